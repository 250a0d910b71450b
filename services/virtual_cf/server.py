"""Virtual Crazyflies on UDP: each one a socket that cflib's `udp://` driver talks to like a real drone.

    python -m services.virtual_cf.server --crazyflies deploy/crazyflies.yaml [--speedup X] [--control-port P]

serves every crazyflie of the fleet file whose uri starts with `udp://` (on that host:port, from its
`initial_position` / `initial_yaw_deg`), prints `virtual-cf NAME URI` per vehicle, and runs until SIGINT or
SIGTERM (exit code 0). With `--control-port P` it also accepts JSON datagrams on 127.0.0.1:P, answered with JSON:

    {"name": "cf1", "fault": "drop", "on": true}     cut the link both ways (no name: every vehicle)
    {"fault": "delay", "value": 0.2}                 send every datagram 0.2 s late (order kept)
    {"fault": "freeze", "on": true}                  link alive, but no log data and no motion
    {"name": "cf1", "fault": "drain", "value": 0.01} battery drain [V/s]; "vbat" sets the voltage
    {"name": "cf1", "query": "events", "last": 100}  events, pose, flags, counters

Threads per vehicle: a receiver (answers each datagram, replies go to the sender of the latest datagram), a
ticker (`tick_hz`: kinematics, watchdog, log blocks) and a sender (the delay fault's ordered queue).
"""

from __future__ import annotations

import argparse
import json
import signal
import socket
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Self
from urllib.parse import urlparse

from services.virtual_cf.protocol import Counters, CrtpFirmware
from services.virtual_cf.vehicle import Pose, Vehicle, VehicleEvent, VehicleSettings, VehicleState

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
    vehicle: VehicleSettings = VehicleSettings()


@dataclass(frozen=True)
class Faults:
    """The fault switches of one vehicle."""

    dropped: bool = False
    frozen: bool = False
    delay_s: float = 0.0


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
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.bind((settings.host, settings.port))
        except OSError:
            self._sock.close()
            raise
        self._sock.settimeout(0.05)
        self.port: int = self._sock.getsockname()[1]
        self._peer: _Addr | None = None
        self._faults = Faults()
        self._dropped_rx = 0
        self._dropped_tx = 0
        self._errors = 0
        self._stop = threading.Event()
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
        if self._faults.dropped:
            self._dropped_tx += 1
            return
        try:
            self._sock.sendto(data, addr)
        except OSError:
            self._errors += 1

    def _receive(self) -> None:
        while not self._stop.is_set():
            try:
                data, addr = self._sock.recvfrom(2048)
            except TimeoutError:
                continue
            except OSError:
                if self._stop.is_set():
                    break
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


class VirtualFleet:
    """Several virtual Crazyflies in one process.

    Raises:
        ValueError: duplicate names.
        OSError: a port is taken (the sockets already bound are closed).
    """

    def __init__(self, settings_list: Iterable[VirtualCfSettings],
                 clock: Callable[[], float] = time.monotonic) -> None:
        settings = list(settings_list)
        names = [s.name for s in settings]
        if len(set(names)) != len(names):
            raise ValueError(f"duplicate vehicle names in {names}")
        self.vehicles: list[VirtualCrazyflie] = []
        try:
            for s in settings:
                self.vehicles.append(VirtualCrazyflie(s, clock))
        except OSError:
            for v in self.vehicles:
                v.stop()
            raise

    def start(self) -> Self:
        """Start every vehicle."""
        for v in self.vehicles:
            v.start()
        return self

    def stop(self) -> None:
        """Stop every vehicle."""
        for v in self.vehicles:
            v.stop()

    def by_name(self, name: str) -> VirtualCrazyflie:
        """The vehicle called `name` (KeyError if none)."""
        for v in self.vehicles:
            if v.name == name:
                return v
        raise KeyError(name)

    def __iter__(self) -> Iterator[VirtualCrazyflie]:
        return iter(self.vehicles)

    def __len__(self) -> int:
        return len(self.vehicles)

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


# ---------------------------------------------------------------------------------------------- fleet file
def fleet_settings(path: str | Path, speedup: float = 1.0, drain_v_per_s: float = 0.0) -> list[VirtualCfSettings]:
    """Settings for every `udp://HOST:PORT` crazyflie of a fleet file (radio ones are skipped).

    Raises:
        SwarmError: an unreadable fleet file, or a udp uri without a port.
    """
    from services.bridge_cf.fleet import load_fleet
    from shared.errors import SwarmError

    out = []
    for d in load_fleet(path).drones:
        if not d.uri.startswith("udp://"):
            continue
        u = urlparse(d.uri)
        if u.port is None:
            raise SwarmError(f"{path} crazyflies.{d.name}: {d.uri} needs a port")
        x, y, z = d.initial_xyz_m
        out.append(VirtualCfSettings(name=d.name, host=u.hostname or "127.0.0.1", port=u.port,
                                     vehicle=VehicleSettings(x_m=x, y_m=y, z_m=z, yaw_deg=d.initial_yaw_deg,
                                                             speedup=speedup, drain_v_per_s=drain_v_per_s)))
    return out


# ---------------------------------------------------------------------------------------------- control port
def _event_json(e: VehicleEvent) -> dict[str, Any]:
    return {"kind": e.kind, "t_s": e.t_s, "data": e.data}


