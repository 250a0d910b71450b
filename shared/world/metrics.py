"""Episode metrics of the evaluation protocol (docs/protocol.md §10): path lengths and the overlap ratio."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from shared.world.config import WorldConfig


def sector_polygon(cell_xy: tuple[int, int], heading_deg: float, fov_deg: float, radius_cells: float,
                   n_arc: int = 20) -> np.ndarray:
    """Vertices (x, y) of the non-occluded sensor sector used by the overlap ratio, rounded to cells.

    The robot cell, `n_arc` arc points (`linspace(start, end, n_arc)`, or half before and half after 0 degrees when
    the sector wraps), then the robot cell again.
    """
    start = (heading_deg - fov_deg / 2.0) % 360.0
    end = (heading_deg + fov_deg / 2.0) % 360.0
    if start < end:
        arc = np.linspace(start, end, n_arc)
    else:
        arc = np.concatenate((np.linspace(start, 360.0, n_arc // 2), np.linspace(0.0, end, n_arc - n_arc // 2)))
    rad = np.deg2rad(arc)
    c = np.asarray(cell_xy, dtype=np.float64)
    pts = np.stack((c[0] + radius_cells * np.cos(rad), c[1] + radius_cells * np.sin(rad)), axis=1)
    return np.round(np.vstack((c, pts, c)))


def polygon_cells(vertices_xy: np.ndarray, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Cells of a grid whose centres lie inside a polygon (even-odd rule), clipped to the grid.

    Args:
        vertices_xy: (V, 2) polygon vertices (x, y) in cell coordinates (cell centres at integers).
        shape: (rows, cols) of the grid.

    Returns:
        (ys, xs) index arrays.
    """
    h, w = shape
    x0 = max(int(np.ceil(vertices_xy[:, 0].min())), 0)
    x1 = min(int(np.floor(vertices_xy[:, 0].max())), w - 1)
    y0 = max(int(np.ceil(vertices_xy[:, 1].min())), 0)
    y1 = min(int(np.floor(vertices_xy[:, 1].max())), h - 1)
    if x1 < x0 or y1 < y0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    ys, xs = np.mgrid[y0 : y1 + 1, x0 : x1 + 1]
    px, py = xs.ravel().astype(np.float64), ys.ravel().astype(np.float64)
    ax, ay = vertices_xy[:-1, 0], vertices_xy[:-1, 1]
    bx, by = vertices_xy[1:, 0], vertices_xy[1:, 1]
    straddle = (ay[None, :] > py[:, None]) != (by[None, :] > py[:, None])
    with np.errstate(divide="ignore", invalid="ignore"):
        xcross = ax[None, :] + (py[:, None] - ay[None, :]) * (bx - ax)[None, :] / (by - ay)[None, :]
    inside = (np.count_nonzero(straddle & (px[:, None] < xcross), axis=1) % 2) == 1
    return ys.ravel()[inside], xs.ravel()[inside]


def overlap_ratio(sector_cells: list[tuple[np.ndarray, np.ndarray]], component: np.ndarray) -> float:
    """Share of sensed cells that two or more agents' sectors cover.

    Args:
        sector_cells: Per agent, the (ys, xs) cells of its sector polygon.
        component: (H, W) bool, the known-free component the agents are in (the reference ANDs each sector
            with the 8-connected free component that holds its robot).

    Returns:
        `#cells covered >= 2 times / #cells covered >= 1 time` (0 when nothing is covered).
    """
    cover = np.zeros(component.shape, dtype=np.int16)
    for ys, xs in sector_cells:
        cover[ys, xs] += 1
    cover *= component
    any_ = int(np.count_nonzero(cover >= 1))
    return float(np.count_nonzero(cover >= 2)) / any_ if any_ else 0.0


@dataclass
class EpisodeMetrics:
    """Everything an episode reports; histories have one entry per decision step (index 0 = after init)."""

    map_name: str
    n_agents: int
    seed: int
    planner: str = ""
    fov_deg: float = WorldConfig.fov_deg
    range_m: float = WorldConfig.range_m
    steps: int = 0
    success: bool = False
    explored_rate: float = 0.0
    trajectory_length_m: float = 0.0
    """Max over agents of the path length at the end of the episode."""
    sum_length_m: float = 0.0
    dist_to_90_m: float | None = None
    """Max over agents of the path length at the first step with explored rate > 0.90 (None if never)."""
    agent_lengths_m: list[float] = field(default_factory=list)
    explored_history: list[float] = field(default_factory=list)
    max_length_history: list[float] = field(default_factory=list)
    overlap_history: list[float] = field(default_factory=list)
    end_reason: str = ""
    wall_time_s: float = 0.0
    decision_ms: list[float] = field(default_factory=list)
    """Planner time per agent decision [ms]."""
    world_update_ms: list[float] = field(default_factory=list)
    """Time of the shared frontier + graph update per step [ms]."""
    n_retired_frontiers: int = 0

    @property
    def mean_overlap(self) -> float:
        """Mean of the per-step overlap ratios (the initial one included)."""
        return float(np.mean(self.overlap_history)) if self.overlap_history else 0.0

    def to_dict(self) -> dict[str, object]:
        """A JSON-ready dict."""
        d = dict(self.__dict__)
        d["mean_overlap"] = self.mean_overlap
        return d
