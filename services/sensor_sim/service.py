"""sensor-sim: the virtual sensor. Ground-truth map + drone states -> field-of-view observations.

A drone is sensed every `spacing_m` of travel and every `yaw_step_deg` of turning, at poses interpolated between
consecutive states (so the sensing does not depend on the state rate or the simulation speed), and once more when
it arrives at a goal. The lockstep protocol senses 6 sub-poses per edge: 0.67 m apart on a 4 m edge, the default
spacing here. Before the drones fly, one 360-degree scan from the start cell (the protocol's initial scan) is sent
as agent `base` as soon as the map server is up.
"""

from __future__ import annotations

import argparse
import logging
import math
import threading
import time
from dataclasses import dataclass, replace

from services.runtime import service_runtime
from shared.bus.recovery import SentHistory
from shared.bus.streams import Streams
from shared.bus.zenoh_bus import Bus, BusSettings
from shared.errors import ConfigError, SwarmError
from shared.msgs.cells import pack_cells, pack_values
from shared.msgs.identity import mission_sensor
from shared.msgs.models import AgentState, MapInfo, Observation, ObservationNack
from shared.options import add_options, from_options, option
from shared.world.belief import Belief
from shared.world.config import WorldConfig
from shared.world.maps import GridMap
from shared.world.mapspec import load_one
from shared.world.replica import MapFrame, reach_cells

log = logging.getLogger("marvel.sensor-sim")
SENSING_MODES = ("flying", "hovering", "takeoff")
HISTORY_SCANS = 2048
"""Scans kept to send again (about 30 s of four drones at time scale 10)."""


@dataclass(frozen=True)
class SensorSettings:
    """Settings of the virtual sensor.

    Attributes:
        map: Map spec of the ground truth (its content must be the map server's).
        fov_deg: Field of view [deg]; None: the mission's, from the map server's `MapInfo` (a value given must
            agree with it).
        range_m: Range [m]; None: the mission's.
        spacing_m: Travel between two scans [m].
        yaw_step_deg: Turn between two scans [deg].
        initial_scan: Send the 360-degree scan from the start cell first.
    """

    map: str = option("generated:0", flag="--map", help="ground-truth map file, folder or generated:SEED")
    fov_deg: float | None = option(None, flag="--fov", unit="deg", help="field of view (default: the mission's, from "
                                   "the map server; a value given must agree with it)")
    range_m: float | None = option(None, flag="--range", help="sensor range (default: the mission's)", unit="m")
    spacing_m: float = option(4.0 / 6.0, flag="--spacing", help="travel between scans", unit="m")
    yaw_step_deg: float = option(20.0, flag="--yaw-step", help="turn between scans", unit="deg")
    initial_scan: bool = option(True, flag="--no-initial-scan", help="skip the 360-degree scan from the start cell")
    takeoff_field_m: float | None = option(None, flag="--takeoff-field", unit="m",
                                           help="send every cell within this radius of the start cell first, walls "
                                           "included: the take-off field a large team starts on (none: no field)")

    def __post_init__(self) -> None:
        self.world_config()  # checks the sensor
        if not (self.spacing_m > 0 and self.yaw_step_deg > 0):
            raise ConfigError(f"scan spacing and yaw step must be positive, got {self.spacing_m:g} m, "
                              f"{self.yaw_step_deg:g} deg")

    def world_config(self) -> WorldConfig:
        """World settings with this sensor (protocol defaults for values not given)."""
        given = {k: v for k, v in (("fov_deg", self.fov_deg), ("range_m", self.range_m)) if v is not None}
        return WorldConfig().with_(takeoff_field_m=self.takeoff_field_m, **given)


@dataclass
class _Track:
    x: float
    y: float
    yaw: float
    scan_x: float
    scan_y: float
    scan_yaw: float
    since_m: float = 0.0
    arrived_goal: int = -1


def _wrap_deg(d: float) -> float:
    return (d + 180.0) % 360.0 - 180.0


