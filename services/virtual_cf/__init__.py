"""virtual-cf: in-repo virtual Crazyflies speaking CRTP over UDP, exactly as cflib's `udp://` driver expects, so the
unmodified cflib `Crazyflie` / `SyncCrazyflie` (and the radio bridge on top) can connect, log, set parameters,
arm, fly the high-level commander and e-stop without hardware; with fault switches (drop, freeze, delay, close)
and measurement hooks (events, counters).

Modules: `vehicle` (pure kinematics and flight state), `protocol` (CRTP formats and firmware services),
`udp_vehicle` (one vehicle on a UDP socket: threads, fault switches, measurement hooks), `fleet` (several vehicles
in one process, their settings from a fleet file), `control` (the JSON fault/query protocol and its UDP port),
`server` (the CLI only: `python -m services.virtual_cf.server --crazyflies FILE`).
The names below are imported lazily so that `python -m services.virtual_cf.server` runs without a warning.
"""

from __future__ import annotations

from typing import Any

_EXPORTS = {
    "VirtualCfSettings": "services.virtual_cf.udp_vehicle",
    "VirtualCrazyflie": "services.virtual_cf.udp_vehicle",
    "VirtualFleet": "services.virtual_cf.fleet",
    "Faults": "services.virtual_cf.udp_vehicle",
    "CrtpFirmware": "services.virtual_cf.protocol",
    "Counters": "services.virtual_cf.protocol",
    "Vehicle": "services.fleet.vehicle",
    "VehicleSettings": "services.fleet.vehicle",
    "VehicleEvent": "services.fleet.vehicle",
    "VehicleState": "services.fleet.vehicle",
    "Pose": "services.fleet.vehicle",
}

__all__ = ["Counters", "CrtpFirmware", "Faults", "Pose", "Vehicle", "VehicleEvent", "VehicleSettings", "VehicleState",
           "VirtualCfSettings", "VirtualCrazyflie", "VirtualFleet"]


def __getattr__(name: str) -> Any:
    """Lazy access to the public classes of the sub-modules."""
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    import importlib

    return getattr(importlib.import_module(_EXPORTS[name]), name)
