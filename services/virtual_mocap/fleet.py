"""A virtual fleet as a motion-capture system sees it: the pose source of a `VirtualMocap` over `VirtualFleet`'s
drones (their bodies, not their estimates), and a server of it at a fleet file's mocap address."""

from __future__ import annotations

import math
import random

from services.virtual_cf.fleet import VirtualFleet
from services.virtual_mocap.server import Pose, VirtualMocap
from shared.errors import SwarmError


class MocapOfFleet:
    """The virtual fleet as a motion-capture system sees it: each drone's true pose (`Vehicle.true_pose`) with
    gaussian noise of `noise_m` per axis, its heading as a quaternion; drones in `cut` are not seen."""

    def __init__(self, fleet: VirtualFleet, noise_m: float = 0.001, seed: int = 0) -> None:
        self.fleet, self.noise_m, self.rng = fleet, noise_m, random.Random(seed)
        self.cut: set[str] = set()

    def poses(self) -> dict[str, Pose]:
        """Every drone not cut: its body's pose with the noise, in the arena frame."""
        out = {}
        for v in self.fleet.vehicles:
            if v.name in self.cut:
                continue
            p = v.vehicle.true_pose()
            g = self.rng.gauss
            h = math.radians(p.yaw_deg) / 2
            out[v.name] = ((p.x_m + g(0, self.noise_m), p.y_m + g(0, self.noise_m), p.z_m + g(0, self.noise_m)),
                           (0.0, 0.0, math.sin(h), math.cos(h)))
        return out


def serve_fleet_mocap(fleet: VirtualFleet, hostname: str, rate_hz: float = 100.0
                      ) -> tuple[VirtualMocap, MocapOfFleet]:
    """A started VRPN mocap of the fleet's bodies on `hostname` (`host:port`, as a fleet file's `mocap.hostname`),
    and what it sees (its `cut` hides drones).

    Raises:
        SwarmError: not `host:port`, or the port is taken.
    """
    host, _, port = hostname.rpartition(":")
    if not host or not port.isdigit():
        raise SwarmError(f"mocap hostname {hostname!r}: the virtual mocap needs host:port")
    source = MocapOfFleet(fleet)
    try:
        server = VirtualMocap(tuple(v.name for v in fleet.vehicles), source.poses, host=host, port=int(port),
                              rate_hz=rate_hz)
    except OSError as e:
        raise SwarmError(f"cannot serve the virtual mocap on {hostname}: {e.strerror or e}") from e
    return server.start(), source
