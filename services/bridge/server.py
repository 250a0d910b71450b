"""One bridge server over a back-end: the bus and the fleet core on one side, the drones on the other.

`marvel service bridge-sim` (`services.bridge_sim`) and `marvel service bridge-crazyflie` (`services.bridge_cf`)
each build a `Backend` and run a `BridgeServer` over it; everything else a bridge does is here, once.

In: `Streams.GOAL` (approved goals, map frame), `ESTOP`, `LAND_ALL`, `MISSION`, and the back-end's own events in
the runtime's inbox (`PoseSample`, `LinkLost`, `LinkBack`, `ReopenFailed`, posted from its threads). Out: `STATE`
per drone at `state_hz`; the same state as `TEAM_STATE` at `TEAM_STATE_HZ` and at each change of mode, goal or
arrival (what the teammates' planners read, so their input grows with the team at 2 Hz, not 20); `LINK` per drone
at `link_hz` where the back-end measures its links; one liveliness token per drone.

Frames and time: the bus speaks the map frame; the core's commands, the samples and `Backend` speak the arena frame
(the core converts, `Fleet.transform`). The core runs on the back-end's clock (`Backend.clock`: simulated seconds
for bridge-sim, the monotonic clock for real drones); inbox items are stamped on the monotonic clock and converted
(`Clock.of`). The loop's rates are wall-clock rates.

Decisions:
* Start-up: the back-end connects its drones (`Backend.connect`; a `SwarmError` ends the service with exit code 2,
  its message logged); the core is fed each drone's first pose samples for at most `first_sample_s` (so that it
  knows which drones are already in the air); then the e-stop and the other streams are subscribed, and only then
  does the back-end start its drones (`Backend.start`: arm and take off, or resume), so that nothing flies before
  the e-stop path is live; then the instance and its drones announce themselves.
* The e-stop path: an e-stop is handled on the Zenoh callback thread that receives it (`Runtime.subscribe_urgent`),
  without the core and without a lock: `Backend.estop` stops every drone it reaches at once and latches it (no
  later command but an e-stop reaches it), and those drones' last published states go out again as `estop` (with
  the pose read right after the stop where the back-end reads poses on demand, `Backend.samples`). Nothing the loop
  does (a long event, a blocked publish, a thread pushed off the CPU) can delay it. The message then also goes into
  the inbox, so the loop brings the core to the same state (its FSMs, one more round of commands); the loop also
  catches up as soon as it sees the callback's flag, before its next tick or publication. Repeated e-stops (the
  arbiter relays a latched one every second) stop the drones again but are logged and published once.
* The loop: each inbox item to the core (`_handle`) and what the core decides to the back-end; every tick the
  back-end's samples read on demand, the core's clock decisions (`FleetCore.tick`: telemetry timeouts, finished
  take-offs and landings, waiting goals, watchdog renewals; the events they raise are logged) and the reopening of
  closed links that is due (`FleetCore.reconnects_due`, `Backend.reopen`); link statistics and states when due.
  Each drone's mode change is logged once.
* Landing before the links close (`land_before_close`): at the mission's end (and on a signal where
  `land_on_signal`) every airborne drone lands, and the server waits at most `land_wait_s` until each has landed by
  its own estimate (low and still, `FleetCore.not_down`) or is e-stopped, still reading samples and link events,
  reopening closed links and publishing states (the last ones say where the drones really ended). Each drone still
  not down is named in an error with what it reports; then `Backend.close` closes the links (for a Crazyflie,
  cflib's zero-thrust setpoint).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

from services.bridge.notes import NoteFilter
from services.fleet.core import FleetCore
from services.fleet.fsm import Command, State
from services.fleet.transform import ArenaTransform
from services.runtime import Received, Runtime
from shared.bus.streams import Streams
from shared.bus.zenoh_bus import Bus
from shared.errors import SwarmError
from shared.msgs.models import AgentState, DroneNote, EStop, Goal, Header, LandAll, LinkStats, Mission, goal_expired


# ---------------------------------------------------------------------------------------------- back-end events
@dataclass(frozen=True)
class PoseSample:
    """One drone's pose sample [arena frame, m / rad; battery V, None where not measured]."""

    name: str
    x_m: float
    y_m: float
    z_m: float
    yaw_rad: float
    vbat_v: float | None


@dataclass(frozen=True)
class LinkLost:
    """The back-end (cflib) closed or lost a drone's link."""

    name: str
    why: str


