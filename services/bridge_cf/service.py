"""bridge-crazyflie: the fleet of a `crazyflies.yaml` behind cflib; the same bus contract as bridge-sim.

In: `Streams.GOAL` (approved goals, map frame), `ESTOP`, `LAND_ALL`, `MISSION`. Out: `STATE` at
`state_hz` (map frame, from the drones' own state estimate), `LINK` at `link_hz` (each drone's ping round trips
and packet rates, `services.bridge_cf.link_stats`), one liveliness token per drone.

Start-up: the fleet file (ours, or Crazyswarm2's `crazyflies.yaml`) is read and its radio plan checked
(`check_fleet`: the loader's notes and the plan's warnings are logged; duplicate addresses refuse the start). Every
drone is then connected in parallel (cflib `Crazyflie.open_link` returns at once and downloads the TOCs on the
link's own threads, with a TOC cache, so a second start skips the download) and its pose log block started
(stateEstimate x/y/z/yaw + pm.vbat at `log_period_ms`). Once each drone's first estimate is in (at most
`first_estimate_s`), the drones on the ground get the fleet file's firmware parameters, the high-level commander
and a Kalman filter reset, then arm and take off together; a drone already in the air (the bridge restarted
mid-mission) is resumed where its own estimate puts it, hovering: no parameters, no estimator reset, no arming, no
take-off (`FleetCore.start`). A drone that does not connect within `connect_timeout_s` ends the service with exit
code 2 and names it. On SIGINT/SIGTERM the bridge lands what is airborne and closes the links only once every
drone reports landed by its own estimate (low and still) or is e-stopped, at most the landing time plus
`LAND_WAIT_EXTRA_S`; a drone still not down is named in an error with what it reports (closing a link sends
cflib's zero-thrust setpoint).

Several radios: cflib runs one thread per Crazyradio and one per link (`services.bridge_cf.radio_plan`), so links
on `radio://0/...` and `radio://1/...` connect and exchange packets in parallel. This loop only hands each packet to
its link's one-packet queue. Several bridges can also share a fleet: each one flies its own fleet file (a subset,
e.g. one per radio host) under its own `--instance`, and no drone can be flown by two of them (each drone's
liveliness token is unique).

The decisions (geofence, link loss, reconnects, battery, at_goal) are in `services.fleet.core`, the flight state
machine in `services.fleet.fsm`; this module only moves events between cflib, Zenoh and the core.

Reconnect: when cflib closes a link (its link-error callback: `connection_lost`), the core plans attempts to reopen
it with back-off (`services.fleet.core.Backoff`: 0.5 s, doubling to 4 s) while the drone is `lost`. Each attempt runs
on a thread of its own: cflib's `Crazyflie` is put back to disconnected without sending anything (its `close_link`
would send a zero-thrust setpoint to a drone that is still flying), `open_link` again (TOCs from the cache), and
once fully connected the pose log block is started again; the parameters, the estimator reset, arming and the
take-off are not repeated. `LinkBack` or `ReopenFailed` goes to the loop, and the core lets the drone rejoin with its
next telemetry sample.

Decisions (the e-stop path):
* An e-stop is handled on the Zenoh callback thread that receives it (`Runtime.subscribe_urgent`), without the
  core and without a lock: the supervisor e-stop packets go to every drone whose link cflib has not closed (the
  core's own choice, `FleetCore.emergency_stop`), each drone's adapter latches (no later command but an e-stop
  is sent), and the drones' last states go out again as `estop`. Nothing the service loop does (a long event, a
  blocked publish, a thread pushed off the CPU) can delay it. The message then also goes into the inbox, so the
  loop brings the core to the same state (its FSM, one more round of packets); the loop also catches up as soon
  as it sees the callback's flag, before its next tick or publication. Repeated e-stops (the arbiter relays a
  latched one every second) send the packets again but are logged and published once.
* The bridge runs under SCHED_RR (`priority.raise_priority`) where that is permitted (root, CAP_SYS_NICE or an
  rtprio limit), so busy processes at normal priority on the same cores do not delay it; otherwise it logs that
  it kept normal priority. `--no-realtime` (or MARVEL_PRIORITY=0 in its environment) keeps normal priority.
* Each e-stop is logged with how long after its sender's wall-clock stamp the packets were out.
"""

from __future__ import annotations

import argparse
import logging
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