class VirtualSensor:
    """Scan scheduling and footprints (no I/O): states in, scan poses and observations out."""

    def __init__(self, settings: SensorSettings, grid: GridMap) -> None:
        self.s = settings
        self.cfg = settings.world_config()
        self.grid = grid
        self.belief = Belief(grid.gt, reach_cells(self.cfg))
        self.frame = MapFrame(grid.start_cell, self.cfg.cell_size_m)
        self.tracks: dict[str, _Track] = {}
        self.n_scans = 0
        self.epoch_ns = time.time_ns()
        """Start of this sensor's scan numbering (`Observation.scan_epoch`)."""
        self.history: SentHistory[Observation] = SentHistory(HISTORY_SCANS)
        self._next_seq = 0

    def numbered(self, obs: Observation) -> Observation:
        """`obs` with the next scan number, kept to be sent again if the map server misses it."""
        out = obs.model_copy(update={"scan_seq": self._next_seq, "scan_epoch": self.epoch_ns})
        self.history.add(self._next_seq, out)
        self._next_seq += 1
        return out

    def resend(self, nack: ObservationNack, me: str) -> list[Observation]:
        """The kept scans a nack addressed to this sensor (`me`, its header's sender) asks for again."""
        if nack.sensor != me or nack.scan_epoch != self.epoch_ns:
            return []
        return self.history.get(nack.seqs)

    def field(self, bus: Bus) -> Observation | None:
        """The take-off field (`WorldConfig.takeoff_field_m`) as one observation of the start cell (None: none)."""
        if self.cfg.takeoff_field_m is None:
            return None
        b = self.belief
        cells = b.disc_cells(self.grid.start_cell, self.cfg.takeoff_field_m / self.cfg.cell_size_m)
        return self.numbered(Observation(hdr=bus.stamp(), agent="base", cells=pack_cells(b.interior_index(cells)),
                                         values=pack_values(b.gt_pad.ravel()[cells])))

    def poses_for(self, st: AgentState) -> tuple[list[tuple[float, float, float]], bool]:
        """Scan poses (x_m, y_m, yaw_deg) that a new state calls for, and whether it marks an arrival (the last
        pose, or an empty observation if the drone already scanned from there)."""
        yaw = math.degrees(st.yaw_rad) % 360.0
        tr = self.tracks.get(st.agent)
        arrival = st.at_goal and st.goal_id >= 0 and st.goal_id != (tr.arrived_goal if tr else -1)
        if tr is None:
            self.tracks[st.agent] = _Track(st.x_m, st.y_m, yaw, st.x_m, st.y_m, yaw,
                                           arrived_goal=st.goal_id if arrival else -1)
            return [(st.x_m, st.y_m, yaw)], arrival
        out: list[tuple[float, float, float]] = []
        seg = math.hypot(st.x_m - tr.x, st.y_m - tr.y)
        dyaw = _wrap_deg(yaw - tr.yaw)
        sp, done = self.s.spacing_m, 0.0
        while seg > 0 and tr.since_m + (seg - done) >= sp:
            done += sp - tr.since_m
            f = done / seg
            out.append((tr.x + f * (st.x_m - tr.x), tr.y + f * (st.y_m - tr.y), (tr.yaw + f * dyaw) % 360.0))
            tr.since_m = 0.0
        tr.since_m += seg - done
        last = out[-1] if out else (tr.scan_x, tr.scan_y, tr.scan_yaw)
        moved = math.hypot(st.x_m - last[0], st.y_m - last[1]) > 0.01 or abs(_wrap_deg(yaw - last[2])) > 1.0
        if moved and (arrival or abs(_wrap_deg(yaw - last[2])) >= self.s.yaw_step_deg):
            out.append((st.x_m, st.y_m, yaw))
            tr.since_m = 0.0
        if arrival:
            tr.arrived_goal = st.goal_id
        tr.x, tr.y, tr.yaw = st.x_m, st.y_m, yaw
        if out:
            tr.scan_x, tr.scan_y, tr.scan_yaw = out[-1]
        return out, arrival

    def observe(self, bus: Bus, agent: str, pose: tuple[float, float, float], fov_deg: float,
                arrival_goal_id: int = -1) -> Observation | None:
        """The observation of one scan (None when the pose is outside the map)."""
        cx, cy = self.frame.to_cell(pose[0], pose[1])
        b = self.belief
        if not (0 <= cx < b.width and 0 <= cy < b.height):
            return None
        written, passed = b.footprint((cx, cy), pose[2], fov_deg, self.cfg.range_cells, self.cfg.ray_step_deg)
        cells = b.interior_index(written)
        self.n_scans += 1
        return self.numbered(Observation(
            hdr=bus.stamp(), agent=agent, cells=pack_cells(cells), values=pack_values(b.gt_pad.ravel()[written]),
            passed=pack_cells(b.interior_index(passed)), x_m=pose[0], y_m=pose[1], yaw_rad=math.radians(pose[2]),
            arrival_goal_id=arrival_goal_id))


