"""The arbiter's decision core: intents in, approved or held goals out. Pure: no I/O, time passed in.

Rules, checked in this order for an intent of agent A to fly to point P:
1. `estop` / `landing`: once latched, nothing is approved again.
2. `no_state`: A's pose is unknown (or A is not flying), so the move cannot be checked.
3. `geofence`: P lies outside the fence rectangle.
4. `occupied`: P is within `min_separation_m` of another drone's position or of its reserved target (same
   viewpoint, or too close to one).
5. `path_blocked`: A's straight path passes closer than `min_separation_m` to a point where another drone is or
   will be hovering: the position of a drone with no reservation (it holds at its goal, is lost, or waits), the
   reserved target of a drone flying to it (it will hold there), and the position of a drone that has not yet
   reported flying its reserved goal (the goal may have been lost on the way: 0.002 m in a lossy mission on val
   3805, a drone approved over a teammate whose new goal never arrived). A move that only takes A further from such a
   point (its closest approach is where A starts) is not blocked, so two drones that start too close can part.
6. `crossing`: A's straight path and another drone's remaining path (each flown from now at the cruise speed, then
   held at its end) pass closer than `min_separation_m` at points the two reach less than `crossing_window_s`
   apart (`paths_conflict`; sampled every `PATH_STEP_M`, so near misses and paths that meet at an end point count,
   which an exact segment intersection missed by floating-point error: 0.38 m between two drones in a lossy-link
   mission on val map 3801).
An approved intent becomes A's reservation until A reaches it; a refused one gets a hold goal at A's current
pose, so the planner re-plans from there with the teammates' reservations in view.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from shared.errors import ConfigError
from shared.options import number_text, option

PATH_STEP_M = 0.1
"""Spacing of the points at which `paths_conflict` compares two paths [m]; the separation it checks is widened by
the spacing used, so the sampling never lets a closer approach through."""
MAX_PATH_POINTS = 400
"""Most points per path: a path longer than 40 m is sampled more coarsely (and the separation widened by as much),
so an absurd intent costs no more than a long one (a fuzzed 1e300 m intent once asked for 1e301 points)."""


def parse_fence(text: str) -> tuple[float, float, float, float]:
    """`x_min,y_min,x_max,y_max` [m] as a fence.

    Raises:
        ConfigError: not four numbers, or an empty region.
    """
    try:
        x0, y0, x1, y1 = (float(v) for v in text.split(","))
    except ValueError:
        raise ConfigError(f"fence {text!r}: use x_min,y_min,x_max,y_max [m]") from None
    if not (x0 < x1 and y0 < y1):
        raise ConfigError(f"fence {text!r}: x_min < x_max and y_min < y_max")
    return x0, y0, x1, y1


@dataclass(frozen=True)
class ArbiterSettings:
    """Rules of the arbiter.

    Attributes:
        min_separation_m: Two drones' positions or targets closer than this conflict [m].
        fence_m: (x_min, y_min, x_max, y_max) allowed region [m, map frame]; None: no fence.
        flight_height_m: Height of approved goals [m].
        speed_m_s: Cruise speed used to time crossings [m/s].
        crossing_window_s: Two drones reaching a crossing point closer in time than this conflict [s].
    """

    min_separation_m: float = option(1.0, flag="--min-separation", help="minimum separation", unit="m")
    fence_m: tuple[float, float, float, float] | None = option(
        None, flag="--fence", help="geofence x_min,y_min,x_max,y_max (map frame; none: no fence)", unit="m",
        parse=parse_fence, show=lambda f: ",".join(number_text(v) for v in f), metavar="X0,Y0,X1,Y1")
    flight_height_m: float = option(1.0, flag="--height", help="flight height of goals", unit="m")
    speed_m_s: float = option(1.0, flag="--cruise-speed", help="cruise speed that times path crossings", unit="m/s")
    crossing_window_s: float = option(2.0, flag="--crossing-window",
                                      help="two drones at a crossing closer in time than this conflict", unit="s")


@dataclass
class Pose:
    """Last known pose of a drone [m, rad; map frame]."""

    x_m: float
    y_m: float
    yaw_rad: float
    flying: bool = True
    lost: bool = False
    """Link lost: the drone may still hover here (an obstacle), but it flies nowhere and holds no reservation."""


@dataclass(frozen=True)
class Verdict:
    """The arbiter's answer to one intent.

    Attributes:
        approved: True if the intent became a goal as asked.
        x_m, y_m, yaw_rad: The goal to fly (the intent, or the hold pose).
        reason: Why it was refused ("" when approved).
        goal_id: Goal number for the agent (increasing per agent).
    """

    approved: bool
    x_m: float
    y_m: float
    yaw_rad: float
    reason: str
    goal_id: int


@dataclass
class Arbiter:
    """Reservations and rules of one mission."""

    settings: ArbiterSettings = field(default_factory=ArbiterSettings)
    poses: dict[str, Pose] = field(default_factory=dict)
    targets: dict[str, tuple[float, float]] = field(default_factory=dict)
    """Reserved target of each drone still flying to it."""
    latched: str = ""
    """"estop" or "landing" once latched."""
    counts: dict[str, int] = field(default_factory=dict)
    reserved_goal: dict[str, int] = field(default_factory=dict)
    """Goal id of each drone's reservation."""
    taken_up: dict[str, int] = field(default_factory=dict)
    """The newest goal id each drone has reported flying."""
    _next_goal: dict[str, int] = field(default_factory=dict)

    def update_pose(self, agent: str, x_m: float, y_m: float, yaw_rad: float, flying: bool,
                    reached_goal_id: int | None = None, lost: bool = False, goal_id: int | None = None) -> None:
        """Record a drone's pose; `reached_goal_id` releases the reservation of that goal; a `lost` drone keeps
        its last pose as an obstacle (it may hover there) and loses its reservation; `goal_id` is the goal the
        drone reports flying (until it reports its reserved goal, it may still hover where it is: the goal can
        have been lost on the way)."""
        self.poses[agent] = Pose(x_m, y_m, yaw_rad, flying or lost, lost)
        if goal_id is not None and goal_id > self.taken_up.get(agent, -1):
            self.taken_up[agent] = goal_id
        if reached_goal_id is not None and reached_goal_id == self._next_goal.get(agent, 0) - 1:
            self.targets.pop(agent, None)
        if not flying or lost:
            self.targets.pop(agent, None)

    def seen_goal(self, agent: str, goal_id: int) -> None:
        """A drone reports flying (or having reached) goal `goal_id`: number later goals above it (a restarted
        arbiter continues the drone's goal numbers instead of reusing them)."""
        if goal_id >= self._next_goal.get(agent, 0):
            self._next_goal[agent] = goal_id + 1

    def latch(self, what: str) -> None:
        """Stop approving anything ("estop" or "landing"); an e-stop overrides a landing."""
        if what not in ("estop", "landing"):
            raise ValueError(f"unknown latch {what!r}")
        if self.latched != "estop":
            self.latched = what
        self.targets.clear()

    def decide(self, agent: str, x_m: float, y_m: float, yaw_rad: float) -> Verdict:
        """Approve an intent or turn it into a hold."""
        reason = self._check(agent, x_m, y_m)
        gid = self._next_goal.get(agent, 0)
        self._next_goal[agent] = gid + 1
        self.counts[reason or "approved"] = self.counts.get(reason or "approved", 0) + 1
        if not reason:
            self.targets[agent] = (x_m, y_m)
            self.reserved_goal[agent] = gid
            return Verdict(True, x_m, y_m, yaw_rad, "", gid)
        self.targets.pop(agent, None)
        p = self.poses.get(agent)
        hx, hy, hyaw = (p.x_m, p.y_m, p.yaw_rad) if p else (x_m, y_m, yaw_rad)
        return Verdict(False, hx, hy, hyaw, reason, gid)

    def _check(self, agent: str, x: float, y: float) -> str:
        s = self.settings
        if self.latched:
            return self.latched
        me = self.poses.get(agent)
        if me is None or not me.flying:
            return "no_state"
        if me.lost:
            return "lost"
        if s.fence_m is not None:
            x0, y0, x1, y1 = s.fence_m
            if not (x0 <= x <= x1 and y0 <= y <= y1):
                return "geofence"
        for other, p in self.poses.items():
            if other == agent or not p.flying:
                continue
            if math.hypot(x - p.x_m, y - p.y_m) < s.min_separation_m:
                return "occupied"
            t = self.targets.get(other)
            if t is not None and math.hypot(x - t[0], y - t[1]) < s.min_separation_m:
                return "occupied"
        for other, p in self.poses.items():
            if other == agent or not p.flying:
                continue
            t = self.targets.get(other)
            hovers = [t] if t is not None else [(p.x_m, p.y_m)]
            if t is not None and self.taken_up.get(other, -1) < self.reserved_goal.get(other, -1):
                hovers.append((p.x_m, p.y_m))  # not flying its reserved goal yet: it may stay where it is
            if any(passes_closer((me.x_m, me.y_m), (x, y), h, s.min_separation_m) for h in hovers):
                return "path_blocked"
            if t is not None and paths_conflict((me.x_m, me.y_m), (x, y), (p.x_m, p.y_m), t, s.speed_m_s,
                                                s.crossing_window_s, s.min_separation_m):
                return "crossing"
        return ""