@dataclass(frozen=True)
class LinkBack:
    """A closed link was reopened (fully connected, telemetry started again)."""

    name: str


@dataclass(frozen=True)
class ReopenFailed:
    """An attempt to reopen a closed link failed."""

    name: str
    why: str


@dataclass(frozen=True)
class MocapLost:
    """The motion capture lost a drone's body (unseen too long), or the whole system is gone (`name` "*")."""

    name: str
    why: str


@dataclass(frozen=True)
class MocapJump:
    """The motion capture refused a pose of a drone's body as a jump it cannot have made."""

    name: str


BACKEND_EVENTS = (PoseSample, LinkLost, LinkBack, ReopenFailed, MocapLost, MocapJump)
"""The back-end's own inbox items (the only ones the landing before close still handles)."""


# ---------------------------------------------------------------------------------------------- the back-end
class Clock(Protocol):
    """The time a back-end's drones live in [s]."""

    def __call__(self) -> float:
        """Now [s]."""
        ...

    def of(self, mono_s: float) -> float:
        """A monotonic-clock time (`time.monotonic`, an inbox item's `t_s`) on this clock [s]."""
        ...


class MonotonicClock:
    """Real drones' time: the monotonic clock itself [s]."""

    def __call__(self) -> float:
        """Now [s]."""
        return time.monotonic()

    def of(self, mono_s: float) -> float:
        """The same time [s]."""
        return mono_s


class Backend(Protocol):
    """What the server needs of a bridge's drones.

    Every pose and command is in the arena frame (m, rad; `services.fleet.transform`), every time on `clock` [s].
    The server calls these on its loop's thread, except `estop` and `samples`, which the e-stop path also calls on
    a Zenoh callback thread: both must be safe there and never block.
    """

    @property
    def clock(self) -> Clock:
        """The time the drones live in; the core runs on it."""
        ...

    def connect(self) -> None:
        """Open every drone's link and start its telemetry (`PoseSample`s and link events into the runtime's inbox,
        or poses read with `samples`).

        Raises:
            SwarmError: a drone cannot be reached (each one named).
        """
        ...

    def start(self, core: FleetCore) -> None:
        """Bring every drone into the core once connected, its first samples in, and execute what the core
        decides: a drone on the ground is prepared, arms and takes off; one already in the air is resumed there."""
        ...

    def samples(self) -> list[PoseSample]:
        """Every drone's pose now where the back-end reads poses on demand (a simulator); [] where they arrive on
        their own, as `PoseSample`s in the inbox."""
        ...

    def execute(self, name: str, cmds: list[Command]) -> None:
        """Play the core's high-level commands on one drone, in order (nothing reaches a drone whose link is gone;
        only e-stops reach one `estop` latched)."""
        ...

    def estop(self, names: tuple[str, ...]) -> list[str]:
        """Stop these drones' motors now and latch them: no later command but an e-stop is sent. Returns the drones
        it reached (not those whose link is gone)."""
        ...

    def reopen(self, name: str) -> None:
        """Start an attempt to reopen a link that the back-end closed (the core's back-off says it is due) without
        waiting for it: `LinkBack` or `ReopenFailed` comes into the inbox. Never called for a back-end whose links
        never close."""
        ...

    def link_stats(self, name: str, hdr: Header, reconnects: int) -> LinkStats | None:
        """One drone's link statistics since the previous call (None where the back-end measures none)."""
        ...

    def close(self) -> None:
        """Close every link (a Crazyflie's: cflib sends a zero-thrust setpoint)."""
        ...


TEAM_STATE_HZ = 2.0
"""Rate of a drone's team state when nothing changes, on the drones' clock (simulated seconds for bridge-sim) [Hz]:
teammates plan on where a drone is and where it goes, which its goal and arrivals say at once; its pose in between
matters to them at this rate."""


@dataclass
class TeamStateTimer:
    """When a drone's team state is due: every `1 / hz` s, and at once when its mode, goal or arrival changed
    since the last one sent (pure; the drones' time passed in) [s]."""

    hz: float = TEAM_STATE_HZ
    sent: dict[str, tuple[float, tuple[str, int, bool]]] = field(default_factory=dict)

    def due(self, st: AgentState, wall_s: float) -> bool:
        """Whether `st` should go out as the drone's team state now (and if so, it counts as sent)."""
        mark = (st.mode, st.goal_id, st.at_goal)
        last = self.sent.get(st.agent)
        if last is not None and last[1] == mark and wall_s - last[0] < 1.0 / self.hz:
            return False
        self.sent[st.agent] = (wall_s, mark)
        return True


