"""What the radio bridge sees of one drone's link: the round trip of cflib's latency pings, and packet rates.

cflib 0.1.34's `Crazyflie.link_statistics.latency` sends an echo request on CRTP port LINKCTRL, channel 0, every
0.1 s while the link is connected (payload `<Bd`: a 0 byte, then `time.time()` when it was sent) and keeps only
a p95 over its last 100 answers. The bridge registers its own callback for the same answers and times each against
the same clock (the stamp is this host's own), so it can publish every round trip and the p50 / p95 itself.

Rates: cflib's radio driver reports link quality and uplink / downlink packet rates (`link_quality_updated`,
`uplink_rate_updated`, `downlink_rate_updated`) over a Crazyradio only; on every link (`udp://` included) the
bridge counts the packets it receives (all of them, and the log-data packets: the telemetry) and sends.

Pure and thread-safe: cflib's threads call the `on_*` methods, the bridge's loop takes `snapshot`s; both clocks are
injected.
"""

from __future__ import annotations

import struct
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

PING_HEADER = 0
"""First payload byte of cflib's latency ping (`cflib.crazyflie.link_statistics.PING_HEADER`)."""
LOG_PORT, LOG_DATA_CHANNEL = 5, 2
"""CRTP port and channel of log data (the telemetry)."""
WINDOW_S = 10.0
"""The live p50 / p95 are over the answers of the last 10 s (cflib's own 100 pings at 10 Hz)."""
MAX_RTT_MS = 10_000.0
"""An answer older than this (or stamped in the future) is not counted as a round trip [ms]."""
MAX_SAMPLES = 64
"""Round trips kept between two snapshots (the newest; the message carries at most this many)."""


@dataclass(frozen=True)
class LinkSnapshot:
    """A link's figures since the previous snapshot (rates, round trips) and over the last `WINDOW_S`.

    Attributes:
        rtt_ms: Round trips of the pings answered since the previous snapshot [ms], oldest first.
        latency_p50_ms, latency_p95_ms: Over the answers of the last `WINDOW_S` [ms] (None: no answer).
        telemetry_hz: Log-data packets received per second since the previous snapshot.
        rx_hz, tx_hz: All packets received / sent per second since the previous snapshot.
        link_quality_pct: cflib's radio link quality, 0..100 % (Crazyradio only, else None).
        uplink_rate_hz, downlink_rate_hz: cflib's radio packet rates (Crazyradio only, else None).
    """

    rtt_ms: tuple[float, ...]
    latency_p50_ms: float | None
    latency_p95_ms: float | None
    telemetry_hz: float
    rx_hz: float
    tx_hz: float
    link_quality_pct: float | None = None
    uplink_rate_hz: float | None = None
    downlink_rate_hz: float | None = None


class LinkMeter:
    """Counts one link's pings and packets.

    Args:
        clock: Monotonic seconds (rates and the latency window).
        wall: The clock cflib stamps its pings with (`time.time`).
    """

    def __init__(self, clock: Callable[[], float] = time.monotonic, wall: Callable[[], float] = time.time) -> None:
        self._clock = clock
        self._wall = wall
        self._lock = threading.Lock()
        self._window: deque[tuple[float, float]] = deque()
        self._new: deque[float] = deque(maxlen=MAX_SAMPLES)
        self._rx = self._tx = self._telemetry = 0
        self._since = clock()
        self._radio: dict[str, float] = {}

    def on_echo(self, payload: bytes) -> float | None:
        """An echo answer on LINKCTRL channel 0; returns its round trip [ms], or None when it is not one of cflib's
        pings (another header byte, a short payload, an impossible stamp)."""
        if len(payload) < 9 or payload[0] != PING_HEADER:
            return None
        (sent,) = struct.unpack_from("<d", payload, 1)
        rtt_ms = (self._wall() - sent) * 1000.0
        if not 0.0 <= rtt_ms <= MAX_RTT_MS:
            return None
        now = self._clock()
        with self._lock:
            self._window.append((now, rtt_ms))
            self._new.append(rtt_ms)
        return rtt_ms

    def on_packet(self, port: int, channel: int) -> None:
        """Any received packet."""
        with self._lock:
            self._rx += 1
            if port == LOG_PORT and channel == LOG_DATA_CHANNEL:
                self._telemetry += 1

    def on_sent(self) -> None:
        """Any sent packet."""
        with self._lock:
            self._tx += 1

    def on_radio(self, what: str, value: float) -> None:
        """A radio statistic from cflib's radio driver: `link_quality` [%], `uplink_rate` or `downlink_rate`
        [packets/s]."""
        with self._lock:
            self._radio[what] = float(value)

    def snapshot(self) -> LinkSnapshot:
        """The figures since the previous snapshot (and over the last `WINDOW_S`); starts the next period."""
        now = self._clock()
        with self._lock:
            while self._window and now - self._window[0][0] > WINDOW_S:
                self._window.popleft()
            window = [r for _, r in self._window]
            new = tuple(self._new)
            self._new.clear()
            dt = max(now - self._since, 1e-6)
            rx, tx, tel = self._rx / dt, self._tx / dt, self._telemetry / dt
            self._rx = self._tx = self._telemetry = 0
            self._since = now
            radio = dict(self._radio)
        p50: float | None = None
        p95: float | None = None
        if window:
            p50, p95 = (float(v) for v in np.percentile(window, [50, 95]))
        return LinkSnapshot(new, p50, p95, tel, rx, tx, radio.get("link_quality"), radio.get("uplink_rate"),
                            radio.get("downlink_rate"))
