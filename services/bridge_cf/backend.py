"""bridge-crazyflie's back-end: one cflib link per Crazyflie, as the bridge server's `Backend`.

Connect: every link is opened in parallel (cflib's `Crazyflie.open_link` returns at once and downloads the TOCs on
the link's own threads, with a TOC cache, so a second start skips the download) and its pose log block started
(stateEstimate x/y/z/yaw + pm.vbat at the fleet's `log_period_ms`); a drone that does not connect within
`connect_timeout_s` fails the start, named. Start: once the server has the drones' first estimates, the drones on
the ground get the fleet file's firmware parameters, the high-level commander and a Kalman filter reset, then arm
and take off; a drone already in the air (the bridge restarted mid-mission) is resumed where its own estimate puts
it, hovering: no parameters, no estimator reset, no arming, no take-off (`FleetCore.start`).

Poses and link events arrive on cflib's threads and go into the runtime's inbox (`PoseSample`, `LinkLost`,
`LinkBack`, `ReopenFailed`, `services.bridge.server`); nothing is read on demand.

Reopen: when cflib closes a link (its link-error callback: `connection_lost`), the core plans attempts to reopen it
with back-off while the drone is `lost`, and the server calls `reopen`. Each attempt runs on a thread of its own:
cflib's `Crazyflie` is put back to disconnected without sending anything (its `close_link` would send a zero-thrust
setpoint to a drone that is still flying), `open_link` again (TOCs from the cache), and once fully connected the pose
log block is started again; the parameters, the estimator reset, arming and the take-off are not repeated.

E-stop: `estop` sends the supervisor e-stop packets to every drone whose link cflib has not closed and latches each
adapter (`CflibDrone.stop_motors`), on whatever thread calls it, without a lock (cflib's `send_packet` takes its
own).

Link statistics: each drone's ping round trips and packet rates (`services.bridge_cf.link_stats`) as a `LinkStats`.

Close: the links close in parallel (cflib's `close_link` sends a zero-thrust setpoint), at most 3 s each.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import replace
from typing import TYPE_CHECKING

from services.bridge.server import LinkBack, LinkLost, MonotonicClock, PoseSample, ReopenFailed
from services.bridge_cf.link_stats import LinkMeter, LinkSnapshot
from services.fleet.core import FleetCore
from services.fleet.fsm import Command
from services.fleet.settings import Fleet, ParamValue
from services.runtime import Runtime
from shared.errors import SwarmError
from shared.msgs.models import Header, LinkStats

if TYPE_CHECKING:
    from services.bridge_cf.mocap import MocapFeed
    from services.bridge_cf.service import BridgeCfSettings

log = logging.getLogger("marvel.bridge-cf")

MOCAP_SETTLE_S = 0.5
"""External poses a tracked drone gets after its estimator reset before it may take off [s]."""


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


def _prepare(core: FleetCore, links: dict[str, CfLink], fleet: Fleet, settings: BridgeCfSettings) -> None:
    """Firmware parameters and the estimator reset, on the drones on the ground only: a drone already in the air
    (this bridge restarted mid-mission) keeps its estimator and settings, or its position would jump. A tracked
    drone gets the motion capture's parameters first (the Kalman estimator, the trust in external poses); the
    fleet file's own win over them."""
    entries = {d.name: d for d in fleet.drones}
    for n, lk in links.items():
        if core.in_the_air(n):
            log.warning("%s: already in the air (its own estimate): resumed there, no reset, no take-off", n)
            lk.drone.prepare(reset_estimator=False)
            continue
        mocap = fleet.mocap.firmware_params(n) if fleet.mocap is not None else {}
        _set_firmware_params(lk, {**mocap, **entries[lk.name].firmware_params})  # before the estimator reset
        lk.drone.prepare(settings.reset_estimator)


