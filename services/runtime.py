"""What every service process shares: stop on SIGINT/SIGTERM, an inbox the Zenoh callbacks fill, heartbeats.

A service's `main(settings, bus_settings, stop)` builds a `Runtime`, subscribes with handlers that only call
`runtime.post(...)`, and turns its loop with `runtime.next(timeout)`; `stop` lets tests and the launcher end it.
"""

from __future__ import annotations

import queue
import signal
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

from shared.bus.zenoh_bus import Bus
from shared.msgs.models import Heartbeat

INBOX_SIZE = 10_000
GIL_SWITCH_S = 0.0005
"""Python's GIL hand-over interval in services (default 5 ms): a message's callback thread must not wait a whole
default interval behind the busy service loop."""


class Runtime:
    """Inbox, heartbeat and stop flag of one service instance.

    Args:
        bus: The service's bus (already claimed).
        stop: Set to end the service; created here if None.
        clock: Monotonic clock [s] (injected for tests).
    """

    def __init__(self, bus: Bus, stop: threading.Event | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        sys.setswitchinterval(GIL_SWITCH_S)
        self.bus = bus
        self.stop = stop or threading.Event()
        self.clock = clock
        self.inbox: queue.Queue[tuple[str, Any, float]] = queue.Queue(INBOX_SIZE)
        self.dropped = 0
        self._loops = 0
        self._last_hb = -1e9
        self._hb_loops = 0

    def install_signals(self) -> None:
        """SIGINT and SIGTERM set the stop flag (main thread only)."""
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, lambda *_: self.stop.set())

    def post(self, what: str, msg: Any) -> None:
        """Hand a decoded message to the service loop (called from Zenoh callback threads)."""
        try:
            self.inbox.put_nowait((what, msg, self.clock()))
        except queue.Full:
            self.dropped += 1

    def handler(self, what: str) -> Callable[[Any, str], None]:
        """A subscription handler that posts messages tagged `what`."""
        return lambda msg, _key: self.post(what, msg)

    def next(self, timeout_s: float) -> tuple[str, Any, float] | None:
        """The next inbox item, or None after `timeout_s`; also sends the heartbeat when due."""
        self._loops += 1
        self.heartbeat()
        try:
            return self.inbox.get(timeout=max(timeout_s, 0.0))
        except queue.Empty:
            return None

    def drain(self, timeout_s: float) -> list[tuple[str, Any, float]]:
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
        b.publish("heartbeat", b.keys.heartbeat(b.role, b.instance),
                  Heartbeat(hdr=b.stamp(), role=b.role, ok=True, loop_hz=float(hz),
                            rejected=b.rejections.total + self.dropped))
