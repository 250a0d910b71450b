"""Where a virtual map lies in the real arena: the transform origin that centres a map, where to put each drone
before take-off, and the check that the drones of a fleet file stand in the map's free space."""

from __future__ import annotations

import math

from services.bridge_cf.fleet import (
    FILE_VERSION,
    ArenaSpec,
    DroneSpec,
    Fleet,
    FleetFile,
    FlightSpec,
    LinkSpec,
    MocapSpec,
    TransformSpec,
)
from services.fleet.fsm import FlightSettings
from services.fleet.safety import Geofence
from services.fleet.transform import ArenaTransform
from shared.errors import SwarmError
from shared.world.maps import FREE, GridMap
from shared.world.replica import MapFrame


def centred_origin(grid: GridMap, transform: ArenaTransform, cell_m: float,
                   arena_centre_m: tuple[float, float] = (0.0, 0.0)) -> tuple[float, float]:
    """The `origin_m` that puts the map's centre on `arena_centre_m` (same scale and rotation) [m, arena]."""
    frame = MapFrame(grid.start_cell, cell_m)
    h, w = grid.shape
    cx, cy = frame.to_m(((w - 1) / 2.0, (h - 1) / 2.0))
    zero = ArenaTransform(transform.scale, (0.0, 0.0), transform.yaw_offset_deg)
    ax, ay, _ = zero.to_arena(cx, cy, 0.0)
    return arena_centre_m[0] - ax, arena_centre_m[1] - ay


def arena_placement(transform: ArenaTransform, poses_map: list[tuple[str, float, float, float]]
                    ) -> list[tuple[str, float, float, float]]:
    """Arena poses (name, x_m, y_m, yaw_deg) of map-frame start poses (name, x_m, y_m, yaw_deg)."""
    out = []
    for name, x, y, yaw_deg in poses_map:
        ax, ay, ayaw = transform.to_arena(x, y, math.radians(yaw_deg))
        out.append((name, ax, ay, math.degrees(ayaw)))
    return out


def fleet_start_poses(fleet: Fleet, grid: GridMap, cell_m: float) -> list[tuple[str, float, float, float]]:
    """Map-frame take-off poses (name, x_m, y_m, yaw_deg) of the fleet file's drones.

    Raises:
        SwarmError: a drone would stand outside the map or on an occupied cell (the message says where).
    """
    frame = MapFrame(grid.start_cell, cell_m)
    h, w = grid.shape
    out, bad = [], []
    for d in fleet.drones:
        x, y, yaw = fleet.transform.to_map(d.initial_xyz_m[0], d.initial_xyz_m[1], math.radians(d.initial_yaw_deg))
        cx, cy = frame.to_cell(x, y)
        if not (0 <= cx < w and 0 <= cy < h) or grid.gt[cy, cx] != FREE:
            bad.append(f"{d.name} at arena ({d.initial_xyz_m[0]:.2f}, {d.initial_xyz_m[1]:.2f}) is map cell "
                       f"({cx}, {cy}), {'outside the map' if not (0 <= cx < w and 0 <= cy < h) else 'a wall'}")
        out.append((d.name, x, y, math.degrees(yaw) % 360.0))
    if bad:
        raise SwarmError("drones outside the map's free space (see `marvel up --bridge crazyflie --placement`): "
                         + "; ".join(bad))
    return out


def map_fence(fleet: Fleet, grid: GridMap, cell_m: float) -> tuple[float, float, float, float]:
    """The arbiter's fence [map frame: x0, y0, x1, y1]: the map's extent cut to the arena geofence (its margin
    included; the bounding box of the fence's corners when the map is rotated in the arena)."""
    g, t = fleet.geofence, fleet.transform
    corners = [t.to_map(x, y, 0.0)[:2] for x in (g.x_min + g.margin_m, g.x_max - g.margin_m)
               for y in (g.y_min + g.margin_m, g.y_max - g.margin_m)]
    frame = MapFrame(grid.start_cell, cell_m)
    h, w = grid.shape
    mx0, my0 = frame.to_m((0, 0))
    mx1, my1 = frame.to_m((w - 1, h - 1))
    x0, x1 = max(mx0, min(c[0] for c in corners)), min(mx1, max(c[0] for c in corners))
    y0, y1 = max(my0, min(c[1] for c in corners)), min(my1, max(c[1] for c in corners))
    if x0 >= x1 or y0 >= y1:
        raise SwarmError("the map and the arena geofence do not overlap: check transform.origin_m and scale")
    return x0, y0, x1, y1


def fleet_yaml(poses_arena: list[tuple[str, float, float, float]], uris: list[str], transform: ArenaTransform,
               flight: FlightSettings | None = None, link: LinkSpec | None = None,
               arena: Geofence | None = None, mocap: MocapSpec | None = None) -> str:
    """A fleet file (fileversion 1) for drones at arena poses (name, x_m, y_m, yaw_deg) with the given URIs.

    Written from the `FleetFile` model (the fleet file's defaults where `flight`, `link` or `arena` is None), so
    it loads back to these values; positions and origin are rounded to 0.1 mm, yaws to 0.01 deg.

    Raises:
        SwarmError: the values make no valid fleet file (the message names the field).
    """
    drones = {name: DroneSpec(uri=uri, initial_position=(round(x, 4), round(y, 4), 0.0),
                              initial_yaw_deg=round(yaw, 2))
              for (name, x, y, yaw), uri in zip(poses_arena, uris, strict=True)}
    tr = TransformSpec(scale=transform.scale, yaw_offset_deg=transform.yaw_offset_deg,
                       origin_m=(round(transform.origin_m[0], 4), round(transform.origin_m[1], 4)))
    spec = FleetFile.checked({"fileversion": FILE_VERSION, "arena": ArenaSpec.from_geofence(arena or Geofence()),
                              "transform": tr, "flight": FlightSpec.from_settings(flight or FlightSettings()),
                              "link": link or LinkSpec(), "mocap": mocap, "crazyflies": drones}, "fleet_yaml")
    return spec.to_yaml()
