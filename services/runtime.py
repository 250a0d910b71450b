"""The skeleton every service process shares: its bus, uniqueness check, liveliness, signals, typed inbox,
heartbeats and close, in one context manager.

    def main(settings, bus_settings, stop=None) -> int:
        with service_runtime(bus_settings, "arbiter", "main", stop) as rt:
            rt.subscribe(Streams.INTENT)              # Zenoh callbacks only post into the inbox
            rt.announce()                             # liveliness token: "I am up and listening"
            while not rt.stop.is_set():
                for item in rt.drain(0.2):            # Received(msg=..., t_s=...)
                    match item.msg:
                        case Intent() as it: ...
        return 0

`stop` lets tests and the launcher end a service; SIGINT, SIGTERM and the run's `MissionEnd` (sent by the launcher
that ends the mission, on any host) set it too.

The safety path (optional): `rt.subscribe_urgent(Streams.ESTOP, handler)` runs `handler` on the Zenoh callback
thread the moment the message arrives, instead of queueing it behind the service loop.

Decisions (the urgent path):
* The handler runs on Zenoh's thread, so it must be short and touch only what is safe from another thread (the
  bridges: thread-safe drone adapters and a flag, never the fleet core, and no lock the loop may hold); an item
  it does not handle (returns False), or whose handler raises, goes into the inbox as with `subscribe`: the
  loop is the fallback, never bypassed.
* Real-time priority (`services.priority`): the bridges call `raise_priority()` before the runtime opens the
  bus, so that Zenoh's threads inherit it.
"""

from __future__ import annotations

import gc
import logging
import queue
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

from shared.bus.streams import Stream, Streams
from shared.bus.zenoh_bus import Bus, BusSettings
from shared.coord.liveness import PeerWatch
from shared.msgs.codec import HeaderStamper
from shared.msgs.models import Heartbeat, MissionEnd

INBOX_SIZE = 10_000
log = logging.getLogger("marvel.runtime")
GIL_SWITCH_S = 0.0005
"""Python's GIL hand-over interval in services (default 5 ms): a message's callback thread must not wait a whole
default interval behind the busy service loop."""

E = TypeVar("E")


@dataclass(frozen=True)
class Received(Generic[E]):
    """One inbox item: a decoded message (or a service's own event dataclass) and when it arrived.

    Attributes:
        msg: The message model instance or event.
        t_s: Arrival time on the runtime's monotonic clock [s].
    """

    msg: E
    t_s: float


