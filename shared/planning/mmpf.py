"""`mmpf`: multi-robot multi-target potential field (Yu et al., ICRA 2021; docs/planners.md §3), on the cell grid.

Per decision:
1. Targets: the frontier cells, clustered by single linkage (cells closer than 3 cells, i.e. 8-connected after a
   one-cell dilation); each cluster's centre is its member nearest the cluster mean and its gain is its size.
2. Distance fields: a 4-connected wavefront through known-free cells from every cluster centre (one field per
   cluster, shared by the team for the step).
3. Potential at a cell x: U(x) = -sum_j g_j / d_j(x) (terms with d < 1 skipped)
   + sum over teammates r of max(0, R_int - |x - p_r|_1)  (the robot resistance, on; R_int = one sensor range)
   + 5 rho on cells already on this descent ("river flow"; rho grows each time no neighbour lowers U).
4. Steepest descent over the 4 neighbours from the robot's cell, at most 3000 iterations or until within one cell
   of a cluster centre; the end of the descent is snapped to the nearest graph node and the robot moves one edge
   along the graph's shortest path toward it.
Heading (MMPF has none, recorded decision): on arrival face the attracting target, i.e. the bearing from the next
node to the descent's end; if they coincide, along the move.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from shared.planning.nearest import NearestPlanner, bearing_deg, first_step
from shared.world.cells import FREE
from shared.world.config import WorldConfig
from shared.world.view import AgentView, Decision


@dataclass(frozen=True)
class MMPFSettings:
    """Tuning of MMPF (defaults adapted from SMMR-Explore to 0.4 m cells)."""

    resistance_range_m: float = 10.0
    """Robot resistance radius R_int [m] (L1 distance); one sensor range."""
    river_penalty: float = 5.0
    """Penalty per unit rho on cells already on the descent path."""
    max_iterations: int = 3000
    """Descent steps at most."""
    max_clusters: int = 64
    """Largest clusters kept (by size) for the distance fields."""


class _Fields:
    """Frontier clusters and their wavefront distance fields for one belief version."""

    def __init__(self, view: AgentView, max_clusters: int) -> None:
        b = view.belief
        free = b.belief == FREE
        front = view.frontiers.mask
        lab, n = ndimage.label(ndimage.binary_dilation(front, structure=np.ones((3, 3), bool)),
                               structure=np.ones((3, 3), bool))
        lab = np.where(front, lab, 0)
        sizes = np.bincount(lab.ravel(), minlength=n + 1)[1:]
        keep = np.argsort(-sizes, kind="stable")[:max_clusters] + 1
        keep = keep[sizes[keep - 1] > 0]
        self.shape = free.shape
        ids = np.full(free.size, -1, dtype=np.int64)
        flat_free = np.flatnonzero(free.ravel())
        ids[flat_free] = np.arange(flat_free.size)
        self.cell_ids = ids
        w = free.shape[1]
        # 4-connected grid graph of known-free cells
        right = flat_free[(flat_free % w < w - 1)]
        right = right[free.ravel()[right + 1]]
        down = flat_free[flat_free + w < free.size]
        down = down[free.ravel()[down + w]]
        a = np.concatenate((ids[right], ids[down]))
        c = np.concatenate((ids[right + 1], ids[down + w]))
        graph = csr_matrix((np.ones(a.size), (a, c)), shape=(flat_free.size, flat_free.size))
        centres, gains = [], []
        for k in keep:
            ys, xs = np.nonzero(lab == k)
            my, mx = ys.mean(), xs.mean()
            j = int(np.argmin((ys - my) ** 2 + (xs - mx) ** 2))
            centres.append((int(xs[j]), int(ys[j])))
            gains.append(float(len(ys)))
        self.centres = np.asarray(centres, dtype=np.int64).reshape(-1, 2)
        self.gains = np.asarray(gains)
        if self.centres.size:
            src = ids[self.centres[:, 1] * w + self.centres[:, 0]]
            self.dist = dijkstra(graph, directed=False, indices=src, unweighted=True)
        else:
            self.dist = np.zeros((0, flat_free.size))

    def attraction(self, flat: np.ndarray) -> np.ndarray:
        """-sum_j g_j / d_j at flat cells (inf where a cell is not known free)."""
        ids = self.cell_ids[flat]
        out = np.full(flat.shape, np.inf)
        ok = ids >= 0
        if not self.centres.size:
            out[ok] = 0.0
            return out
        d = self.dist[:, ids[ok]]
        with np.errstate(divide="ignore"):
            terms = np.where((d >= 1) & np.isfinite(d), self.gains[:, None] / d, 0.0)
        out[ok] = -terms.sum(axis=0)
        return out


class MMPFPlanner:
    """Potential-field exploration with robot resistance."""

    name = "mmpf"
    needs_ground_truth = False

    def __init__(self, settings: MMPFSettings | None = None) -> None:
        self.settings = settings or MMPFSettings()
        self._fields: tuple[int, _Fields] | None = None
        self._fallback = NearestPlanner()

    def reset(self, n_agents: int, cfg: WorldConfig, seed: int) -> None:
        """Drop cached fields."""
        self._fields = None

    def _get_fields(self, view: AgentView) -> _Fields:
        if self._fields is None or self._fields[0] != view.graph.version:
            self._fields = (view.graph.version, _Fields(view, self.settings.max_clusters))
        return self._fields[1]

    def descend(self, view: AgentView) -> tuple[int, int]:
        """Steepest descent from the agent's cell; returns the end cell (x, y)."""
        f = self._get_fields(view)
        g, cfg, s = view.graph, view.cfg, self.settings
        h, w = f.shape
        x, y = (int(v) for v in g.xy[view.node])
        others = [g.xy[int(n)] for a, n in enumerate(view.team_nodes) if a != view.agent_id]
        r_int = s.resistance_range_m / cfg.cell_size_m
        on_path: set[int] = {y * w + x}
        rho = 1.0
        centres = f.centres

        def potential(cells: np.ndarray) -> np.ndarray:
            flat = cells[:, 1] * w + cells[:, 0]
            u = f.attraction(flat)
            for o in others:
                u = u + np.maximum(0.0, r_int - np.abs(cells - o).sum(axis=1))
            u = u + np.array([s.river_penalty * rho if int(c) in on_path else 0.0 for c in flat])
            return u

        steps = np.array([[1, 0], [-1, 0], [0, 1], [0, -1]])
        cur = np.array([x, y])
        u_cur = float(potential(cur[None, :])[0])
        for _ in range(s.max_iterations):
            if centres.size and np.abs(centres - cur).max(axis=1).min() <= 1:
                break
            nb = cur[None, :] + steps
            inside = (nb[:, 0] >= 0) & (nb[:, 0] < w) & (nb[:, 1] >= 0) & (nb[:, 1] < h)
            nb = nb[inside]
            u = potential(nb)
            k = int(np.argmin(u))
            if not np.isfinite(u[k]):
                break
            if u[k] < u_cur:
                cur, u_cur = nb[k], float(u[k])
                on_path.add(int(cur[1] * w + cur[0]))
            else:
                rho += 1.0  # stuck in a local minimum: raise the river-flow penalty and try again
                u_cur = float(potential(cur[None, :])[0])
                if rho > 50:
                    break
        return int(cur[0]), int(cur[1])

    def plan(self, view: AgentView) -> Decision:
        """Descend the potential, snap its end to the graph and move one edge toward it."""
        g = view.graph
        f = self._get_fields(view)
        if not f.centres.size:
            return self._fallback.plan(view)
        ex, ey = self.descend(view)
        n = g.n_nodes
        reachable = np.flatnonzero(np.isfinite(view.dist_m[:n]))
        d2 = ((g.xy[reachable] - np.array([ex, ey])) ** 2).sum(axis=1)
        order = reachable[np.lexsort((reachable, d2))]
        goal = next((int(v) for v in order if int(v) != view.node), -1)
        if goal < 0:
            return self._fallback.plan(view)
        nxt = first_step(view, goal)
        if nxt < 0:
            return self._fallback.plan(view)
        end = np.array([ex, ey])
        heading = (bearing_deg(g.xy[nxt], end) if not np.array_equal(g.xy[nxt], end)
                   else bearing_deg(g.xy[view.node], g.xy[nxt]))
        return Decision(int(nxt), heading, goal)
