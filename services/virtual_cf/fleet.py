"""Several virtual Crazyflies in one process (`VirtualFleet`), and their settings read from a fleet file
(`fleet_settings`: every crazyflie whose uri starts with `udp://`)."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Self
from urllib.parse import urlparse

from services.fleet.vehicle import VehicleSettings
from services.virtual_cf.udp_vehicle import VirtualCfSettings, VirtualCrazyflie


class VirtualFleet:
    """Several virtual Crazyflies in one process.

    Raises:
        ValueError: duplicate names.
        OSError: a port is taken (the sockets already bound are closed).
    """

    def __init__(self, settings_list: Iterable[VirtualCfSettings],
                 clock: Callable[[], float] = time.monotonic) -> None:
        settings = list(settings_list)
        names = [s.name for s in settings]
        if len(set(names)) != len(names):
            raise ValueError(f"duplicate vehicle names in {names}")
        self.vehicles: list[VirtualCrazyflie] = []
        try:
            for s in settings:
                self.vehicles.append(VirtualCrazyflie(s, clock))
        except OSError:
            for v in self.vehicles:
                v.stop()
            raise

    def start(self) -> Self:
        """Start every vehicle."""
        for v in self.vehicles:
            v.start()
        return self

    def stop(self) -> None:
        """Stop every vehicle."""
        for v in self.vehicles:
            v.stop()

    def by_name(self, name: str) -> VirtualCrazyflie:
        """The vehicle called `name` (KeyError if none)."""
        for v in self.vehicles:
            if v.name == name:
                return v
        raise KeyError(name)

    def __iter__(self) -> Iterator[VirtualCrazyflie]:
        return iter(self.vehicles)

    def __len__(self) -> int:
        return len(self.vehicles)

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


# ---------------------------------------------------------------------------------------------- fleet file
def fleet_settings(path: str | Path, speedup: float = 1.0, drain_v_per_s: float = 0.0) -> list[VirtualCfSettings]:
    """Settings for every `udp://HOST:PORT` crazyflie of a fleet file (radio ones are skipped); a drone the file's
    motion capture tracks estimates its pose from the external poses it is sent (`VehicleSettings.external_pose`).

    Raises:
        SwarmError: an unreadable fleet file, or a udp uri without a port.
    """
    from services.bridge_cf.fleet import load_fleet
    from shared.errors import SwarmError

    out = []
    fleet = load_fleet(path)
    tracked = set(fleet.mocap.bodies) if fleet.mocap is not None else set()
    for d in fleet.drones:
        if not d.uri.startswith("udp://"):
            continue
        u = urlparse(d.uri)
        if u.port is None:
            raise SwarmError(f"{path} crazyflies.{d.name}: {d.uri} needs a port")
        x, y, z = d.initial_xyz_m
        out.append(VirtualCfSettings(name=d.name, host=u.hostname or "127.0.0.1", port=u.port,
                                     vehicle=VehicleSettings(x_m=x, y_m=y, z_m=z, yaw_deg=d.initial_yaw_deg,
                                                             speedup=speedup, drain_v_per_s=drain_v_per_s,
                                                             external_pose=d.name in tracked)))
    return out
