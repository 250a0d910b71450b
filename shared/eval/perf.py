"""Speed and memory benchmark of the exploration core (one process, one thread).

Figures: a 120-degree scan; full-map frontier extraction; graph + observation update per agent decision;
a complete 4-agent `nearest` episode; peak RSS of one 4-agent episode in a fresh process.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from shared.eval.episode import run_episode
from shared.planning.registry import make_planner
from shared.world.cells import FREE
from shared.world.config import WorldConfig
from shared.world.maps import GridMap
from shared.world.mapspec import resolve_maps
from shared.world.view import Decision
from shared.world.world import ExplorationWorld


def _stats(ms: list[float]) -> dict[str, float]:
    a = np.asarray(ms)
    return {"mean_ms": float(a.mean()), "p50_ms": float(np.percentile(a, 50)), "p95_ms": float(np.percentile(a, 95)),
            "max_ms": float(a.max()), "n": int(a.size)}


def bench_scan(grid: GridMap, n: int = 3000, fov_deg: float = WorldConfig.fov_deg) -> dict[str, float]:
    """Time single sector scans from random free cells with random headings (10 m range)."""
    world = ExplorationWorld(grid, 1, WorldConfig(fov_deg=fov_deg), seed=0)
    ys, xs = np.nonzero(grid.gt == FREE)
    rng = np.random.default_rng(0)
    pick = rng.integers(len(xs), size=n)
    heads = rng.uniform(0, 360, size=n)
    b, r = world.belief, world.cfg.range_cells
    out = []
    for k in range(n):
        t0 = time.perf_counter()
        b.scan((int(xs[pick[k]]), int(ys[pick[k]])), float(heads[k]), fov_deg, r)
        out.append((time.perf_counter() - t0) * 1e3)
    return _stats(out)


def _play(world: ExplorationWorld, steps: int) -> None:
    planner = make_planner("nearest")
    planner.reset(world.n_agents, world.cfg, 0)
    for _ in range(steps):
        if world.done:
            return
        claims: dict[int, Decision] = {}
        for i in range(world.n_agents):
            claims[i] = planner.plan(world.view(i, claims))
        world.step([claims[i] for i in range(world.n_agents)])


def bench_frontiers(grid: GridMap, reps: int = 300) -> dict[str, float]:
    """Time full-map frontier extraction (with downsampling and the sticky rule) on a half-explored belief."""
    world = ExplorationWorld(grid, 4, seed=0)
    _play(world, 30)
    out = []
    for _ in range(reps):
        t0 = time.perf_counter()
        world.tracker.update()
        out.append((time.perf_counter() - t0) * 1e3)
    return {**_stats(out), "explored_rate": world.belief.explored_rate()}


def bench_decisions(grids: list[GridMap], n_agents: int = 4) -> dict[str, Any]:
    """Per agent decision: the shared step update (frontiers, labels, graph) charged in full to every agent's
    decision, plus that agent's padded policy observation."""
    update, obs, per_decision, nodes = [], [], [], []
    planner = make_planner("nearest")
    for k, grid in enumerate(grids):
        world = ExplorationWorld(grid, n_agents, seed=k)
        planner.reset(n_agents, world.cfg, k)
        while not world.done:
            u = world.metrics.world_update_ms[-1] if world.metrics.world_update_ms else None
            claims: dict[int, Decision] = {}
            for i in range(n_agents):
                t0 = time.perf_counter()
                world.observe(i, pad=True)
                dt = (time.perf_counter() - t0) * 1e3
                obs.append(dt)
                if u is not None:
                    per_decision.append(u + dt)
                claims[i] = planner.plan(world.view(i, claims))
            nodes.append(world.graph.n_nodes)
            world.step([claims[i] for i in range(n_agents)])
        update.extend(world.metrics.world_update_ms)
    return {"step_update": _stats(update), "observation": _stats(obs), "update_plus_observation": _stats(per_decision),
            "graph_nodes_mean": float(np.mean(nodes)), "graph_nodes_max": int(np.max(nodes))}


def bench_episodes(grids: list[GridMap], n_agents: int = 4) -> dict[str, Any]:
    """Wall time of complete `nearest` episodes."""
    run_episode(grids[0], make_planner("nearest"), n_agents, seed=999)  # warm-up (imports, caches)
    times, lengths = [], []
    for k, grid in enumerate(grids):
        t0 = time.perf_counter()
        m, _ = run_episode(grid, make_planner("nearest"), n_agents, seed=k)
        times.append(time.perf_counter() - t0)
        lengths.append(m.trajectory_length_m)
    a = np.asarray(times)
    return {"mean_s": float(a.mean()), "p50_s": float(np.median(a)), "max_s": float(a.max()), "n": len(times),
            "mean_length_m": float(np.mean(lengths))}


