"""Motion capture for the fleet: which system the radio bridge reads, which rigid body is which drone, how the
mocap frame lies in the arena, and the rules that turn the mocap's frames into drone faults (typed values and pure
decisions; the fleet file reads them, `services.bridge_cf.mocap` runs them).

The arena frame is the one the drones fly in (right-handed, z up, metres); a mocap system has its own origin and
heading, so a body's pose is turned by `yaw_deg` about z and shifted by `offset_m` into the arena frame.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Literal

MocapSystem = Literal["vicon", "optitrack", "optitrack_closed_source", "qualisys", "nokov", "vrpn", "motionanalysis"]
"""The systems of the `motioncapture` client (libmotioncapture), named as Crazyswarm2's `motion_capture.yaml` does."""

Quat = tuple[float, float, float, float]
"""A unit quaternion (x, y, z, w)."""


@dataclass(frozen=True)
class MocapFrame:
    """Where the mocap frame lies in the arena: arena = rotate_z(yaw_deg) * mocap + offset_m."""

    yaw_deg: float = 0.0
    offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def to_arena(self, xyz_m: tuple[float, float, float], quat: Quat) -> tuple[tuple[float, float, float], Quat]:
        """A mocap-frame pose [m; quaternion x, y, z, w] in the arena frame."""
        h = math.radians(self.yaw_deg)
        c, s = math.cos(h), math.sin(h)
        x, y, z = xyz_m
        pos = (c * x - s * y + self.offset_m[0], s * x + c * y + self.offset_m[1], z + self.offset_m[2])
        rz, rw = math.sin(h / 2), math.cos(h / 2)  # the frame's turn, composed on the left
        qx, qy, qz, qw = quat
        return pos, (rw * qx - rz * qy, rw * qy + rz * qx, rw * qz + rz * qw, rw * qw - rz * qz)


@dataclass(frozen=True)
class MocapSettings:
    """How the bridge uses a motion-capture system.

    Attributes:
        system: The mocap system (the `motioncapture` client's type).
        hostname: Where its server is (`host` or `host:port`, as the client takes it).
        bodies: Drone name -> its rigid body's name in the mocap system (drones not listed fly without mocap).
        position_only: Drones whose body has no usable orientation (a single marker): position only is sent.
        rate_hz: External poses sent to each drone per second (the Kalman filter's input rate).
        lost_s: A body not seen this long: its drone lands where it is and stays down (`FleetCore.on_mocap_lost`) [s].
        max_speed_m_s: A pose further from the last one than this speed (over the time between them) allows is
            a jump the drone cannot have made: refused and counted [m/s].
        system_lost_s: No frame at all for this long: the mocap system is gone, every drone lands [s].
        frame: The mocap frame in the arena.
        pos_std_m, quat_std_rad: The firmware's trust in the external pose (`locSrv.extPosStdDev`,
            `locSrv.extQuatStdDev`), set after connecting with the Kalman estimator.
    """

    system: MocapSystem
    hostname: str
    bodies: Mapping[str, str] = field(default_factory=dict, hash=False)
    position_only: frozenset[str] = frozenset()
    rate_hz: float = 50.0
    lost_s: float = 0.5
    max_speed_m_s: float = 6.0
    system_lost_s: float = 1.0
    frame: MocapFrame = MocapFrame()
    pos_std_m: float = 0.01
    quat_std_rad: float = 0.05

    def firmware_params(self, name: str) -> dict[str, float]:
        """The parameters the bridge sets on drone `name` after connecting: the Kalman estimator, and how much it
        trusts the external poses (none for a drone without a body)."""
        if name not in self.bodies:
            return {}
        params = {"stabilizer.estimator": 2, "locSrv.extPosStdDev": self.pos_std_m}
        if name not in self.position_only:
            params["locSrv.extQuatStdDev"] = self.quat_std_rad
        return params


FIRST_POSE_S = 2.0
"""A body's first pose may take this long after the mocap client connected before its drone counts as lost [s]."""

BodyVerdict = Literal["ok", "jump"]