def _sense(bus: Bus, sensor: VirtualSensor, st: AgentState) -> None:
    """Publish the observations one drone state calls for."""
    poses, arrival = sensor.poses_for(st)
    for i, pose in enumerate(poses):
        obs = sensor.observe(bus, st.agent, pose, sensor.cfg.fov_deg,
                             st.goal_id if arrival and i == len(poses) - 1 else -1)
        if obs is not None:
            bus.publish(Streams.OBSERVATION, obs, agent=st.agent)
    if arrival and not poses:
        bus.publish(Streams.OBSERVATION, sensor.numbered(Observation(
            hdr=bus.stamp(), agent=st.agent, cells=b"", values=b"", x_m=st.x_m, y_m=st.y_m, yaw_rad=st.yaw_rad,
            arrival_goal_id=st.goal_id)), agent=st.agent)


def mission_settings(settings: SensorSettings, info: MapInfo, grid: GridMap) -> SensorSettings:
    """The sensor settings of the mission the map server serves, checked against this sensor's own options and
    ground truth.

    Raises:
        SwarmError: a FoV or range option differs from the mission's, or the ground truth is another map.
    """
    fov, rng = mission_sensor(info.identity, settings.fov_deg, settings.range_m, "sensor-sim")
    ident = info.identity
    if ident is not None and grid.sha256() != ident.map_sha256:
        raise SwarmError(f"sensor-sim: its map {settings.map} ({grid.name}, sha256 {grid.sha256()[:12]}) is not the "
                         f"mission's {ident.map_name} (sha256 {ident.map_sha256[:12]})")
    return replace(settings, fov_deg=fov, range_m=rng)


def main(settings: SensorSettings, bus_settings: BusSettings, stop: threading.Event | None = None) -> int:
    """Run the virtual sensor until stopped."""
    grid = load_one(settings.map)
    with service_runtime(bus_settings, "sensor-sim", "main", stop) as rt:
        bus = rt.bus
        rt.subscribe(Streams.STATE)  # states queue up in the inbox while the map server comes up
        rt.subscribe(Streams.OBSERVATION_NACK)
        info = None
        while info is None and not rt.stop.is_set():
            if bus.live_instances("map-server", "main", timeout_s=0.5):
                info = bus.query(Streams.MAP_INFO, timeout_s=1.0)
            rt.heartbeat()
        if info is None:
            return 0
        sensor = VirtualSensor(mission_settings(settings, info, grid), grid)
        log.info("sensing with FoV %g deg, range %g m on %s", sensor.cfg.fov_deg, sensor.cfg.range_m, grid.name)
        rt.announce()
        if settings.initial_scan:
            for obs in (sensor.observe(bus, "base", (0.0, 0.0, 0.0), sensor.cfg.initial_scan_fov_deg),
                        sensor.field(bus)):
                if obs is not None and not rt.stop.is_set():
                    bus.publish(Streams.OBSERVATION, obs, agent="base")
        me = bus.stamp.sender
        while not rt.stop.is_set():
            items = [it.msg for it in rt.drain(0.2)]
            for nack in (m for m in items if isinstance(m, ObservationNack)):
                for obs in sensor.resend(nack, me):
                    bus.publish(Streams.OBSERVATION, obs, agent=obs.agent)
            batch = [m for m in items if isinstance(m, AgentState) and m.mode in SENSING_MODES]
            # drones that just arrived first (their planners wait for that scan), each drone's states in order
            agents = sorted({m.agent for m in batch}, key=lambda a: not any(m.agent == a and m.at_goal
                                                                               for m in batch))
            for agent in agents:
                for st in (m for m in batch if m.agent == agent):
                    _sense(bus, sensor, st)
        log.info("scans: %d sent again when the map server asked, %d asked for that were no longer kept",
                 sensor.history.resent, sensor.history.too_old)
    return 0


def add_arguments(p: argparse.ArgumentParser) -> None:
    """CLI options of the virtual sensor (from `SensorSettings`)."""
    add_options(p, SensorSettings)


def settings_from(args: argparse.Namespace) -> SensorSettings:
    """Settings from parsed CLI options."""
    return from_options(SensorSettings, args)