class CfBackend:
    """Crazyflies over cflib (any link: radio, USB, or `udp://` for a simulator), one `CfLink` each [arena frame].

    Args:
        links: Every drone's link, made but not opened (the runtime's inbox is theirs to post into).
        fleet: The fleet file's contents.
        settings: The radio bridge's settings (connect and reopen timeouts, the estimator reset).
        post: The runtime's inbox, for the motion capture's faults (needed with a fleet that has `mocap`).
    """

    def __init__(self, links: dict[str, CfLink], fleet: Fleet, settings: BridgeCfSettings,
                 post: Callable[[object], None] | None = None) -> None:
        self.links, self.fleet, self.settings = links, fleet, settings
        self.clock = MonotonicClock()
        self.feed: MocapFeed | None = None
        if fleet.mocap is not None:
            from services.bridge_cf.mocap import MocapFeed

            senders = {n: lk.cf.extpos for n, lk in links.items() if n in fleet.mocap.bodies}
            self.feed = MocapFeed(replace(fleet.mocap, bodies={n: b for n, b in fleet.mocap.bodies.items()
                                                               if n in links}), senders, post or (lambda _m: None))

    def connect(self) -> None:
        """Open every link in parallel and start the pose logs (`SwarmError` naming the drones that failed); then
        the motion capture's feed, if the fleet has one."""
        t0 = time.monotonic()
        _connect_all(self.links, self.fleet, self.settings)
        log.info("connected %d drones in %.2f s", len(self.links), time.monotonic() - t0)
        if self.feed is not None:
            self.feed.start()

    def start(self, core: FleetCore) -> None:
        """Parameters and estimator reset on the ground, then each drone started by its first estimate: on the
        ground it arms and takes off, in the air it is resumed there (`FleetCore.start`). A tracked drone takes
        off only with recent external poses (the feed is given `MOCAP_SETTLE_S` after the reset for them)."""
        _prepare(core, self.links, self.fleet, self.settings)
        if self.feed is not None:
            time.sleep(MOCAP_SETTLE_S)  # the estimator converges on the external poses after its reset
            self.feed.wait_ready(MOCAP_SETTLE_S)
        now = self.clock()
        for n in core.names:
            why = self.feed.not_ready(n) if self.feed is not None and not core.in_the_air(n) else None
            self.execute(n, core.on_mocap_lost(n, why, now) if why else core.start(n, now))

    def samples(self) -> list[PoseSample]:
        """None read on demand: the pose log posts every sample into the inbox."""
        return []

    def execute(self, name: str, cmds: list[Command]) -> None:
        """Send one drone the commands (`CflibDrone.execute`: nothing once its link is lost)."""
        drone = self.links[name].drone
        for c in cmds:
            drone.execute(c)

    def estop(self, names: tuple[str, ...]) -> list[str]:
        """Supervisor e-stop packets to each of these drones whose link is up, adapters latched (any thread)."""
        return [n for n in names if self.links[n].drone.stop_motors()]

    def reopen(self, name: str) -> None:
        """An attempt to reopen the drone's closed link, on a thread of its own (`CfLink.reopen`)."""
        self.links[name].reopen(self.fleet.log_period_ms, self.settings.reopen_timeout_s)

    def link_stats(self, name: str, hdr: Header, reconnects: int) -> LinkStats | None:
        """The drone's link statistics since the previous call."""
        return self.links[name].stats(hdr, reconnects)

    def close(self) -> None:
        """Stop the motion capture's feed (its counts logged), then close every link, in parallel, waiting at most
        3 s for each."""
        if self.feed is not None:
            self.feed.stop()
            for n, (sent, jumps) in self.feed.counts().items():
                log.info("%s: %d external poses sent, %d jumps refused", n, sent, jumps)
            if self.feed.send_errors:
                log.warning("motion capture: %d external poses could not be sent (links closing)",
                            self.feed.send_errors)
        closers = [threading.Thread(target=lk.close, daemon=True) for lk in self.links.values()]
        for t in closers:
            t.start()
        for t in closers:
            t.join(3.0)
