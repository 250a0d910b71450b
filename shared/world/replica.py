"""A copy of the team's belief kept from map messages, and the planning state derived from it.

The map server owns the authoritative `MapReplica`; each planner keeps its own, fed by the same deltas, so every
replica holds the same belief and the same sticky-frontier pass counts as the lockstep world would after the same
scans. `PlanningMap` adds frontiers, free-space labels and the viewpoint graph on top, refreshed on demand.

Frames: cells are (x=col, y=row); the map frame is metres with its origin at the start cell, x along columns and
y along rows (see `shared.msgs.models`).
"""

from __future__ import annotations

import zlib

import numpy as np
from scipy import ndimage

from shared.world.belief import Belief
from shared.world.cells import FREE, OCCUPIED, UNKNOWN
from shared.world.config import WorldConfig
from shared.world.frontiers import FrontierSet, FrontierTracker, Region
from shared.world.graph import EIGHT, ViewpointGraph


def reach_cells(cfg: WorldConfig) -> int:
    """Padding the world model needs around a map for this sensor and graph [cells]."""
    return max(int(np.ceil(cfg.range_cells)) + 1, int(np.ceil(cfg.utility_range_cells)) + 1,
               cfg.neighbour_span * cfg.node_cells)


class MapFrame:
    """Conversions between cells and the map frame of one map.

    Args:
        start_cell: (x, y) cell of the map frame's origin.
        cell_m: Cell side [m].
    """

    def __init__(self, start_cell: tuple[int, int], cell_m: float) -> None:
        self.start = (int(start_cell[0]), int(start_cell[1]))
        self.cell_m = float(cell_m)

    def to_m(self, cell_xy: tuple[float, float] | np.ndarray) -> tuple[float, float]:
        """Map-frame position [m] of a cell (fractional cells give points between cell centres)."""
        return ((float(cell_xy[0]) - self.start[0]) * self.cell_m, (float(cell_xy[1]) - self.start[1]) * self.cell_m)

    def to_cell(self, x_m: float, y_m: float) -> tuple[int, int]:
        """Cell (x, y) containing a map-frame position (rounded to the nearest cell centre)."""
        return (round(x_m / self.cell_m) + self.start[0], round(y_m / self.cell_m) + self.start[1])


class MapReplica:
    """Belief grid plus pass counts, updated from packed cell lists (no ground truth).

    Args:
        height, width: Map size [cells].
        cfg: World settings (padding).
    """

    def __init__(self, height: int, width: int, cfg: WorldConfig) -> None:
        self.cfg = cfg
        self.belief = Belief(np.full((int(height), int(width)), UNKNOWN, dtype=np.uint8), reach_cells(cfg))
        self.height, self.width = self.belief.height, self.belief.width
        self.n_cells = self.height * self.width
        self.rev = 0

    def padded(self, flat: np.ndarray) -> np.ndarray:
        """Padded-grid flat indices of interior flat indices."""
        y, x = np.divmod(flat, self.width)
        return self.belief.flat_index(x, y)

    def interior(self, flat_pad: np.ndarray) -> np.ndarray:
        """Interior flat indices of padded-grid flat indices."""
        return self.belief.interior_index(flat_pad)

    def apply(self, cells: np.ndarray, values: np.ndarray, passed: np.ndarray) -> np.ndarray:
        """Write observed cells and count passes; returns the interior indices whose value changed.

        Known cells never go back to unknown; an observed value replaces the old one (the virtual sensor reads
        a static ground truth, so a known cell only changes if two sensors disagree).

        Raises:
            ValueError: values that are not FREE or OCCUPIED, or mismatched lengths.
        """
        if cells.shape != values.shape:
            raise ValueError("cells and values differ in length")
        if values.size and not np.all((values == FREE) | (values == OCCUPIED)):
            raise ValueError("cell values must be FREE (255) or OCCUPIED (1)")
        b = self.belief
        flat = b.belief_pad.ravel()
        pc = self.padded(cells)
        changed = flat[pc] != values
        flat[pc[changed]] = values[changed]
        if passed.size:
            b.passes_pad.ravel()[self.padded(passed)] += 1
        return cells[changed]

    def values_at(self, cells: np.ndarray) -> np.ndarray:
        """Current belief values of interior flat indices."""
        return self.belief.belief_pad.ravel()[self.padded(cells)]

    def snapshot_bytes(self) -> tuple[bytes, bytes]:
        """(belief, passes) of the interior, zlib-compressed row-major uint8 and uint16."""
        p = self.belief.pad
        passes = self.belief.passes_pad[p : p + self.height, p : p + self.width]
        return (zlib.compress(np.ascontiguousarray(self.belief.belief).tobytes(), 6),
                zlib.compress(np.ascontiguousarray(passes).astype("<u2").tobytes(), 6))

    def load_snapshot(self, data: bytes, passes: bytes, rev: int) -> None:
        """Replace the belief (and pass counts, if given) with a snapshot.

        Raises:
            ValueError: the snapshot does not match this map's size or holds invalid cell values.
        """
        grid = np.frombuffer(_inflate(data, self.n_cells), dtype=np.uint8).reshape(self.height, self.width)
        if not np.all((grid == FREE) | (grid == OCCUPIED) | (grid == UNKNOWN)):
            raise ValueError("snapshot holds invalid cell values")
        self.belief.belief[:] = grid
        p = self.belief.pad
        if passes:
            counts = np.frombuffer(_inflate(passes, 2 * self.n_cells), dtype="<u2").reshape(self.height, self.width)
            self.belief.passes_pad[p : p + self.height, p : p + self.width] = counts
        self.rev = int(rev)

    def merge_snapshot(self, data: bytes, rev: int) -> tuple[np.ndarray, np.ndarray]:
        """Take a snapshot's knowledge without forgetting ours: unknown cells get the snapshot's values, known
        cells stay. Returns the interior indices and values we know and the snapshot does not (to send back).

        Raises:
            ValueError: the snapshot does not match this map.
        """
        grid = np.frombuffer(_inflate(data, self.n_cells), dtype=np.uint8).reshape(self.height, self.width)
        if not np.all((grid == FREE) | (grid == OCCUPIED) | (grid == UNKNOWN)):
            raise ValueError("snapshot holds invalid cell values")
        mine = self.belief.belief
        theirs_only = (mine == UNKNOWN) & (grid != UNKNOWN)
        mine_only = (mine != UNKNOWN) & (grid == UNKNOWN)
        mine[theirs_only] = grid[theirs_only]
        self.rev = int(rev)
        flat = np.flatnonzero(mine_only.ravel())
        return flat, mine.ravel()[flat].copy()

    def n_known_free(self) -> int:
        """Known free cells."""
        return int(np.count_nonzero(self.belief.belief == FREE))