@dataclass(frozen=True)
class ServerSettings:
    """How a bridge server runs.

    Attributes:
        tick_hz: Rate of the decision loop (samples read on demand, the core's clock, reconnects), wall clock [Hz].
        state_hz: Agent-state publication rate, wall clock [Hz].
        land_wait_s: Longest wait for every drone to report landed before the links close, wall clock [s].
        link_hz: Link-statistics publication rate per drone [Hz] (0: none).
        first_sample_s: Longest wait for each drone's first pose sample before the start, wall clock [s] (0: none).
        land_on_signal: Land before closing also when a signal, not the mission's end, stopped the service (real
            drones; simulated ones end with the process, and a launcher gone or Ctrl-C wants it now).
    """

    tick_hz: float
    state_hz: float
    land_wait_s: float
    link_hz: float = 0.0
    first_sample_s: float = 0.0
    land_on_signal: bool = True


# ---------------------------------------------------------------------------------------------- the e-stop path
@dataclass
class EStopPath:
    """What the e-stop callback and the service loop share: the callback's flag and the states last published.

    Attributes:
        seen: Set by the callback; the loop applies the core's e-stop when it sees it.
        published: The last state published per drone (written by the loop, read by the callback).
    """

    seen: threading.Event = field(default_factory=threading.Event)
    published: dict[str, AgentState] = field(default_factory=dict)


def estop_now(backend: Backend, names: tuple[str, ...], transform: ArenaTransform, path: EStopPath, bus: Bus,
              item: Received[EStop], log: logging.Logger) -> bool:
    """The e-stop callback: every drone the back-end reaches stopped now, and their `estop` states published (once);
    returns False, so the loop also applies it to the core."""
    first = not path.seen.is_set()
    path.seen.set()
    reached = backend.estop(names)
    if first:
        age_ms = (time.time_ns() - item.msg.hdr.t_wall_ns) / 1e6
        poses = {s.name: s for s in backend.samples()}
        for n in reached:
            st = path.published.get(n)
            if st is None:
                continue
            update: dict[str, Any] = {"hdr": bus.stamp(), "mode": "estop", "at_goal": False}
            p = poses.get(n)
            if p is not None:  # where it stopped, not where it was at the last publication
                x, y, yaw = transform.to_map(p.x_m, p.y_m, p.yaw_rad)
                update |= {"x_m": x, "y_m": y, "z_m": p.z_m / transform.scale, "yaw_rad": yaw}
            bus.publish(Streams.STATE, st.model_copy(update=update), agent=n)
        log.warning("e-stop: %d drones stopped in the callback %.1f ms after it was sent (%s: %s)", len(reached),
                    age_ms, item.msg.hdr.sender, item.msg.reason)
    return False


# ---------------------------------------------------------------------------------------------- inbox items
def _execute_all(backend: Backend, cmds: Mapping[str, list[Command]]) -> None:
    for name, c in cmds.items():
        backend.execute(name, c)


def _on_sample(core: FleetCore, backend: Backend, s: PoseSample, now: float) -> None:
    backend.execute(s.name, core.on_sample(s.name, s.x_m, s.y_m, s.z_m, s.yaw_rad, s.vbat_v, now))


