"""A mission as the settings of each of its processes, and as their `marvel service ...` command lines: what
`marvel up` starts, and what `--print-commands` prints for several machines.

Each child's settings are its own service's settings class, filled from `UpSettings` through the fields declared
`same_as` a child's (`shared.options.forwarded_to`) and from what the launcher works out (the team, its poses,
the fence); its argv is `shared.options.to_argv` of them, which the child's parser reads back.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from services.arbiter.service import ArbiterServiceSettings
from services.bridge_cf.placement import map_fence
from services.bridge_cf.service import BridgeCfSettings
from services.bridge_sim.service import BridgeSimSettings, SimDroneSpec
from services.dashboard.server import DashboardSettings
from services.fleet.settings import Fleet
from services.launcher.settings import UpSettings
from services.launcher.team import start_poses
from services.map_server.service import MapServerSettings
from services.monitor.foxglove_live import FoxgloveSettings
from services.planner.settings import PlannerSettings
from services.priority import REALTIME_ROLES
from services.sensor_sim.service import SensorSettings
from shared.bus.zenoh_bus import BusSettings
from shared.coord.arbiter import ArbiterSettings
from shared.options import forwarded_to, to_argv
from shared.world.config import WorldConfig
from shared.world.maps import GridMap
from shared.world.mapspec import load_one


@dataclass(frozen=True)
class Child:
    """One process of a mission.

    Attributes:
        name: Its name in the mission (`map-server`, `bridge-sim`, `planner-cf1`, ...).
        service: The `marvel service` it runs.
        settings: That service's settings.
        bus: How it joins the bus.
        realtime: Started with `--realtime` (SCHED_RR for the decision loop's light services).
    """

    name: str
    service: str
    settings: Any
    bus: BusSettings
    realtime: bool = False

    def argv(self) -> list[str]:
        """`marvel service` arguments: the service, then its bus options, then its own."""
        rt = ["--realtime"] if self.realtime else []
        return [self.service, *rt, *to_argv(self.bus), *to_argv(self.settings)]


def mission_children(settings: UpSettings, endpoint: str, run_id: str, snapshot: str | None = None,
                     resume: bool = False, drones: list[tuple[str, float, float, float]] | None = None
                     ) -> list[Child]:
    """Every service of a mission with its settings, in start-up order.

    The sensor settings and the team go to the map server only; it publishes them in `MapInfo`, and the sensor and
    the planners take them from there.

    Loads the map and places the team on it (unless `drones`, the team's `start_poses` [id, x_m, y_m, yaw_deg],
    are given), so a map that cannot be read or a team that does not fit fails here, before any process starts.
    """
    grid = load_one(settings.map)
    drones = drones if drones is not None else start_poses(settings)
    fleet = settings.fleet()
    fence = _fence(grid, fleet if settings.crazyflies else None)
    bus = BusSettings(connect=(endpoint,), run_id=run_id, **forwarded_to(settings, BusSettings))
    team = tuple(d[0] for d in drones)
    bridge: Child
    if fleet is not None and settings.crazyflies:
        bridge = Child("bridge-crazyflie", "bridge-crazyflie", BridgeCfSettings(
            fleet_path=settings.crazyflies, cache_dir=str(Path(settings.out) / "cf-toc-cache"),
            **forwarded_to(settings, BridgeCfSettings)), bus)
    else:
        bridge = Child("bridge-sim", "bridge-sim", BridgeSimSettings(
            drones=tuple(SimDroneSpec(a, x, y, math.radians(yaw)) for a, x, y, yaw in drones),
            **forwarded_to(settings, BridgeSimSettings)), bus)
    rt = settings.realtime
    children = [
        Child("map-server", "map-server", MapServerSettings(
            team=team, snapshot_path=snapshot, resume=resume, **forwarded_to(settings, MapServerSettings)),
            bus, rt and "map-server" in REALTIME_ROLES),
        Child("sensor-sim", "sensor-sim", SensorSettings(**forwarded_to(settings, SensorSettings)), bus,
              rt and "sensor-sim" in REALTIME_ROLES),  # its sensor: the map server's
        Child("arbiter", "arbiter", ArbiterServiceSettings(
            rules=ArbiterSettings(fence_m=fence),
            **forwarded_to(settings, ArbiterServiceSettings)), bus, rt and "arbiter" in REALTIME_ROLES),
        bridge,
    ]
    if settings.dashboard_port is not None:
        children.append(Child("dashboard", "dashboard", DashboardSettings(port=settings.dashboard_port), bus))
    if settings.foxglove_port is not None:
        children.append(Child("foxglove", "foxglove", FoxgloveSettings(port=settings.foxglove_port), bus))
    for group in settings.planner_groups(team):  # drone i's planner seed: seed + i, also within a group
        served = {"agent": group[0]} if len(group) == 1 else {"agents": group}
        children.append(Child(f"planner-{group[0]}", "planner", PlannerSettings(
            team=team, seed=settings.seed + team.index(group[0]), **served,
            **forwarded_to(settings, PlannerSettings)), bus))
    return children


def _fence(grid: GridMap, fleet: Fleet | None) -> tuple[float, float, float, float]:
    """The arbiter's geofence [m, map frame: x_min, y_min, x_max, y_max]: the map's extent, cut to the arena of a
    radio fleet."""
    cell = WorldConfig().cell_size_m
    if fleet is not None:
        return map_fence(fleet, grid, cell)
    (h, w), (sc, sr) = grid.shape, grid.start_cell
    return -sc * cell, -sr * cell, (w - 1 - sc) * cell, (h - 1 - sr) * cell


def mission_fence(settings: UpSettings) -> tuple[float, float, float, float]:
    """The geofence the mission's arbiter gets [m, map frame: x_min, y_min, x_max, y_max]."""
    return _fence(load_one(settings.map), settings.fleet() if settings.crazyflies else None)


def service_commands(settings: UpSettings, endpoint: str, run_id: str, snapshot: str | None = None,
                     resume: bool = False, drones: list[tuple[str, float, float, float]] | None = None
                     ) -> list[tuple[str, list[str]]]:
    """Every service of a mission as `marvel service ...` arguments, in start-up order (name, args)
    (`mission_children`' processes)."""
    return [(c.name, c.argv()) for c in mission_children(settings, endpoint, run_id, snapshot, resume, drones)]