class Runtime:
    """Inbox, heartbeat, liveliness and stop flag of one service instance.

    Args:
        bus: The service's bus.
        stop: Set to end the service; created here if None.
        clock: Monotonic clock [s] (injected for tests).
    """

    def __init__(self, bus: Bus, stop: threading.Event | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        sys.setswitchinterval(GIL_SWITCH_S)
        self.bus = bus
        self.stop = stop or threading.Event()
        self.clock = clock
        self.inbox: queue.Queue[Received[Any]] = queue.Queue(INBOX_SIZE)
        self.dropped = 0
        self.errors = 0
        """Failures of the service's own work (counted by the service; sent in every heartbeat)."""
        self.decisions = 0
        """Units of work done (counted by the service; sent in every heartbeat)."""
        self.ended: MissionEnd | None = None
        """The `MissionEnd` that stopped this service, if one did."""
        self.also: dict[str, HeaderStamper] = {}
        """Further instances of this service's role that this process serves (`serve_also`), with their stampers."""
        self.counts: dict[str, tuple[int, int]] = {}
        """(errors, decisions) of each of `also` (set by the service; sent in their heartbeats)."""
        self._loops = 0
        self._last_hb = -1e9
        self._hb_loops = 0

    def install_signals(self) -> None:
        """SIGINT and SIGTERM set the stop flag (main thread only)."""
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, lambda *_: self.stop.set())

    def post(self, msg: object) -> None:
        """Hand a message or event to the service loop (called from Zenoh or driver callback threads)."""
        try:
            self.inbox.put_nowait(Received(msg, self.clock()))
        except queue.Full:
            self.dropped += 1

    def on_mission_end(self, msg: MissionEnd, run_id: str | None) -> None:
        """Stop when this service's run ended (any run of the mission when `run_id` is None)."""
        if run_id is None or msg.run_id == run_id:
            self.ended = msg
            self.stop.set()

    def subscribe(self, stream: Stream[Any], **parts: str) -> None:
        """Post every valid message of `stream` (key parts not given: all) into the inbox."""
        self.bus.subscribe(stream, lambda msg, _key: self.post(msg), **parts)

    def subscribe_urgent(self, stream: Stream[Any], handler: Callable[[Received[Any]], bool], **parts: str) -> None:
        """Call `handler(item)` on the Zenoh callback thread as soon as a valid message of `stream` arrives (the
        safety path: it does not wait for the service loop). Items the handler returns False for, and items whose
        handler raised (logged), are posted into the inbox as `subscribe` does."""
        def on_msg(msg: Any, _key: str) -> None:
            item = Received(msg, self.clock())
            try:
                if handler(item):
                    return
            except Exception:  # logged, and the loop still gets the message: it is the fallback
                log.exception("urgent handler of %s failed; the service loop takes the message", stream.name)
            try:
                self.inbox.put_nowait(item)
            except queue.Full:
                self.dropped += 1

        self.bus.subscribe(stream, on_msg, **parts)

    def announce(self) -> None:
        """Declare this instance's liveliness token (once it listens; others wait for it), and those of `also`."""
        self.bus.claim(unique=False)
        for instance in self.also:
            self.bus.declare_alive(self.bus.role, instance)

    def serve_also(self, instance: str) -> HeaderStamper:
        """Serve a further instance of this role from this process (a planner process that plans for several
        drones): `announce` declares its liveliness token and every heartbeat goes out for it too, from the stamper
        returned (its messages' sender, `<role>-<instance>`). Check it is free first (`service_runtime`'s
        `unique`)."""
        stamp = HeaderStamper(f"{self.bus.role}-{instance}"[:32])
        self.also[instance] = stamp
        return stamp

    def next(self, timeout_s: float) -> Received[Any] | None:
        """The next inbox item, or None after `timeout_s`; also sends the heartbeat when due."""
        self._loops += 1
        self.heartbeat()
        try:
            return self.inbox.get(timeout=max(timeout_s, 0.0))
        except queue.Empty:
            return None

    def tick(self) -> None:
        """Count a unit of the loop's work done between two `next` calls (one decision of several in a long loop
        body) as progress, and send the heartbeat when due: a loop that works on is not taken for a hung one."""
        self._loops += 1
        self.heartbeat()

    def drain(self, timeout_s: float) -> list[Received[Any]]:
        """Everything in the inbox (waiting up to `timeout_s` for the first item); also sends the heartbeat."""
        first = self.next(timeout_s)
        if first is None:
            return []
        items = [first]
        while True:
            try:
                items.append(self.inbox.get_nowait())
            except queue.Empty:
                return items

    def heartbeat(self, period_s: float = 0.5) -> None:
        """Publish the application heartbeat once per period. Watchers call a peer lost after 2.5 s without one
        (`shared.coord.liveness.PeerWatch`): at 2 Hz a lossy link must drop 4 in a row to fake a loss (with a 1 Hz
        heartbeat and a 3 s timeout 2 drops did: 2-4 false alarms per mission with 5 % drops on every stream)."""
        now = self.clock()
        if now - self._last_hb < period_s:
            return
        dt = now - self._last_hb
        hz = (self._loops - self._hb_loops) / dt if self._last_hb > 0 else 0.0
        self._last_hb, self._hb_loops = now, self._loops
        b = self.bus
        b.publish(Streams.HEARTBEAT, Heartbeat(hdr=b.stamp(), role=b.role, ok=True, loop_hz=float(hz),
                                               rejected=b.rejections.total + self.dropped, progress=self._loops,
                                               errors=self.errors, decisions=self.decisions),
                  role=b.role, instance=b.instance)
        for instance, stamp in self.also.items():  # the process's rejections count once, in its own heartbeat
            errors, decisions = self.counts.get(instance, (0, 0))
            b.publish(Streams.HEARTBEAT, Heartbeat(hdr=stamp(), role=b.role, ok=True, loop_hz=float(hz),
                                                   rejected=0, progress=self._loops, errors=errors,
                                                   decisions=decisions), role=b.role, instance=instance)


def freeze_startup_objects() -> None:
    """Move every object alive now (modules, classes, the libraries' tables: tens of thousands) out of the garbage
    collector's reach. Otherwise each full collection walks them all, a pause of about 10 ms at a random moment
    in every service (measured on the CI machine's CPU), which lands in the decision loop's tail."""
    gc.collect()
    gc.freeze()


