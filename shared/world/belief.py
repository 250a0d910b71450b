"""The shared belief grid and the sector sensor that writes it.

Both the ground truth and the belief are stored with a border of `OUTSIDE` cells wide enough that no ray or
line-of-sight walk leaves the array, so the hot paths index flat arrays without bounds checks.
"""

from __future__ import annotations

from typing import overload

import numpy as np

from shared.world.cells import FREE, OCCUPIED, OUTSIDE, UNKNOWN
from shared.world.raycast import RayTable, sector_angles


class Belief:
    """Ground truth plus the team's shared belief, on a padded grid.

    Attributes:
        height, width: Size of the map [cells].
        pad: Border width [cells]; interior cell (x, y) sits at padded (x + pad, y + pad).
        gt_pad, belief_pad: (height + 2 pad, width + 2 pad) uint8 grids.
        gt, belief: Views of the interiors, indexed [y, x].
        passes_pad: uint16 per-cell count of scans whose ray passed through the cell (see `scan`).
        table: The ray table shared by the sensor, line-of-sight and edge checks.
    """

    def __init__(self, gt: np.ndarray, max_ray_cells: int) -> None:
        if gt.ndim != 2:
            raise ValueError("ground truth must be a 2-D array")
        self.height, self.width = int(gt.shape[0]), int(gt.shape[1])
        self.pad = int(max_ray_cells) + 1
        p = self.pad
        self.padded_width = self.width + 2 * p
        shape = (self.height + 2 * p, self.padded_width)
        self.gt_pad = np.full(shape, OUTSIDE, dtype=np.uint8)
        self.gt_pad[p : p + self.height, p : p + self.width] = gt
        self.belief_pad = np.full(shape, OUTSIDE, dtype=np.uint8)
        self.belief_pad[p : p + self.height, p : p + self.width] = UNKNOWN
        self.passes_pad = np.zeros(shape, dtype=np.uint16)
        self.gt = self.gt_pad[p : p + self.height, p : p + self.width]
        self.belief = self.belief_pad[p : p + self.height, p : p + self.width]
        self._gt_flat = self.gt_pad.ravel()
        self._belief_flat = self.belief_pad.ravel()
        self._passes_flat = self.passes_pad.ravel()
        self.n_free_gt = int(np.count_nonzero(gt == FREE))
        self.table = RayTable(max_ray_cells, self.padded_width)

    @overload
    def flat_index(self, x: int, y: int) -> int: ...
    @overload
    def flat_index(self, x: np.ndarray, y: np.ndarray) -> np.ndarray: ...
    def flat_index(self, x: int | np.ndarray, y: int | np.ndarray) -> int | np.ndarray:
        """Flat index into the padded grids of interior cell (x, y) (ints give an int, arrays an array)."""
        return (y + self.pad) * self.padded_width + (x + self.pad)

    def scan(self, cell_xy: tuple[int, int], heading_deg: float, fov_deg: float, range_cells: float,
             step_deg: float = 0.5) -> None:
        """One sector scan from a cell; writes ground-truth values into the belief.

        Reference semantics (docs/protocol.md §3): each ray writes every cell from its start up to and including
        the first obstacle cell, never the cell after it and never its own end cell at full range; rays stop
        without writing when they leave the map. Also counts, once per scan, every cell that a ray passed through
        and went on for at least two more written cells (input of the sticky-frontier rule, docs/protocol.md §4).

        Args:
            cell_xy: Sensor cell (x=col, y=row), inside the map.
            heading_deg: Sensor heading [deg; 0 = +x, 90 = +y].
            fov_deg: Field of view [deg], 1..360.
            range_cells: Range [cells]; ray ends are `round(cell + range * (cos, sin))`.
            step_deg: Angular spacing of the rays [deg].
        """
        idx, written, passed = self._walk_gt(cell_xy, heading_deg, fov_deg, range_cells, step_deg)
        cells = idx[written]
        self._belief_flat[cells] = self._gt_flat[cells]
        self._passes_flat[idx[passed]] += 1  # buffered: once per scan per cell

    def _walk_gt(self, cell_xy: tuple[int, int], heading_deg: float, fov_deg: float, range_cells: float,
                 step_deg: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Ray cells of a scan against the ground truth: (flat indices, written mask, passed-through mask)."""
        idx, steps, lengths = self._rays(cell_xy, heading_deg, fov_deg, range_cells, step_deg)
        g = self._gt_flat[idx]
        stop = (g != FREE) | (steps >= lengths[:, None])
        first = stop.argmax(axis=1)
        n_write = first + (g[np.arange(len(lengths)), first] == OCCUPIED)
        return idx, steps < n_write[:, None], steps < (n_write - 2)[:, None]

    def scan_cells(self, cell_xy: tuple[int, int], heading_deg: float, fov_deg: float, range_cells: float,
                   step_deg: float = 0.5) -> np.ndarray:
        """Sorted distinct flat indices (padded grid) of the cells a scan would write; changes nothing."""
        idx, written, _ = self._walk_gt(cell_xy, heading_deg, fov_deg, range_cells, step_deg)
        return np.unique(idx[written])

    def disc_cells(self, cell_xy: tuple[int, int], radius_cells: float) -> np.ndarray:
        """Sorted padded flat indices of the map's cells within `radius_cells` of a cell (centre to centre)."""
        r = int(np.floor(radius_cells))
        x0, y0 = int(cell_xy[0]), int(cell_xy[1])
        ys, xs = np.mgrid[max(0, y0 - r):min(self.height, y0 + r + 1), max(0, x0 - r):min(self.width, x0 + r + 1)]
        inside = (xs - x0) ** 2 + (ys - y0) ** 2 <= radius_cells ** 2
        return np.sort(self.flat_index(xs[inside], ys[inside]).astype(np.int64))

    def reveal(self, flat_pad: np.ndarray) -> None:
        """Make these cells (padded flat indices) known as they are in the ground truth, without a scan (no pass
        counts)."""
        self._belief_flat[flat_pad] = self._gt_flat[flat_pad]

    def interior_index(self, flat_pad: np.ndarray) -> np.ndarray:
        """Flat indices `y * width + x` of the interior for padded-grid flat indices (inverse of `flat_index`)."""
        y, x = np.divmod(flat_pad, self.padded_width)
        return (y - self.pad) * self.width + (x - self.pad)

    def footprint(self, cell_xy: tuple[int, int], heading_deg: float, fov_deg: float, range_cells: float,
                  step_deg: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
        """What `scan` would do, without doing it: sorted distinct padded flat indices of the cells it writes and
        of the cells whose pass count it increments (the virtual sensor's observation)."""
        idx, written, passed = self._walk_gt(cell_xy, heading_deg, fov_deg, range_cells, step_deg)
        return np.unique(idx[written]), np.unique(idx[passed])

    def _rays(self, cell_xy: tuple[int, int], heading_deg: float, fov_deg: float, range_cells: float,
              step_deg: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Distinct ray walks of a sector scan: flat indices (rays, steps), step numbers, walk lengths."""
        x0, y0 = int(cell_xy[0]), int(cell_xy[1])
        t = self.table
        rad = np.deg2rad(sector_angles(heading_deg, fov_deg, step_deg))
        dx = np.round(x0 + range_cells * np.cos(rad)).astype(np.int64) - x0
        dy = np.round(y0 + range_cells * np.sin(rad)).astype(np.int64) - y0
        ids = t.unique_ids(t.walk_ids(dx, dy))
        lengths = t.lengths[ids]
        n = int(lengths.max()) + 1
        return t.offsets[ids, :n] + self.flat_index(x0, y0), t.steps[:n], lengths

    def visible_unknown(self, cell_xy: tuple[int, int], heading_deg: float, fov_deg: float, range_cells: float,
                        step_deg: float = 0.5) -> np.ndarray:
        """Unknown cells a scan could reveal, optimistically: rays pass through unknown cells and stop at the
        first known obstacle or the map edge (what the wedge would reveal if the unknown were free).

        Returns:
            Sorted distinct flat indices (padded grid) of unknown cells.
        """
        idx, steps, lengths = self._rays(cell_xy, heading_deg, fov_deg, range_cells, step_deg)
        v = self._belief_flat[idx]
        stop = (v == OCCUPIED) | (v == OUTSIDE) | (steps >= lengths[:, None])
        first = stop.argmax(axis=1)
        seen = idx[(steps < first[:, None]) & (v == UNKNOWN)]
        return np.unique(seen)

    def explored_rate(self) -> float:
        """Known free cells over ground-truth free cells."""
        return float(np.count_nonzero(self.belief == FREE)) / max(self.n_free_gt, 1)

    def known_mask(self) -> np.ndarray:
        """(H, W) bool: cells that are no longer unknown."""
        return self.belief != UNKNOWN
