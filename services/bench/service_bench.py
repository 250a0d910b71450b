"""Asynchronous service mode versus the lockstep benchmark on the same maps and start states.

For each map: one `marvel up` mission (every service its own process, real Zenoh on loopback) and one lockstep
episode with the same planner, team size, sensor and episode seed (so the same take-off poses). Writes
`service_bench.json` and `service_bench.md` with per-map longest paths, their ratio, and the service-mode
latencies, delta sizes and planner decision times.

    python -m services.bench.service_bench --maps ../shared/maps/marvel_val --limit 20 --speed 10
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

from services.launcher.settings import UpSettings
from services.launcher.up import up
from shared.eval.bench import episode_seed
from shared.eval.episode import run_episode
from shared.planning.registry import make_planner
from shared.world.config import WorldConfig
from shared.world.mapspec import resolve_maps


def main(argv: list[str] | None = None) -> int:
    """Run the comparison and write its report."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--maps", default="../shared/maps/marvel_val")
    p.add_argument("--limit", type=int, default=20)
    p.add_argument("--agents", type=int, default=4)
    p.add_argument("--planner", default="explorer")
    p.add_argument("--speed", type=float, default=10.0, help="simulated seconds per wall second")
    p.add_argument("--out", default="runs/service_bench")
    p.add_argument("--no-lockstep", action="store_true", help="service missions only (latency runs)")
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    pooled: dict[str, list[float]] = {}
    t_start = time.monotonic()
    for src in resolve_maps(args.maps, limit=args.limit):
        grid = src.load()
        seed = episode_seed(grid.name)
        lock = None if args.no_lockstep else run_episode(grid, make_planner(args.planner), args.agents,
                                                         WorldConfig(), seed)[0]
        t0 = time.monotonic()
        res = up(UpSettings(agents=args.agents, map=src.path or f"generated:{src.seed}", planner=args.planner,
                            seed=seed, time_scale=args.speed, mission=f"bench-{grid.name}"[:32].lower(),
                            out=str(out / grid.name), monitor=False, record=False, max_time_s=900.0))
        row = {"map": grid.name, "seed": seed, "lockstep_m": lock.trajectory_length_m if lock else float("nan"),
               "lockstep_success": lock.success if lock else None, "service_m": res.max_path_m,
               "service_coverage": res.coverage, "service_end": res.end_reason,
               "wall_s": time.monotonic() - t0,
               **{k: res.figures[k] for k in ("loop_ms_p50", "loop_ms_p99", "loop_total_ms_p99", "plan_ms_p50",
                                      "plan_ms_p95", "delta_bytes_median", "holds", "intents")}}
        row["ratio"] = row["service_m"] / max(row["lockstep_m"], 1e-9)
        rows.append(row)
        for name, values in res.figures["samples"].items():
            pooled.setdefault(name, []).extend(values)
        print(f"{grid.name}: lockstep {row['lockstep_m']:.1f} m, service {row['service_m']:.1f} m "
              f"({100 * (row['ratio'] - 1):+.1f} %), coverage {100 * row['service_coverage']:.2f} %, "
              f"loop p99 {row['loop_ms_p99']} ms, plan p95 {row['plan_ms_p95']} ms", flush=True)
        (out / "service_bench.json").write_text(json.dumps(rows, indent=1, default=float))
        if res.end_reason == "interrupted":
            print("interrupted: stopping the benchmark", flush=True)
            break
    lock_m = np.array([r["lockstep_m"] for r in rows])
    serv_m = np.array([r["service_m"] for r in rows])
    lines = ["# Service mode vs lockstep", "",
             (f"{len(rows)} maps from {args.maps}, {args.agents} drones, planner {args.planner}, time scale "
              f"{args.speed:g}; {time.monotonic() - t_start:.0f} s wall time in all on {os.cpu_count()} CPUs"), "",
             (f"* lockstep longest path {lock_m.mean():.1f} ± {lock_m.std():.1f} m; service mode "
              f"{serv_m.mean():.1f} ± {serv_m.std():.1f} m ({100 * (serv_m.mean() / lock_m.mean() - 1):+.1f} %)"),
             f"* service missions reaching > 99 %: {sum(r['service_coverage'] > 0.99 for r in rows)}/{len(rows)}",
             *(f"* {name} over all missions: p50 {np.percentile(v, 50):.1f}, p95 {np.percentile(v, 95):.1f}, "
               f"p99 {np.percentile(v, 99):.1f} ({len(v)} samples)" for name, v in pooled.items() if v),
             "", "| map | lockstep m | service m | ratio | coverage % | loop p99 ms | plan p95 ms | delta median B |",
             "|---|---|---|---|---|---|---|---|"]
    lines.extend(f"| {r['map']} | {r['lockstep_m']:.1f} | {r['service_m']:.1f} | {r['ratio']:.3f} | "
                 f"{100 * r['service_coverage']:.2f} | {r['loop_ms_p99']:.1f} | {r['plan_ms_p95']:.1f} | "
                 f"{r['delta_bytes_median']:.0f} |" for r in rows)
    (out / "service_bench.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines[:6]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
