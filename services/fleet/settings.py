"""A fleet as the fleet core flies it: its drones, the arena's geofence, the map <-> arena transform, the flight
envelope, battery thresholds and the link-loss policy (typed values; the radio bridge reads them from a fleet file,
`services.bridge_cf.fleet`, the simulated bridge makes them from its settings)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Literal

from services.fleet.fsm import FlightSettings
from services.fleet.mocap import MocapSettings
from services.fleet.safety import BatteryWatch, Geofence
from services.fleet.transform import ArenaTransform

ParamValue = int | float
"""A firmware parameter's value (the firmware's TOC gives its C type; a bool is written as 0 or 1)."""


@dataclass(frozen=True)
class DroneEntry:
    """One Crazyflie of the fleet.

    Attributes:
        battery_warn_v, battery_land_v: This drone's in-flight battery thresholds [V]; None: the fleet's (`Fleet`).
        preflight_warn_v, preflight_min_v: The pre-flight check of the idle voltage before take-off [V]: below
            `preflight_warn_v` a warning, below `preflight_min_v` the drone does not take off (Crazyswarm2's
            `voltage_warning` / `voltage_critical`); None: no check.
        firmware_params: Firmware parameters the bridge sets after connecting, `{"group.name": value}` (those
            the firmware's parameter TOC lacks are skipped and logged). Not to be mutated.
    """

    name: str
    uri: str
    initial_xyz_m: tuple[float, float, float]
    initial_yaw_deg: float = 0.0
    battery_warn_v: float | None = None
    battery_land_v: float | None = None
    firmware_params: Mapping[str, ParamValue] = field(default_factory=dict, hash=False)
    preflight_warn_v: float | None = None
    preflight_min_v: float | None = None


@dataclass(frozen=True)
class Fleet:
    """Everything the radio bridge needs to fly the fleet.

    Attributes:
        battery_warn_v, battery_land_v: The fleet's battery thresholds [V]: every drone's whose entry has none of
            its own (`battery_thresholds`).
        on_link_loss: `hover`: a running high-level go_to completes and the drone hovers (firmware default);
            `emergency_stop_watchdog`: the bridge keeps refreshing the supervisor's e-stop watchdog, so a
            drone whose link drops stops its motors (fail-stop; it falls, so only over a net or low).
        mocap: The motion-capture system the bridge reads and sends each drone's pose from; None: the drones
            estimate their poses themselves (Lighthouse, Loco, flow deck).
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
    mocap: MocapSettings | None = None

    def battery_thresholds(self, name: str | None = None) -> tuple[float, float]:
        """(warn_v, land_v) [V] of drone `name`: its own where its entry has them, else the fleet's (and the
        fleet's for None or a name not in the fleet)."""
        entry = next((d for d in self.drones if d.name == name), None)
        if entry is None:
            return self.battery_warn_v, self.battery_land_v
        warn = self.battery_warn_v if entry.battery_warn_v is None else entry.battery_warn_v
        land = self.battery_land_v if entry.battery_land_v is None else entry.battery_land_v
        return warn, land

    def battery_watch(self, name: str | None = None) -> BatteryWatch:
        """A fresh battery watch with drone `name`'s thresholds (`battery_thresholds`)."""
        warn, land = self.battery_thresholds(name)
        return BatteryWatch(warn_v=warn, land_v=land)