from services.bridge_cf.link_stats import LinkMeter, LinkSnapshot
from services.bridge_cf.radio_plan import read_checked
from services.fleet.core import FleetCore
from services.fleet.fsm import Command
from services.fleet.settings import Fleet, ParamValue
from services.priority import RT_PRIORITY, priority_levers_on, raise_priority
from services.runtime import Received, Runtime, service_runtime
from shared.bus.keys import check_id
from shared.bus.streams import Streams
from shared.bus.zenoh_bus import Bus, BusSettings
from shared.errors import SwarmError
from shared.msgs.models import AgentState, EStop, Goal, Header, LandAll, LinkStats, Mission, goal_expired
from shared.options import add_options, from_options, option

log = logging.getLogger("marvel.bridge-cf")


@dataclass(frozen=True)
class PoseSample:
    """A drone's pose log sample, as its cflib callback posts it [arena frame, m / rad; battery V]."""

    name: str
    x_m: float
    y_m: float
    z_m: float
    yaw_rad: float
    vbat_v: float | None


@dataclass(frozen=True)
class LinkLost:
    """cflib closed or lost a drone's link."""

    name: str
    why: str


@dataclass(frozen=True)
class LinkBack:
    """A closed link was reopened (fully connected, pose log started again)."""

    name: str


@dataclass(frozen=True)
class ReopenFailed:
    """An attempt to reopen a closed link failed."""

    name: str
    why: str


@dataclass(frozen=True)
class BridgeCfSettings:
    """Settings of the radio bridge.

    Attributes:
        fleet_path: The fleet file (deploy/crazyflies.yaml format, or Crazyswarm2's crazyflies.yaml).
        agents: Drones of the fleet this bridge flies (empty: all).
        instance: This bridge's instance id (`bridge/<instance>` on the bus, and in the secure profile): one per
            bridge when several fly parts of one fleet (one per radio host).
        cache_dir: cflib TOC cache folder.
        connect_timeout_s: Longest wait for one drone's link and TOCs [s].
        state_hz: Agent-state publication rate [Hz].
        link_hz: Link-statistics publication rate per drone [Hz].
        reopen_timeout_s: Longest wait for one attempt to reopen a closed link [s] (then it counts as failed).
        tick_hz: Rate of the decision loop (timeouts, waiting goals, reconnects) [Hz].
        reset_estimator: Reset the Kalman filter after connecting (positioning decks).
        realtime: Run under SCHED_RR where permitted (default: on unless MARVEL_PRIORITY=0).
        rt_priority: Its real-time priority (1..99).
        first_estimate_s: Longest wait for each drone's first pose sample after connecting [s]: a drone already
            in the air (this bridge restarted mid-mission) is resumed there, not taken off.
    """

    fleet_path: str = option(flag="--crazyflies", help="fleet file: deploy/crazyflies.yaml's format, or "
                             "Crazyswarm2's crazyflies.yaml (`marvel fleet check FILE` shows its radio plan)")
    agents: tuple[str, ...] = option((), flag="--agents", help="comma-separated subset of the fleet (default: all)")
    instance: str = option("crazyflie", flag="--instance", help="this bridge's instance id, one per bridge when "
                           "several fly parts of one fleet (e.g. one per radio host, each with its own --crazyflies)")
    cache_dir: str = option("runs/cf-toc-cache", flag="--cache-dir", help="cflib TOC cache folder")
    connect_timeout_s: float = option(20.0, flag="--connect-timeout", help="longest wait for one link", unit="s")
    state_hz: float = option(20.0, flag="--state-hz", help="agent-state rate", unit="Hz")
    link_hz: float = option(1.0, flag="--link-hz", help="link-statistics rate per drone", unit="Hz")
    reopen_timeout_s: float = option(5.0, flag="--reopen-timeout", help="longest wait for one attempt to reopen a "
                                     "closed link", unit="s")
    tick_hz: float = option(50.0, flag="--tick-hz", help="rate of the decision loop", unit="Hz")
    reset_estimator: bool = option(True, flag="--no-estimator-reset", help="skip the Kalman reset after connecting")
    realtime: bool = option(flag="--no-realtime", factory=priority_levers_on,
                            help="keep normal priority (default: SCHED_RR where permitted, unless MARVEL_PRIORITY=0)")
    rt_priority: int = option(RT_PRIORITY, flag="--rt-priority", help="SCHED_RR priority (1..99)")
    first_estimate_s: float = option(2.0, flag="--first-estimate", help="longest wait for each drone's first pose "
                                     "after connecting (one in the air is resumed there)", unit="s")


