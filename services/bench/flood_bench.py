"""RL-07 campaign (docs/reliability.md §6): a hostile publisher floods every key of a mission with bad input at 1 kHz
for 30 s, against clean runs of the same mission.

    python -m services.bench.flood_bench --map ../shared/maps/marvel_val/3801.png --clean 3 --out deploy/results/flood

Per run: `marvel up` (4 drones, explorer, `--speed`), and for the flood run `services.bench.hostile flood` from
10 % coverage (random bytes, wrong shapes, deep nesting, oversized payloads, NaN and out-of-range numbers, unknown
kinds, replayed real messages). Figures: coverage and longest path of every run, whether the flood run lies within
the clean runs' spread (mean +- 2 standard deviations, or their range if wider), what the flood sent and what each
service counted as refused, and the safety invariants of every run.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from shared.bus.streams import Streams
from shared.bus.zenoh_bus import free_tcp_endpoint
from shared.msgs.models import Mission

PY = [sys.executable, "-m", "services.cli"]


def run(map_spec: str, out: Path, speed: float, flood_s: float, rate_hz: float) -> dict[str, object]:
    """One mission (flooded for `flood_s` from 10 % coverage when `flood_s` > 0); its report's figures."""
    from services.bench.failover_bench import Run, _safety, join_when_up

    ep, mission = free_tcp_endpoint(), "fl"
    out.mkdir(parents=True, exist_ok=True)
    with (out / "up.log").open("wb") as log:
        proc = subprocess.Popen([*PY, "up", "--agents", "4", "--map", map_spec, "--speed", f"{speed:g}", "--listen",
                                 ep, "--mission", mission, "--no-monitor", "--out", str(out), "--max-time", "600"],
                                stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    sent: dict[str, int] = {}
    try:
        if flood_s > 0:
            cov: list[float] = []
            bus = join_when_up(ep, mission, "flood-bench")
            bus.subscribe(Streams.MISSION, lambda m, _k: cov.append(m.coverage) if isinstance(m, Mission) else None)
            while proc.poll() is None and not (cov and cov[-1] > 0.1):
                time.sleep(0.1)
            bus.close()
            fl = subprocess.run([sys.executable, "-m", "services.bench.hostile", "flood", "--connect", ep,
                                 "--mission", mission, "--identity", "monitor/hostile", "--rate", f"{rate_hz:g}",
                                 "--seconds", f"{flood_s:g}"], capture_output=True, text=True, timeout=flood_s + 120,
                                check=False)
            lines = [ln for ln in fl.stdout.splitlines() if ln.startswith("{")]
            sent = json.loads(lines[-1]).get("sent", {}) if lines else {}
        proc.wait(900)
    finally:
        if proc.poll() is None:
            proc.kill()
    rep = json.loads((out / "latest" / "report.json").read_text())
    fig = Run(Path(map_spec).stem, float(rep["coverage"]), float(rep["max_path_m"]), str(rep["end_reason"]),
              proc.returncode)
    _safety(fig, out / "latest", map_spec)
    return {"coverage": fig.coverage, "max_path_m": fig.max_path_m, "end_reason": fig.end_reason,
            "exit_code": fig.exit_code, "restarts": rep["restarts"], "sent": sent,
            "service_rejections": rep["service_rejections"], "min_separation_m": fig.min_separation_m,
            "separation_violations": fig.separation_violations, "fence_violations": fig.fence_violations,
            "wall_time_s": rep["wall_time_s"]}


def main(argv: list[str] | None = None) -> int:
    """Run the clean missions and the flooded one; write `flood.json` / `.md`."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--map", default="../shared/maps/marvel_val/3801.png")
    p.add_argument("--clean", type=int, default=3)
    p.add_argument("--seconds", type=float, default=30.0, help="flood duration [s]")
    p.add_argument("--rate", type=float, default=1000.0, help="flood rate [messages/s]")
    p.add_argument("--speed", type=float, default=10.0)
    p.add_argument("--work", default="/tmp/marvel-flood")
    p.add_argument("--out", default="deploy/results/flood")
    a = p.parse_args(argv)
    t0 = time.monotonic()
    clean = [run(a.map, Path(a.work) / f"clean{i}", a.speed, 0.0, a.rate) for i in range(a.clean)]
    flooded = run(a.map, Path(a.work) / "flood", a.speed, a.seconds, a.rate)
    wall = time.monotonic() - t0
    lengths = np.array([float(str(c["max_path_m"])) for c in clean])
    mean, sd = float(lengths.mean()), float(lengths.std(ddof=1)) if len(lengths) > 1 else 0.0
    lo, hi = min(mean - 2 * sd, float(lengths.min())), max(mean + 2 * sd, float(lengths.max()))
    fl_len = float(str(flooded["max_path_m"]))
    within = lo <= fl_len <= hi
    doc = {"map": a.map, "speed": a.speed, "rate_hz": a.rate, "flood_s": a.seconds, "clean": clean,
           "flooded": flooded, "clean_mean_m": mean, "clean_sd_m": sd, "band_m": [lo, hi],
           "flood_within_band": within, "wall_time_s": wall,
           "command": " ".join(["python -m services.bench.flood_bench", *(argv or sys.argv[1:])])}
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "flood.json").write_text(json.dumps(doc, indent=1))
    sent = flooded["sent"]
    assert isinstance(sent, dict)
    covs = ", ".join(f"{float(str(c['coverage'])):.4f}" for c in clean)
    lens = ", ".join(f"{x:.1f}" for x in lengths)
    lines = [(f"# RL-07 (docs/reliability.md §6): a flood of bad input at {a.rate:g} Hz for {a.seconds:g} s "
              f"({Path(a.map).name}, 4 drones, explorer, --speed {a.speed:g})"), "", f"`{doc['command']}`", "",
             f"{wall:.0f} s wall time on {os.cpu_count()} CPUs.", "",
             f"* clean runs: longest path {lens} m (mean {mean:.1f}, sd {sd:.1f}); coverage {covs}",
             (f"* flooded run: longest path {fl_len:.1f} m, coverage {float(str(flooded['coverage'])):.4f}, "
              f"{'within' if within else 'OUTSIDE'} the clean band [{lo:.1f}, {hi:.1f}] m; restarts "
              f"{flooded['restarts'] or 'none'}"),
             f"* the flood sent {sum(sent.values())} messages: {sent}",
             f"* refused and counted by the services: {flooded['service_rejections']}",
             (f"* safety: {sum(int(str(r['separation_violations'])) for r in [*clean, flooded])} separation "
              f"encounters below 1 m, {sum(int(str(r['fence_violations'])) for r in [*clean, flooded])} states "
              "outside the fence over all runs")]
    (out / "flood.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