def vehicle_report(v: VirtualCrazyflie, last: int = 100) -> dict[str, Any]:
    """A JSON-able report of one vehicle: pose, flags, faults, counters and the last `last` events."""
    s = v.state()
    events = v.events()
    return {"name": v.name, "uri": v.uri, "pose": asdict(s.pose), "armed": s.armed, "flying": s.flying,
            "locked": s.locked, "vbat_v": s.vbat_v, "faults": asdict(v.faults()), "counters": asdict(v.counters()),
            "events_total": len(events), "events": [_event_json(e) for e in events[-last:] if last > 0]}


def control(fleet: VirtualFleet, msg: dict[str, Any]) -> dict[str, Any]:
    """Apply one control message (see the module docstring); returns the JSON-able reply, never raises."""
    try:
        name = msg.get("name")
        targets = [fleet.by_name(str(name))] if name is not None else list(fleet)
        if "fault" in msg:
            fault = msg["fault"]
            for v in targets:
                if fault == "drop":
                    v.drop_link(bool(msg.get("on", True)))
                elif fault == "freeze":
                    v.freeze(bool(msg.get("on", True)))
                elif fault == "delay":
                    v.delay_s(float(msg["value"]))
                elif fault == "drain":
                    v.set_drain(float(msg["value"]))
                elif fault == "vbat":
                    v.set_vbat(float(msg["value"]))
                else:
                    return {"ok": False, "error": f"unknown fault {fault!r}"}
            return {"ok": True, "applied": [v.name for v in targets]}
        query = msg.get("query")
        if query == "list":
            return {"ok": True, "vehicles": {v.name: v.uri for v in fleet}}
        if query in ("events", "state"):
            last = int(msg.get("last", 100)) if query == "events" else 0
            if name is not None:
                return {"ok": True, **vehicle_report(targets[0], last)}
            return {"ok": True, "vehicles": {v.name: vehicle_report(v, last) for v in targets}}
        return {"ok": False, "error": "expected a 'fault' or a 'query'"}
    except KeyError as e:
        return {"ok": False, "error": f"no such vehicle or field: {e}"}
    except (TypeError, ValueError, AttributeError) as e:
        return {"ok": False, "error": str(e)}


class ControlServer:
    """The JSON fault/query port of a fleet (one datagram in, one JSON datagram back)."""

    MAX_REPLY_BYTES = 60000

    def __init__(self, fleet: VirtualFleet, host: str = "127.0.0.1", port: int = 0) -> None:
        self.fleet = fleet
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind((host, port))
        self._sock.settimeout(0.1)
        self.port: int = self._sock.getsockname()[1]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="virtual-cf-control", daemon=True)

    def start(self) -> Self:
        """Start answering."""
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop and close the socket."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(1.0)
        self._sock.close()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data, addr = self._sock.recvfrom(65535)
            except TimeoutError:
                continue
            except OSError:
                if self._stop.is_set():
                    break
                continue
            reply: dict[str, Any]
            try:
                msg = json.loads(data.decode("utf-8"))
                reply = control(self.fleet, msg) if isinstance(msg, dict) else {"ok": False,
                                                                                 "error": "expected an object"}
            except (UnicodeError, ValueError) as e:
                reply = {"ok": False, "error": f"bad JSON: {e}"}
            raw = json.dumps(reply).encode("utf-8")
            while len(raw) > self.MAX_REPLY_BYTES and isinstance(reply.get("events"), list) and reply["events"]:
                events: list[Any] = reply["events"]
                reply["events"] = events[len(events) // 2 + 1:]  # keep the newest half
                raw = json.dumps(reply).encode("utf-8")
            try:
                self._sock.sendto(raw[:self.MAX_REPLY_BYTES], addr)
            except OSError:
                pass


# ---------------------------------------------------------------------------------------------- CLI
def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m services.virtual_cf.server",
                                description="Serve the udp:// crazyflies of a fleet file as virtual Crazyflies.")
    p.add_argument("--crazyflies", required=True, type=Path, help="fleet file (deploy/crazyflies.yaml format)")
    p.add_argument("--speedup", type=float, default=1.0, help="divide commanded durations by X (default 1)")
    p.add_argument("--drain-v-per-s", type=float, default=0.0, help="battery drain [V/s] (default 0)")
    p.add_argument("--control-port", type=int, default=None, help="JSON fault/query port on 127.0.0.1")
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the fleet until SIGINT/SIGTERM; 0 on a clean stop, 2 on a bad fleet file or a taken port."""
    from shared.errors import SwarmError

    args = _parser().parse_args(argv)
    if not args.speedup > 0:
        print("virtual-cf: --speedup must be > 0", file=sys.stderr)
        return 2
    try:
        settings = fleet_settings(args.crazyflies, args.speedup, args.drain_v_per_s)
        if not settings:
            raise SwarmError(f"{args.crazyflies}: no crazyflie with a udp:// uri")
        fleet = VirtualFleet(settings)
    except (SwarmError, OSError, ValueError) as e:
        print(f"virtual-cf: {e}", file=sys.stderr)
        return 2
    stop = threading.Event()
    previous: dict[signal.Signals, Any] = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *_: stop.set())
    ctl: ControlServer | None = None
    try:
        fleet.start()
        if args.control_port is not None:
            ctl = ControlServer(fleet, port=args.control_port).start()
        for v in fleet:
            print(f"virtual-cf {v.name} {v.uri}", flush=True)
        if ctl is not None:
            print(f"virtual-cf-control udp://127.0.0.1:{ctl.port}", flush=True)
        while not stop.wait(0.2):
            pass
    except KeyboardInterrupt:
        pass
    except OSError as e:
        print(f"virtual-cf: {e}", file=sys.stderr)
        return 2
    finally:
        if ctl is not None:
            ctl.stop()
        fleet.stop()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0


if __name__ == "__main__":
    sys.exit(main())