def passes_closer(a0: tuple[float, float], a1: tuple[float, float], q: tuple[float, float], dist_m: float) -> bool:
    """Whether flying straight a0 -> a1 comes closer than `dist_m` to point q at some point after the start and
    closer than the start already is [m, map frame]."""
    dx, dy = a1[0] - a0[0], a1[1] - a0[1]
    len2 = dx * dx + dy * dy
    if len2 < 1e-18:
        return False
    u = ((q[0] - a0[0]) * dx + (q[1] - a0[1]) * dy) / len2
    if u <= 1e-9:
        return False  # q is behind the start: every step goes away from it
    u = min(u, 1.0)
    closest = math.hypot(a0[0] + u * dx - q[0], a0[1] + u * dy - q[1])
    return closest < dist_m and closest < math.hypot(a0[0] - q[0], a0[1] - q[1]) - 1e-9


def _timed_points(p0: tuple[float, float], p1: tuple[float, float], speed_m_s: float
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Points along p0 -> p1 every `PATH_STEP_M` or more (at most `MAX_PATH_POINTS`, both ends included) with the
    time span each is occupied: (points (K, 2) [m], from (K,) [s], until (K,) [s], the spacing [m]); the end point
    is held for ever."""
    length = math.hypot(p1[0] - p0[0], p1[1] - p0[1])
    n = _steps(length)
    u = np.linspace(0.0, 1.0, n + 1)
    pts = np.stack((p0[0] + u * (p1[0] - p0[0]), p0[1] + u * (p1[1] - p0[1])), axis=1)
    t = u * length / speed_m_s
    until = t.copy()
    until[-1] = math.inf
    return pts, t, until, length / n


def _steps(length_m: float) -> int:
    """Steps between the points `_timed_points` puts on a path this long: one per `PATH_STEP_M` or more, at most
    `MAX_PATH_POINTS - 1`."""
    return max(1, math.ceil(min(length_m / PATH_STEP_M, MAX_PATH_POINTS - 1)))


def _spacing(p0: tuple[float, float], p1: tuple[float, float]) -> float:
    """The spacing of `_timed_points` along p0 -> p1 [m]."""
    length = math.hypot(p1[0] - p0[0], p1[1] - p0[1])
    return length / _steps(length)


def _box_gap(a0: tuple[float, float], a1: tuple[float, float], b0: tuple[float, float],
             b1: tuple[float, float]) -> float:
    """Distance between the bounding boxes of two segments (0 when they overlap) [m]: no point of one segment is
    closer than this to a point of the other."""
    gx = max(0.0, min(b0[0], b1[0]) - max(a0[0], a1[0]), min(a0[0], a1[0]) - max(b0[0], b1[0]))
    gy = max(0.0, min(b0[1], b1[1]) - max(a0[1], a1[1]), min(a0[1], a1[1]) - max(b0[1], b1[1]))
    return math.hypot(gx, gy)


def paths_conflict(a0: tuple[float, float], a1: tuple[float, float], b0: tuple[float, float],
                   b1: tuple[float, float], speed_m_s: float, window_s: float, separation_m: float) -> bool:
    """Whether drone A flying a0 -> a1 and drone B flying b0 -> b1, both starting now at `speed_m_s` and holding at
    their ends, come closer than `separation_m` (plus the sampling's spacing) at points they occupy less than `window_s`
    apart; approaches no closer than the two are now do not count, so drones that start too close can part
    [m, s, map frame]."""
    if not all(math.isfinite(v) for v in (*a0, *a1, *b0, *b1)) or not math.isfinite(
            math.hypot(a1[0] - a0[0], a1[1] - a0[1]) + math.hypot(b1[0] - b0[0], b1[1] - b0[1])):
        return True  # a path that cannot be measured cannot be shown clear
    reach = separation_m + max(_spacing(a0, a1), _spacing(b0, b1), PATH_STEP_M)
    if _box_gap(a0, a1, b0, b1) >= reach + 1e-6:
        return False  # the cheap test first: no two points of the paths are that close
    pa, fa, ua, step_a = _timed_points(a0, a1, speed_m_s)
    pb, fb, ub, step_b = _timed_points(b0, b1, speed_m_s)
    d = np.hypot(pa[:, None, 0] - pb[None, :, 0], pa[:, None, 1] - pb[None, :, 1])
    now = math.hypot(a0[0] - b0[0], a0[1] - b0[1])
    close = (d < separation_m + max(step_a, step_b, PATH_STEP_M)) & (d < now - 1e-9)
    together = (fa[:, None] - ub[None, :] < window_s) & (fb[None, :] - ua[:, None] < window_s)
    return bool(np.any(close & together))


@dataclass
class StartupGate:
    """A (re)started arbiter approves nothing until it knows where every drone will be: it listens `settle_s` for
    the drones' states, then until each drone it heard is settled, at most `max_wait_s`. Intents that arrive
    meanwhile wait (the newest per drone) and are decided when the gate opens.

    Settled: on the ground, at its goal, or in the air with no goal (`goal_id` -1: taking off or hovering where it
    is, as every drone of a fresh mission does, so a fresh mission's first goals are not held). Only a drone flying
    a goal approved before the restart is not: it has a target this arbiter never saw.

    Attributes:
        settle_s: Shortest listening time [s] (several state periods).
        max_wait_s: Longest wait for in-flight drones to arrive [s].
    """

    settle_s: float = 1.0
    max_wait_s: float = 10.0
    started_s: float | None = None
    settled: dict[str, bool] = field(default_factory=dict)
    is_open: bool = False

    def on_state(self, agent: str, airborne: bool, at_goal: bool, now: float, goal_id: int = 0) -> None:
        """A drone's state: whether it is in the air, at its goal, and the goal it flies (-1: none)."""
        if self.started_s is None:
            self.started_s = now
        self.settled[agent] = at_goal or not airborne or goal_id < 0

    def check(self, now: float) -> bool:
        """Whether the gate is open now (once open, it stays open)."""
        if self.started_s is None:
            self.started_s = now
        waited = now - self.started_s
        if not self.is_open and waited >= self.settle_s and (all(self.settled.values()) or waited >= self.max_wait_s):
            self.is_open = True
        return self.is_open
