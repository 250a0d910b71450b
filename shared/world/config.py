"""Typed settings of the exploration world.

The defaults reproduce the MARVEL evaluation protocol (docs/protocol.md). Every field is a value
passed in; nothing in the world reads a global.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any, Literal

from shared.errors import ConfigError


@dataclass(frozen=True)
class WorldConfig:
    """Protocol and algorithm constants of one exploration episode."""

    cell_size_m: float = 0.4
    """Side of one belief cell [m]. A reference PNG pixel is half of it (2x2 min-pool)."""
    fov_deg: float = 120.0
    """Horizontal field of view of the sector sensor [deg], 1..360."""
    range_m: float = 10.0
    """Sensor range [m]. The ray end point is `range_m / cell_size_m` cells away (25 cells at 10 m)."""
    ray_step_deg: float = 0.5
    """Angular spacing of the sensor rays [deg]."""
    initial_scan_fov_deg: float = 360.0
    """Field of view of the scan from the start cell before the agents are placed [deg]."""
    takeoff_field_m: float | None = None
    """Radius of the take-off field [m]: every cell within it of the start cell, walls included, is known before the
    agents are placed, as a lab knows the floor it sets its drones on (None: no field, as in the reference). The
    agents start on distinct lattice nodes of the known start area, and one 360-degree scan reveals about 20 (fewer
    indoors), so a larger team needs the field."""
    utility_range_factor: float = 0.9
    """A frontier counts toward a node's utility within `factor * range_m` (9 m at 10 m), strictly."""
    min_utility: int = 1
    """Utilities at or below this count are zeroed (a node needs at least 2 observable frontiers)."""
    node_resolution_m: float = 4.0
    """Spacing of the viewpoint lattice [m]; must be a whole number of cells."""
    neighbour_span: int = 2
    """Edges reach +-span lattice steps in x and y (the 5x5 neighbourhood of the reference)."""
    frontier_cell_m: float = 0.8
    """Frontier downsampling voxel [m]; must be a whole number of cells."""
    sticky_frontier_passes: int = 4
    """A frontier cell is retired after this many sensor scans passed a ray through it (with the ray going on for at
    least two more cells) while its unknown neighbourhood stayed the same (docs/protocol.md §14.3). 0 disables it.
    Chosen by `deploy/campaigns/sticky_sweep.sh` (nearest, 200 val maps, 4 agents): off 497 m / 74 % success,
    1 -> 419 m / 98 %, 2 -> 420 m / 100 %, 4 -> 422 m / 100 %, 8 -> 429 m, 12 -> 437 m; 4 keeps a margin from
    the value at which real frontiers start to be dropped."""
    velocity_m_s: float = 1.0
    """Flight speed [m/s]; with `yaw_rate_deg_s` it sets the yaw limit per metre travelled."""
    yaw_rate_deg_s: float = 35.0
    """Yaw rate [deg/s]: an agent turns at most `yaw_rate_deg_s / velocity_m_s` degrees per metre."""
    n_substeps: int = 6
    """Sensing sub-poses per move (the start pose of a move is not sensed)."""
    max_steps: int = 128
    """Decision steps before an episode is cut."""
    done_explored: float = 0.99
    """An episode succeeds once the explored rate is strictly above this."""
    coverage_mark: float = 0.90
    """Explored rate at which the "distance to 90 %" metric is read."""
    initial_heading: Literal["fixed", "random"] = "fixed"
    """Start headings: all `initial_heading_deg` (evaluation) or uniform in [0, 360) (training)."""
    initial_heading_deg: float = 270.0
    """Start heading for `initial_heading="fixed"` [deg; 0 = +x = image right, 90 = +y = image down]."""
    n_heading_candidates: int = 3
    """Heading candidates per neighbouring node in the pruned action space."""
    heading_min_separation_deg: float = 30.0
    """Heading candidates of one node are at least this far apart (non-maximum suppression, docs/protocol.md §14.6)."""
    feature_window_m: float = 56.0
    """Relative node positions are divided by twice this in the observation (the reference's 56 m window)."""
    node_padding: int = 360
    """Padded node count of observations."""
    k_size: int = 25
    """Padded neighbour slots of observations (24 neighbours plus the node itself)."""

    def __post_init__(self) -> None:
        if not 1.0 <= self.fov_deg <= 360.0:  # also refuses NaN
            raise ConfigError(f"field of view must be within 1..360 deg, got {self.fov_deg:g}")
        if not 0.0 < self.range_m < float("inf"):
            raise ConfigError(f"sensor range must be a positive number of metres, got {self.range_m:g}")
        if self.takeoff_field_m is not None and not 0.0 < self.takeoff_field_m < float("inf"):
            raise ConfigError(f"take-off field radius must be a positive number of metres, got "
                              f"{self.takeoff_field_m:g}")
        if not 0.0 < self.cell_size_m < float("inf"):
            raise ConfigError(f"cell size must be a positive number of metres, got {self.cell_size_m:g}")
        for name in ("node_resolution_m", "frontier_cell_m"):
            cells = getattr(self, name) / self.cell_size_m
            if abs(cells - round(cells)) > 1e-9 or round(cells) < 1:
                raise ConfigError(f"{name} must be a whole number of cells, got {getattr(self, name)}")

    @property
    def range_cells(self) -> float:
        """Sensor range in cells (float; the reference uses 10 / 0.4 = 25.0)."""
        return self.range_m / self.cell_size_m

    @property
    def utility_range_cells(self) -> float:
        """Radius for observable frontiers in cells (9 m -> 22.5 cells)."""
        return self.utility_range_factor * self.range_m / self.cell_size_m

    @property
    def node_cells(self) -> int:
        """Lattice spacing in cells (4 m -> 10)."""
        return round(self.node_resolution_m / self.cell_size_m)

    @property
    def frontier_voxel_cells(self) -> int:
        """Frontier downsampling voxel in cells (0.8 m -> 2)."""
        return round(self.frontier_cell_m / self.cell_size_m)

    @property
    def yaw_per_m_deg(self) -> float:
        """Largest heading change per metre travelled [deg/m] (35 by default)."""
        return self.yaw_rate_deg_s / self.velocity_m_s

    @property
    def utility_norm(self) -> float:
        """The reference's utility normaliser `2 * R * 3.14 // 0.8` (78 at 10 m)."""
        return float((2 * self.range_m * 3.14) // self.frontier_cell_m)

    @property
    def team_reward_norm(self) -> float:
        """The reference's team-reward normaliser `R * 3.14 // 0.8` (39 at 10 m)."""
        return float((self.range_m * 3.14) // self.frontier_cell_m)

    def with_(self, **changes: Any) -> WorldConfig:
        """A copy with some fields replaced (an unknown name is a TypeError, a bad value a ConfigError)."""
        return replace(self, **changes)
