"""What a move would reveal: optimistic visibility of unknown cells along a move's sensing sub-poses, used to
choose the heading of each step within the yaw limit.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from shared.world.belief import Belief
from shared.world.config import WorldConfig
from shared.world.headings import BIN_CENTRES_DEG, in_wedge, wrap_deg
from shared.world.motion import sub_poses


class MoveGain:
    """Per move, the unknown cells each sub-pose could see in any direction (computed once), then the gain of
    any final heading as the number of distinct cells inside the sub-poses' wedges.

    Args:
        belief: The shared belief.
        cfg: Sensor and motion settings.
        start_xy, end_xy: Cells of the move.
        start_deg: Heading at the start of the move [deg].
        visible: Cells a 360-degree look from a cell could reveal (flat indices); default: the optimistic
            `Belief.visible_unknown`. The oracle passes the true newly seen free cells instead.
    """

    def __init__(self, belief: Belief, cfg: WorldConfig, start_xy: tuple[int, int], end_xy: tuple[int, int],
                 start_deg: float, visible: Callable[[tuple[int, int]], np.ndarray] | None = None) -> None:
        self.cfg = cfg
        self.start_deg = float(start_deg)
        self.cells, _ = sub_poses(start_xy, end_xy, start_deg, start_deg, cfg.n_substeps)
        self.idx: list[np.ndarray] = []
        self.bearing: list[np.ndarray] = []
        self._flat: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None
        w, p = belief.padded_width, belief.pad
        if visible is None:
            def visible(c: tuple[int, int]) -> np.ndarray:
                return belief.visible_unknown(c, 0.0, 360.0, cfg.range_cells, cfg.ray_step_deg)
        for x, y in self.cells:
            seen = visible((int(x), int(y)))
            sy, sx = np.divmod(seen, w)
            self.idx.append(seen)
            self.bearing.append(np.degrees(np.arctan2(sy - p - y, sx - p - x)) % 360.0)
        self.distance_m = float(np.hypot(end_xy[0] - start_xy[0], end_xy[1] - start_xy[1])) * cfg.cell_size_m

    def feasible_headings(self, extra: list[float] | None = None) -> np.ndarray:
        """Final headings reachable on this move: bin centres within the yaw limit, the limits themselves, the
        current heading and any `extra` headings that are reachable [deg]."""
        reach = self.distance_m * self.cfg.yaw_per_m_deg
        if reach >= 180.0:
            cands = list(BIN_CENTRES_DEG)
        else:
            cands = [h for h in BIN_CENTRES_DEG if abs(wrap_deg(h - self.start_deg)) <= reach]
            cands += [(self.start_deg + reach) % 360.0, (self.start_deg - reach) % 360.0]
        cands.append(self.start_deg)
        for h in extra or []:
            if abs(wrap_deg(h - self.start_deg)) <= reach + 1e-9:
                cands.append(float(h) % 360.0)
        return np.asarray(cands, dtype=np.float64)

    def seen_cells(self, final_deg: float) -> np.ndarray:
        """Distinct flat indices of unknown cells the move could reveal ending at `final_deg`."""
        d = float(wrap_deg(final_deg - self.start_deg))
        n = len(self.idx)
        parts = []
        for k in range(n):
            h = (self.start_deg + d * (k + 1) / n) % 360.0
            parts.append(self.idx[k][in_wedge(self.bearing[k], h, self.cfg.fov_deg)])
        return np.unique(np.concatenate(parts)) if parts else np.zeros(0, dtype=np.int64)

    def gains(self, headings: np.ndarray, claimed: np.ndarray | None = None) -> np.ndarray:
        """Cells each final heading could reveal, not counting cells in the boolean flat mask `claimed`: every
        heading at once (the cells of `seen_cells` for each, counted)."""
        headings = np.asarray(headings, dtype=np.float64)
        n = len(self.idx)
        if n == 0 or headings.size == 0:
            return np.zeros(headings.size)
        uniq, which, sub, bearing = self._all_cells()
        d = wrap_deg(headings - self.start_deg)
        sub_heading = (self.start_deg + d[:, None] * np.arange(1, n + 1)[None, :] / n) % 360.0  # (H, sub-poses)
        inside = in_wedge(bearing[None, :], sub_heading[:, sub], self.cfg.fov_deg)  # (H, cells)
        rows, cols = np.nonzero(inside)
        hit = np.zeros((headings.size, uniq.size), dtype=bool)
        hit[rows, which[cols]] = True
        if claimed is not None:
            hit &= ~claimed[uniq][None, :]
        return np.count_nonzero(hit, axis=1).astype(np.float64)

    def _all_cells(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Every sub-pose's cells in one array, worked out once per move: (the distinct flat indices, each cell's
        place among them, its sub-pose number, its bearing [deg])."""
        if self._flat is None:
            uniq, which = np.unique(np.concatenate(self.idx), return_inverse=True)
            self._flat = (uniq, which, np.repeat(np.arange(len(self.idx)), [i.size for i in self.idx]),
                          np.concatenate(self.bearing))
        return self._flat
