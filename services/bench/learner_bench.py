"""Learner throughput: training samples through a gradient step per second, of the dense reference
implementation and of the current one (attention over packed graphs, one forward per critic in a SAC update,
freed memory kept for reuse), on the same machine, with the same networks and the same batches.

    python -m services.bench.learner_bench --out deploy/results/learner

Data: every decision of `explorer` rollouts on generated maps, recorded as the imitation phase records them (the
teacher acts and labels, random start headings, 4 agents) with the privileged views SAC needs. A behaviour-cloning
step is `bc_step` on a batch of labelled decisions; a SAC update is `SACLearner.update` on a batch of transitions
(critic warm-up off, so the policy and temperature steps run). Samples/s = batch size / median step time.

Every measurement runs in its own process (the allocator setting is per process) after one warm-up step, and the
variants alternate within each round, in an order rotated from round to round, so a load that changes during the
run falls on all of them alike. `old` is the networks, `collate` and the learner at `--baseline-rev` (read from
git) under glibc's default allocator, as the trainer ran before; `new` is the working tree with
`retain_freed_memory()`, as `marvel train` runs now; `old+retain` and `new-glibc` split the gain between the
allocator setting and the code.
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import platform
import random
import statistics
import subprocess
import sys
import tempfile
import time
import types
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

BASELINE_REV = "8bd544f83bd219a369710e2d0e37c9785f32b828"
"""The last commit of `shared/policy/gat.py`, `shared/policy/records.py` and `services/trainer/learner.py` with
the dense reference implementation (dense masked attention over batches padded to their largest graph)."""
BASELINE_FILES = ("shared/policy/gat.py", "shared/policy/records.py", "services/trainer/learner.py")
VARIANTS = {"old": ("old", False), "old+retain": ("old", True), "new-glibc": ("new", False), "new": ("new", True)}
"""Variant -> (implementation, freed memory retained)."""
ROOT = Path(__file__).resolve().parents[2]


@dataclass(frozen=True)
class Spec:
    """One measurement (one child process)."""

    variant: str
    phase: str
    """bc, sac or infer (one forward of a full 360-node graph, one thread)."""
    dim: int
    layers: int
    batch: int
    threads: int
    steps: int
    data: str
    baseline: str
    """Folder holding the baseline sources."""
    seed: int = 0
    omp_wait: str = ""
    """OMP_WAIT_POLICY of the process (empty: libgomp's default, threads spin before they sleep)."""


# ---------------------------------------------------------------- data


def collect(path: Path, maps: str, episodes: int) -> dict[str, Any]:
    """Teacher rollouts with privileged views (cached in `path`)."""
    key = {"maps": maps, "episodes": episodes}
    if path.is_file():
        with path.open("rb") as f:
            blob = pickle.load(f)
        if blob.get("key") == key:
            return blob
    from services.trainer.rollout import RolloutJob, play
    from shared.policy.checkpoint import NetConfig
    from shared.world.config import WorldConfig
    from shared.world.mapspec import resolve_maps

    world = WorldConfig(initial_heading="random")
    results = []
    for e, src in enumerate(resolve_maps(maps, episodes)):
        t0 = time.perf_counter()
        r = play(RolloutJob(episode=e, source=src, seed=0, world=world, n_agents=4, net=NetConfig(dim=64, layers=4),
                            weights=None, beta=1.0, teacher="explorer", privileged=True))
        print(f"learner_bench: episode {e} ({src.name}): {len(r.decisions)} decisions in "
              f"{time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)
        results.append(r.decisions)
    blob = {"key": key, "episodes": results}
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("wb") as f:
        pickle.dump(blob, f)
    return blob


def data_stats(blob: dict[str, Any]) -> dict[str, Any]:
    """Graph sizes of the recorded decisions."""
    ds = [d for ep in blob["episodes"] for d in ep]
    pol = [d.obs.n for d in ds]
    priv = [d.priv.n for d in ds]
    deg = [float((d.obs.neighbours >= 0).sum(1).mean()) for d in ds]
    return {"decisions": len(ds), "labelled": sum(d.label >= 0 for d in ds),
            "policy_nodes_mean": statistics.fmean(pol), "policy_nodes_max": max(pol),
            "critic_nodes_mean": statistics.fmean(priv), "critic_nodes_max": max(priv),
            "policy_list_length_mean": statistics.fmean(deg)}


# ---------------------------------------------------------------- implementations


def _module(name: str, source: str, preset: dict[str, Any]) -> types.ModuleType:
    mod = types.ModuleType(name)
    mod.__dict__.update(preset)
    sys.modules[name] = mod
    exec(compile(source, f"<{name}>", "exec"), mod.__dict__)
    return mod


def baseline_sources(rev: str, folder: Path) -> None:
    """Write the baseline files of `rev` into `folder` (from git).

    Raises:
        RuntimeError: git cannot show them.
    """
    folder.mkdir(parents=True, exist_ok=True)
    for path in BASELINE_FILES:
        out = subprocess.run(["git", "show", f"{rev}:{path}"], cwd=ROOT, capture_output=True, text=True, check=False)
        if out.returncode != 0:
            raise RuntimeError(f"git show {rev}:{path}: {out.stderr.strip()}")
        (folder / Path(path).name).write_text(out.stdout)


def implementation(name: str, baseline: Path) -> types.SimpleNamespace:
    """PolicyNet, bc_step, SACLearner and Transition of the working tree (`new`) or of the baseline (`old`)."""
    if name == "new":
        from services.trainer import learner
        from shared.policy import gat
    else:
        gat = _module("marvel_baseline_gat", (baseline / "gat.py").read_text(), {})
        records = _module("marvel_baseline_records", (baseline / "records.py").read_text(), {})
        src = (baseline / "learner.py").read_text()
        for line in ("from shared.policy.gat import PolicyNet, QNet\n", "from shared.policy.records import collate\n"):
            if line not in src:
                raise RuntimeError(f"baseline learner.py has no {line.strip()!r}")
            src = src.replace(line, "")
        learner = _module("marvel_baseline_learner", src,
                          {"PolicyNet": gat.PolicyNet, "QNet": gat.QNet, "collate": records.collate})
    return types.SimpleNamespace(PolicyNet=gat.PolicyNet, bc_step=learner.bc_step, SACLearner=learner.SACLearner,
                                 Transition=learner.Transition)


# ---------------------------------------------------------------- one measurement (child process)


def _full_graph(n: int = 360, k: int = 25) -> dict[str, Any]:
    """The worst-case inference input of `marvel perf` (`shared/eval/perf.py`)."""
    import torch

    g = torch.Generator().manual_seed(0)
    em = torch.ones(1, n, n, dtype=torch.bool)
    em[0, torch.arange(n), torch.arange(n)] = False
    em[0, torch.arange(n)[:, None], torch.randint(0, n, (n, 24), generator=g)] = False
    return {"node_inputs": torch.randn(1, n, 6, generator=g), "node_padding_mask": torch.zeros(1, n, dtype=torch.bool),
            "edge_mask": em, "current_index": torch.zeros(1, 1, dtype=torch.long),
            "current_edge": torch.randint(0, n, (1, k), generator=g),
            "frontier_distribution": torch.rand(1, n, 36, generator=g),
            "heading_visited": torch.rand(1, n, 36, generator=g),
            "neighbor_best_headings": torch.rand(1, k, 3, 36, generator=g),
            "action_mask": torch.ones(1, k * 3, dtype=torch.bool)}


def attention_variants(batch: dict[str, Any], dim: int, heads: int = 4) -> tuple[Any, dict[str, Any]]:
    """Three ways to compute one encoder layer's graph attention from packed q, k, v (T, 3D), for the `attention`
    phase: per chunk of similar-sized graphs (shipped), over each node's neighbour list (gathered keys and values,
    nodes grouped by list length), and dense over the batch padded to its largest graph (before).

    Returns:
        (the packed (T, 3D) input, name -> function of it).
    """
    import torch
    import torch.nn.functional as F

    from shared.policy.gat import NEG, PackedGraphs

    graphs = PackedGraphs.build(batch["node_padding_mask"], neighbours=batch["neighbours"])
    hd = dim // heads
    (b, n), rows = batch["node_padding_mask"].shape, graphs.rows
    if rows is None:
        raise ValueError("the attention phase needs a batch with padding")
    t = rows.numel()
    qkv = torch.randn(t, 3 * dim).requires_grad_()
    pos = torch.full((b * n,), t, dtype=torch.long)
    pos[rows] = torch.arange(t)
    nb = batch["neighbours"].reshape(b * n, -1)[rows]
    keys = torch.where(nb >= 0, pos[(nb.clamp(min=0) + rows[:, None] // n * n)], torch.arange(t)[:, None])
    degree, order = torch.sort((nb >= 0).sum(1), stable=True)
    groups, lo = [], 0
    for width in (5, 9, 13, 17, 21, nb.shape[1]):
        hi = int((degree <= width).sum())
        if hi > lo:
            idx = order[lo:hi]
            w = int(degree[hi - 1])
            groups.append((idx, keys[idx, :w].reshape(-1), torch.zeros(hi - lo, w, 1).masked_fill(
                (nb[idx, :w] < 0)[..., None], NEG), w))
            lo = hi
    back = torch.argsort(torch.cat([g[0] for g in groups]))
    dense_bias = torch.zeros(b, 1, n, n).masked_fill(batch["edge_mask"][:, None] | batch["node_padding_mask"][:, None,
                                                                                                           None], NEG)

    def chunked(x: Any) -> Any:  # as MultiHeadAttention.attend_graphs
        x = torch.cat((x, x.new_zeros(1, 3 * dim)))
        outs = []
        for (first, c, size), slots, bias in zip(graphs.chunks, graphs.slots, graphs.bias, strict=True):
            chunk = x[first:first + c * size] if slots is None else x.index_select(0, slots)
            q, k, v = chunk.view(c, size, 3, heads, hd).permute(2, 0, 3, 1, 4)
            outs.append(F.scaled_dot_product_attention(q, k, v, attn_mask=bias).transpose(1, 2).reshape(-1, dim))
        out = torch.cat(outs)
        return out if graphs.back is None else out.index_select(0, graphs.back)

    def neighbour_lists(x: Any) -> Any:
        q, k, v = x[:, :dim], x[:, dim:2 * dim], x[:, 2 * dim:]
        outs = []
        for idx, flat, bias, w in groups:
            m = len(idx)
            kg, vg = (y.index_select(0, flat).view(m, w, heads, hd) for y in (k, v))
            p = torch.softmax((q.index_select(0, idx).view(m, 1, heads, hd) * kg).sum(-1) / hd**0.5 + bias, dim=1)
            outs.append((p[..., None] * vg).sum(1).reshape(m, dim))
        return torch.cat(outs).index_select(0, back)

    def dense(x: Any) -> Any:
        padded = torch.cat((x, x.new_zeros(1, 3 * dim))).index_select(0, pos).view(b, n, 3, heads, hd)
        q, k, v = padded.permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=dense_bias).transpose(1, 2).reshape(b * n, dim)
        return out.index_select(0, rows)

    return qkv, {"chunked dense (shipped)": chunked, "neighbour lists": neighbour_lists, "dense padded (before)": dense}


def measure(spec: Spec) -> dict[str, Any]:
    """Run one measurement in this process and return its per-step wall and CPU times."""
    import torch

    from services.trainer.config import SACConfig
    from services.trainer.learner import retain_freed_memory
    from shared.policy.checkpoint import NetConfig
    from shared.world.config import WorldConfig

    impl_name, retain = VARIANTS[spec.variant]
    torch.set_num_threads(spec.threads)
    retained = retain_freed_memory() if retain else False
    impl = implementation(impl_name, Path(spec.baseline))
    torch.manual_seed(spec.seed)
    net = NetConfig(dim=spec.dim, layers=spec.layers, heads=4, use_headings=True)
    policy = impl.PolicyNet(6, spec.dim, spec.layers, 4, use_headings=True)
    load0 = os.getloadavg()[0]
    walls, cpus = [], []
    if spec.phase == "attention":
        from shared.policy.records import collate

        with open(spec.data, "rb") as f:
            decisions = [d for ep in pickle.load(f)["episodes"] for d in ep]
        items = random.Random(spec.seed).sample(decisions, spec.batch)
        batch = collate([d.obs for d in items], [d.actions for d in items], WorldConfig(), edge_mask=True)
        qkv, fns = attention_variants(batch, spec.dim)
        grad = torch.randn(qkv.shape[0], spec.dim)
        ref = fns["dense padded (before)"](qkv).detach()
        times: dict[str, list[float]] = {k: [] for k in fns}
        for _ in range(spec.steps):
            for name, fn in fns.items():
                assert torch.allclose(fn(qkv).detach(), ref, atol=1e-4)
                qkv.grad = None
                c0 = time.process_time()
                fn(qkv).backward(grad)
                times[name].append(time.process_time() - c0)
        return {**asdict(spec), "retained": retained, "cpu_s_by_variant": times, "load_start": load0,
                "load_end": os.getloadavg()[0], "wall_s": [], "cpu_s": []}
    if spec.phase == "infer":
        policy.eval()
        full = _full_graph()
        with torch.inference_mode():
            for i in range(spec.steps + 3):
                w0, c0 = time.perf_counter(), time.process_time()
                policy(full)
                if i >= 3:
                    walls.append(time.perf_counter() - w0)
                    cpus.append(time.process_time() - c0)
    else:
        with open(spec.data, "rb") as f:
            episodes = pickle.load(f)["episodes"]
        world = WorldConfig(initial_heading="random")
        rng = random.Random(spec.seed)
        if spec.phase == "bc":
            opt = torch.optim.Adam(policy.parameters(), lr=1e-3)
            pool: list[Any] = [d for ep in episodes for d in ep if d.label >= 0]

            def step(items: list[Any]) -> None:
                impl.bc_step(policy, opt, items, world, net)
        else:
            sac = impl.SACLearner(policy, net, SACConfig(batch_size=spec.batch, lr_q=1e-4), world, 4)
            pool = [impl.Transition(now=d, nxt=ds[j + 4] if j + 4 < len(ds) and not d.done else None)
                    for ds in episodes for j, d in enumerate(ds)]  # as Trainer._add_transitions

            def step(items: list[Any]) -> None:
                sac.update(items)
        batches = [rng.sample(pool, spec.batch) for _ in range(spec.steps + 1)]
        for i, items in enumerate(batches):  # the first is the warm-up
            w0, c0 = time.perf_counter(), time.process_time()
            step(items)
            if i:
                walls.append(time.perf_counter() - w0)
                cpus.append(time.process_time() - c0)
    return {**asdict(spec), "retained": retained, "wall_s": walls, "cpu_s": cpus,
            "load_start": load0, "load_end": os.getloadavg()[0]}


def _spawn(spec: Spec, timeout_s: float) -> dict[str, Any]:
    cmd = [sys.executable, "-m", "services.bench.learner_bench", "--child", json.dumps(asdict(spec))]
    env = {**os.environ, "OMP_WAIT_POLICY": spec.omp_wait} if spec.omp_wait else None
    try:
        out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout_s, check=False, env=env)
    except subprocess.TimeoutExpired:
        return {**asdict(spec), "error": f"timed out after {timeout_s:.0f} s"}
    if out.returncode != 0:
        return {**asdict(spec), "error": out.stderr.strip().splitlines()[-1] if out.stderr.strip() else "failed"}
    return dict(json.loads(out.stdout.strip().splitlines()[-1]))


# ---------------------------------------------------------------- report


def summarise(results: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per configuration: samples/s of each variant and the speed-ups of `new` over the others."""
    rows: dict[tuple, dict[str, Any]] = {}
    for r in results:
        if "error" in r or r["phase"] == "attention":
            continue
        key = (r["phase"], r["dim"], r["layers"], r["batch"], r["threads"], r.get("omp_wait", ""))
        row = rows.setdefault(key, {"phase": r["phase"], "dim": r["dim"], "layers": r["layers"], "batch": r["batch"],
                                    "threads": r["threads"], "omp_wait": key[-1], "wall_s": {}, "cpu_s": {}})
        row["wall_s"].setdefault(r["variant"], []).extend(r["wall_s"])
        row["cpu_s"].setdefault(r["variant"], []).extend(r["cpu_s"])
    out = []
    for row in rows.values():
        med = {v: statistics.median(t) for v, t in row["wall_s"].items()}
        row["median_step_s"] = med
        row["median_cpu_s"] = {v: statistics.median(t) for v, t in row["cpu_s"].items()}
        if row["phase"] != "infer":
            row["samples_per_s"] = {v: row["batch"] / t for v, t in med.items()}
        for base in ("old", "old+retain", "new-glibc"):
            if base in med and "new" in med:
                row[f"speedup_vs_{base}"] = med[base] / med["new"]
                row[f"cpu_speedup_vs_{base}"] = row["median_cpu_s"][base] / row["median_cpu_s"]["new"]
        out.append(row)
    return sorted(out, key=lambda r: ({"bc": 0, "sac": 1, "infer": 2}[r["phase"]], r["dim"], r["batch"], r["threads"],
                                      r["omp_wait"]))


def markdown(report: dict[str, Any]) -> str:
    """The report as a markdown page."""
    env = report["environment"]
    data = report["data"]
    lines = [
        "# Learner throughput (`python -m services.bench.learner_bench`)", "",
        (f"{env['cpu_count']} CPUs ({env['processor']}), torch {env['torch']}, {env['threads']} torch threads per "
         f"learner; load average {env['load_start']:.1f} at the start, {env['load_end']:.1f} at the end (other jobs "
         f"ran beside it); whole run {report['wall_time_s'] / 60:.1f} min. Baseline `{report['baseline_rev'][:10]}`. "
         f"Every figure is the median over {report['rounds']} rounds x {report['steps']} timed steps (after one "
         "warm-up step per process); the variants alternated within each round, so they saw the same load."), "",
        (f"Data: {data['decisions']} decisions of `explorer` on `{report['maps']}` ({report['episodes']} episodes, "
         f"4 agents); policy graphs {data['policy_nodes_mean']:.0f} nodes on average (max "
         f"{data['policy_nodes_max']}), critic graphs {data['critic_nodes_mean']:.0f} (max "
         f"{data['critic_nodes_max']}), {data['policy_list_length_mean']:.1f} keys per neighbour list on average."), "",
        ("Samples/s = batch / median step wall time (a SAC sample is one transition through the policy, both "
         "critics and both targets). `old`: the code at the baseline, glibc's default allocator (the trainer "
         "before); `new`: this tree with freed memory retained (the trainer now). The speed-up in CPU time (user + "
         "system, all threads) is less sensitive to the other jobs."), "",
        "| phase | width / layers | batch | old | old+retain | new-glibc | new | new / old (wall) | new / old (CPU) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    main_rows = [r for r in report["summary"] if r["phase"] != "infer" and r["threads"] == env["threads"]
                 and not r["omp_wait"]]
    for r in main_rows:
        sps = r["samples_per_s"]
        cells = [f"{sps[v]:.1f}" if v in sps else "" for v in VARIANTS]
        speed = f"x{r['speedup_vs_old']:.2f}" if "speedup_vs_old" in r else ""
        cpu = f"x{r['cpu_speedup_vs_old']:.2f}" if "cpu_speedup_vs_old" in r else ""
        lines.append(f"| {r['phase']} | {r['dim']} / {r['layers']} | {r['batch']} | {' | '.join(cells)} | {speed} | "
                     f"{cpu} |")
    thread_rows = [r for r in report["summary"] if r["phase"] != "infer" and r not in main_rows]
    if thread_rows:
        lines += ["", ("Thread settings (the same batches; OMP_WAIT_POLICY=PASSIVE makes idle OpenMP threads sleep "
                       "instead of spinning against the other jobs), samples/s:"), "",
                  "| phase | width / layers | batch | torch threads | OMP_WAIT_POLICY | old | new |",
                  "|---|---|---|---|---|---|---|"]
        for r in [*thread_rows, *(r for r in main_rows if (r["phase"], r["dim"], r["batch"]) in
                                   {(t["phase"], t["dim"], t["batch"]) for t in thread_rows})]:
            sps = r["samples_per_s"]
            lines.append(f"| {r['phase']} | {r['dim']} / {r['layers']} | {r['batch']} | {r['threads']} | "
                         f"{r['omp_wait'] or 'default'} | {sps.get('old', float('nan')):.1f} | "
                         f"{sps.get('new', float('nan')):.1f} |")
    attention: dict[tuple[int, int], dict[str, list[float]]] = {}
    for r in report["results"]:
        if r["phase"] == "attention" and "error" not in r:
            for name, ts in r["cpu_s_by_variant"].items():
                attention.setdefault((r["dim"], r["layers"]), {}).setdefault(name, []).extend(ts)
    if attention:
        names = list(next(iter(attention.values())))
        lines += ["", ("Attention alone, one encoder layer forward + backward from packed q, k, v, policy batch of "
                       "64, one thread, median CPU ms (`attention_variants`):"), "",
                  f"| width | {' | '.join(names)} |", "|---|" + "---|" * len(names)]
        for (dim, _layers), by in attention.items():
            lines.append(f"| {dim} | " + " | ".join(f"{1e3 * statistics.median(by[k]):.0f}" for k in names) + " |")
    infer = [r for r in report["summary"] if r["phase"] == "infer"]
    if infer:
        lines += ["", ("Inference, one forward of a full 360-node graph (`marvel perf`'s worst case, dense edge "
                       "mask converted to neighbour lists inside the forward), one thread, median ms:"), "",
                  "| width / layers | old | new |", "|---|---|---|"]
        for r in infer:
            med = r["median_step_s"]
            lines.append(f"| {r['dim']} / {r['layers']} | {1e3 * med.get('old', float('nan')):.1f} | "
                         f"{1e3 * med.get('new', float('nan')):.1f} |")
    errors = [r for r in report["results"] if "error" in r]
    if errors:
        lines += ["", "Failed measurements:", ""]
        lines += [f"* {e['variant']} {e['phase']} {e['dim']}/{e['layers']} batch {e['batch']}: {e['error']}"
                  for e in errors]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    """Collect the data, run the measurements round by round, write `learner_bench.json` / `.md`."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--maps", default="generated:2000")
    p.add_argument("--episodes", type=int, default=6, help="teacher episodes to record")
    p.add_argument("--data", default="runs/bench/learner_data.pkl", help="cache of the recorded decisions")
    p.add_argument("--sizes", default="64x4,128x6", help="width x layers, comma separated")
    p.add_argument("--batches", default="64,128,256")
    p.add_argument("--phases", default="bc,sac")
    p.add_argument("--threads", type=int, default=1,
                   help="torch threads of the learner in the main table (the trainer's configs use 2; see "
                        "--thread-settings)")
    p.add_argument("--steps", type=int, default=2, help="timed steps per process")
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--thread-settings", default="64x4",
                   help="sizes whose batch-64 steps also run with 1 and 2 threads, and 2 with OMP_WAIT_POLICY=PASSIVE")
    p.add_argument("--attribution", default="64x4",
                   help="sizes whose batch-64 steps also run old+retain and new-glibc (comma separated, empty: none)")
    p.add_argument("--baseline-rev", default=BASELINE_REV)
    p.add_argument("--timeout", type=float, default=3600.0, help="per measurement [s]")
    p.add_argument("--out", default="deploy/results/learner")
    p.add_argument("--child", help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.child:
        print(json.dumps(measure(Spec(**json.loads(a.child)))))
        return 0
    import torch

    t0 = time.monotonic()
    load_start = os.getloadavg()[0]
    data_path = Path(a.data)
    blob = collect(data_path, a.maps, a.episodes)
    sizes = [tuple(int(x) for x in s.split("x")) for s in a.sizes.split(",") if s]
    attribution = {tuple(int(x) for x in s.split("x")) for s in a.attribution.split(",") if s}
    with tempfile.TemporaryDirectory() as tmp:
        baseline_sources(a.baseline_rev, Path(tmp))
        specs: list[list[Spec]] = []
        for dim, layers in sizes:
            for phase in a.phases.split(","):
                for batch in (int(b) for b in a.batches.split(",")):
                    variants = list(VARIANTS) if (dim, layers) in attribution and batch == 64 else ["old", "new"]
                    specs.append([Spec(v, phase, dim, layers, batch, a.threads, a.steps, str(data_path), tmp)
                                  for v in variants])
            if f"{dim}x{layers}" in a.thread_settings.split(","):
                specs += [[Spec(v, phase, dim, layers, 64, threads, a.steps, str(data_path), tmp, omp_wait=w)
                           for v in ("old", "new") for threads, w in ((1, ""), (2, ""), (2, "PASSIVE"))
                           if (threads, w) != (a.threads, "")] for phase in a.phases.split(",")]
            specs.append([Spec(v, "infer", dim, layers, 1, 1, 30, str(data_path), tmp) for v in ("old", "new")])
            specs.append([Spec("new", "attention", dim, layers, 64, 1, 3, str(data_path), tmp)])
        results = []
        for rnd in range(a.rounds):
            for group in specs:
                shift = rnd % len(group)
                for spec in group[shift:] + group[:shift]:
                    r = _spawn(spec, a.timeout)
                    r["round"] = rnd
                    results.append(r)
                    took = (f"{statistics.median(r['wall_s']):.3f} s/step" if r.get("wall_s") else
                            r.get("error", "done"))
                    print(f"learner_bench: round {rnd} {spec.variant:10s} {spec.phase} {spec.dim}/{spec.layers} "
                          f"batch {spec.batch}: {took}", file=sys.stderr, flush=True)
    report = {"baseline_rev": a.baseline_rev, "maps": a.maps, "episodes": a.episodes, "rounds": a.rounds,
              "steps": a.steps, "data": data_stats(blob), "wall_time_s": time.monotonic() - t0,
              "environment": {"cpu_count": os.cpu_count(), "processor": platform.processor() or platform.machine(),
                              "torch": torch.__version__, "threads": a.threads, "python": platform.python_version(),
                              "load_start": load_start, "load_end": os.getloadavg()[0]},
              "summary": summarise(results), "results": results}
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "learner_bench.json").write_text(json.dumps(report, indent=1))
    text = markdown(report)
    (out / "learner_bench.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
