"""Precomputed 4-connected ray walks: the sensor, line-of-sight and edge checks all read these tables.

The walk is the reference's Bresenham variant (docs/protocol.md §3): from (0, 0) to (dx, dy) it moves one axis
per step, `err = |dx| - |dy|` with doubled increments, an x step when `err > 0` and a y step otherwise (ties step
in y), so a 45-degree ray goes (0,0) -> (0,1) -> (1,1) -> (1,2). A walk's cells are the start cell and every cell
before the end cell: `|dx| + |dy|` cells. Because the start of a ray is always a whole cell, the walk depends only
on the end offset, so one table of flat offsets serves every ray of every scan on a grid of a given padded width.
"""

from __future__ import annotations

import numpy as np


class RayTable:
    """All walks with end offsets in [-max_delta, max_delta]^2, as flat offsets in a padded grid.

    Attributes:
        max_delta: Largest |dx| or |dy| of a stored walk [cells].
        width: Row length of the padded grid the flat offsets index [cells].
        offsets: (n_walks, 2 * max_delta + 1) int64 flat offsets; entry k is the k-th cell of the walk.
            Entries at k >= length repeat the end cell, so every entry indexes inside the padded grid.
        lengths: (n_walks,) number of cells of each walk, `|dx| + |dy|` (the end cell is excluded).
        dx, dy: (n_walks, width) per-step cell offsets, for callers that need coordinates.
    """

    def __init__(self, max_delta: int, width: int) -> None:
        if max_delta < 1:
            raise ValueError("max_delta must be at least 1")
        self.max_delta = int(max_delta)
        self.width = int(width)
        m = self.max_delta
        span = 2 * m + 1
        ddx, ddy = np.meshgrid(np.arange(-m, m + 1), np.arange(-m, m + 1), indexing="ij")
        dx_end, dy_end = ddx.ravel(), ddy.ravel()
        n_steps = 2 * m + 1  # longest walk has 2m cells; one more column is always past the end
        adx, ady = np.abs(dx_end), np.abs(dy_end)
        sx = np.where(dx_end > 0, 1, -1)
        sy = np.where(dy_end > 0, 1, -1)
        err = adx - ady
        x = np.zeros_like(dx_end)
        y = np.zeros_like(dy_end)
        xs = np.empty((span * span, n_steps), dtype=np.int64)
        ys = np.empty_like(xs)
        for k in range(n_steps):
            xs[:, k] = x
            ys[:, k] = y
            moving = (x != dx_end) | (y != dy_end)  # a finished walk stays on its end cell
            step_x = (err > 0) & moving
            step_y = (err <= 0) & moving
            x = x + np.where(step_x, sx, 0)
            y = y + np.where(step_y, sy, 0)
            err = np.where(step_x, err - 2 * ady, np.where(step_y, err + 2 * adx, err))
        self.lengths = (adx + ady).astype(np.int64)
        self.dx = xs
        self.dy = ys
        self.offsets = ys * self.width + xs
        self.steps = np.arange(n_steps)
        self._mark = np.zeros(span * span, dtype=bool)

    def walk_ids(self, dx: np.ndarray, dy: np.ndarray) -> np.ndarray:
        """Walk ids of end offsets (arrays of ints within +-max_delta)."""
        m = self.max_delta
        return (np.asarray(dx, dtype=np.int64) + m) * (2 * m + 1) + (np.asarray(dy, dtype=np.int64) + m)

    def unique_ids(self, ids: np.ndarray) -> np.ndarray:
        """Sorted distinct walk ids (faster than np.unique for the few hundred rays of a scan)."""
        mark = self._mark
        mark[ids] = True
        out = np.flatnonzero(mark)
        mark[out] = False
        return out

    def walk_cells(self, dx: int, dy: int) -> list[tuple[int, int]]:
        """The (x, y) cell offsets of one walk, start included and end excluded (for tests and plots)."""
        wid = int(self.walk_ids(np.array([dx]), np.array([dy]))[0])
        n = int(self.lengths[wid])
        return [(int(self.dx[wid, k]), int(self.dy[wid, k])) for k in range(n)]


def sector_angles(heading_deg: float, fov_deg: float, step_deg: float = 0.5) -> np.ndarray:
    """Ray angles of one sector scan [deg], exactly as the reference builds them (docs/protocol.md §3).

    `start = (heading - fov/2) mod 360` and `end = (heading + fov/2) mod 360`; if start < end the rays are
    `arange(start, end + step, step)` (both ends included), otherwise the sector wraps through 0 and the rays are
    `arange(start, 360, step)` followed by `arange(0, end + step, step)`. A 360-degree scan therefore has 721 rays
    and a 120-degree scan 241 (242 for some fractional headings).
    """
    start = (heading_deg - fov_deg / 2.0) % 360.0
    end = (heading_deg + fov_deg / 2.0) % 360.0
    if start < end:
        return np.arange(start, end + step_deg, step_deg)
    return np.concatenate((np.arange(start, 360.0, step_deg), np.arange(0.0, end + step_deg, step_deg)))
