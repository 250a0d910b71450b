"""A fleet as the fleet core flies it: its drones, the arena's geofence, the map <-> arena transform, the flight
envelope, battery thresholds and the link-loss policy (typed values; the radio bridge reads them from a fleet file,
`services.bridge_cf.fleet`, the simulated bridge makes them from its settings)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from services.fleet.fsm import FlightSettings
from services.fleet.safety import BatteryWatch, Geofence
from services.fleet.transform import ArenaTransform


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
