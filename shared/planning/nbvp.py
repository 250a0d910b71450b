"""`nbvp`: receding-horizon next-best-view planning (Bircher et al., ICRA 2016; docs/planners.md §4), adapted to
the 2D lattice graph and the sector sensor.

Per decision:
1. Tree: the agent's node is the root; vertices are random reachable graph nodes within `horizon_m` of it (plus
   the remainder of the previous best branch, re-inserted as in the original); each vertex's parent is the nearest
   tree vertex on its shortest path from the root (so branches follow collision-free graph paths).
2. Yaw: every vertex gets `yaw_samples` random headings and keeps the best (the original samples one per vertex).
3. Gain: the unknown cells the wedge could reveal from the vertex (rays pass through unknown cells and stop at
   known obstacles), times exp(-lambda * path length from the root); a branch's value is the sum along it.
4. Execution: one lattice edge toward the first vertex of the best branch; on arrival the agent faces that
   vertex's yaw if it is the next node, else the bearing toward it. With no gain anywhere it falls back to the
   nearest frontier (the original returns along its history).
The tree is seeded per episode, so runs are reproducible. Decision (scale): lambda = 0.1 per metre, since one
lattice edge is 4-11 m where the original's extension step is 1 m (lambda 0.25-0.5).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.planning.nearest import NearestPlanner, bearing_deg, first_step
from shared.world.config import WorldConfig
from shared.world.graph import path_to
from shared.world.view import AgentView, Decision


@dataclass(frozen=True)
class NBVPSettings:
    """Tuning of NBVP."""

    n_samples: int = 30
    """Random tree vertices per decision."""
    yaw_samples: int = 4
    """Random headings tried per vertex."""
    horizon_m: float = 30.0
    """Vertices are drawn among nodes within this graph distance [m]."""
    discount_per_m: float = 0.1
    """lambda of the gain discount exp(-lambda * distance)."""


class NBVPPlanner:
    """Sampled tree of viewpoints with discounted wedge gains; executes the first edge of the best branch."""

    name = "nbvp"
    needs_ground_truth = False

    def __init__(self, settings: NBVPSettings | None = None) -> None:
        self.settings = settings or NBVPSettings()
        self._rng = np.random.default_rng(0)
        self._best_branch: dict[int, list[int]] = {}
        self._fallback = NearestPlanner()

    def reset(self, n_agents: int, cfg: WorldConfig, seed: int) -> None:
        """Seed the sampler and forget remembered branches."""
        self._rng = np.random.default_rng(np.random.SeedSequence([seed, 0x6E627670]))
        self._best_branch = {}

    def _gain(self, view: AgentView, node: int, heading: float) -> float:
        cfg = view.cfg
        cells = view.belief.visible_unknown(view.graph.cell_of(node), heading, cfg.fov_deg, cfg.range_cells,
                                            cfg.ray_step_deg)
        return float(cells.size)

    def plan(self, view: AgentView) -> Decision:
        """Grow the tree, pick the best branch and take its first edge."""
        g, s = view.graph, self.settings
        n = g.n_nodes
        d = view.dist_m[:n]
        pool = np.flatnonzero(np.isfinite(d) & (d <= s.horizon_m) & (np.arange(n) != view.node))
        if pool.size == 0:
            return self._fallback.plan(view)
        k = min(s.n_samples, pool.size)
        verts = set(self._rng.choice(pool, size=k, replace=False).tolist())
        verts.update(v for v in self._best_branch.get(view.agent_id, []) if v in set(pool.tolist()))
        best_val, best_branch, best_yaw = -1.0, [], {}
        yaw: dict[int, float] = {}
        value: dict[int, float] = {}
        for v in sorted(verts, key=lambda u: (d[u], u)):  # parents (closer to the root) first
            heads = self._rng.uniform(0.0, 360.0, size=s.yaw_samples)
            gains = [self._gain(view, v, float(h)) for h in heads]
            j = int(np.argmax(gains))
            yaw[v] = float(heads[j])
            path = path_to(view.pred, view.node, v)
            parent = next((u for u in reversed(path[:-1]) if u in value), None)
            value[v] = (value[parent] if parent is not None else 0.0) + gains[j] * np.exp(-s.discount_per_m * d[v])
            if value[v] > best_val:
                branch = [u for u in path if u in value]
                best_val, best_branch, best_yaw = value[v], branch, {u: yaw[u] for u in branch}
        if best_val <= 0.0 or not best_branch:
            self._best_branch.pop(view.agent_id, None)
            return self._fallback.plan(view)
        first = best_branch[0]
        nxt = first_step(view, first)
        self._best_branch[view.agent_id] = best_branch[1:] if nxt == first else best_branch
        heading = best_yaw[first] if nxt == first else bearing_deg(g.xy[nxt], g.xy[first])
        return Decision(int(nxt), heading, int(best_branch[-1]))
