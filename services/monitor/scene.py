"""What a mission looks like as a picture: the team's belief map, each drone's pose, FoV, trail, goal and mode,
coverage over time, and (on demand) the frontiers and viewpoint graph the planners see.

Pure: fed by messages (live subscriptions, a recording or a replay), read by the dashboard, the recording's
Foxglove views and `marvel render`. Frames: cells are (x=col, y=row) of the map grid; positions are map-frame
metres (origin at the start cell, x along columns, y along rows), as in `shared.msgs.models`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel
from scipy import sparse

from shared.msgs.cells import unpack_change
from shared.msgs.codec import decode
from shared.msgs.models import AgentState, Goal, MapDelta, MapInfo, MapSnapshot, Mission
from shared.world.cells import UNKNOWN
from shared.world.config import WorldConfig
from shared.world.replica import PlanningMap

TRAIL_STEP_M = 0.2
"""A trail point is kept once the drone has moved this far from the last one [m]."""


@dataclass
class DroneView:
    """One drone as the picture shows it."""

    agent: str
    x_m: float = 0.0
    y_m: float = 0.0
    yaw_rad: float = 0.0
    mode: str = "idle"
    path_m: float = 0.0
    battery_v: float | None = None
    goal: tuple[float, float, float] | None = None
    """Approved goal (x_m, y_m, yaw_rad); None when holding or without one."""
    trail: list[tuple[float, float]] = field(default_factory=list)
    t_ns: int = 0
    """When its last state was seen [ns, the feeder's clock]."""


@dataclass
class MissionScene:
    """The picture of one mission, built from its messages only."""

    info: MapInfo | None = None
    map: PlanningMap | None = None
    drones: dict[str, DroneView] = field(default_factory=dict)
    coverage: list[tuple[float, float, float]] = field(default_factory=list)
    """(t_s since the first message, coverage, longest path so far [m])."""
    mission_state: str = "unknown"
    t0_ns: int | None = None
    changed: list[np.ndarray] = field(default_factory=list)
    """Flat indices of cells changed since `take_changes` was last called."""
    _early: list[MapDelta] = field(default_factory=list)

    # ------------------------------------------------------------------ input
    def feed(self, key: str, payload: bytes, t_ns: int) -> str | None:
        """Take one raw sample; returns the kind of what changed (`state`, `goal`, `map`, `mission`), None if
        nothing the picture shows."""
        if not any(key.endswith(s) for s in ("/state", "/goal", "/map/delta", "/mission", "/map/info")):
            return None
        msg = decode(payload, None)
        return None if msg is None else self.feed_msg(msg, t_ns)

    def feed_msg(self, msg: BaseModel, t_ns: int) -> str | None:
        """Take one decoded message (see `feed`)."""
        if self.t0_ns is None:
            self.t0_ns = t_ns
        if isinstance(msg, AgentState):
            d = self.drones.setdefault(msg.agent, DroneView(msg.agent))
            d.x_m, d.y_m, d.yaw_rad, d.mode, d.path_m = msg.x_m, msg.y_m, msg.yaw_rad, msg.mode, msg.path_m
            d.battery_v, d.t_ns = msg.battery_v, t_ns
            if not d.trail or math.hypot(d.trail[-1][0] - msg.x_m, d.trail[-1][1] - msg.y_m) > TRAIL_STEP_M:
                d.trail.append((msg.x_m, msg.y_m))
            if msg.mode in ("landed", "landing", "estop", "lost"):
                d.goal = None
            return "state"
        if isinstance(msg, Goal):
            d = self.drones.setdefault(msg.agent, DroneView(msg.agent))
            d.goal = None if (msg.hold or msg.land) else (msg.x_m, msg.y_m, msg.yaw_rad)
            return "goal"
        if isinstance(msg, MapInfo):
            self.set_info(msg)
            return "map"
        if isinstance(msg, MapDelta):
            if self.map is None:
                self._early.append(msg)
                return None
            self._apply(msg)
            return "map"
        if isinstance(msg, MapSnapshot):
            self.load_snapshot(msg)
            return "map"
        if isinstance(msg, Mission):
            self.mission_state = msg.state
            t_s = (t_ns - (self.t0_ns or t_ns)) / 1e9
            self.coverage.append((t_s, msg.coverage, self.max_path_m()))
            return "mission"
        return None

    def set_info(self, info: MapInfo) -> None:
        """The mission's map (size, cell, start, sensor): needed before deltas can be drawn."""
        if self.map is not None and self.info is not None and (info.height, info.width) == (self.info.height,
                                                                                            self.info.width):
            return
        ident = info.identity
        cfg = WorldConfig(cell_size_m=info.cell_m) if ident is None else WorldConfig(
            cell_size_m=info.cell_m, fov_deg=ident.fov_deg, range_m=ident.range_m)
        self.info = info
        self.map = PlanningMap(info.height, info.width, (info.start_col, info.start_row), cfg)
        early, self._early = self._early, []
        for d in early:
            self._apply(d)

    def load_snapshot(self, snap: MapSnapshot) -> None:
        """Replace the belief with a snapshot (a dashboard that joins a mission under way)."""
        if self.map is None or (snap.height, snap.width) != (self.map.height, self.map.width):
            return
        try:
            self.map.load_snapshot(snap.data, snap.passes, snap.rev)
        except ValueError:
            return
        self.changed.append(np.flatnonzero(self.map.belief.belief.ravel() != UNKNOWN))

    def _apply(self, d: MapDelta) -> None:
        m = self.map
        assert m is not None
        try:
            changed = m.apply(*unpack_change(d.cells, d.values, d.passed, m.n_cells))
        except ValueError:
            return  # a delta that does not fit this map: the picture skips it (the services count it)
        if changed.size:
            self.changed.append(changed)

    # ------------------------------------------------------------------ output
    @property
    def grid(self) -> np.ndarray | None:
        """(H, W) uint8 belief: 0 unknown, 1 obstacle, 255 free (`shared.world.cells`)."""
        return None if self.map is None else self.map.belief.belief

    def take_changes(self) -> tuple[np.ndarray, np.ndarray]:
        """Flat indices and values of the cells changed since the last call (the dashboard's map deltas)."""
        if self.map is None or not self.changed:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.uint8)
        cells = np.unique(np.concatenate(self.changed))
        self.changed = []
        return cells, self.map.belief.belief.ravel()[cells]

    def coverage_now(self) -> float:
        """The last coverage the map server reported."""
        return self.coverage[-1][1] if self.coverage else 0.0

    def max_path_m(self) -> float:
        """The longest distance any drone has flown [m]."""
        return max((d.path_m for d in self.drones.values()), default=0.0)

    def cell_m(self) -> float:
        """Cell side [m] (0.4 until the map is known)."""
        return self.info.cell_m if self.info is not None else 0.4

    def sensor(self) -> tuple[float, float]:
        """(fov_deg, range_m) of the mission's sensor (the defaults until the map server tells)."""
        ident = self.info.identity if self.info is not None else None
        d = WorldConfig()
        return (ident.fov_deg, ident.range_m) if ident is not None else (d.fov_deg, d.range_m)

    def to_cell(self, x_m: float, y_m: float) -> tuple[float, float]:
        """Fractional cell (x, y) of a map-frame position."""
        if self.info is None:
            return x_m, y_m
        c = self.info.cell_m
        return x_m / c + self.info.start_col, y_m / c + self.info.start_row

    def planning_layers(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """What the planners see on this belief: frontier cells (K, 2) and graph nodes (N, 2) as (x, y) cells,
        and graph edges (E, 2) as node index pairs."""
        m = self.map
        empty = np.zeros((0, 2), dtype=np.int64)
        if m is None:
            return empty, empty, empty
        m.refresh()
        fy, fx = np.nonzero(m.frontiers.mask)
        g = m.graph
        nodes = g.xy[: g.n_nodes].copy()
        if g.n_nodes and g.csr.shape[0] == g.n_nodes:
            a, b = sparse.triu(g.csr, k=1).nonzero()
            edges = np.stack((a, b), axis=1).astype(np.int64)
        else:
            edges = empty
        return np.stack((fx, fy), axis=1).astype(np.int64), nodes, edges