def _handle(core: FleetCore, backend: Backend, item: Received[object], clock: Clock, log: logging.Logger) -> None:
    """One inbox item (a bus message or a back-end event) to the core, and what it decides to the drones."""
    now = clock.of(item.t_s)
    match item.msg:
        case EStop():
            _execute_all(backend, core.emergency_stop(now))
        case PoseSample() as p:
            _on_sample(core, backend, p, now)
        case Goal() as g if g.agent in core.drones and goal_expired(g, time.time_ns()):
            log.warning("%s: goal %d refused: stale (%.1f s old)", g.agent, g.goal_id,
                        (time.time_ns() - g.hdr.t_wall_ns) / 1e9)
        case Goal(land=True) as g if g.agent in core.drones:
            log.warning("%s: landing on the arbiter's order (%s)", g.agent, g.reason)
            backend.execute(g.agent, core.land(g.agent, now))
        case Goal(takeoff=True) as g if g.agent in core.drones:
            log.warning("%s: taking off again on the arbiter's order (%s)", g.agent, g.reason)
            backend.execute(g.agent, core.take_off_again(g.agent, now))
        case Goal() as g if g.agent in core.drones:
            reason = core.on_goal(g.agent, g.x_m, g.y_m, g.yaw_rad, g.goal_id, now)
            if reason:
                log.warning("%s: goal %d refused: %s", g.agent, g.goal_id, reason)
        case LinkLost() as lost:
            core.on_link_lost(lost.name, lost.why, now, closed=True)
            due = core.drones[lost.name].reopen_at
            log.warning("%s: link lost: %s (cflib closed it%s)", lost.name, lost.why,
                        "" if due is None else f"; reopening it in {due - now:.1f} s")
        case LinkBack(name=name):
            backend.execute(name, core.on_link_back(name, now))
            log.warning("%s: link reopened (%d so far)", name, core.drones[name].reconnects)
        case MocapLost(name="*") as gone:
            log.error("motion capture gone: %s: landing every drone", gone.why)
            for n in core.names:
                backend.execute(n, core.on_mocap_lost(n, gone.why, now))
        case MocapLost() as lost_body:
            log.error("%s: motion capture lost: %s: landing", lost_body.name, lost_body.why)
            backend.execute(lost_body.name, core.on_mocap_lost(lost_body.name, lost_body.why, now))
        case MocapJump(name=name):
            core.on_mocap_jump(name, now)
        case ReopenFailed() as failed:
            core.on_reconnect_failed(failed.name, failed.why, now)
            log.info("%s: reopening the link failed: %s", failed.name, failed.why)
        case LandAll():
            _execute_all(backend, core.land_all(now))
        case Mission(state="complete"):
            _execute_all(backend, core.mission_complete(now))


def _reopen_due(core: FleetCore, backend: Backend, log: logging.Logger, now: float) -> None:
    for n in core.reconnects_due(now):
        log.info("%s: reopening its link", n)
        backend.reopen(n)


# ---------------------------------------------------------------------------------------------- landing, closing
def land_before_close(core: FleetCore, backend: Backend, rt: Runtime, log: logging.Logger, wait_s: float,
                      publish: Callable[[float, float], None] | None = None) -> None:
    """Land whatever is airborne and wait until every drone reports landed by its own estimate or is e-stopped
    (`FleetCore.not_down`), at most `wait_s` [wall clock s]; samples and link events are still handled, so a drone
    whose closed link comes back in that time lands too. Each drone still not down then is named in an error with
    what it reports (closing its link may stop its motors in the air).

    Args:
        publish: Called with (wall clock, core clock) every round, to publish the states when due (None: none).
    """
    clock = backend.clock
    t0 = time.monotonic()
    wall, now = t0, clock.of(t0)
    _execute_all(backend, core.land_all(now))
    while (core.not_down(now) or core.closed_links()) and wall < t0 + wait_s:
        for item in rt.drain(0.05):
            if isinstance(item.msg, BACKEND_EVENTS):
                _handle(core, backend, item, clock, log)
        wall = time.monotonic()
        now = clock.of(wall)
        for s in backend.samples():
            _on_sample(core, backend, s, now)
        _execute_all(backend, core.tick(now))
        _reopen_due(core, backend, log, now)
        if publish is not None:
            publish(wall, now)
    down = core.not_down(now)
    for n in core.names:
        if n not in down:
            log.info("%s: %s", n, "estop" if core.drones[n].fsm.state == State.ESTOP else "landed")
    for n, what in down.items():
        log.error("%s: not landed %.1f s after land-all (%s): closing its link anyway", n, wall - t0, what)


