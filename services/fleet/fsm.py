"""The flight state machine of one Crazyflie, pure: events and time in, high-level commands out.

    disconnected -> connected -> armed -> takeoff -> flying <-> (go_to in progress) -> landing -> landed
    landed -> takeoff (an explicit take-off again: `take_off_again`);  resumed by a restarted bridge: flying or landed
    any -> estop (terminal: motors off);  any flying state -> lost (link gone: no command can be sent)

Rules: nothing flies before arming and take-off has finished (a goal that arrives earlier waits); go_tos never
overlap (a newer goal waits for the running one, and only the newest waiting goal is kept); each go_to lasts
long enough for both the speed and the yaw-rate limit; landing and e-stop cancel waiting goals.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import StrEnum


class State(StrEnum):
    """Where one drone's flight stands (the diagram above)."""

    DISCONNECTED = "disconnected"
    CONNECTED = "connected"
    ARMED = "armed"
    TAKEOFF = "takeoff"
    FLYING = "flying"
    LANDING = "landing"
    LANDED = "landed"
    ESTOP = "estop"
    """Motors off; terminal."""
    LOST = "lost"
    """The link is gone; no command can be sent."""


class CommandKind(StrEnum):
    """A high-level command of the Crazyflie (supervisor and high-level commander)."""

    ARM = "arm"
    TAKEOFF = "takeoff"
    GO_TO = "go_to"
    LAND = "land"
    STOP = "stop"
    EMERGENCY_STOP = "emergency_stop"
    WATCHDOG = "watchdog"
    """Renews the firmware's e-stop watchdog (link-loss policy `emergency_stop_watchdog`)."""


@dataclass(frozen=True)
class FlightSettings:
    """Flight envelope of the arena (arena frame).

    Attributes:
        height_m: Flight height [m].
        speed_m_s: Largest horizontal speed [m/s].
        yaw_rate_deg_s: Largest yaw rate [deg/s].
        takeoff_s, land_s: Durations of take-off and landing [s].
        min_goto_s: Shortest go_to [s].

    These defaults are the fleet file's `flight` defaults (`services.bridge_cf.fleet.FlightSpec` takes them from
    here).
    """

    height_m: float = 0.5
    speed_m_s: float = 0.3
    yaw_rate_deg_s: float = 35.0
    takeoff_s: float = 2.5
    land_s: float = 2.5
    min_goto_s: float = 0.5


@dataclass(frozen=True)
class Command:
    """One high-level command for the Crazyflie (arena frame, yaw in radians)."""

    kind: CommandKind
    x_m: float = 0.0
    y_m: float = 0.0
    z_m: float = 0.0
    yaw_rad: float = 0.0
    duration_s: float = 0.0


