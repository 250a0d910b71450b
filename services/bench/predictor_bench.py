"""Latency of the map predictor on one core: P(free) of every cell of a full map's belief.

    python -m services.bench.predictor_bench [--weights FILE] [--calls 200] [--out deploy/results/predictor]

For each map (by default a reference map, `marvel_train/3600.png`, the last of `marvel_train[:3600]`, 250 x 250
cells = 100 m square, falling back to `generated:5000` without `../shared`, and a generated map, `generated:7`) it
plays a few
lockstep steps of `nearest` (4 agents) for a realistic belief, then times `predict_cells` (pooling, the network,
upsampling: all of what a planner would call) with `torch.set_num_threads(1)`: p50 / p95 / max over `--calls`
calls after 10 warm-up calls. The latency does not depend on the weights' values: without `--weights` (or a file
at the default path) a fresh network of the default size is timed. The issue's target is p95 <= 20 ms.
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

DEFAULT_WEIGHTS = "policy_weights/predictor/predictor.pt"


def time_calls_ms(fn: Callable[[], object], calls: int, warmup: int = 10,
                  clock: Callable[[], float] = time.perf_counter) -> list[float]:
    """Milliseconds of each of `calls` calls of `fn`, after `warmup` untimed ones."""
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(calls):
        t0 = clock()
        fn()
        out.append((clock() - t0) * 1e3)
    return out


def summarise_ms(times_ms: list[float]) -> dict[str, float]:
    """p50 / p95 / max / mean of a list of milliseconds."""
    a = np.asarray(times_ms, dtype=np.float64)
    return {"p50_ms": float(np.percentile(a, 50)), "p95_ms": float(np.percentile(a, 95)), "max_ms": float(a.max()),
            "mean_ms": float(a.mean()), "calls": float(a.size)}


def bench_belief(spec: str, steps: int = 6) -> tuple[str, np.ndarray, float]:
    """(map name, belief codes, explored rate) after a few `nearest` steps of 4 agents on the map `spec`."""
    from shared.planning.registry import make_planner
    from shared.sim.loop import PlannerDecider, apply_step
    from shared.world.config import WorldConfig
    from shared.world.mapspec import load_one
    from shared.world.world import ExplorationWorld

    grid = load_one(spec)
    cfg = WorldConfig()
    world = ExplorationWorld(grid, 4, cfg, seed=1)
    planner = make_planner("nearest")
    planner.reset(4, cfg, 1)
    decide = PlannerDecider(planner)
    for _ in range(steps):
        if world.done:
            break
        apply_step(world, decide(world))
    return grid.name, world.belief.belief.copy(), world.belief.explored_rate()


def main(argv: list[str] | None = None) -> int:
    """Time the predictor on each map and print (and optionally write) the figures as JSON."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--weights", default=None, help=f"predictor weights (default: {DEFAULT_WEIGHTS} if present)")
    p.add_argument("--maps", default="../shared/maps/marvel_train/3600.png,generated:7",
                   help="comma-separated map specs (a missing file falls back to generated:5000)")
    p.add_argument("--calls", type=int, default=200)
    p.add_argument("--out", default=None, help="folder for predictor_bench.json")
    args = p.parse_args(argv)

    import torch

    from shared.policy.predictor import LearnedPredictor, PredictorNet, load_predictor, n_parameters
    from shared.world.config import WorldConfig
    from shared.world.mapspec import maps_exist

    cell_m = WorldConfig().cell_size_m
    torch.set_num_threads(1)
    weights = args.weights or (DEFAULT_WEIGHTS if Path(DEFAULT_WEIGHTS).is_file() else None)
    predictor = load_predictor(weights) if weights else LearnedPredictor(PredictorNet())
    rows: list[dict[str, Any]] = []
    results: dict[str, Any] = {"weights": weights or "(fresh network, default size)",
                               "parameters": n_parameters(predictor.net), "net": asdict(predictor.net.cfg),
                               "torch_threads": torch.get_num_threads(), "maps": rows}
    for spec in (s.strip() for s in args.maps.split(",") if s.strip()):
        spec_used = spec if maps_exist(spec) else "generated:5000"
        name, belief, explored = bench_belief(spec_used)
        times = time_calls_ms(functools.partial(predictor.predict_cells, belief), args.calls)
        row = {"map": name, "spec": spec_used, "cells": list(belief.shape),
               "size_m": [round(belief.shape[0] * cell_m, 1), round(belief.shape[1] * cell_m, 1)],
               "explored": explored, **summarise_ms(times)}
        rows.append(row)
        print(f"{name}: {belief.shape[0]}x{belief.shape[1]} cells, p50 {row['p50_ms']:.2f} ms, "
              f"p95 {row['p95_ms']:.2f} ms, max {row['max_ms']:.2f} ms", file=sys.stderr)
    text = json.dumps(results, indent=1)
    print(text)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "predictor_bench.json").write_text(text + "\n")
    return 0


if __name__ == "__main__":  # pragma: no cover - command line
    raise SystemExit(main())