def _inflate(data: bytes, n: int) -> bytes:
    d = zlib.decompressobj()
    try:
        raw = d.decompress(data, n + 1)
    except zlib.error as e:
        raise ValueError(f"corrupt snapshot: {e}") from e
    if len(raw) != n or d.unconsumed_tail:
        raise ValueError(f"snapshot holds {len(raw)}+ bytes, expected {n}")
    return raw


class PlanningMap(MapReplica):
    """A replica with frontiers and the viewpoint graph, for planners.

    Args:
        height, width: Map size [cells].
        start_cell: The map's start cell (lattice and frontier-voxel alignment).
        cfg: World settings.
    """

    def __init__(self, height: int, width: int, start_cell: tuple[int, int], cfg: WorldConfig) -> None:
        super().__init__(height, width, cfg)
        self.start_cell = (int(start_cell[0]), int(start_cell[1]))
        self.tracker = FrontierTracker(self.belief, self.start_cell, cfg.frontier_voxel_cells,
                                       cfg.sticky_frontier_passes)
        self.graph = ViewpointGraph(cfg, self.belief, self.start_cell)
        self._frontiers: FrontierSet | None = self.tracker.update()
        self.dirty = True
        self._tracked = True
        self._regions: list[Region] | None = []
        """Where the belief or pass counts changed since the frontiers were tracked; None: anywhere."""

    def apply(self, cells: np.ndarray, values: np.ndarray, passed: np.ndarray) -> np.ndarray:
        """`MapReplica.apply`, marking frontiers and graph stale."""
        changed = super().apply(cells, values, passed)
        touched = np.concatenate((changed, passed)) if passed.size else changed
        if touched.size:
            ys, xs = np.divmod(touched, self.width)
            if self._regions is not None:
                self._regions.append((int(ys.min()), int(ys.max()) + 1, int(xs.min()), int(xs.max()) + 1))
            self.dirty, self._tracked = True, False
        return changed

    def load_snapshot(self, data: bytes, passes: bytes, rev: int) -> None:
        """`MapReplica.load_snapshot`, marking frontiers and graph stale."""
        super().load_snapshot(data, passes, rev)
        self.dirty, self._tracked, self._regions = True, False, None

    def merge_snapshot(self, data: bytes, rev: int) -> tuple[np.ndarray, np.ndarray]:
        """`MapReplica.merge_snapshot`, marking frontiers and graph stale."""
        out = super().merge_snapshot(data, rev)
        self.dirty, self._tracked, self._regions = True, False, None
        return out

    @property
    def frontiers(self) -> FrontierSet:
        """The frontiers as of the last `track_frontiers()` (built when first read after it)."""
        if self._frontiers is None:
            self._frontiers = self.tracker.current()
        return self._frontiers

    def track_frontiers(self) -> None:
        """Update the frontier cells' sticky state after a batch of deltas, around what the deltas changed (cheap;
        keeps the pass resets close to the lockstep world's once-per-step update)."""
        if not self._tracked:
            self.tracker.track(self._regions)
            self._tracked, self._regions, self._frontiers = True, [], None

    def refresh(self) -> None:
        """Bring frontiers, labels and graph up to date (call before planning; no-op when nothing changed)."""
        if not self.dirty:
            return
        self.track_frontiers()
        labels, _ = ndimage.label(self.belief.belief == FREE, structure=EIGHT)
        self.graph.update(self.frontiers, labels)
        self.dirty = False

    def nearest_node(self, cell_xy: tuple[int, int]) -> int:
        """The graph node nearest a cell (-1 on an empty graph)."""
        g = self.graph
        if g.n_nodes == 0:
            return -1
        exact = g.node_at(cell_xy)
        if exact >= 0:
            return exact
        d = np.hypot(g.xy[: g.n_nodes, 0] - cell_xy[0], g.xy[: g.n_nodes, 1] - cell_xy[1])
        return int(np.argmin(d))