def _short(msg: str) -> str:
    """cflib's error text on one line (its first two lines; it appends a traceback)."""
    return " ".join(" ".join(msg.strip().splitlines()[:2]).split())[:160]


class CfLink:
    """One drone's cflib objects, callbacks posting into the runtime's inbox."""

    def __init__(self, name: str, uri: str, rt: Runtime, cache_dir: str) -> None:
        from cflib.crazyflie import Crazyflie

        from services.bridge_cf.drone import CflibDrone

        self.name, self.uri = name, uri
        self.connected = threading.Event()
        """Set when an open (or reopen) attempt ends: fully connected, failed or lost half-way (`failed`)."""
        self.failed = ""
        self.closing = threading.Event()
        self.cf = Crazyflie(rw_cache=cache_dir) if cache_dir else Crazyflie()
        self.meter = LinkMeter()
        self._vbat: float | None = None
        self.drone = CflibDrone(self.cf, self._pose, lambda why: rt.post(LinkLost(name, _short(why))), self._battery,
                                self.meter)
        self.cf.fully_connected.add_callback(lambda _uri: self.connected.set())
        self.cf.connection_failed.add_callback(self._failed)
        self.cf.connection_lost.add_callback(self._failed)
        self._rt = rt
        self._reopener: threading.Thread | None = None

    def _failed(self, _uri: str, msg: str) -> None:
        self.failed = _short(msg) or "failed"
        self.connected.set()

    def _battery(self, volts: float) -> None:
        self._vbat = volts

    def _pose(self, x: float, y: float, z: float, yaw_rad: float, _t_ms: int) -> None:
        self._rt.post(PoseSample(self.name, x, y, z, yaw_rad, self._vbat))

    def open(self) -> None:
        self.cf.open_link(self.uri)

    def reopen(self, log_period_ms: int, timeout_s: float) -> None:
        """Reopen the link cflib closed, on a thread of its own; posts `LinkBack` or `ReopenFailed`."""
        self._reopener = threading.Thread(target=self._reopen, args=(log_period_ms, timeout_s),
                                          name=f"reopen-{self.name}", daemon=True)
        self._reopener.start()

    def _reopen(self, log_period_ms: int, timeout_s: float) -> None:
        try:
            self._reset()
            self.connected.clear()
            self.failed = ""
            self.cf.open_link(self.uri)
            if not self.connected.wait(timeout_s) or self.failed or self.closing.is_set():
                why = self.failed or ("the bridge is closing" if self.closing.is_set()
                                      else f"not connected within {timeout_s:g} s")
                self._reset()
                self._rt.post(ReopenFailed(self.name, why))
                return
            self.drone.start_pose_log(log_period_ms, battery=True)  # no prepare(): the drone is still in the air
            self.drone.link_back()
            self._rt.post(LinkBack(self.name))
        except Exception as e:  # noqa: BLE001 - whatever breaks an attempt makes it one failed attempt
            try:
                self._reset()
            finally:
                self._rt.post(ReopenFailed(self.name, f"{type(e).__name__}: {e}"))

    def _reset(self) -> None:
        """cflib's `Crazyflie` back to disconnected without a packet: `close_link` sends a zero-thrust setpoint
        while a link is open (it would stop a drone that still hears us), so the driver is closed and dropped
        first; `close_link` then clears cflib's state (pending answers, its packet thread) and sends nothing."""
        link = self.cf.link
        if link is not None:
            self.cf.link = None
            link.close()
        self.cf.close_link()

    def close(self) -> None:
        self.closing.set()
        self.connected.set()  # ends an attempt's wait: it puts cflib back to disconnected, sending nothing
        if self._reopener is not None:
            self._reopener.join(1.0)
        try:
            self.cf.close_link()
        except Exception as e:  # noqa: BLE001 - closing must not stop the others from closing
            log.warning("%s: close failed: %s", self.name, e)

    def stats(self, hdr: Header, reconnects: int) -> LinkStats:
        """The link's statistics message (the meter's figures since the previous one)."""
        return link_stats(hdr, self.name, self.meter.snapshot(), not self.drone.lost.is_set(), reconnects)


def link_stats(hdr: Header, name: str, snap: LinkSnapshot, up: bool, reconnects: int) -> LinkStats:
    """The `LinkStats` message of one drone's meter snapshot."""
    q = snap.link_quality_pct
    return LinkStats(hdr=hdr, agent=name, up=up, rtt_ms=list(snap.rtt_ms), latency_p50_ms=snap.latency_p50_ms,
                     latency_p95_ms=snap.latency_p95_ms, telemetry_hz=snap.telemetry_hz, rx_hz=snap.rx_hz,
                     tx_hz=snap.tx_hz, link_quality_pct=None if q is None else min(100.0, max(0.0, q)),
                     uplink_rate_hz=snap.uplink_rate_hz, downlink_rate_hz=snap.downlink_rate_hz,
                     reconnects=reconnects)


