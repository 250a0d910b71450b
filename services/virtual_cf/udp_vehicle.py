"""One virtual Crazyflie on a UDP socket that cflib's `udp://` driver talks to like a real drone: its settings, fault
switches (drop, freeze, delay, close) and measurement hooks (events, counters, pose, parameters).

Threads per vehicle: a receiver (answers each datagram, replies go to the sender of the latest datagram), a
ticker (`tick_hz`: kinematics, watchdog, log blocks) and a sender (the delay fault's ordered queue).

What each fault does to cflib 0.1.34's `udp://` link (`cflib/crtp/udpdriver.py`): the driver's receive thread waits
1 s at a time and treats a timeout as "nothing yet", so silence alone (`drop`) never closes a link: the bridge's
own telemetry timeout notices it, and the link carries on when the vehicle answers again. Only a socket error
closes it: `close` unbinds the vehicle's port, the kernel answers cflib's next datagram (its 10 Hz latency ping
at the latest) with ICMP port unreachable, the driver's `recv` raises ECONNREFUSED, and cflib's link-error callback
closes the link (`Crazyflie.connection_lost`) within a ping period or two (0.2 s measured), as cflib's radio
driver does after 100 packets without an acknowledgement. The echo of LINKCTRL channel 0 (cflib's latency ping) is
an ordinary reply: `delay` delays it, `drop` and `close` silence it, and `freeze` (telemetry and motion stopped,
link alive) still answers it.
"""

from __future__ import annotations

import socket
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Self

from services.fleet.vehicle import Pose, Vehicle, VehicleEvent, VehicleSettings, VehicleState
from services.virtual_cf.protocol import Counters, CrtpFirmware

_Addr = tuple[str, int]


GIL_SWITCH_S = 0.0005
"""A real Crazyflie answers from its own microcontroller; virtual ones share one Python process (and its GIL) with
each other and often with a test, so the process hands the GIL over every 0.5 ms instead of Python's 5 ms: a packet's
receive thread then does not wait whole default intervals behind the ticker threads."""


@dataclass(frozen=True)
class VirtualCfSettings:
    """One virtual Crazyflie: where it listens and how often it ticks; its pose, battery and timing are `vehicle`.

    Attributes:
        port: UDP port; 0 picks a free one (see `VirtualCrazyflie.uri`).
        tick_hz: Kinematics and log-emission rate [Hz].
        vehicle: Initial pose [arena frame], battery model, watchdog timeout and speed-up of the vehicle model.
    """

    name: str = "cf1"
    host: str = "127.0.0.1"
    port: int = 0
    tick_hz: float = 100.0
    vehicle: VehicleSettings = field(default_factory=VehicleSettings)


@dataclass(frozen=True)
class Faults:
    """The fault switches of one vehicle."""

    dropped: bool = False
    frozen: bool = False
    delay_s: float = 0.0
    closed: bool = False
    """The UDP port is unbound (`VirtualCrazyflie.close_port`)."""


class _Outbox:
    """Sends datagrams now, or `delay_s` late from a thread, always in the order they were queued."""

    def __init__(self, clock: Callable[[], float], emit: Callable[[bytes, _Addr], None], name: str) -> None:
        self._clock = clock
        self._emit = emit
        self._cond = threading.Condition()
        self._queue: deque[tuple[float, bytes, _Addr]] = deque()
        self._closed = False
        self.delay_s = 0.0
        self.thread = threading.Thread(target=self._run, name=f"virtual-cf-{name}-tx", daemon=True)

    def send(self, data: bytes, addr: _Addr) -> None:
        with self._cond:
            if self.delay_s <= 0.0 and not self._queue:
                self._emit(data, addr)
                return
            due = self._clock() + max(0.0, self.delay_s)
            if self._queue:
                due = max(due, self._queue[-1][0])
            self._queue.append((due, data, addr))
            self._cond.notify()

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._queue.clear()
            self._cond.notify()

    def _run(self) -> None:
        with self._cond:
            while not self._closed:
                if not self._queue:
                    self._cond.wait()
                    continue
                wait_s = self._queue[0][0] - self._clock()
                if wait_s > 0:
                    self._cond.wait(wait_s)
                    continue
                _, data, addr = self._queue.popleft()
                self._emit(data, addr)


