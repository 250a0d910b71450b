"""Frontier cells, their 0.8 m downsampling, and the retirement of frontiers no pose can resolve.

A frontier cell is a known-free cell with 2..7 unknown cells among its 8 neighbours; cells beyond the map edge do
not count as unknown (docs/protocol.md §4).

Downsampling: cells are grouped into square voxels of `frontier_voxel_cells` cells (2 cells = 0.8 m) aligned on the
start cell, and each voxel keeps one representative frontier cell, the one nearest the voxel's corner toward negative x
and y (ties: smaller x offset first, the reference's column-major enumeration). Decision (docs/protocol.md §14.2): the
reference truncates world coordinates toward zero, which makes the voxels through the start row and column twice as
wide; marvel-swarm floors, so every voxel has the same size.

Sticky frontiers (docs/protocol.md §14.3, decision): a frontier cell is retired once `sticky_frontier_passes` scans have
passed a ray through it (with the ray going on for at least two more cells) while the cell and its 8 neighbours kept the
same known/unknown pattern. Such a cell borders unknown cells that the sensor keeps missing from the poses it is seen
from; without the rule the nearest-frontier planner shuttles between two nodes until the step limit (the reference's map
3805 at 70.5 %). A retired cell comes back as soon as its neighbourhood changes.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from shared.world.belief import Belief
from shared.world.cells import FREE, UNKNOWN

_NO_STATE = np.uint8(255)


def unknown_neighbour_counts(belief_pad: np.ndarray, pad: int, height: int, width: int) -> np.ndarray:
    """(H, W) uint8: number of UNKNOWN cells among each interior cell's 8 neighbours."""
    u = (belief_pad[pad - 1 : pad + height + 1, pad - 1 : pad + width + 1] == UNKNOWN).view(np.uint8)
    c = u[0:-2, 0:-2] + u[0:-2, 1:-1]
    c += u[0:-2, 2:]
    c += u[1:-1, 0:-2]
    c += u[1:-1, 2:]
    c += u[2:, 0:-2]
    c += u[2:, 1:-1]
    c += u[2:, 2:]
    return c


