"""Lower bounds on the longest agent path of an episode (docs/protocol.md §13.3), from the ground truth and the
episode's actual start state (after the initial scans).

Notation: R = sensor range, k = the number of still-unknown free cells that must be seen for the explored rate to
pass the threshold. Distances d8 are 8-connected grid geodesics through free cells; the true geodesic is at least
d8 / 1.0824 (the octile metric overestimates a straight line by at most that factor), and a seen cell lies within
R of a pose on the path with line of sight. A slack of one cell is taken off every bound for rounding of poses.

* area (tube): everything seen lies within R of some path, and the R-neighbourhood of a path of length L has
  area <= 2 R L + pi R^2, so L_max >= (A_new / n - pi R^2) / (2 R) with A_new the area of the k cells;
* distance: the k-th nearest unknown free cell (by the distance to the nearest agent start) must be seen, so some
  agent travels at least d_k / 1.0824 - R;
* pigeonhole: n + 1 far-apart target cells, each with the radius rho of the smallest ball around it holding more
  unknown free cells than may stay unseen; some agent must come within R + rho of two targets.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from shared.world.cells import FREE, UNKNOWN
from shared.world.world import ExplorationWorld

OCTILE_FACTOR = 1.0824
"""max over directions of octile distance / Euclidean distance (at 22.5 degrees)."""


@dataclass(frozen=True)
class Bounds:
    """Lower bounds on the longest agent path [m]; `bound` is their maximum."""

    area_m: float
    distance_m: float
    pigeonhole_m: float

    @property
    def bound_m(self) -> float:
        """The combined lower bound."""
        return max(0.0, self.area_m, self.distance_m, self.pigeonhole_m)


def _free_graph(gt: np.ndarray, cell_m: float) -> tuple[csr_matrix, np.ndarray]:
    """8-connected graph of free cells (edge weights in metres) and the node id of every cell (-1 if not free)."""
    free = gt == FREE
    h, w = free.shape
    ids = np.full(free.size, -1, dtype=np.int64)
    flat = np.flatnonzero(free.ravel())
    ids[flat] = np.arange(flat.size)
    ys, xs = np.divmod(flat, w)
    rows, cols, wts = [], [], []
    for dy, dx, cost in ((0, 1, 1.0), (1, 0, 1.0), (1, 1, math.sqrt(2)), (1, -1, math.sqrt(2))):
        ny, nx = ys + dy, xs + dx
        ok = (ny < h) & (nx >= 0) & (nx < w)
        nb = ids[np.where(ok, ny * w + np.clip(nx, 0, w - 1), 0)]
        ok &= nb >= 0
        rows.append(ids[flat[ok]])
        cols.append(nb[ok])
        wts.append(np.full(int(ok.sum()), cost * cell_m))
    r, c, v = np.concatenate(rows), np.concatenate(cols), np.concatenate(wts)
    return csr_matrix((v, (r, c)), shape=(flat.size, flat.size)), ids


def lower_bounds(world: ExplorationWorld, seeds: int = 3) -> Bounds:
    """Bounds for an episode, computed from a freshly initialised world (its starts and initial scans).

    Args:
        world: The world right after construction (before any step).
        seeds: Farthest-point samplings tried for the pigeonhole bound (the best is kept).
    """
    cfg = world.cfg
    grid = world.grid
    n = world.n_agents
    r_m = cfg.range_m
    slack = cfg.cell_size_m
    graph, ids = _free_graph(grid.gt, cfg.cell_size_m)
    w = grid.gt.shape[1]
    belief = world.belief.belief
    unknown_free = np.flatnonzero(((belief == UNKNOWN) & (grid.gt == FREE)).ravel())
    n_free = world.belief.n_free_gt
    known_free = int(np.count_nonzero(belief == FREE))
    must = math.floor(cfg.done_explored * n_free) + 1 - known_free  # strictly above the threshold
    if must <= 0 or unknown_free.size == 0:
        return Bounds(0.0, 0.0, 0.0)
    unseen_allowed = unknown_free.size - must
    starts = [int(ids[int(y) * w + int(x)]) for x, y in world.graph.xy[world.nodes]]
    d_start = np.atleast_2d(dijkstra(graph, directed=False, indices=starts))
    d_min = d_start.min(axis=0)[ids[unknown_free]]
    cell_area = cfg.cell_size_m**2
    area = (must * cell_area / n - math.pi * r_m**2) / (2.0 * r_m)
    kth = float(np.sort(d_min)[must - 1])
    distance = kth / OCTILE_FACTOR - r_m - slack
    pigeon = max((_pigeonhole(graph, ids, unknown_free, d_start, unseen_allowed, n, r_m, slack, s)
                  for s in range(seeds)), default=0.0)
    return Bounds(area_m=area, distance_m=distance, pigeonhole_m=pigeon)


def _pigeonhole(graph: csr_matrix, ids: np.ndarray, unknown_free: np.ndarray, d_start: np.ndarray,
                unseen_allowed: int, n: int, r_m: float, slack: float, seed: int) -> float:
    cand = ids[unknown_free]
    reach = d_start.min(axis=0)[cand]
    ok = np.isfinite(reach)
    cand, reach = cand[ok], reach[ok]
    if cand.size < n + 1:
        return 0.0
    rng = np.random.default_rng(seed)
    first = int(np.argmax(reach)) if seed == 0 else int(rng.choice(np.argsort(-reach)[: max(1, cand.size // 20)]))
    targets = [int(cand[first])]
    d_t = [dijkstra(graph, directed=False, indices=targets[0])]
    nearest = np.minimum(reach, d_t[0][cand])
    while len(targets) < n + 1:
        j = int(np.argmax(nearest))
        targets.append(int(cand[j]))
        d_t.append(dijkstra(graph, directed=False, indices=targets[-1]))
        nearest = np.minimum(nearest, d_t[-1][cand])
    rho = [float(np.sort(d[cand])[min(unseen_allowed, cand.size - 1)]) for d in d_t]
    radius = [r_m + p + slack for p in rho]
    best = np.inf
    for a in range(len(targets)):
        for b in range(a + 1, len(targets)):
            gap = max(0.0, d_t[a][targets[b]] / OCTILE_FACTOR - radius[a] - radius[b])
            to_a = d_start[:, targets[a]] / OCTILE_FACTOR - radius[a]
            to_b = d_start[:, targets[b]] / OCTILE_FACTOR - radius[b]
            best = min(best, float(np.min(np.minimum(to_a, to_b))) + gap)
    return max(0.0, best)