class VirtualCrazyflie:
    """One virtual Crazyflie on a UDP socket (bound at construction, so `uri` is known before `start`).

    Args:
        settings: Address, initial pose, battery, timing.
        clock: Seconds, monotonic; drives kinematics, event times, log timestamps and the delay fault.
    """

    def __init__(self, settings: VirtualCfSettings = VirtualCfSettings(),
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.settings = settings
        self._clock = clock
        self.vehicle = Vehicle(settings.vehicle, clock)
        self.firmware = CrtpFirmware(self.vehicle, clock)
        self._sock = self._bind(settings.port)
        self.port: int = self._sock.getsockname()[1]
        self._peer: _Addr | None = None
        self._faults = Faults()
        self._dropped_rx = 0
        self._dropped_tx = 0
        self._errors = 0
        self._stop = threading.Event()
        self._rx_parked = threading.Event()
        """Set by the receiver while the port is closed and it is off the socket."""
        self._started = False
        self._outbox = _Outbox(clock, self._emit, settings.name)
        self._threads = [threading.Thread(target=self._receive, name=f"virtual-cf-{settings.name}-rx", daemon=True),
                         threading.Thread(target=self._tick, name=f"virtual-cf-{settings.name}-tick", daemon=True),
                         self._outbox.thread]

    @property
    def name(self) -> str:
        """The vehicle's name."""
        return self.settings.name

    @property
    def uri(self) -> str:
        """`udp://HOST:PORT` for cflib (127.0.0.1 when bound to all interfaces)."""
        host = self.settings.host if self.settings.host not in ("", "0.0.0.0") else "127.0.0.1"
        return f"udp://{host}:{self.port}"

    # ------------------------------------------------------------------ life cycle
    def start(self) -> Self:
        """Start the receiver, ticker and sender threads (once)."""
        if not self._started:
            self._started = True
            sys.setswitchinterval(min(sys.getswitchinterval(), GIL_SWITCH_S))
            for t in self._threads:
                t.start()
        return self

    def stop(self, timeout_s: float = 1.0) -> None:
        """Stop the threads (joined within `timeout_s` in total) and close the socket."""
        self._stop.set()
        self._outbox.close()
        deadline = time.monotonic() + timeout_s
        for t in self._threads:
            if t.is_alive():
                t.join(max(0.0, deadline - time.monotonic()))
        self._sock.close()

    def _bind(self, port: int) -> socket.socket:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind((self.settings.host, port))
        except OSError:
            sock.close()
            raise
        sock.settimeout(0.05)
        return sock

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ fault switches
    def drop_link(self, on: bool) -> None:
        """Discard every datagram, both ways, while `on` (a link that went silent, not a closed port)."""
        self._faults = replace(self._faults, dropped=bool(on))

    def freeze(self, on: bool) -> None:
        """While `on`: link, TOC and param traffic still answered, but no log data and no motion."""
        self._faults = replace(self._faults, frozen=bool(on))
        self.vehicle.set_frozen(bool(on))

    def close_port(self, on: bool) -> None:
        """While `on`, the vehicle's UDP port is closed (unbound: the process that served it went away, as far as
        the network can tell), so cflib's udp driver gets ECONNREFUSED and closes its link; the vehicle itself
        flies on (a running go_to finishes, then it hovers). `on=False` binds the same port again and answers.

        Raises:
            OSError: the port was taken by someone else while it was closed.
        """
        if on and not self._faults.closed:
            self._rx_parked.clear()
            self._faults = replace(self._faults, closed=True)
            self._sock.close()
            if self._threads[0].is_alive():  # the port is free once the receiver's call on it has returned
                self._rx_parked.wait(1.0)
        elif not on and self._faults.closed:
            self._sock = self._bind(self.port)
            self._faults = replace(self._faults, closed=False)

    def delay_s(self, value: float) -> None:
        """Send every outgoing datagram `value` seconds late (0: immediately), keeping their order."""
        if not value >= 0.0:
            raise ValueError(f"delay must be >= 0 s, got {value!r}")
        self._faults = replace(self._faults, delay_s=float(value))
        self._outbox.delay_s = float(value)

    def faults(self) -> Faults:
        """The current fault switches."""
        return self._faults

    # ------------------------------------------------------------------ measurement hooks
    def events(self) -> list[VehicleEvent]:
        """A copy of the events the vehicle received, with `clock()` times."""
        return self.vehicle.events()

    def counters(self) -> Counters:
        """Packet counters, including the datagrams the drop-link fault discarded."""
        c = self.firmware.counters()
        return replace(c, dropped_rx=self._dropped_rx, dropped_tx=self._dropped_tx,
                       errors=c.errors + self._errors)

    def pose(self) -> Pose:
        """The current pose (yaw in degrees)."""
        return self.vehicle.pose()

    def state(self) -> VehicleState:
        """A snapshot of pose, battery and flags."""
        return self.vehicle.state()

    def param_value(self, complete_name: str) -> float:
        """The stored value of a parameter."""
        return self.firmware.param_value(complete_name)

    def set_drain(self, drain_v_per_s: float) -> None:
        """Change the battery drain rate from now on."""
        self.vehicle.set_drain(drain_v_per_s)

    def set_vbat(self, vbat_v: float) -> None:
        """Set the battery voltage now."""
        self.vehicle.set_vbat(vbat_v)

    # ------------------------------------------------------------------ threads
    def _emit(self, data: bytes, addr: _Addr) -> None:
        if self._faults.dropped or self._faults.closed:
            self._dropped_tx += 1
            return
        try:
            self._sock.sendto(data, addr)
        except OSError:
            if self._faults.closed:  # closed between the check and the send
                self._dropped_tx += 1
            else:
                self._errors += 1

    def _receive(self) -> None:
        while not self._stop.is_set():
            sock = self._sock
            if self._faults.closed:
                self._rx_parked.set()
                self._stop.wait(0.01)
                continue
            try:
                data, addr = sock.recvfrom(2048)
            except TimeoutError:
                continue
            except OSError:
                if self._stop.is_set():
                    break
                if sock is not self._sock or self._faults.closed:  # `close_port` closed it under us
                    continue
                self._errors += 1
                self._stop.wait(0.01)
                continue
            if self._faults.dropped:
                self._dropped_rx += 1
                continue
            if data != b"\xff":  # a scan probe is answered but does not steal the log stream
                self._peer = addr
            for reply in self.firmware.handle(data):
                self._outbox.send(reply, addr)

    def _tick(self) -> None:
        period_s = 1.0 / max(1.0, self.settings.tick_hz)
        next_s = time.monotonic()
        while not self._stop.wait(max(0.0, next_s - time.monotonic())):
            now = time.monotonic()
            next_s = max(next_s + period_s, now)
            try:
                self.vehicle.update()
                packets = self.firmware.due_log_packets(emit=not self._faults.frozen)
            except Exception:  # noqa: BLE001 - keep ticking; counted
                self._errors += 1
                continue
            peer = self._peer
            if peer is not None:
                for p in packets:
                    self._outbox.send(p, peer)