@dataclass
class FlightFsm:
    """State of one drone's flight."""

    settings: FlightSettings = field(default_factory=FlightSettings)
    state: State = State.DISCONNECTED
    pose: tuple[float, float, float, float] | None = None
    """Last estimated pose (x, y, z, yaw_rad)."""
    pending: tuple[float, float, float, float, int] | None = None
    """The newest goal not sent yet (x, y, z, yaw_rad, goal id)."""
    current_goal: int = -1
    busy_until: float = 0.0
    """End of the running take-off, go_to or landing [s]."""
    goal_pose: tuple[float, float, float] | None = None
    """(x, y, yaw_rad) of the last go_to sent."""

    def on_connected(self) -> list[Command]:
        """The link is up and the TOCs are in: arm."""
        if self.state != State.DISCONNECTED:
            return []
        self.state = State.ARMED
        return [Command(CommandKind.ARM)]

    def take_off(self, now: float) -> list[Command]:
        """Start the take-off (only from `armed`)."""
        if self.state != State.ARMED:
            return []
        s = self.settings
        self.state, self.busy_until = State.TAKEOFF, now + s.takeoff_s
        return [Command(CommandKind.TAKEOFF, z_m=s.height_m, duration_s=s.takeoff_s)]

    def take_off_again(self, now: float) -> list[Command]:
        """Take a landed drone off again where it is (arm again: the supervisor disarms after a landing); nothing
        from any other state."""
        if self.state != State.LANDED:
            return []
        s = self.settings
        self.pending = None
        self.drop_goal()
        self.state, self.busy_until = State.TAKEOFF, now + s.takeoff_s
        return [Command(CommandKind.ARM), Command(CommandKind.TAKEOFF, z_m=s.height_m, duration_s=s.takeoff_s)]

    def resume(self, airborne: bool) -> None:
        """A restarted bridge takes over a drone where it is: hovering (`flying`, no goal) or `landed`; no command
        (a flying drone is armed and holds by itself)."""
        self.pending = None
        self.drop_goal()
        self.busy_until = 0.0
        self.state = State.FLYING if airborne else State.LANDED

    def on_goal(self, x: float, y: float, z: float, yaw_rad: float, goal_id: int) -> bool:
        """Queue an approved goal; False when the drone cannot take goals now (landing, landed, e-stop, lost)."""
        if self.state not in (State.ARMED, State.TAKEOFF, State.FLYING):
            return False
        self.pending = (x, y, z, yaw_rad, goal_id)
        return True

    def on_pose(self, x: float, y: float, z: float, yaw_rad: float) -> None:
        """A new state estimate."""
        self.pose = (x, y, z, yaw_rad)

    def tick(self, now: float) -> list[Command]:
        """Commands due at time `now` [s]: finish take-off / landing, send the waiting goal."""
        if self.state == State.TAKEOFF and now >= self.busy_until:
            self.state = State.FLYING
        if self.state == State.LANDING and now >= self.busy_until:
            self.state = State.LANDED
        if self.state != State.FLYING or self.pending is None or now < self.busy_until:
            return []
        x, y, z, yaw, gid = self.pending
        self.pending = None
        dur = self.goto_duration(x, y, yaw)
        self.current_goal, self.busy_until, self.goal_pose = gid, now + dur, (x, y, yaw)
        return [Command(CommandKind.GO_TO, x, y, z, yaw, dur)]

    def goto_duration(self, x: float, y: float, yaw_rad: float) -> float:
        """How long a go_to from the last pose must take for the speed and yaw-rate limits [s]."""
        s = self.settings
        if self.pose is None:
            return max(s.min_goto_s, 2.0)
        px, py, _, pyaw = self.pose
        dist = math.hypot(x - px, y - py)
        turn = abs((yaw_rad - pyaw + math.pi) % (2 * math.pi) - math.pi)
        return max(s.min_goto_s, dist / s.speed_m_s, math.degrees(turn) / s.yaw_rate_deg_s)

    def hold_here(self, now: float) -> list[Command]:
        """Stop where the drone is: drop the waiting goal, and cut a running go_to with a go_to to the current
        pose (never the firmware's `stop`, which would drop a real Crazyflie)."""
        self.pending = None
        if self.state != State.FLYING or self.pose is None or now >= self.busy_until:
            return []
        x, y, _z, yaw = self.pose
        dur = self.settings.min_goto_s
        self.busy_until, self.goal_pose = now + dur, (x, y, yaw)
        return [Command(CommandKind.GO_TO, x, y, self.settings.height_m, yaw, dur)]

    def land(self, now: float) -> list[Command]:
        """Land where the drone is (from any airborne state)."""
        if self.state in (State.ARMED, State.CONNECTED):
            self.state = State.LANDED
            return []
        if self.state not in (State.TAKEOFF, State.FLYING):
            return []
        self.pending = None
        self.state, self.busy_until = State.LANDING, now + self.settings.land_s
        return [Command(CommandKind.LAND, z_m=0.0, duration_s=self.settings.land_s)]

    def emergency_stop(self) -> list[Command]:
        """Motors off now; terminal."""
        if self.state == State.ESTOP:
            return []
        self.pending = None
        self.state = State.ESTOP
        return [Command(CommandKind.EMERGENCY_STOP)]

    def on_link_lost(self) -> None:
        """The radio link is gone: nothing can be sent; what the firmware does is its link-loss policy."""
        if self.state not in (State.ESTOP, State.LANDED):
            self.state, self.pending = State.LOST, None

    def at_goal(self, tol_m: float = 0.05, tol_deg: float = 5.0) -> bool:
        """True once the last sent goal is reached (position and yaw) and nothing waits."""
        return self.state == State.FLYING and self.pending is None and self.current_goal >= 0 and self._near(tol_m,
                                                                                                          tol_deg)

    def near_goal(self, tol_m: float = 0.05, tol_deg: float = 5.0) -> bool:
        """True when the pose is at the last sent go_to's position and yaw (whatever the state)."""
        return self._near(tol_m, tol_deg)

    def drop_goal(self) -> None:
        """Forget the last go_to (it was lost with the link): no current goal (-1) until the next one is sent."""
        self.current_goal, self.goal_pose = -1, None

    def _near(self, tol_m: float, tol_deg: float) -> bool:
        if self.pose is None or self.goal_pose is None:
            return False
        (x, y, _, yaw), (gx, gy, gyaw) = self.pose, self.goal_pose
        turn = abs((yaw - gyaw + math.pi) % (2 * math.pi) - math.pi)
        return math.hypot(x - gx, y - gy) <= tol_m and turn <= math.radians(tol_deg)