# ---------------------------------------------------------------------------------------------- the server
class BridgeServer:
    """A bridge service's life over one back-end: connect, start, the loop, land, close.

    Args:
        backend: The drones.
        core: The fleet core of the back-end's drones.
        rt: The service's runtime (inbox, bus, stop flag, the mission's end).
        log: The service's logger (so its lines keep the service's name).
        settings: Rates and waits.
        on_states: Called after each round of published states with the last state of every drone (bridge-sim
            keeps them in its black box).
    """

    def __init__(self, backend: Backend, core: FleetCore, rt: Runtime, log: logging.Logger, settings: ServerSettings,
                 on_states: Callable[[Mapping[str, AgentState]], None] | None = None) -> None:
        self.backend, self.core, self.rt, self.log, self.settings = backend, core, rt, log, settings
        self.on_states = on_states
        self.path = EStopPath()
        self._reported: dict[str, str] = {}
        self._next_pub = time.monotonic()
        self._team = TeamStateTimer()
        self._notes = NoteFilter()

    def run(self) -> int:
        """Fly the back-end's drones until stopped; 0, or 2 after a `SwarmError` (logged). The links are closed
        on the way out, whatever happens."""
        rt, names = self.rt, self.core.names
        try:
            self.backend.connect()
            self._first_samples()
            rt.subscribe_urgent(Streams.ESTOP, lambda item: estop_now(self.backend, names, self.core.fleet.transform,
                                                                      self.path, rt.bus, item, self.log))
            for stream in (Streams.GOAL, Streams.LAND_ALL, Streams.MISSION):
                rt.subscribe(stream)
            self.backend.start(self.core)
            rt.announce()
            for n in names:
                rt.bus.declare_alive("drone", n)
            self._loop()
            if self.settings.land_on_signal or rt.ended is not None:
                land_before_close(self.core, self.backend, rt, self.log, self.settings.land_wait_s,
                                  self._publish_due)
            return 0
        except SwarmError as e:
            self.log.error("%s", e)
            return 2
        finally:
            self.backend.close()

    def _first_samples(self) -> None:
        """Feed the core the drones' first pose samples (at most `first_sample_s`): whether each is in the air."""
        core, backend, clock = self.core, self.backend, self.backend.clock
        deadline = time.monotonic() + self.settings.first_sample_s
        while any(core.drones[n].fsm.pose is None for n in core.names) and time.monotonic() < deadline:
            for s in backend.samples():
                _on_sample(core, backend, s, clock())
            for item in self.rt.drain(0.05):
                _handle(core, backend, item, clock, self.log)

    def _loop(self) -> None:
        core, backend, rt, clock, log = self.core, self.backend, self.rt, self.backend.clock, self.log
        tick_s, links = 1.0 / self.settings.tick_hz, self.settings.link_hz > 0
        link_s = 1.0 / self.settings.link_hz if links else math.inf
        next_tick = self._next_pub = time.monotonic()
        next_link = next_tick if links else math.inf
        caught_up = False
        while not rt.stop.is_set():
            for item in rt.drain(max(0.0, min(next_tick, self._next_pub, next_link) - time.monotonic())):
                _handle(core, backend, item, clock, log)
            wall = time.monotonic()
            now = clock.of(wall)
            if self.path.seen.is_set() and not caught_up:  # the callback stopped the drones: the core follows at once
                caught_up = True
                _execute_all(backend, core.emergency_stop(now))
            if wall >= next_tick:
                next_tick = wall + tick_s
                for s in backend.samples():
                    _on_sample(core, backend, s, now)
                seen = core.n_events
                _execute_all(backend, core.tick(now))
                for _, n, what in core.events_since(seen):  # what the clock decided: telemetry timeouts, goals lost
                    log.info("%s: %s", n, what)
                _reopen_due(core, backend, log, now)
            if wall >= next_link:
                next_link = wall + link_s
                for n in core.names:
                    stats = backend.link_stats(n, rt.bus.stamp(), core.drones[n].reconnects)
                    if stats is not None:
                        rt.bus.publish(Streams.LINK, stats, agent=n)
            self._publish_due(wall, now)

    def _publish_due(self, wall: float, now: float) -> None:
        """Publish the fleet core's new notes, every drone's state if the state period is up, and its team state
        where that is due (`TEAM_STATE`: the teammates' planners read that one) [wall clock s; core clock s]."""
        core, bus = self.core, self.rt.bus
        if core.n_events != self._notes.seen:
            new = core.events_since(self._notes.seen)
            self._notes.seen = core.n_events
            for name, what in self._notes.due(new, wall):
                bus.publish(Streams.NOTE, DroneNote(hdr=bus.stamp(), agent=name, what=what), agent=name)
        if wall < self._next_pub:
            return
        self._next_pub = wall + 1.0 / self.settings.state_hz
        for n in self.core.names:
            st = self.core.state_of(n, now)
            if st is None:
                continue
            if st.mode != self._reported.get(n):
                self._reported[n] = st.mode
                self.log.info("%s: %s", n, st.mode)
            msg = st.agent_state(bus.stamp())
            self.path.published[n] = msg
            bus.publish(Streams.STATE, msg, agent=n)
            if self._team.due(msg, now):  # on the drones' clock: the rate planning needs is in their time
                bus.publish(Streams.TEAM_STATE, msg, agent=n)
        if self.on_states is not None and self.path.published:
            self.on_states(self.path.published)
