"""The floor under a behaviour-cloning step: the time of its per-node dense layers alone on this CPU.

    python -m services.bench.learner_floor --out deploy/results/learner

Every graph encoder layer multiplies each real node's features by the q, k, v and output projections (D x 4D) and
the two FFN matrices (D x 512 and 512 x D); with T real nodes in a batch that is 2 T (4 D^2 + 1024 D) FLOPs a
layer forward and about twice that backward. This times exactly those matrix products (torch.nn.Linear forward
and backward, random data, one torch thread, freed memory retained as `marvel train` does) for the real node
count of batches drawn from the recorded data of `learner_bench` (`runs/bench/learner_data.pkl`, made by
`python -m services.bench.learner_bench`), and reports their rate and what a step could reach if attention, the
frontier convolution, the decoder, the losses, the optimiser and the collation cost nothing: an upper bound on the
learner's samples/s for that network and batch.
"""

from __future__ import annotations

import argparse
import json
import pickle
import random
import statistics
import sys
import time
from pathlib import Path


def floor_s(nodes: int, dim: int, layers: int, hidden: int = 512, repeats: int = 5) -> tuple[float, float]:
    """(median seconds, GFLOP) of the encoder's dense layers forward + backward for `nodes` packed nodes."""
    import torch

    x = torch.randn(nodes, dim, requires_grad=True)
    mods = [torch.nn.Linear(dim, 3 * dim, bias=False), torch.nn.Linear(dim, dim, bias=False),
            torch.nn.Linear(dim, hidden), torch.nn.Linear(hidden, dim)]
    times = []
    for _ in range(repeats + 1):
        t0 = time.perf_counter()
        for _layer in range(layers):
            h = mods[1](mods[0](x)[:, :dim])
            out = mods[3](torch.relu(mods[2](h)))
            out.sum().backward()
        times.append(time.perf_counter() - t0)
    flops = 3 * 2 * nodes * (4 * dim * dim + 2 * dim * hidden) * layers  # forward, and backward as twice that
    return statistics.median(times[1:]), flops / 1e9


def main(argv: list[str] | None = None) -> int:
    """Time the floor for each size and write `learner_floor.json` / `.md`."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", default="runs/bench/learner_data.pkl")
    p.add_argument("--sizes", default="64x4,128x6")
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--batches", type=int, default=5, help="batches drawn to average the node count")
    p.add_argument("--bench", default="deploy/results/learner/learner_bench.json",
                   help="learner_bench results to set the floor against (optional)")
    p.add_argument("--out", default="deploy/results/learner")
    a = p.parse_args(argv)
    import torch

    from services.trainer.learner import retain_freed_memory

    torch.set_num_threads(1)
    retain_freed_memory()  # as the trainer runs: no page faults on reallocated activations
    t0 = time.monotonic()
    with Path(a.data).open("rb") as f:
        blob = pickle.load(f)
    labelled = [d for ep in blob["episodes"] for d in ep if d.label >= 0]
    rng = random.Random(0)
    nodes = round(statistics.mean(sum(d.obs.n for d in rng.sample(labelled, a.batch)) for _ in range(a.batches)))
    measured: dict[tuple[int, int], dict[str, float]] = {}
    bench = Path(a.bench)
    if bench.is_file():
        for r in json.loads(bench.read_text())["summary"]:
            if r["phase"] == "bc" and r["batch"] == a.batch and r["threads"] == 1 and not r.get("omp_wait"):
                measured[(r["dim"], r["layers"])] = r["samples_per_s"]
    rows = []
    for size in a.sizes.split(","):
        dim, layers = (int(x) for x in size.split("x"))
        sec, gflop = floor_s(nodes, dim, layers)
        row = {"dim": dim, "layers": layers, "batch": a.batch, "nodes": nodes, "floor_s": sec, "gflop": gflop,
               "gflop_per_s": gflop / sec, "ceiling_samples_per_s": a.batch / sec,
               **{f"measured_{k}": v for k, v in measured.get((dim, layers), {}).items()}}
        rows.append(row)
        print(f"learner_floor: {dim}/{layers}: {1e3 * sec:.0f} ms, {gflop / sec:.1f} GFLOP/s", file=sys.stderr)
    report = {"data": a.data, "rows": rows, "wall_time_s": time.monotonic() - t0, "torch": torch.__version__}
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "learner_floor.json").write_text(json.dumps(report, indent=1))
    lines = [f"# The floor under a behaviour-cloning step (batch {a.batch}, one torch thread)", "",
             (f"`python -m services.bench.learner_floor` ({report['wall_time_s']:.0f} s wall time; {nodes} real "
              f"nodes per batch on average over {a.batches} batches of the recorded explorer decisions)."), "",
             ("| width / layers | dense layers fwd+bwd [ms] | GFLOP | GFLOP/s | ceiling [samples/s] | old | new | "
              "ceiling / old |"), "|---|---|---|---|---|---|---|---|"]

    def cell(v: float | None, fmt: str) -> str:
        return "" if v is None else format(v, fmt)

    for r in rows:
        old, new, ceiling = r.get("measured_old"), r.get("measured_new"), r["ceiling_samples_per_s"]
        ratio = None if old is None else ceiling / old
        lines.append(f"| {r['dim']} / {r['layers']} | {1e3 * r['floor_s']:.0f} | {r['gflop']:.1f} | "
                     f"{r['gflop_per_s']:.1f} | {ceiling:.0f} | {cell(old, '.1f')} | {cell(new, '.1f')} | "
                     f"{'' if ratio is None else f'x{ratio:.1f}'} |")
    lines += ["", ("`old` / `new`: samples/s of the whole step from `learner_bench.md` (same batch, one thread). The "
                   "ceiling counts only these matrix products: any implementation of the same network on this CPU "
                   "and thread count is slower than it.")]
    (out / "learner_floor.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