_RSS_SCRIPT = """
import resource, sys
from shared.eval.episode import run_episode
from shared.planning.registry import make_planner
from shared.world.mapspec import resolve_maps
src = resolve_maps(sys.argv[1])[0]
m, _ = run_episode(src.load(), make_planner("nearest"), 4, seed=0)
print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, m.steps)
"""


def bench_memory(map_spec: str) -> dict[str, float]:
    """Peak RSS [MB] of a fresh process that runs one 4-agent episode."""
    out = subprocess.run([sys.executable, "-c", _RSS_SCRIPT, map_spec], capture_output=True, text=True, check=True)
    rss, steps = out.stdout.split()
    return {"peak_rss_mb": float(rss), "steps": int(steps)}


def bench_policy(grids: list[GridMap], weights: str | None = None, n_agents: int = 4) -> dict[str, Any]:
    """Policy forward-pass time per decision (observation building excluded), one thread.

    Uses the shipped `marvel` weights if present (else a fresh network of the shipped size): single-agent
    decisions on the graphs met in `nearest` episodes, the batched 4-agent decision per agent, and the worst case
    of a full 360-node graph.
    """
    import torch

    from shared.policy.checkpoint import NetConfig, load_policy
    from shared.policy.records import action_record, collate, policy_record
    from shared.policy.settings import WEIGHTS_DIR

    torch.set_num_threads(1)
    path = Path(weights) if weights else WEIGHTS_DIR / "marvel" / "policy.pt"
    net = load_policy(path)[0] if path.is_file() else NetConfig(dim=64, layers=4).policy().eval()
    single, batched, nodes = [], [], []
    planner = make_planner("nearest")
    for k, grid in enumerate(grids[:4]):
        world = ExplorationWorld(grid, n_agents, seed=k)
        planner.reset(n_agents, world.cfg, k)
        while not world.done:
            recs, acts = [], []
            for i in range(n_agents):
                obs, a = world.observe(i, pad=False)
                recs.append(policy_record(world.graph, obs["node_inputs"], int(obs["current_index"][0])))
                acts.append(action_record(a))
            with torch.inference_mode():
                b1 = collate(recs[:1], acts[:1], world.cfg)
                t0 = time.perf_counter()
                net(b1)
                single.append((time.perf_counter() - t0) * 1e3)
                b4 = collate(recs, acts, world.cfg)
                t0 = time.perf_counter()
                net(b4)
                batched.append((time.perf_counter() - t0) * 1e3 / n_agents)
            nodes.append(world.graph.n_nodes)
            claims: dict[int, Decision] = {}
            for i in range(n_agents):
                claims[i] = planner.plan(world.view(i, claims))
            world.step([claims[i] for i in range(n_agents)])
    n, kk = 360, 25
    em = torch.ones(1, n, n, dtype=torch.bool)
    em[0, torch.arange(n), torch.arange(n)] = False
    idx = torch.randint(0, n, (n, 24))
    em[0, torch.arange(n)[:, None], idx] = False
    full = {"node_inputs": torch.randn(1, n, 6), "node_padding_mask": torch.zeros(1, n, dtype=torch.bool),
            "edge_mask": em, "current_index": torch.zeros(1, 1, dtype=torch.long),
            "current_edge": torch.randint(0, n, (1, kk)), "frontier_distribution": torch.rand(1, n, 36),
            "heading_visited": torch.rand(1, n, 36), "neighbor_best_headings": torch.rand(1, kk, 3, 36),
            "action_mask": torch.ones(1, kk * 3, dtype=torch.bool)}
    worst = []
    with torch.inference_mode():
        for _ in range(50):
            t0 = time.perf_counter()
            net(full)
            worst.append((time.perf_counter() - t0) * 1e3)
    return {"weights": str(path) if path.is_file() else "untrained (shipped size)", "single": _stats(single),
            "batched_per_agent": _stats(batched), "graph_nodes_mean": float(np.mean(nodes)),
            "graph_nodes_max": int(np.max(nodes)), "full_360_nodes": _stats(worst)}


def run_perf(maps: str = "generated:10", limit: int = 10, out: str | None = None) -> dict[str, Any]:
    """Run every figure and return (and optionally write) them as a dict."""
    sources = resolve_maps(maps, limit)
    grids = [s.load() for s in sources]
    res = {
        "maps": maps, "n_maps": len(grids),
        "scan_120": bench_scan(grids[0]),
        "scan_360": bench_scan(grids[0], n=500, fov_deg=360.0),
        "frontiers_full_map": bench_frontiers(grids[0]),
        "decision": bench_decisions(grids),
        "episode_4_agents": bench_episodes(grids),
        "memory_4_agents": bench_memory(sources[0].path or f"generated:{sources[0].seed}-{sources[0].seed}"),
        "policy_inference": bench_policy(grids),
    }
    if out:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(json.dumps(res, indent=1))
    return res
