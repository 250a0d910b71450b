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
"""

from __future__ import annotations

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
from shared.msgs.models import Heartbeat, MissionEnd

INBOX_SIZE = 10_000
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
        self.ended: MissionEnd | None = None
        """The `MissionEnd` that stopped this service, if one did."""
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

    def announce(self) -> None:
        """Declare this instance's liveliness token (once it listens; others wait for it)."""
        self.bus.claim(unique=False)

    def next(self, timeout_s: float) -> Received[Any] | None:
        """The next inbox item, or None after `timeout_s`; also sends the heartbeat when due."""
        self._loops += 1
        self.heartbeat()
        try:
            return self.inbox.get(timeout=max(timeout_s, 0.0))
        except queue.Empty:
            return None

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

    def heartbeat(self, period_s: float = 1.0) -> None:
        """Publish the application heartbeat once per period."""
        now = self.clock()
        if now - self._last_hb < period_s:
            return
        dt = now - self._last_hb
        hz = (self._loops - self._hb_loops) / dt if self._last_hb > 0 else 0.0
        self._last_hb, self._hb_loops = now, self._loops
        b = self.bus
        b.publish(Streams.HEARTBEAT, Heartbeat(hdr=b.stamp(), role=b.role, ok=True, loop_hz=float(hz),
                                               rejected=b.rejections.total + self.dropped),
                  role=b.role, instance=b.instance)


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
        yield rt
    finally:
        bus.close()

