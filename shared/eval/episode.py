"""Run one lockstep episode with a planner and collect its metrics."""

from __future__ import annotations

import time

from shared.planning.protocol import Planner
from shared.world.view import Decision
from shared.world.config import WorldConfig
from shared.world.maps import GridMap
from shared.world.metrics import EpisodeMetrics
from shared.world.world import ExplorationWorld


def run_episode(grid: GridMap, planner: Planner, n_agents: int, cfg: WorldConfig | None = None, seed: int = 0,
                keep_world: bool = False) -> tuple[EpisodeMetrics, ExplorationWorld | None]:
    """Play one episode to its end.

    Agents decide in id order on the same pre-step state; each sees the decisions of the agents before it in
    `claims`. A planner with a `plan_team(views)` method decides for the whole team in one call instead (its time
    is shared equally among the agents). Planner time per decision is recorded in `metrics.decision_ms`.

    Args:
        grid: Ground-truth map.
        planner: Any `Planner`.
        n_agents: Team size.
        cfg: World settings (protocol defaults if None).
        seed: Episode seed (start draw); the planner is reset with the same seed.
        keep_world: Also return the finished world (for pictures); otherwise None.

    Returns:
        (metrics, world or None).
    """
    cfg = cfg or WorldConfig()
    world = ExplorationWorld(grid, n_agents, cfg, seed)
    planner.reset(n_agents, cfg, seed)
    world.metrics.planner = planner.name
    gt = grid if getattr(planner, "needs_ground_truth", False) else None
    decision_ms = world.metrics.decision_ms
    team = getattr(planner, "plan_team", None)
    while not world.done:
        claims: dict[int, Decision] = {}
        if team is not None:  # agents that decide together in one batched call (learned policies)
            views = [world.view(i) for i in range(n_agents)]
            t0 = time.perf_counter()
            decisions = team(views)
            per_agent = (time.perf_counter() - t0) * 1e3 / n_agents
            decision_ms.extend([per_agent] * n_agents)
            world.step(decisions)
            continue
        for i in range(n_agents):
            view = world.view(i, claims)
            view.oracle_map = gt
            t0 = time.perf_counter()
            claims[i] = planner.plan(view)
            decision_ms.append((time.perf_counter() - t0) * 1e3)
        world.step([claims[i] for i in range(n_agents)])
    return world.metrics, (world if keep_world else None)
