"""`nearest`: multi-robot nearest frontier on the viewpoint graph (Yamauchi 1998; docs/planners.md §2).

Each agent heads for the closest node with utility by graph distance that no teammate has claimed as its goal,
moves one edge along the shortest path and, on arrival, faces the informative heading of the node it reaches (the
best wedge of frontiers there), or along its path when that node has no utility; the world clips the heading to
the yaw limit. With every utility node claimed it shares the nearest one. With no utility left anywhere it heads
for the node nearest (by graph distance plus straight-line distance) to any remaining frontier cell.
"""

from __future__ import annotations

import numpy as np

from shared.world.config import WorldConfig
from shared.world.graph import path_to
from shared.world.headings import bin_centre_deg
from shared.world.view import AgentView, Decision


def bearing_deg(from_xy: np.ndarray, to_xy: np.ndarray) -> float:
    """Direction from one cell to another [deg; 0 = +x, 90 = +y]."""
    d = np.asarray(to_xy, dtype=np.float64) - np.asarray(from_xy, dtype=np.float64)
    return float(np.degrees(np.arctan2(d[1], d[0])) % 360.0)


def arrival_heading(view: AgentView, next_node: int, goal: int) -> float:
    """Informative heading at `next_node`, or the bearing toward the goal (or along the move) without utility."""
    g = view.graph
    if g.utility[next_node] > 0:
        return float(bin_centre_deg(int(g.informative_bin[next_node])))
    if goal != next_node:
        return bearing_deg(g.xy[next_node], g.xy[goal])
    return bearing_deg(g.xy[view.node], g.xy[next_node])


def first_step(view: AgentView, goal: int) -> int:
    """First node after the agent's own on the shortest path to `goal` (a graph neighbour)."""
    path = path_to(view.pred, view.node, goal)
    return path[0] if path else -1


class NearestPlanner:
    """Greedy nearest-frontier exploration with goal claiming between teammates."""

    name = "nearest"
    needs_ground_truth = False

    def reset(self, n_agents: int, cfg: WorldConfig, seed: int) -> None:
        """Nothing to reset: the planner keeps no state between decisions."""

    def plan(self, view: AgentView) -> Decision:
        """Choose the next node and heading for `view.agent_id`."""
        g = view.graph
        n = g.n_nodes
        dist = view.dist_m[:n]
        reachable = np.isfinite(dist) & (np.arange(n) != view.node)
        useful = reachable & (g.utility[:n] > 0)
        claimed = {c.goal_node for a, c in view.claims.items() if a != view.agent_id and c.goal_node is not None}
        goal = _nearest(dist, useful & ~np.isin(np.arange(n), list(claimed)))
        if goal < 0:
            goal = _nearest(dist, useful)
        if goal < 0:
            goal = _nearest_to_frontier(view, reachable)
        if goal < 0:
            nbrs = g.neighbours(view.node)
            target = int(nbrs[0]) if nbrs.size else view.node
            return Decision(target, view.heading_deg, None)
        nxt = first_step(view, goal)
        return Decision(nxt, arrival_heading(view, nxt, goal), goal)


def _nearest(dist: np.ndarray, mask: np.ndarray) -> int:
    """Index of the smallest distance under a mask (lowest index on ties), or -1."""
    if not mask.any():
        return -1
    idx = np.flatnonzero(mask)
    return int(idx[np.argmin(dist[idx])])


def _nearest_to_frontier(view: AgentView, reachable: np.ndarray) -> int:
    """Reachable node minimising graph distance plus straight distance to its closest frontier cell, or -1."""
    reps = view.frontiers.reps
    if reps.shape[0] == 0 or not reachable.any():
        return -1
    idx = np.flatnonzero(reachable)
    xy = view.graph.xy[idx].astype(np.float64)
    d_front = np.sqrt(((xy[:, None, :] - reps[None, :, :]) ** 2).sum(axis=2)).min(axis=1) * view.cfg.cell_size_m
    return int(idx[np.argmin(view.dist_m[idx] + d_front)])
