"""Where a mission's team starts: the lockstep benchmark's start state for the map and seed (so service-mode and
lockstep runs start alike), or where a fleet file's Crazyflies stand; and the fleet file of virtual Crazyflies
placed at those poses.
"""

from __future__ import annotations

from services.bridge_cf.fleet import LinkSpec, MocapSpec
from services.bridge_cf.placement import arena_placement, centred_origin, fleet_start_poses, fleet_yaml
from services.fleet.fsm import FlightSettings
from services.fleet.safety import Geofence
from services.fleet.transform import ArenaTransform
from services.launcher.settings import UpSettings
from shared.world.config import WorldConfig
from shared.world.mapspec import load_one
from shared.world.replica import MapFrame
from shared.world.world import ExplorationWorld


def start_poses(settings: UpSettings) -> list[tuple[str, float, float, float]]:
    """Drone ids and take-off poses (x_m, y_m, yaw_deg) in the map frame: the lockstep start for the seed, or,
    with the radio bridge, where the fleet file's drones stand (checked to be free map cells)."""
    grid = load_one(settings.map)
    fleet = settings.fleet()
    if fleet is not None:
        return fleet_start_poses(fleet, grid, WorldConfig().cell_size_m)
    cfg = settings.world_config()
    world = ExplorationWorld(grid, settings.agents, cfg, settings.seed)
    frame = MapFrame(grid.start_cell, cfg.cell_size_m)
    out = []
    for i in range(settings.agents):
        x, y = frame.to_m(world.graph.xy[int(world.nodes[i])])
        out.append((f"cf{i + 1}", x, y, float(world.headings[i])))
    return out


VIRTUAL_ARENA = Geofence(z_max=1.5)
"""The arena of a virtual fleet: the default 4 m square under a 1.5 m ceiling, as in `deploy/crazyflies.yaml`."""


def virtual_fleet_text(map_spec: str, agents: int, base_port: int = 19850, seed: int = 0,
                       flight: FlightSettings | None = None, link: LinkSpec | None = None,
                       scale: float = ArenaTransform.scale, uris: list[str] | None = None,
                       arena: Geofence = VIRTUAL_ARENA, mocap_hostname: str | None = None) -> str:
    """A fleet file for `agents` virtual Crazyflies on `udp://127.0.0.1:base_port+i` (or `uris`): the map centred
    in `arena`, each drone at the benchmark's start pose for `seed`, so `--bridge crazyflie` starts like
    `--bridge sim`. `flight` and `link` default to the fleet file's defaults. With `mocap_hostname`, the drones are
    positioned by a VRPN mocap there (the virtual one: `marvel virtual-cf --mocap`)."""
    grid = load_one(map_spec)
    cell = WorldConfig().cell_size_m
    tr = ArenaTransform(scale, centred_origin(grid, ArenaTransform(scale), cell))
    poses = start_poses(UpSettings(agents=agents, map=map_spec, seed=seed))
    uris = uris or [f"udp://127.0.0.1:{base_port + i}" for i in range(agents)]
    mocap = None if mocap_hostname is None else MocapSpec(system="vrpn", hostname=mocap_hostname)
    return fleet_yaml(arena_placement(tr, poses), uris, tr, flight, link, arena, mocap)