def frontier_mask(belief: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """(H, W) bool: known-free cells with 2..7 unknown neighbours."""
    return (belief == FREE) & (counts >= 2) & (counts <= 7)


def downsample(cells_x: np.ndarray, cells_y: np.ndarray, origin_xy: tuple[int, int], voxel: int
               ) -> tuple[np.ndarray, np.ndarray]:
    """One representative per voxel.

    Args:
        cells_x, cells_y: Frontier cells (any order).
        origin_xy: Cell on which the voxel grid is aligned (the start cell).
        voxel: Voxel side [cells].

    Returns:
        (reps, voxel_keys): reps is (F, 2) int64 cells (x, y) sorted by voxel key; voxel_keys are (F,) int64 ids
        of the voxels, stable for the whole episode.
    """
    if cells_x.size == 0:
        return np.zeros((0, 2), dtype=np.int64), np.zeros(0, dtype=np.int64)
    rx = cells_x.astype(np.int64) - origin_xy[0]
    ry = cells_y.astype(np.int64) - origin_xy[1]
    vx, vy = np.floor_divide(rx, voxel), np.floor_divide(ry, voxel)
    lx, ly = rx - vx * voxel, ry - vy * voxel
    dist2 = lx * lx + ly * ly
    keys = (vy + 4096) * 8192 + (vx + 4096)
    order = np.lexsort((lx, dist2, keys))
    k_sorted = keys[order]
    first = np.ones(len(order), dtype=bool)
    first[1:] = k_sorted[1:] != k_sorted[:-1]
    pick = order[first]
    reps = np.stack((cells_x[pick], cells_y[pick]), axis=1).astype(np.int64)
    return reps, keys[pick]


@dataclass
class FrontierSet:
    """Frontiers of the current belief.

    Attributes:
        mask: (H, W) bool frontier cells still in play (retired cells removed).
        reps: (F, 2) int64 representative cells (x, y), one per voxel.
        voxel_keys: (F,) int64 voxel ids of the representatives.
        n_retired: Frontier cells currently retired by the sticky rule.
    """

    mask: np.ndarray
    reps: np.ndarray
    voxel_keys: np.ndarray
    n_retired: int


Region = tuple[int, int, int, int]
"""(y0, y1, x0, x1): interior cells y0 <= y < y1, x0 <= x < x1 whose belief or pass count changed."""


class FrontierTracker:
    """Keeps the per-cell state that the sticky-frontier rule needs between updates.

    `update()` recomputes the whole belief; `update(regions)` only the cells within one cell of the given changed
    regions (a cell's frontier state depends on itself, its 8 neighbours and its pass count, so no cell further away
    can change): the same result for a fraction of the work when a scan changed a small part of a large map.
    """

    def __init__(self, belief: Belief, origin_xy: tuple[int, int], voxel: int, sticky_passes: int) -> None:
        self._b = belief
        self._origin = (int(origin_xy[0]), int(origin_xy[1]))
        self._voxel = int(voxel)
        self._sticky = int(sticky_passes)
        self._state = np.full((belief.height, belief.width), _NO_STATE, dtype=np.uint8)
        p = belief.pad
        self._passes = belief.passes_pad[p : p + belief.height, p : p + belief.width]
        self._mask = np.zeros((belief.height, belief.width), dtype=bool)
        """Frontier cells in play as of the last `track()`."""
        self._tracked_once = False
        """Whether `track()` ran once over the whole belief (the first always does)."""
        self._retired = np.zeros((belief.height, belief.width), dtype=bool)

    def update(self, regions: Sequence[Region] | None = None) -> FrontierSet:
        """The frontiers after the sensing of a step: `track(regions)`, then `current()`."""
        self.track(regions)
        return self.current()

    def track(self, regions: Sequence[Region] | None = None) -> None:
        """Bring the frontier cells and the sticky rule's state up to date with the belief: over the whole belief,
        or only around `regions` when every change since the last call lies inside them."""
        b = self._b
        if not self._tracked_once or regions is None:
            self._update_window(self._mask, 0, b.height, 0, b.width)
            self._tracked_once = True
            return
        for y0, y1, x0, x1 in regions:
            ya, yb = max(0, int(y0) - 1), min(b.height, int(y1) + 1)
            xa, xb = max(0, int(x0) - 1), min(b.width, int(x1) + 1)
            if ya < yb and xa < xb:
                self._update_window(self._mask, ya, yb, xa, xb)

    def current(self) -> FrontierSet:
        """The frontiers as of the last `track()` (a new set: later tracking does not change it)."""
        if not self._tracked_once:
            self.track()
        mask = self._mask.copy()
        ys, xs = np.nonzero(mask)
        reps, keys = downsample(xs, ys, self._origin, self._voxel)
        n_retired = int(np.count_nonzero(self._retired)) if self._sticky > 0 else 0
        return FrontierSet(mask=mask, reps=reps, voxel_keys=keys, n_retired=n_retired)

    def _update_window(self, out: np.ndarray, ya: int, yb: int, xa: int, xb: int) -> None:
        """Recompute counts, sticky state and frontier cells of one window into `out` (the frontier mask)."""
        b, p = self._b, self._b.pad
        counts = unknown_neighbour_counts(b.belief_pad[ya:, xa:], p, yb - ya, xb - xa)
        belief = b.belief[ya:yb, xa:xb]
        mask = frontier_mask(belief, counts)
        if self._sticky > 0:
            state = np.where(belief == FREE, counts, _NO_STATE)
            old = self._state[ya:yb, xa:xb]
            passes = self._passes[ya:yb, xa:xb]
            passes[state != old] = 0
            old[...] = state
            retired = mask & (passes >= self._sticky)
            self._retired[ya:yb, xa:xb] = retired
            mask &= ~retired
        out[ya:yb, xa:xb] = mask
