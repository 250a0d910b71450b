"""The decisions of a drone back-end for its whole fleet, pure: bus events, telemetry and time in, high-level
commands and drone states out. No cflib, no Zenoh and no kinematics here: the radio bridge's back-end
(`services/bridge_cf/backend.py`) sends the commands over cflib, the simulated bridge's (`services/bridge_sim/`)
plays them on kinematic vehicles; the bridge server both run (`services/bridge/server.py`) publishes `state_of`.

Frames: goals and published states are in the map frame; commands, samples, the geofence and the flight envelope
are in the arena frame (`Fleet.transform` converts).

Decisions recorded here:
* A goal is transformed to the arena, clamped to the geofence or refused (NaN, too far outside); its height is the
  fleet's flight height (the map frame's height means nothing in the arena).
* A hold from the arbiter is flown like a goal (a short go_to to where the drone is), so `at_goal` answers it.
* `at_goal` needs the go_to's planned duration to have passed and the pose within `arrive_tol_m` / `arrive_tol_deg`.
* Link loss: cflib's callback, or no telemetry for `telemetry_timeout_s`, makes the drone `lost` (published in
  the agent state, so the arbiter keeps its last pose as an obstacle and releases its reservation, and the planners
  re-plan its area). If telemetry comes back on a link that was never closed, the drone rejoins: `flying` again
  (hover policy: the firmware finished its go_to and hovers; a take-off that was under way goes on, a landing is
  asked for again since the link may have lost its command) or `estop` (watchdog policy: the firmware cut the
  motors when the watchdog ran out). Its planner then plans for it again; a land-all given while it was lost
  lands it now. A go_to the link lost on its way (the drone is not at
  that goal once its time is up) is dropped: the drone reports no goal (-1), and its planner asks again (never
  re-flown on its own: the arbiter released that goal's reservation when the drone was lost).
* Reconnect: a link cflib closed is reopened while the drone is `lost`: the first attempt `backoff.first_s`
  (0.5 s) after the loss, each failed one doubling the wait up to `backoff.max_s` (4 s), for as long as the drone
  stays lost (`reconnects_due`, `on_reconnect_failed`, `on_link_back`). Reopening re-runs only what talks to the
  link (TOCs from the cache, the pose log): no arming, take-off or estimator reset, since the drone is still in
  the air. Once reopened, its telemetry makes it rejoin as above; an e-stop given while the link was closed (it
  could not be sent) is sent as soon as the link is back.
* Battery: `warn` is published; `land` lands that drone and refuses its goals. Before take-off, the idle voltage
  is checked against the drone's pre-flight levels (Crazyswarm2's `voltage_warning` / `voltage_critical`): below
  the minimum the drone stays on the ground (landed, retired), below the warning level an event says so.
* Mission complete: drones hover where they are (a running go_to is cut by one to the current pose) and take no
  more goals; land-all (sent by the launcher at the end) lands them.
* Take-off again: a drone the arbiter landed (its planner was lost) takes off again where it is on the arbiter's
  explicit order (`Goal.takeoff`, once its planner is back): only from `landed`, never after an e-stop, a land-all,
  mission completion or a battery landing; it then takes goals again.
* Resume: a restarted bridge takes its drones over where they are (`resume`): one in the air hovers there (no
  arming, no take-off), one on the ground stays landed, an e-stopped one stays e-stopped; its odometer goes on.
* E-stop: every drone whose link is not closed, a drone lost by the telemetry timeout included (the radio may
  still carry it); the bridges' e-stop callbacks stop the same drones before the core hears of it.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

from services.fleet.fsm import Command, CommandKind, FlightFsm, State
from services.fleet.safety import BatteryWatch
from services.fleet.settings import Fleet
from shared.msgs.models import AgentState, Header, Mode

EVENTS_KEPT = 1000
"""Safety events a fleet core keeps in memory (the oldest go first)."""

WATCHDOG_PERIOD_S = 0.25
"""How often the e-stop watchdog is renewed under the `emergency_stop_watchdog` link-loss policy [s]."""
RECONNECT_FIRST_S = 0.5
"""Wait from a link cflib closed to the first attempt to reopen it [s]."""
RECONNECT_MAX_S = 4.0
"""Longest wait between two attempts to reopen a closed link [s] (each failure doubles the wait up to this)."""
GROUND_Z_M = 0.1
"""A drone whose estimated height is at most this [m, arena frame] may be on the ground."""
GROUND_STILL_M = 0.01
"""... and whose height has changed by no more than this [m] ..."""
GROUND_STILL_S = 0.3
"""... for this long [s] has landed (`FleetCore.reports_landed`): its landing has ended, not merely passed 10 cm."""


@dataclass(frozen=True)
class Backoff:
    """When to try reopening a closed link again: `first_s` after the loss, the wait doubling (`factor`) after
    each failed attempt, never longer than `max_s` [s]."""

    first_s: float = RECONNECT_FIRST_S
    max_s: float = RECONNECT_MAX_S
    factor: float = 2.0

    def delay_s(self, failures: int) -> float:
        """The wait before the next attempt after `failures` failed ones [s]."""
        return min(self.max_s, self.first_s * self.factor ** min(failures, 64))


@dataclass(frozen=True)
class DroneStatus:
    """What a back-end publishes of one drone [map frame, m / rad]."""

    name: str
    x_m: float
    y_m: float
    z_m: float
    yaw_rad: float
    mode: Mode
    goal_id: int
    at_goal: bool
    battery_v: float | None
    path_m: float

    def agent_state(self, hdr: Header) -> AgentState:
        """The `AgentState` message of this status."""
        return AgentState(hdr=hdr, agent=self.name, x_m=self.x_m, y_m=self.y_m, z_m=self.z_m, yaw_rad=self.yaw_rad,
                          mode=self.mode, goal_id=self.goal_id, at_goal=self.at_goal, battery_v=self.battery_v,
                          path_m=self.path_m)


MODE: dict[State, Mode] = {State.DISCONNECTED: "idle", State.CONNECTED: "idle", State.ARMED: "idle",
                           State.TAKEOFF: "takeoff", State.FLYING: "flying", State.LANDING: "landing",
                           State.LANDED: "landed", State.ESTOP: "estop", State.LOST: "lost"}
"""Flight-state-machine state -> the `mode` of the published agent state."""


@dataclass
class DroneSlot:
    """Everything the core knows about one drone."""

    name: str
    fsm: FlightFsm
    battery: BatteryWatch
    last_sample_s: float | None = None
    vbat_v: float | None = None
    lost_reason: str = ""
    link_closed: bool = False
    """cflib closed the link: nothing reaches the drone until it is reopened."""
    lost_from: State = State.FLYING
    """What the drone was doing when its link went (a take-off goes on in the firmware; a landing is asked again)."""
    reopen_at: float | None = None
    """When the next attempt to reopen the closed link is due [s] (None: none planned)."""
    reopening: bool = False
    """An attempt to reopen the link is under way."""
    reopen_failures: int = 0
    """Failed attempts since the link closed (the back-off's exponent)."""
    reconnects: int = 0
    """Times the link was reopened."""
    check_goal: bool = False
    """Rejoined after a link loss: once its go_to's time is up, is the drone at that goal (or was the go_to lost)?"""
    hovering: bool = False
    """Mission complete: hold here, no more goals."""
    retired: bool = False
    """Landed on the arbiter's order (its planner was lost): no more goals."""
    path_m: float = 0.0
    """Map-frame distance flown since take-off [m]."""
    map_pose: tuple[float, float, float, float] | None = None
    """Last pose in the map frame (x_m, y_m, z_m, yaw_rad)."""
    last_watchdog_s: float = -1e9
    refused: int = 0
    mocap_jumps: int = 0
    """Poses of its body the motion capture refused as jumps."""
    ground: tuple[float, float] | None = None
    """(since when, at what height [m]) the estimate has stayed low and still (None: in the air or moving)."""


@dataclass
class FleetCore:
    """Decisions of the bridge for every drone of a fleet.

    Args:
        fleet: The fleet file's contents.
        names: The drones this bridge flies (a subset of the fleet; default all).
        arrive_tol_m: Position tolerance of `at_goal` [m, arena frame].
        arrive_tol_deg: Yaw tolerance of `at_goal` [deg].
        backoff: When to reopen a link cflib closed.
    """

    fleet: Fleet
    names: tuple[str, ...] = ()
    arrive_tol_m: float = 0.05
    arrive_tol_deg: float = 5.0
    backoff: Backoff = field(default_factory=Backoff)
    drones: dict[str, DroneSlot] = field(default_factory=dict)
    events: deque[tuple[float, str, str]] = field(default_factory=lambda: deque(maxlen=EVENTS_KEPT))
    """(time [s], drone, what) of the last `EVENTS_KEPT` safety events: refusals, losses, reconnects, battery,
    e-stop (the mission report keeps them all; this is the back-end's short memory)."""
    n_events: int = 0
    """Safety events since the start (also those no longer in `events`)."""
    estop_latched: bool = False
    """An e-stop was given: a drone whose closed link comes back is stopped at once."""
    land_all_latched: bool = False
    """Land-all was given: a drone that rejoins after a link loss lands at once."""

    def __post_init__(self) -> None:
        names = self.names or tuple(d.name for d in self.fleet.drones)
        known = {d.name for d in self.fleet.drones}
        missing = [n for n in names if n not in known]
        if missing:
            raise ValueError(f"not in the fleet file: {missing}")
        self.names = names
        for n in names:
            self.drones[n] = DroneSlot(n, FlightFsm(self.fleet.flight), self.fleet.battery_watch(n))

    # ------------------------------------------------------------------ events
    def on_connected(self, name: str, now: float) -> list[Command]:
        """The link is up and the pose log runs: arm and take off, unless the pre-flight check of the idle battery
        refuses (below the drone's `preflight_min_v`: it stays on the ground, landed and retired)."""
        d = self.drones[name]
        d.last_sample_s = now
        if self._preflight_refused(name, d, now):
            d.fsm.state, d.retired = State.LANDED, True
            return []
        return d.fsm.on_connected() + d.fsm.take_off(now)

    def _preflight_refused(self, name: str, d: DroneSlot, now: float) -> bool:
        """The pre-flight check of the idle voltage (the drone's first samples' `vbat`): an event below the warning
        level; True below the minimum."""
        entry = next((e for e in self.fleet.drones if e.name == name), None)
        if entry is None or d.vbat_v is None:
            return False
        if entry.preflight_min_v is not None and d.vbat_v < entry.preflight_min_v:
            self._event(now, name, f"take-off refused: idle battery {d.vbat_v:.2f} V below the pre-flight minimum "
                                   f"{entry.preflight_min_v:.2f} V")
            return True
        if entry.preflight_warn_v is not None and d.vbat_v < entry.preflight_warn_v:
            self._event(now, name, f"idle battery {d.vbat_v:.2f} V below the pre-flight warning level "
                                   f"{entry.preflight_warn_v:.2f} V: taking off")
        return False

    def in_the_air(self, name: str) -> bool:
        """Whether the drone's own estimate puts it in the air: at least half the flight height up (and above
        twice `GROUND_Z_M`); False before its first sample."""
        pose = self.drones[name].fsm.pose
        return pose is not None and pose[2] >= max(2 * GROUND_Z_M, 0.5 * self.fleet.flight.height_m)

    def start(self, name: str, now: float) -> list[Command]:
        """The link is up and the drone's first estimate is in (`on_sample`): a drone already in the air (a
        restarted bridge) is resumed there, hovering, with no arming and no take-off; one on the ground arms and
        takes off (`on_connected`)."""
        d = self.drones[name]
        if d.fsm.pose is None or not self.in_the_air(name):
            return self.on_connected(name, now)
        x, y, z, yaw = d.fsm.pose
        return self.resume(name, "flying", x, y, z, yaw, 0.0, now)

    def resume(self, name: str, mode: Mode, x_m: float, y_m: float, z_m: float, yaw_rad: float, path_m: float,
               now: float) -> list[Command]:
        """A restarted bridge takes the drone over in `mode` at this pose [arena frame] (the last published state,
        or the drone's own estimate): `flying`/`hovering`/`takeoff` hover there, `landing` lands, `landed` stays
        on the ground, `estop` stays stopped; any other mode (`idle`, `lost`) starts as `on_connected` does."""
        d = self.drones[name]
        if mode not in ("takeoff", "flying", "hovering", "landing", "landed", "estop"):
            return self.on_connected(name, now)
        d.last_sample_s = now
        d.path_m = path_m
        d.fsm.on_pose(x_m, y_m, z_m, yaw_rad)
        mx, my, myaw = self.fleet.transform.to_map(x_m, y_m, yaw_rad)
        d.map_pose = (mx, my, z_m / self.fleet.transform.scale, myaw)
        self._event(now, name, f"resumed {mode} at ({mx:.2f}, {my:.2f}, {d.map_pose[2]:.2f}) [map frame]")
        if mode == "estop":
            d.fsm.state = State.ESTOP
            return []
        d.fsm.resume(mode != "landed")
        d.hovering = mode == "hovering"
        return d.fsm.land(now) if mode == "landing" else []

    def take_off_again(self, name: str, now: float) -> list[Command]:
        """The arbiter's order to take a landed drone off again (its planner is back): only from `landed`, and not
        after an e-stop, a land-all, mission completion or a battery landing; it takes goals again."""
        d = self.drones.get(name)
        if d is None:
            return []
        why = ("e-stopped" if self.estop_latched or d.fsm.state == State.ESTOP else "land-all given"
               if self.land_all_latched else "mission complete" if d.hovering else "battery low"
               if d.battery.level == "land" else "" if d.fsm.state == State.LANDED else f"not landed ({d.fsm.state})")
        if why:
            self._event(now, name, f"take-off again refused: {why}")
            return []
        d.retired = False
        self._event(now, name, "taking off again on the arbiter's order")
        return d.fsm.take_off_again(now)

    def on_sample(self, name: str, x_m: float, y_m: float, z_m: float, yaw_rad: float, vbat_v: float | None,
                  now: float) -> list[Command]:
        """A telemetry sample [arena frame]; may recover a lost drone or start a battery landing."""
        d = self.drones[name]
        if not all(math.isfinite(v) for v in (x_m, y_m, z_m, yaw_rad)):
            self._event(now, name, "non-finite pose sample ignored")
            return []
        d.last_sample_s = now
        d.fsm.on_pose(x_m, y_m, z_m, yaw_rad)
        if z_m > GROUND_Z_M:
            d.ground = None
        elif d.ground is None or abs(z_m - d.ground[1]) > GROUND_STILL_M:
            d.ground = (now, z_m)
        mx, my, myaw = self.fleet.transform.to_map(x_m, y_m, yaw_rad)
        if d.map_pose is not None and d.fsm.state in (State.FLYING, State.TAKEOFF, State.LANDING):
            d.path_m += math.hypot(mx - d.map_pose[0], my - d.map_pose[1])
        d.map_pose = (mx, my, z_m / self.fleet.transform.scale, myaw)
        out: list[Command] = []
        if d.fsm.state == State.LOST and not d.link_closed:
            out += self._rejoin(name, d, now)
        if vbat_v is not None and math.isfinite(vbat_v):
            before = d.battery.level
            d.vbat_v = vbat_v
            level = d.battery.update(vbat_v, now)
            if level != before:
                self._event(now, name, f"battery {level} at {vbat_v:.2f} V")
            if level == "land":
                out += d.fsm.land(now)
        return out

    def on_goal(self, name: str, x_m: float, y_m: float, yaw_rad: float, goal_id: int, now: float) -> str:
        """An approved goal [map frame]; returns "" when queued, else why it was refused."""
        d = self.drones.get(name)
        if d is None:
            return "not this bridge's drone"
        if d.hovering or d.retired or d.battery.level == "land":
            reason = "retired" if d.retired else "mission complete" if d.hovering else "battery low"
        elif not all(math.isfinite(v) for v in (x_m, y_m, yaw_rad)):
            reason = "not finite"
        else:
            ax, ay, ayaw = self.fleet.transform.to_arena(x_m, y_m, yaw_rad)
            checked = self.fleet.geofence.check(ax, ay, self.fleet.flight.height_m)
            if isinstance(checked, str):
                reason = checked
            else:
                reason = "" if d.fsm.on_goal(checked[0], checked[1], checked[2], ayaw, goal_id) else d.fsm.state
        if reason:
            d.refused += 1
            self._event(now, name, f"goal {goal_id} refused: {reason}")
        return reason

    def on_link_lost(self, name: str, reason: str, now: float, closed: bool = True) -> None:
        """The link is gone (`closed`: cflib closed it, and it is reopened from `backoff.first_s` on while the drone
        is lost; else the telemetry timeout)."""
        d = self.drones[name]
        if d.fsm.state in (State.ESTOP, State.LANDED, State.LOST):
            d.link_closed = d.link_closed or closed
        else:
            d.lost_from = d.fsm.state
            d.fsm.on_link_lost()
            d.lost_reason, d.link_closed = reason, closed
            self._event(now, name, f"link lost: {reason}")
        if closed and d.fsm.state == State.LOST and not d.reopening and d.reopen_at is None:
            d.reopen_at = now + self.backoff.delay_s(d.reopen_failures)

    def on_mocap_lost(self, name: str, why: str, now: float) -> list[Command]:
        """The motion capture lost the drone's body (or the whole system is gone): its estimate will drift, so it
        lands where it is now and is retired (its goals are refused from then on)."""
        d = self.drones.get(name)
        if d is None or d.fsm.state in (State.ESTOP, State.LANDING, State.LANDED):
            if d is not None:
                d.retired = True
            return []
        d.retired = True
        airborne = d.fsm.state in (State.TAKEOFF, State.FLYING)
        self._event(now, name, f"motion capture lost ({why}): {'landing' if airborne else 'not taking off'}")
        return d.fsm.land(now)

    def on_mocap_jump(self, name: str, now: float) -> None:
        """A pose of the drone's body further than it can have flown was refused (counted; the drone flies on)."""
        d = self.drones.get(name)
        if d is not None:
            d.mocap_jumps += 1
            self._event(now, name, "motion capture: a pose jump refused")

    def reconnects_due(self, now: float) -> list[str]:
        """The drones whose closed link is to be reopened now; each attempt ends in `on_link_back` or
        `on_reconnect_failed` (no second attempt for a drone before that)."""
        due = []
        for n, d in self.drones.items():
            if (d.reopen_at is not None and now >= d.reopen_at and not d.reopening and d.link_closed
                    and d.fsm.state == State.LOST):
                d.reopen_at, d.reopening = None, True
                self._event(now, n, f"reopening the link (attempt {d.reopen_failures + 1})")
                due.append(n)
        return due

    def on_reconnect_failed(self, name: str, why: str, now: float) -> None:
        """An attempt to reopen the link failed: the next one after the doubled wait (while the drone is lost)."""
        d = self.drones[name]
        d.reopening = False
        d.reopen_failures += 1
        if d.link_closed and d.fsm.state == State.LOST:
            wait = self.backoff.delay_s(d.reopen_failures)
            d.reopen_at = now + wait
            self._event(now, name, f"reopening the link failed ({why}): next attempt in {wait:g} s")

    def on_link_back(self, name: str, now: float) -> list[Command]:
        """The closed link is open again (TOCs and pose log): the drone rejoins with its next telemetry sample.
        Returns the e-stop it missed, if one was given while the link was closed."""
        d = self.drones[name]
        d.reopening, d.reopen_at, d.reopen_failures = False, None, 0
        d.link_closed = False
        d.reconnects += 1
        self._event(now, name, f"link reopened (reconnect {d.reconnects})")
        if self.estop_latched and d.fsm.state == State.LOST:
            self._event(now, name, "e-stop given while its link was closed: sent now")
            return d.fsm.emergency_stop()
        return []

    def _rejoin(self, name: str, d: DroneSlot, now: float) -> list[Command]:
        """Telemetry back on an open link of a lost drone."""
        if self.fleet.on_link_loss != "hover":
            d.fsm.state = State.ESTOP
            self._event(now, name, "telemetry back after the watchdog ran out: estop")
            return []
        if d.lost_from == State.LANDING:  # asked for again: the link may have lost the land command
            d.fsm.state = State.FLYING
            out = d.fsm.land(now)
        else:
            d.fsm.state = State.TAKEOFF if d.lost_from == State.TAKEOFF else State.FLYING
            d.check_goal = True
            out = d.fsm.land(now) if self.land_all_latched else []
        self._event(now, name, f"telemetry back: {d.fsm.state}")
        return out

    def emergency_stop(self, now: float) -> dict[str, list[Command]]:
        """Motors off on every drone whose link is not closed (a drone lost by the telemetry timeout may still
        hear it; one whose link is closed gets it when the link is reopened); terminal, so a drone whose telemetry
        comes back stays `estop`."""
        self._event(now, "*", "emergency stop")
        self.estop_latched = True
        return {n: d.fsm.emergency_stop() for n, d in self.drones.items()
                if not (d.fsm.state == State.LOST and d.link_closed)}

    def land(self, name: str, now: float) -> list[Command]:
        """Land one drone where it is (its goals are refused from then on)."""
        d = self.drones.get(name)
        if d is None:
            return []
        d.retired = True
        self._event(now, name, "landing on the arbiter's order")
        return d.fsm.land(now)

    def land_all(self, now: float) -> dict[str, list[Command]]:
        """Land every airborne drone where it is (and a lost one when it rejoins)."""
        self.land_all_latched = True
        return {n: d.fsm.land(now) for n, d in self.drones.items()}

    def mission_complete(self, now: float) -> dict[str, list[Command]]:
        """Hold every drone where it is (a go_to to its current pose cuts the running one); no more goals."""
        out: dict[str, list[Command]] = {}
        for n, d in self.drones.items():
            d.hovering = True
            cmds = d.fsm.hold_here(now)
            if cmds:
                out[n] = cmds
        return out

    # ------------------------------------------------------------------ time
    def tick(self, now: float) -> dict[str, list[Command]]:
        """Commands due now: telemetry timeouts, finished take-offs/landings, waiting goals, watchdog renewals."""
        out: dict[str, list[Command]] = {}
        timeout = self.fleet.telemetry_timeout_s
        for n, d in self.drones.items():
            cmds: list[Command] = []
            if (d.last_sample_s is not None and now - d.last_sample_s > timeout
                    and d.fsm.state not in (State.DISCONNECTED, State.ESTOP, State.LANDED, State.LOST)):
                self.on_link_lost(n, f"no telemetry for {now - d.last_sample_s:.2f} s", now, closed=False)
            if d.check_goal and d.fsm.state == State.FLYING and now >= d.fsm.busy_until:
                d.check_goal = False
                if d.fsm.current_goal >= 0 and not d.fsm.near_goal(self.arrive_tol_m, self.arrive_tol_deg):
                    self._event(now, n, f"goal {d.fsm.current_goal} not reached across the link loss (its go_to was "
                                "lost): dropped, so its planner asks again")
                    d.fsm.drop_goal()
            cmds += d.fsm.tick(now)  # a hovering drone has no waiting goal: this only ends landings
            airborne = d.fsm.state in (State.TAKEOFF, State.FLYING, State.LANDING)
            if (self.fleet.on_link_loss == "emergency_stop_watchdog" and airborne
                    and now - d.last_watchdog_s >= WATCHDOG_PERIOD_S):
                d.last_watchdog_s = now
                cmds.append(Command(CommandKind.WATCHDOG))
            if cmds:
                out[n] = cmds
        return out

    # ------------------------------------------------------------------ out
    def state_of(self, name: str, now: float) -> DroneStatus | None:
        """The drone's published state [map frame], or None before its first sample."""
        d = self.drones[name]
        if d.map_pose is None:
            return None
        f = d.fsm
        mode: Mode = MODE[f.state]
        if d.hovering and f.state == State.FLYING:
            mode = "hovering"
        at_goal = (f.at_goal(self.arrive_tol_m, self.arrive_tol_deg) and now >= f.busy_until)
        x, y, z, yaw = d.map_pose
        return DroneStatus(name, x, y, z, yaw, mode, f.current_goal, at_goal, d.vbat_v, d.path_m)

    def reports_landed(self, name: str, now: float) -> bool:
        """Whether the drone has landed by its own estimate: its landing is over (`landed`), and its height has
        stayed at most `GROUND_Z_M` and still (within `GROUND_STILL_M`) for `GROUND_STILL_S`."""
        d = self.drones[name]
        return (d.fsm.state == State.LANDED and d.ground is not None and now - d.ground[0] >= GROUND_STILL_S
                and d.last_sample_s is not None and now - d.last_sample_s <= max(GROUND_STILL_S, 0.5))

    def not_down(self, now: float) -> dict[str, str]:
        """The drones that have neither landed by their own estimate (`reports_landed`) nor been e-stopped, each
        with what it reports (mode and height): a link closed now would cut a flying drone's motors."""
        out = {}
        for n, d in self.drones.items():
            if d.fsm.state == State.ESTOP or self.reports_landed(n, now):
                continue
            z = "no pose" if d.fsm.pose is None else f"z {d.fsm.pose[2]:.2f} m"
            age = "never" if d.last_sample_s is None else f"{now - d.last_sample_s:.1f} s ago"
            out[n] = f"{d.fsm.state}, {z}, last sample {age}"
        return out

    def closed_links(self) -> list[str]:
        """Lost drones whose link cflib closed (being reopened)."""
        return [n for n, d in self.drones.items() if d.fsm.state == State.LOST and d.link_closed]

    def airborne(self) -> list[str]:
        """Drones in the air (or on the way up or down)."""
        return [n for n, d in self.drones.items() if d.fsm.state in (State.TAKEOFF, State.FLYING, State.LANDING)]

    def _event(self, now: float, name: str, what: str) -> None:
        self.events.append((now, name, what))
        self.n_events += 1

    def events_since(self, count: int) -> list[tuple[float, str, str]]:
        """The events after the first `count` (`n_events` as it was), as far as `events` still holds them."""
        new = self.n_events - count
        return list(self.events)[-new:] if new > 0 else []
