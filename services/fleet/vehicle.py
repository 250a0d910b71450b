"""Kinematics and flight state of one virtual Crazyflie: pure Python, clock-injected, no sockets.

What it models (the subset the radio bridge relies on), in the arena frame (right-handed, z up, metres, yaw in
degrees counter-clockwise, wrapped to [-180, 180)):

* arming (supervisor): high-level commands are refused (and counted) until the system is armed;
* take-off: climbs from the current z to the target height in exactly `duration_s`;
* go_to: moves in a straight line, position and yaw interpolated linearly (yaw the short way round), arriving
  after exactly `duration_s`; absolute or relative to the current pose; refused on the ground (take off first);
* land: descends to the target height in `duration_s`; at the end, at or below `landed_z_m`, it stops flying and
  disarms (like the firmware's supervisor, which must be re-armed after a landing);
* stop: **hover in place** (the running segment is cut at the current pose). The firmware's HL `stop` disables
  the high-level commander and, with no other setpoint, the motors stop and the drone drops; the virtual drone
  holds its pose instead, so a bridge that sends `stop` as a "halt" sees a halted drone. Documented choice.
* emergency stop (supervisor, legacy localization packet, or the e-stop watchdog expiring): motors off, disarmed,
  locked, z -> 0 at once; every later motion or arming command is refused (a real Crazyflie must be rebooted);
* low-level stop (a zero-thrust setpoint on port 3, e.g. the one cflib's `close_link` sends, or a generic STOP
  setpoint): the firmware lets it override the high-level commander, so a flying drone's motors stop; the virtual
  drone drops to z = 0 (still armed, not locked). Other low-level setpoints are ignored;
* battery: `vbat` drains linearly from `vbat_start_v` at `drain_v_per_s` (both settable at run time);
* freeze (a fault switch): the motion clock stops, so the drone holds still; commands are still recorded and
  start from where the drone is when it thaws;
* external poses (with `external_pose`, a drone positioned by motion capture): the pose it flies and logs is its
  estimate, and the body is where the estimate's error puts it (`true_pose`). Each external pose (`locSrv`
  extpos / extpose) pulls the error toward that pose's own noise with gain `EXTPOSE_GAIN`, as a Kalman update
  would; without one for `fresh_pose_s` the error grows in flight at `drift_m_s` (seconds of the vehicle's clock,
  times `speedup`) in a direction of its own, and a take-off is refused ("no position"). Without `external_pose` the
  estimate is the truth (Lighthouse, LPS), as before.

`speedup` divides every commanded duration (and multiplies the battery drain): a mission runs `speedup` times
faster in wall time, while link timing (log periods, watchdog timeout) stays in wall-clock seconds.

Every received command is recorded as a `VehicleEvent` with the `clock()` time, accepted or not.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class VehicleSettings:
    """Initial pose, battery model and safety timing of one virtual vehicle."""

    x_m: float = 0.0
    y_m: float = 0.0
    z_m: float = 0.0
    yaw_deg: float = 0.0
    vbat_start_v: float = 4.1
    drain_v_per_s: float = 0.0
    watchdog_timeout_s: float = 1.0
    landed_z_m: float = 0.05
    low_power_v: float = 3.2
    speedup: float = 1.0
    max_events: int = 20000
    external_pose: bool = False
    drift_m_s: float = 0.05
    fresh_pose_s: float = 0.5


EXTPOSE_GAIN = 0.3
"""How far one external pose pulls the estimate toward it (a Kalman gain at a mocap's 50-100 Hz and its noise)."""


@dataclass(frozen=True)
class Pose:
    """A position [m] and heading [deg] in the arena frame."""

    x_m: float
    y_m: float
    z_m: float
    yaw_deg: float


@dataclass(frozen=True)
class VehicleEvent:
    """One thing the vehicle received (or did by itself: `landed`, a watchdog `estop`), at `clock()` time."""

    kind: str
    t_s: float
    data: dict[str, Any] = field(default_factory=dict, hash=False)


@dataclass(frozen=True)
class VehicleState:
    """A snapshot of everything the log and supervisor report."""

    t_s: float
    pose: Pose
    vx_m_s: float
    vy_m_s: float
    vz_m_s: float
    vbat_v: float
    armed: bool
    flying: bool
    locked: bool
    hl_active: bool
    hl_finished: bool
    hl_disabled: bool
    low_power: bool

    @property
    def can_be_armed(self) -> bool:
        """Arming would be accepted now."""
        return not self.armed and not self.locked

    @property
    def can_fly(self) -> bool:
        """Armed and not locked."""
        return self.armed and not self.locked

    @property
    def battery_level_pct(self) -> int:
        """A linear 3.0 V -> 0 %, 4.2 V -> 100 % estimate."""
        return int(max(0.0, min(100.0, (self.vbat_v - 3.0) / 1.2 * 100.0)))


def wrap_deg(angle_deg: float) -> float:
    """An angle wrapped to [-180, 180)."""
    return (angle_deg + 180.0) % 360.0 - 180.0


@dataclass(frozen=True)
class _Segment:
    """A straight-line move in motion time; yaw is unwrapped (start + shortest delta)."""

    kind: str
    start: Pose
    end: Pose
    t0_s: float
    duration_s: float

    def alpha(self, t_s: float) -> float:
        if self.duration_s <= 0.0:
            return 1.0
        return max(0.0, min(1.0, (t_s - self.t0_s) / self.duration_s))

    def done(self, t_s: float) -> bool:
        return self.alpha(t_s) >= 1.0

    def at(self, t_s: float) -> tuple[Pose, tuple[float, float, float]]:
        a = self.alpha(t_s)
        s, e = self.start, self.end
        pose = Pose(s.x_m + (e.x_m - s.x_m) * a, s.y_m + (e.y_m - s.y_m) * a, s.z_m + (e.z_m - s.z_m) * a,
                    wrap_deg(s.yaw_deg + (e.yaw_deg - s.yaw_deg) * a))
        if 0.0 < a < 1.0:
            d = self.duration_s
            vel = ((e.x_m - s.x_m) / d, (e.y_m - s.y_m) / d, (e.z_m - s.z_m) / d)
        else:
            vel = (0.0, 0.0, 0.0)
        return pose, vel


def _hold(pose: Pose, t_s: float, kind: str = "hold") -> _Segment:
    return _Segment(kind, pose, pose, t_s, 0.0)


def _move(kind: str, start: Pose, end: Pose, t_s: float, duration_s: float) -> _Segment:
    yaw_end = start.yaw_deg + wrap_deg(end.yaw_deg - start.yaw_deg)
    return _Segment(kind, start, Pose(end.x_m, end.y_m, end.z_m, yaw_end), t_s, max(0.0, duration_s))


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


class Vehicle:
    """The flight state of one virtual Crazyflie (thread-safe; every method reads `clock()` itself).

    Args:
        settings: Initial pose, battery and safety timing.
        clock: Seconds, monotonic (injected for tests).
    """

    def __init__(self, settings: VehicleSettings = VehicleSettings(),
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.settings = settings
        self._clock = clock
        self._lock = threading.RLock()
        now = clock()
        self._paused_total_s = 0.0
        self._pause_start_s: float | None = None
        start = Pose(settings.x_m, settings.y_m, settings.z_m, wrap_deg(settings.yaw_deg))
        self._segment = _hold(start, self._motion_time(now))
        self._armed = False
        self._flying = False
        self._locked = False
        self._hl_active = False
        self._hl_disabled = False
        self._hl_commanded = False
        self._group_mask = 0
        self._watchdog_last_s: float | None = None
        self._vbat_ref_v = settings.vbat_start_v
        self._vbat_ref_t_s = now
        self._drain_v_per_s = settings.drain_v_per_s
        self._events: deque[VehicleEvent] = deque(maxlen=settings.max_events)
        self._rejected = 0
        self._err = (0.0, 0.0, 0.0)  # estimate - true [m]
        self._err_t_s = now
        heading = math.radians(37.0 + 101.0 * (settings.x_m + 3.0 * settings.y_m))  # a drift of its own
        self._drift_dir = (math.cos(heading), math.sin(heading), 0.0)
        self._ext_last_s: float | None = None
        self._ext_count = 0

    # ------------------------------------------------------------------ time
    def _motion_time(self, now_s: float) -> float:
        paused = self._paused_total_s + (now_s - self._pause_start_s if self._pause_start_s is not None else 0.0)
        return now_s - paused

    def _duration(self, duration_s: float) -> float:
        return max(0.0, duration_s) / max(1e-9, self.settings.speedup)

    def _record(self, kind: str, now_s: float, **data: Any) -> None:
        self._events.append(VehicleEvent(kind, now_s, data))

    def _refuse(self, kind: str, now_s: float, reason: str, **data: Any) -> bool:
        self._rejected += 1
        self._record(kind, now_s, accepted=False, reason=reason, **data)
        return False

    def _in_group(self, group_mask: int) -> bool:
        return group_mask == 0 or (group_mask & self._group_mask) != 0

    def _current(self, now_s: float) -> Pose:
        return self._segment.at(self._motion_time(now_s))[0]

    def _update(self, now_s: float) -> None:
        if (self._watchdog_last_s is not None and not self._locked
                and now_s - self._watchdog_last_s > self.settings.watchdog_timeout_s):
            self._estop(now_s, "watchdog_timeout")
            self._record("estop", now_s, source="watchdog_timeout")
        seg = self._segment
        if seg.kind == "land" and seg.done(self._motion_time(now_s)):
            self._segment = _hold(seg.at(self._motion_time(now_s))[0], self._motion_time(now_s))
            if seg.end.z_m <= self.settings.landed_z_m:
                self._flying = False
                self._armed = False
                self._hl_active = False
                self._record("landed", now_s)

    def _estop(self, now_s: float, source: str) -> None:
        p = self._current(now_s)
        self._segment = _hold(Pose(p.x_m, p.y_m, 0.0, p.yaw_deg), self._motion_time(now_s), "estop")
        self._armed = self._flying = self._hl_active = False
        self._hl_disabled = True
        self._locked = True

    # ------------------------------------------------------------------ supervisor
    def arm(self, on: bool) -> bool:
        """Arm (`on`) or disarm; disarming in flight cuts the motors (the drone drops to z = 0)."""
        with self._lock:
            now = self._clock()
            self._update(now)
            if self._locked:
                return self._refuse("arm", now, "locked", on=on)
            if not on and self._flying:
                p = self._current(now)
                self._segment = _hold(Pose(p.x_m, p.y_m, 0.0, p.yaw_deg), self._motion_time(now))
                self._flying = self._hl_active = False
            self._armed = on
            self._record("arm", now, accepted=True, on=on)
            return True

    def recover(self) -> bool:
        """Crash recovery: nothing to recover from unless locked, and a lock needs a reboot, so always False."""
        with self._lock:
            now = self._clock()
            self._record("recover", now, accepted=False, reason="locked" if self._locked else "not crashed")
            return False

    def emergency_stop(self, source: str = "supervisor") -> None:
        """Motors off, locked, z -> 0 immediately; later motion commands are refused."""
        with self._lock:
            now = self._clock()
            self._update(now)
            if not self._locked:
                self._estop(now, source)
            self._record("estop", now, source=source)

    def cut_motors(self, source: str) -> None:
        """A zero-thrust low-level setpoint or a STOP setpoint (cflib's `close_link` sends one): a flying drone
        drops to z = 0 where it is; it stays armed and unlocked, so it can take off again."""
        with self._lock:
            now = self._clock()
            self._update(now)
            was_flying = self._flying
            if was_flying:
                p = self._current(now)
                self._segment = _hold(Pose(p.x_m, p.y_m, 0.0, p.yaw_deg), self._motion_time(now))
                self._flying = self._hl_active = False
            self._record("motors_off", now, source=source, was_flying=was_flying)

    def watchdog(self) -> None:
        """An e-stop watchdog refresh; from the first one on, a gap above `watchdog_timeout_s` e-stops."""
        with self._lock:
            now = self._clock()
            self._update(now)
            self._watchdog_last_s = now
            self._record("watchdog", now)

    # ------------------------------------------------------------------ high-level commander
    def set_group_mask(self, group_mask: int) -> None:
        """The groups this vehicle belongs to (HL commands with a non-zero mask apply only to those)."""
        with self._lock:
            self._group_mask = group_mask & 0xFF
            self._record("group_mask", self._clock(), group_mask=self._group_mask)

    def takeoff(self, height_m: float, duration_s: float, yaw_deg: float | None = None,
                group_mask: int = 0) -> bool:
        """Climb vertically to absolute `height_m` in `duration_s` (yaw None: keep the current heading)."""
        with self._lock:
            now = self._clock()
            self._update(now)
            data = {"height_m": height_m, "duration_s": duration_s, "yaw_deg": yaw_deg}
            reason = self._motion_refusal(group_mask) or ("flying" if self._flying else None)
            if reason is None and self.settings.external_pose and not self._pose_fresh(now):
                reason = "no position"
            if reason is None and not _finite(height_m, duration_s, 0.0 if yaw_deg is None else yaw_deg):
                reason = "not finite"
            if reason:
                return self._refuse("takeoff", now, reason, **data)
            p = self._current(now)
            end = Pose(p.x_m, p.y_m, height_m, p.yaw_deg if yaw_deg is None else yaw_deg)
            self._segment = _move("takeoff", p, end, self._motion_time(now), self._duration(duration_s))
            self._flying = self._hl_active = True
            self._hl_disabled = False
            self._hl_commanded = True
            self._record("takeoff", now, accepted=True, **data)
            return True

    def land(self, height_m: float, duration_s: float, yaw_deg: float | None = None, group_mask: int = 0) -> bool:
        """Descend vertically to absolute `height_m` in `duration_s`; at the ground it stops flying and disarms."""
        with self._lock:
            now = self._clock()
            self._update(now)
            data = {"height_m": height_m, "duration_s": duration_s, "yaw_deg": yaw_deg}
            reason = self._motion_refusal(group_mask) or (None if self._flying else "not flying")
            if reason is None and not _finite(height_m, duration_s, 0.0 if yaw_deg is None else yaw_deg):
                reason = "not finite"
            if reason:
                return self._refuse("land", now, reason, **data)
            p = self._current(now)
            end = Pose(p.x_m, p.y_m, height_m, p.yaw_deg if yaw_deg is None else yaw_deg)
            self._segment = _move("land", p, end, self._motion_time(now), self._duration(duration_s))
            self._hl_active = True
            self._hl_disabled = False
            self._hl_commanded = True
            self._record("land", now, accepted=True, **data)
            return True

    def go_to(self, x_m: float, y_m: float, z_m: float, yaw_deg: float, duration_s: float,
              relative: bool = False, group_mask: int = 0) -> bool:
        """Fly a straight line to (x, y, z, yaw) [absolute, or relative to the current pose] in `duration_s`."""
        with self._lock:
            now = self._clock()
            self._update(now)
            data = {"x_m": x_m, "y_m": y_m, "z_m": z_m, "yaw_deg": yaw_deg, "duration_s": duration_s,
                    "relative": relative}
            reason = self._motion_refusal(group_mask) or (None if self._flying else "not flying")
            if reason is None and not _finite(x_m, y_m, z_m, yaw_deg, duration_s):
                reason = "not finite"
            if reason:
                return self._refuse("go_to", now, reason, **data)
            p = self._current(now)
            if relative:
                end = Pose(p.x_m + x_m, p.y_m + y_m, p.z_m + z_m, p.yaw_deg + yaw_deg)
            else:
                end = Pose(x_m, y_m, z_m, yaw_deg)
            self._segment = _move("go_to", p, end, self._motion_time(now), self._duration(duration_s))
            self._hl_active = True
            self._hl_disabled = False
            self._hl_commanded = True
            self._record("go_to", now, accepted=True, **data)
            return True

    def stop(self, group_mask: int = 0) -> bool:
        """Cut the running segment and hover where the drone is (see the module docstring)."""
        with self._lock:
            now = self._clock()
            self._update(now)
            if not self._in_group(group_mask):
                return self._refuse("stop", now, "group", group_mask=group_mask)
            self._segment = _hold(self._current(now), self._motion_time(now))
            self._hl_active = False
            self._hl_disabled = True
            self._record("stop", now, accepted=True)
            return True

    def _motion_refusal(self, group_mask: int) -> str | None:
        if self._locked:
            return "locked"
        if not self._armed:
            return "not armed"
        if not self._in_group(group_mask):
            return "group"
        return None

    # ------------------------------------------------------------------ estimator, battery, faults
    def _pose_fresh(self, now_s: float) -> bool:
        return self._ext_last_s is not None and now_s - self._ext_last_s <= self.settings.fresh_pose_s

    def _advance_error(self, now_s: float) -> None:
        """Grow the estimate's error by the drift since the last call, in flight where no fresh external pose holds
        it (on the ground the body cannot follow a drifting estimate, and its error is what it was)."""
        dt = now_s - self._err_t_s
        self._err_t_s = now_s
        if self.settings.external_pose and self._flying and dt > 0 and not self._pose_fresh(now_s):
            step = self.settings.drift_m_s * self.settings.speedup * dt
            self._err = tuple(e + step * d for e, d in zip(self._err, self._drift_dir, strict=True))  # type: ignore[assignment]

    def external_pose(self, x_m: float, y_m: float, z_m: float,
                      quat_xyzw: tuple[float, float, float, float] | None = None) -> bool:
        """An external pose (motion capture) of the body [arena frame]: the estimate is pulled toward it. False
        (refused and counted) for a value that is not finite, or without `external_pose`."""
        with self._lock:
            now = self._clock()
            values = (x_m, y_m, z_m, *(quat_xyzw or ()))
            if not self.settings.external_pose or not _finite(*values):
                return self._refuse("extpose", now, "not finite" if self.settings.external_pose else "not used")
            self._advance_error(now)
            est = self._current(now)
            true = (est.x_m - self._err[0], est.y_m - self._err[1], est.z_m - self._err[2])
            noise = (x_m - true[0], y_m - true[1], z_m - true[2])
            self._err = tuple((1 - EXTPOSE_GAIN) * e + EXTPOSE_GAIN * n  # type: ignore[assignment]
                              for e, n in zip(self._err, noise, strict=True))
            self._ext_last_s = now
            self._ext_count += 1
            return True

    @property
    def external_poses(self) -> int:
        """External poses taken so far."""
        return self._ext_count

    def true_pose(self) -> Pose:
        """Where the body is (its estimate less the estimate's error; the estimate itself without
        `external_pose`). This is what a motion-capture system sees."""
        with self._lock:
            now = self._clock()
            self._update(now)
            self._advance_error(now)
            p = self._current(now)
            return Pose(p.x_m - self._err[0], p.y_m - self._err[1], max(0.0, p.z_m - self._err[2]), p.yaw_deg)

    def estimate_error_m(self) -> float:
        """The estimate's distance from the body now [m]."""
        with self._lock:
            self._advance_error(self._clock())
            return math.hypot(*self._err)

    def reset_estimation(self) -> None:
        """`kalman.resetEstimation`: recorded only. The virtual drone stands for one with absolute positioning
        (mocap, Lighthouse, LPS), whose estimate re-converges to the true pose at once, so the pose is unchanged."""
        with self._lock:
            now = self._clock()
            self._update(now)
            self._record("reset_estimation", now, flying=self._flying)

    def set_drain(self, drain_v_per_s: float) -> None:
        """Change the battery drain rate from now on."""
        with self._lock:
            now = self._clock()
            self._vbat_ref_v, self._vbat_ref_t_s = self._vbat(now), now
            self._drain_v_per_s = drain_v_per_s

    def set_vbat(self, vbat_v: float) -> None:
        """Set the battery voltage now (it keeps draining from there)."""
        with self._lock:
            self._vbat_ref_v, self._vbat_ref_t_s = vbat_v, self._clock()

    def _vbat(self, now_s: float) -> float:
        drained = self._drain_v_per_s * self.settings.speedup * (now_s - self._vbat_ref_t_s)
        return max(0.0, self._vbat_ref_v - drained)

    def set_frozen(self, on: bool) -> None:
        """Freeze (stop the motion clock) or thaw the vehicle."""
        with self._lock:
            now = self._clock()
            if on and self._pause_start_s is None:
                self._pause_start_s = now
            elif not on and self._pause_start_s is not None:
                self._paused_total_s += now - self._pause_start_s
                self._pause_start_s = None

    @property
    def frozen(self) -> bool:
        """Whether the motion clock is stopped."""
        return self._pause_start_s is not None

    # ------------------------------------------------------------------ reading
    def update(self) -> None:
        """Advance time-driven state (landing completion, watchdog expiry); the server's ticker calls this."""
        with self._lock:
            self._update(self._clock())

    def pose(self) -> Pose:
        """The current pose."""
        return self.state().pose

    def state(self) -> VehicleState:
        """A consistent snapshot of pose, velocity, battery and flags."""
        with self._lock:
            now = self._clock()
            self._update(now)
            t = self._motion_time(now)
            pose, vel = self._segment.at(t)
            if self.frozen:
                vel = (0.0, 0.0, 0.0)
            vbat = self._vbat(now)
            return VehicleState(t_s=now, pose=pose, vx_m_s=vel[0], vy_m_s=vel[1], vz_m_s=vel[2], vbat_v=vbat,
                                armed=self._armed, flying=self._flying, locked=self._locked,
                                hl_active=self._hl_active, hl_finished=self._hl_commanded and self._segment.done(t),
                                hl_disabled=self._hl_disabled, low_power=vbat < self.settings.low_power_v)

    def events(self) -> list[VehicleEvent]:
        """A copy of the events recorded up to now, oldest first. The motion is brought up to date first, as by
        `state()`: a landing that ended since the last command or telemetry read is recorded (`landed`) even when
        nothing has asked since (a bridge that closed its link as the landing ended)."""
        with self._lock:
            self._update(self._clock())
            return list(self._events)

    @property
    def rejected_commands(self) -> int:
        """Motion/arming commands refused (not armed, locked, not flying, wrong group, non-finite)."""
        return self._rejected