@dataclass
class EStopPath:
    """What the e-stop callback and the service loop share: the callback's flag and the states last published.

    Attributes:
        seen: Set by the callback; the loop applies the core's e-stop when it sees it.
        published: The last state published per drone (written by the loop, read by the callback).
    """

    seen: threading.Event = field(default_factory=threading.Event)
    published: dict[str, AgentState] = field(default_factory=dict)


def estop_now(links: dict[str, CfLink], path: EStopPath, bus: Bus, item: Received[EStop]) -> bool:
    """The e-stop callback: supervisor e-stop packets to every drone whose link is up, now, and their `estop`
    states published (once); returns False, so the loop also applies it to the core."""
    first = not path.seen.is_set()
    path.seen.set()
    sent = [n for n, lk in links.items() if lk.drone.stop_motors()]
    if first:
        age_ms = (time.time_ns() - item.msg.hdr.t_wall_ns) / 1e6
        for n in sent:
            st = path.published.get(n)
            if st is not None:
                estop = st.model_copy(update={"hdr": bus.stamp(), "mode": "estop", "at_goal": False})
                bus.publish(Streams.STATE, estop, agent=n)
        log.warning("e-stop: %d drones stopped in the callback %.1f ms after it was sent (%s: %s)", len(sent), age_ms,
                    item.msg.hdr.sender, item.msg.reason)
    return False


def check_fleet(path: str) -> Fleet:
    """Read the fleet file (either format) and check its radio plan. The loader's notes (info or warning) and the
    plan (each radio and its drones; its warnings as warnings) are logged, one line each.

    Raises:
        SwarmError: the file cannot be used, or the plan has errors (two drones on one channel, rate and address,
            or one URI twice): the bridge refuses to start.
    """
    loaded, plan = read_checked(path)
    for note in loaded.notes:
        (log.warning if note.level == "warning" else log.info)("%s: %s", path, note.text)
    for line in plan.lines():
        (log.warning if line.startswith("warning: ") else log.info)("radio plan: %s", line.removeprefix("warning: "))
    return loaded.fleet


def _set_firmware_params(lk: CfLink, params: Mapping[str, ParamValue]) -> None:
    """The fleet file's firmware parameters on one drone, each set or skipped one logged."""
    done, skipped = lk.drone.set_firmware_params(params)
    for name in done:
        log.info("%s: firmware parameter %s = %s", lk.name, name, params[name])
    for name, why in skipped:
        log.warning("%s: firmware parameter %s not set: %s", lk.name, name, why)


def _connect_all(links: dict[str, CfLink], fleet: Fleet, settings: BridgeCfSettings) -> None:
    """Open every link in parallel (`open_link` returns at once) and start each pose log; raises SwarmError naming
    the drones that failed."""
    for lk in links.values():
        lk.open()
    deadline = time.monotonic() + settings.connect_timeout_s
    late = f"no connection within {settings.connect_timeout_s:g} s"
    bad = [f"{lk.name} ({lk.uri}): {lk.failed or late}" for lk in links.values()
           if not lk.connected.wait(max(0.0, deadline - time.monotonic())) or lk.failed]
    if bad:
        raise SwarmError("could not connect: " + "; ".join(bad))
    for lk in links.values():
        lk.drone.start_pose_log(fleet.log_period_ms, battery=True)


def _first_estimates(core: FleetCore, links: dict[str, CfLink], rt: Runtime, timeout_s: float) -> None:
    """Feed the core the drones' first pose samples (at most `timeout_s`): whether each is already in the air."""
    deadline = time.monotonic() + timeout_s
    while any(core.drones[n].fsm.pose is None for n in core.names) and time.monotonic() < deadline:
        for item in rt.drain(0.05):
            _handle(core, links, item)


def _prepare(core: FleetCore, links: dict[str, CfLink], fleet: Fleet, settings: BridgeCfSettings) -> None:
    """Firmware parameters and the estimator reset, on the drones on the ground only: a drone already in the air
    (this bridge restarted mid-mission) keeps its estimator and settings, or its position would jump."""
    entries = {d.name: d for d in fleet.drones}
    for n, lk in links.items():
        if core.in_the_air(n):
            log.warning("%s: already in the air (its own estimate): resumed there, no reset, no take-off", n)
            lk.drone.prepare(reset_estimator=False)
            continue
        _set_firmware_params(lk, entries[lk.name].firmware_params)  # before the estimator reset
        lk.drone.prepare(settings.reset_estimator)