@contextmanager
def service_runtime(bus_settings: BusSettings, role: str, instance: str, stop: threading.Event | None = None,
                    unique: tuple[tuple[str, str], ...] = (),
                    clock: Callable[[], float] = time.monotonic) -> Iterator[Runtime]:
    """Join the network as `role`/`instance`, refuse to start if that instance (or any of `unique`, such as the
    drones a bridge serves) is already live, install the signal handlers, and close the bus on the way out.

    Raises:
        SwarmError: the network cannot be joined, or a `DuplicateInstance`.
    """
    bus = Bus(bus_settings, role, instance)
    try:
        rt = Runtime(bus, stop, clock)
        rt.install_signals()
        bus.subscribe(Streams.MISSION_END, lambda msg, _key: rt.on_mission_end(msg, bus_settings.run_id))
        for r, i in ((role, instance), *unique):
            bus.ensure_unique(r, i)
        freeze_startup_objects()
        yield rt
    finally:
        bus.close()


@dataclass(frozen=True)
class _Token:
    """A liveliness token event (posted from the Zenoh callback into the service inbox)."""

    role: str
    instance: str
    zid: str
    alive: bool


class TeamWatch:
    """Which planners of the team are there (planners watch their teammates', a standby planner the team's, the
    arbiter the drones whose planner is gone), from their liveliness tokens (every session of an instance) and
    heartbeats (`shared.coord.liveness.PeerWatch` decides)."""

    CHECK_PERIOD_S = 0.05
    """The peers are judged at most this often [s]: a service asks after every message (the arbiter some 1,000 times
    a second at 49 drones, each a pass over every peer), while losses are confirmed over 0.2 s or more."""

    def __init__(self, team: tuple[str, ...], me: str = "") -> None:
        """`me`: the watching instance (`planner/cf1`), whose own token and heartbeat prove nothing."""
        self.team = team
        self.me = me
        self.watch = PeerWatch()
        self._zids: dict[str, set[str]] = {}
        self._judged: tuple[float, dict[str, str], bool] | None = None
        """(when, the lost team drones, whether any planner is alive) of the last judgement."""

    def attach(self, rt: Runtime) -> None:
        """Feed the watch from `rt`'s bus through its inbox."""
        def on_token(key: str, alive: bool) -> None:
            parts = key.split("/")  # marvel/<mission>/alive/<role>/<instance>/<zid>
            if len(parts) == 6:
                rt.post(_Token(parts[3], parts[4], parts[5], alive))

        rt.bus.watch_alive(on_token)
        rt.subscribe(Streams.HEARTBEAT, role="planner")

    def on_item(self, msg: object, t_s: float) -> bool:
        """Take an inbox item if it is the watch's (a token or a planner heartbeat)."""
        if isinstance(msg, _Token):
            peer = f"{msg.role}/{msg.instance}"
            zids = self._zids.setdefault(peer, set())
            (zids.add if msg.alive else zids.discard)(msg.zid)
            self.watch.on_token(peer, bool(zids), t_s)
            return True
        if isinstance(msg, Heartbeat) and msg.role == "planner":
            self.watch.on_heartbeat(f"planner/{msg.hdr.sender.removeprefix('planner-')}", msg.progress, t_s)
            return True
        return False

    def known(self) -> set[str]:
        """Drones whose planner the watch has heard of (a token or a heartbeat), present or gone."""
        return {p.removeprefix("planner/") for p in self.watch.peers if p.startswith("planner/") and p != self.me}

    def lost(self, now: float) -> dict[str, str]:
        """Team drones (every drone with an empty team) whose planner is lost, with why."""
        return dict(self._judge(now)[1])

    def any_alive(self, now: float) -> bool:
        """Whether some planner is alive (`PeerWatch.alive`)."""
        return self._judge(now)[2]

    def _judge(self, now: float) -> tuple[float, dict[str, str], bool]:
        """The last judgement, made again when `CHECK_PERIOD_S` has passed (or the clock went back)."""
        if self._judged is None or not 0.0 <= now - self._judged[0] < self.CHECK_PERIOD_S:
            gone = self.watch.lost(now, "planner/", self.me)
            lost = {p.removeprefix("planner/"): why for p, why in gone.items()
                    if not self.team or p.removeprefix("planner/") in self.team}
            self._judged = (now, lost, bool(self.watch.present(gone, "planner/")))
        return self._judged