@dataclass
class BodyTrack:
    """One body's last accepted pose and its counts (pure: times come in)."""

    last_s: float | None = None
    last_xyz_m: tuple[float, float, float] | None = None
    accepted: int = 0
    jumps: int = 0

    def offer(self, xyz_m: tuple[float, float, float], t_s: float, max_speed_m_s: float) -> BodyVerdict:
        """A new pose at `t_s`: `ok` (kept as the last one) or `jump` (further than `max_speed_m_s` allows since
        the last accepted pose; refused and counted, the last one kept)."""
        if self.last_xyz_m is not None and self.last_s is not None:
            dt = max(t_s - self.last_s, 1e-3)
            if math.dist(xyz_m, self.last_xyz_m) > max_speed_m_s * dt + 0.05:  # 5 cm: the mocap's own jitter
                self.jumps += 1
                return "jump"
        self.last_s, self.last_xyz_m = t_s, xyz_m
        self.accepted += 1
        return "ok"

    def unseen_s(self, now_s: float) -> float:
        """Seconds since the last accepted pose (infinite before the first)."""
        return math.inf if self.last_s is None else now_s - self.last_s


@dataclass(frozen=True)
class FrameOut:
    """What one mocap frame decides: the external poses to send now (drone, arena position, arena quaternion or
    None for position only), the drones whose pose jumped (refused), and the drones lost or back since."""

    send: list[tuple[str, tuple[float, float, float], Quat | None]]
    jumped: list[str]
    lost: list[str]


class MocapWatch:
    """The pure decisions of the bridge's motion capture over every tracked drone (times come in, in seconds of
    any monotonic clock): which poses to send at `rate_hz`, which jumps to refuse, which bodies are lost (unseen
    for `lost_s`, once each), and whether the system is gone (no frame with any body for `system_lost_s`)."""

    def __init__(self, settings: MocapSettings, now_s: float) -> None:
        self.settings = settings
        self.tracks = {d: BodyTrack() for d in settings.bodies}
        self.lost: set[str] = set()
        self.sent = dict.fromkeys(settings.bodies, 0)
        self._next_send = dict.fromkeys(settings.bodies, 0.0)
        self._drone_of = {body: d for d, body in settings.bodies.items()}
        self._started_s = now_s
        self.last_frame_s: float | None = None
        self.down = False

    def frame(self, bodies: Mapping[str, tuple[tuple[float, float, float], Quat]], now_s: float) -> FrameOut:
        """One frame of the mocap (its rigid bodies by name, in the mocap frame) at `now_s`."""
        s = self.settings
        send: list[tuple[str, tuple[float, float, float], Quat | None]] = []
        jumped: list[str] = []
        if bodies:
            self.last_frame_s = now_s
        for body, (xyz, quat) in bodies.items():
            drone = self._drone_of.get(body)
            if drone is None or drone in self.lost or not all(map(math.isfinite, (*xyz, *quat))):
                continue
            pos, q = s.frame.to_arena(xyz, quat)
            if self.tracks[drone].offer(pos, now_s, s.max_speed_m_s) == "jump":
                jumped.append(drone)
                continue
            if now_s >= self._next_send[drone]:
                self._next_send[drone] = max(self._next_send[drone] + 1.0 / s.rate_hz, now_s)
                self.sent[drone] += 1
                send.append((drone, pos, None if drone in s.position_only else q))
        return FrameOut(send, jumped, self.check(now_s))

    def check(self, now_s: float) -> list[str]:
        """The drones lost now (their body unseen for `lost_s` since its last pose, or never seen `FIRST_POSE_S`
        after the start; each once); also marks the system `down` when no frame had any body for
        `system_lost_s` (never: for `FIRST_POSE_S`)."""
        s = self.settings
        out = []
        for drone, track in self.tracks.items():
            never = track.last_s is None
            unseen = now_s - (self._started_s if never else track.last_s)  # type: ignore[operator]
            if drone not in self.lost and unseen > (max(s.lost_s, FIRST_POSE_S) if never else s.lost_s):
                self.lost.add(drone)
                out.append(drone)
        if self.last_frame_s is None:
            self.down = now_s - self._started_s > max(s.system_lost_s, FIRST_POSE_S)
        else:
            self.down = now_s - self.last_frame_s > s.system_lost_s
        return out