def main(settings: BridgeCfSettings, bus_settings: BusSettings, stop: threading.Event | None = None) -> int:
    """Fly the fleet until stopped."""
    import cflib.crtp

    logging.getLogger("cflib").setLevel(logging.WARNING)  # cflib logs every connection step at INFO
    log.info("%s", raise_priority(settings.rt_priority) if settings.realtime else "real-time priority off")
    fleet = check_fleet(settings.fleet_path)
    core = FleetCore(fleet, settings.agents)
    uris = {d.name: d.uri for d in fleet.drones}
    links: dict[str, CfLink] = {}
    path = EStopPath()
    unique = tuple(("drone", n) for n in core.names)
    with service_runtime(bus_settings, "bridge", check_id(settings.instance, "bridge instance"), stop,
                         unique=unique) as rt:
        bus = rt.bus
        try:
            cflib.crtp.init_drivers()
            Path(settings.cache_dir).mkdir(parents=True, exist_ok=True)
            links = {n: CfLink(n, uris[n], rt, settings.cache_dir) for n in core.names}
            t0 = time.monotonic()
            _connect_all(links, fleet, settings)
            log.info("connected %d drones in %.2f s", len(links), time.monotonic() - t0)
            _first_estimates(core, links, rt, settings.first_estimate_s)
            _prepare(core, links, fleet, settings)
            rt.subscribe_urgent(Streams.ESTOP, lambda item: estop_now(links, path, bus, item))
            for stream in (Streams.GOAL, Streams.LAND_ALL, Streams.MISSION):
                rt.subscribe(stream)
            now = time.monotonic()
            for n in core.names:
                _send(links, n, core.start(n, now))
            rt.announce()
            for n in core.names:
                bus.declare_alive("drone", n)
            _loop(core, links, bus, rt, settings, path)
            _land_before_exit(core, links, rt, fleet, settings)
            return 0
        except SwarmError as e:
            log.error("%s", e)
            return 2
        finally:
            closers = [threading.Thread(target=lk.close, daemon=True) for lk in links.values()]
            for t in closers:
                t.start()
            for t in closers:
                t.join(3.0)


def _send(links: dict[str, CfLink], name: str, cmds: list[Command]) -> None:
    for c in cmds:
        links[name].drone.execute(c)


def _handle(core: FleetCore, links: dict[str, CfLink], item: Received[object]) -> None:
    t = item.t_s
    match item.msg:
        case EStop():
            for n, cmds in core.emergency_stop(t).items():
                _send(links, n, cmds)
        case PoseSample() as p:
            _send(links, p.name, core.on_sample(p.name, p.x_m, p.y_m, p.z_m, p.yaw_rad, p.vbat_v, t))
        case Goal() as g if g.agent in core.drones and goal_expired(g, time.time_ns()):
            log.warning("%s: goal %d refused: stale (%.1f s old)", g.agent, g.goal_id,
                        (time.time_ns() - g.hdr.t_wall_ns) / 1e9)
        case Goal(land=True) as g if g.agent in core.drones:
            log.warning("%s: landing on the arbiter's order (%s)", g.agent, g.reason)
            _send(links, g.agent, core.land(g.agent, t))
        case Goal(takeoff=True) as g if g.agent in core.drones:
            log.warning("%s: taking off again on the arbiter's order (%s)", g.agent, g.reason)
            _send(links, g.agent, core.take_off_again(g.agent, t))
        case Goal() as g if g.agent in core.drones:
            reason = core.on_goal(g.agent, g.x_m, g.y_m, g.yaw_rad, g.goal_id, t)
            if reason:
                log.warning("%s: goal %d refused: %s", g.agent, g.goal_id, reason)
        case LinkLost() as lost:
            core.on_link_lost(lost.name, lost.why, t, closed=True)
            due = core.drones[lost.name].reopen_at
            log.warning("%s: link lost: %s (cflib closed it%s)", lost.name, lost.why,
                        "" if due is None else f"; reopening it in {due - t:.1f} s")
        case LinkBack(name=name):
            _send(links, name, core.on_link_back(name, t))
            log.warning("%s: link reopened (%d so far)", name, core.drones[name].reconnects)
        case ReopenFailed() as failed:
            core.on_reconnect_failed(failed.name, failed.why, t)
            log.info("%s: reopening the link failed: %s", failed.name, failed.why)
        case LandAll():
            for n, cmds in core.land_all(t).items():
                _send(links, n, cmds)
        case Mission(state="complete"):
            for n, cmds in core.mission_complete(t).items():
                _send(links, n, cmds)


