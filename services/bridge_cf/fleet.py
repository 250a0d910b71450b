"""The fleet file (`deploy/crazyflies.yaml`): radios, arena, map <-> arena transform, flight envelope, link-loss
policy, battery thresholds. Loaded into typed, validated values; every error names the file and the field."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import yaml

from services.bridge_cf.fsm import FlightSettings
from services.bridge_cf.safety import BatteryWatch, Geofence
from services.bridge_cf.transform import ArenaTransform
from shared.bus.keys import check_id
from shared.errors import SwarmError

FILE_VERSION = 1


@dataclass(frozen=True)
class DroneEntry:
    """One Crazyflie of the fleet."""

    name: str
    uri: str
    initial_xyz_m: tuple[float, float, float]
    initial_yaw_deg: float = 0.0


@dataclass(frozen=True)
class Fleet:
    """Everything the radio bridge needs to fly the fleet.

    Attributes:
        on_link_loss: `hover`: a running high-level go_to completes and the drone hovers (firmware default);
            `emergency_stop_watchdog`: the bridge keeps refreshing the supervisor's e-stop watchdog, so a
            drone whose link drops stops its motors (fail-stop; it falls, so only over a net or low).
    """

    drones: tuple[DroneEntry, ...]
    geofence: Geofence
    transform: ArenaTransform
    flight: FlightSettings
    battery_warn_v: float = 3.5
    battery_land_v: float = 3.3
    telemetry_timeout_s: float = 1.0
    on_link_loss: Literal["hover", "emergency_stop_watchdog"] = "hover"
    log_period_ms: int = 50

    def battery_watch(self) -> BatteryWatch:
        """A fresh battery watch with this fleet's thresholds."""
        return BatteryWatch(warn_v=self.battery_warn_v, land_v=self.battery_land_v)


def _num(d: dict[str, Any], key: str, default: float, where: str) -> float:
    v = d.get(key, default)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
        raise SwarmError(f"{where}: {key} must be a finite number, got {v!r}")
    return float(v)


def load_fleet(path: str | Path) -> Fleet:
    """Read and validate a fleet file.

    Raises:
        SwarmError: unreadable file, wrong `fileversion`, or an invalid field (the message names it).
    """
    p = Path(path)
    try:
        raw = yaml.safe_load(p.read_text())
    except (OSError, yaml.YAMLError) as e:
        raise SwarmError(f"{p}: cannot read the fleet file: {e}") from e
    if not isinstance(raw, dict):
        raise SwarmError(f"{p}: expected a mapping at the top level")
    if raw.get("fileversion") != FILE_VERSION:
        raise SwarmError(f"{p}: fileversion must be {FILE_VERSION}, got {raw.get('fileversion')!r}")
    try:
        arena = raw.get("arena") or {}
        fence = Geofence(x_min=_num(arena, "x_min", -2, f"{p} arena"), x_max=_num(arena, "x_max", 2, f"{p} arena"),
                         y_min=_num(arena, "y_min", -2, f"{p} arena"), y_max=_num(arena, "y_max", 2, f"{p} arena"),
                         z_max=_num(arena, "z_max", 2, f"{p} arena"),
                         margin_m=_num(arena, "margin_m", 0.2, f"{p} arena"))
        tr = raw.get("transform") or {}
        origin = tr.get("origin_m", [0.0, 0.0])
        if not (isinstance(origin, list) and len(origin) == 2):
            raise SwarmError(f"{p} transform: origin_m must be [x, y]")
        transform = ArenaTransform(scale=_num(tr, "scale", 0.04, f"{p} transform"),
                                   origin_m=(float(origin[0]), float(origin[1])),
                                   yaw_offset_deg=_num(tr, "yaw_offset_deg", 0.0, f"{p} transform"))
        fl = raw.get("flight") or {}
        w = f"{p} flight"
        flight = FlightSettings(height_m=_num(fl, "height_m", 0.5, w), speed_m_s=_num(fl, "speed_m_s", 0.3, w),
                                yaw_rate_deg_s=_num(fl, "yaw_rate_deg_s", 35.0, w),
                                takeoff_s=_num(fl, "takeoff_s", 2.5, w), land_s=_num(fl, "land_s", 2.5, w),
                                min_goto_s=_num(fl, "min_goto_s", 0.5, w))
        if flight.height_m > fence.z_max or flight.speed_m_s <= 0 or flight.yaw_rate_deg_s <= 0:
            raise SwarmError(f"{w}: need 0 < height_m <= arena z_max and positive speed and yaw rate")
        link = raw.get("link") or {}
        policy = link.get("on_loss", "hover")
        if policy not in ("hover", "emergency_stop_watchdog"):
            raise SwarmError(f"{p} link: on_loss must be hover or emergency_stop_watchdog, got {policy!r}")
        bat = raw.get("battery") or {}
        drones = []
        for name, d in (raw.get("crazyflies") or {}).items():
            check_id(str(name), "drone name")
            if not isinstance(d, dict) or not isinstance(d.get("uri"), str):
                raise SwarmError(f"{p} crazyflies.{name}: needs a uri")
            pos = d.get("initial_position", [0.0, 0.0, 0.0])
            if not (isinstance(pos, list) and len(pos) == 3):
                raise SwarmError(f"{p} crazyflies.{name}: initial_position must be [x, y, z]")
            drones.append(DroneEntry(str(name), d["uri"], (float(pos[0]), float(pos[1]), float(pos[2])),
                                     _num(d, "initial_yaw_deg", 0.0, f"{p} crazyflies.{name}")))
        if not drones:
            raise SwarmError(f"{p}: no crazyflies listed")
        period = int(_num(raw, "log_period_ms", 50, str(p)))
        if not 10 <= period <= 2550:
            raise SwarmError(f"{p}: log_period_ms must be within 10..2550")
        return Fleet(drones=tuple(drones), geofence=fence, transform=transform, flight=flight,
                     battery_warn_v=_num(bat, "warn_v", 3.5, f"{p} battery"),
                     battery_land_v=_num(bat, "land_v", 3.3, f"{p} battery"),
                     telemetry_timeout_s=_num(link, "telemetry_timeout_s", 1.0, f"{p} link"),
                     on_link_loss=policy, log_period_ms=period)
    except ValueError as e:
        raise SwarmError(f"{p}: {e}") from e
