"""Run one lockstep episode with a planner and collect its metrics."""

from __future__ import annotations

from shared.planning.protocol import Planner
from shared.sim.loop import PlannerDecider, run_loop
from shared.world.config import WorldConfig
from shared.world.maps import GridMap
from shared.world.metrics import EpisodeMetrics
from shared.world.world import ExplorationWorld


def run_episode(grid: GridMap, planner: Planner, n_agents: int, cfg: WorldConfig | None = None, seed: int = 0,
                keep_world: bool = False) -> tuple[EpisodeMetrics, ExplorationWorld | None]:
    """Play one episode to its end.

    The episode runs through the shared loop (`shared.sim.loop.run_loop` with a `PlannerDecider`): agents decide
    in id order on the same pre-step state; each sees the decisions of the agents before it in `claims`. A planner
    with a `plan_team(views)` method decides for the whole team in one call instead (its time is shared equally
    among the agents). Planner time per decision is recorded in `metrics.decision_ms`.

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
    run_loop(world, PlannerDecider(planner, gt))
    return world.metrics, (world if keep_world else None)