def _loop(core: FleetCore, links: dict[str, CfLink], bus: Bus, rt: Runtime, settings: BridgeCfSettings,
          path: EStopPath) -> None:
    tick, publish, link_period = 1.0 / settings.tick_hz, 1.0 / settings.state_hz, 1.0 / settings.link_hz
    next_tick = next_pub = next_link = time.monotonic()
    reported: dict[str, str] = {}
    caught_up = False
    while not rt.stop.is_set():
        for item in rt.drain(max(0.0, min(next_tick, next_pub, next_link) - time.monotonic())):
            _handle(core, links, item)
        now = time.monotonic()
        if path.seen.is_set() and not caught_up:  # the callback stopped the drones: the core follows at once
            caught_up = True
            for n, cmds in core.emergency_stop(now).items():
                _send(links, n, cmds)
        if now >= next_tick:
            next_tick = now + tick
            seen = core.n_events
            for n, cmds in core.tick(now).items():
                _send(links, n, cmds)
            for _, n, what in core.events_since(seen):  # what the clock decided: telemetry timeouts, goals lost
                log.info("%s: %s", n, what)
            _reopen_due(core, links, settings, now)
        if now >= next_link:
            next_link = now + link_period
            for n in core.names:
                bus.publish(Streams.LINK, links[n].stats(bus.stamp(), core.drones[n].reconnects), agent=n)
        if now >= next_pub:
            next_pub = now + publish
            for n in core.names:
                st = core.state_of(n, now)
                if st is None:
                    continue
                if st.mode != reported.get(n):
                    reported[n] = st.mode
                    log.info("%s: %s", n, st.mode)
                msg = st.agent_state(bus.stamp())
                path.published[n] = msg
                bus.publish(Streams.STATE, msg, agent=n)


def _reopen_due(core: FleetCore, links: dict[str, CfLink], settings: BridgeCfSettings, now: float) -> None:
    for n in core.reconnects_due(now):
        log.info("%s: reopening its link", n)
        links[n].reopen(core.fleet.log_period_ms, settings.reopen_timeout_s)


LAND_WAIT_EXTRA_S = 4.0
"""`_land_before_exit` waits at most the landing time plus this for every drone to report landed [s] (the launcher
gives the bridge its grace, 4 s, plus the landing time plus 3 s before SIGKILL)."""


def _land_before_exit(core: FleetCore, links: dict[str, CfLink], rt: Runtime, fleet: Fleet,
                      settings: BridgeCfSettings) -> None:
    """Land whatever is airborne and wait until every drone reports landed by its own estimate or is e-stopped
    (`FleetCore.not_down`), at most the landing time plus `LAND_WAIT_EXTRA_S`; a drone whose closed link comes back
    in that time lands too. A drone still not down then is named in an error with what it reports: closing its
    link sends a zero-thrust setpoint (cflib's `close_link`)."""
    now = time.monotonic()
    for n, cmds in core.land_all(now).items():
        _send(links, n, cmds)
    deadline = now + fleet.flight.land_s + LAND_WAIT_EXTRA_S
    while (core.not_down(now) or core.closed_links()) and now < deadline:
        for item in rt.drain(0.05):
            if isinstance(item.msg, (PoseSample, LinkLost, LinkBack, ReopenFailed)):
                _handle(core, links, item)
        now = time.monotonic()
        for n, cmds in core.tick(now).items():
            _send(links, n, cmds)
        _reopen_due(core, links, settings, now)
    for n in core.names:
        if n not in core.not_down(now):
            log.info("%s: %s", n, "estop" if core.drones[n].fsm.state == "estop" else "landed")
    for n, what in core.not_down(now).items():
        log.error("%s: not landed %.1f s after land-all (%s): closing its link anyway", n,
                  now - deadline + fleet.flight.land_s + LAND_WAIT_EXTRA_S, what)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """CLI options of the radio bridge (from `BridgeCfSettings`)."""
    add_options(p, BridgeCfSettings)


def settings_from(args: argparse.Namespace) -> BridgeCfSettings:
    """Settings from parsed CLI options."""
    return from_options(BridgeCfSettings, args)
