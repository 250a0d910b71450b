"""A motion-capture system without cameras: a VRPN tracker server that streams rigid bodies' poses, so that the real
mocap client (the `motioncapture` package, as Crazyswarm2 labs use it) reads them exactly as it reads a Vicon,
OptiTrack or Qualisys system's VRPN output.

One tracker (VRPN sender) per rigid body, named as the body; `Pos_Quat` messages for every body the pose source
shows at `rate_hz`, to every client. A body the source leaves out is not seen (cut for a test); a source that
raises or a `pause` stops the stream (the mocap system gone). Clients connect over TCP, or ask over UDP to be
connected back (VRPN's two ways, `services.virtual_mocap.vrpn`); each is told the bodies' names on connecting.
"""

from __future__ import annotations

import contextlib
import logging
import socket
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Self

from services.virtual_mocap import vrpn

log = logging.getLogger("marvel.virtual-mocap")

Pose = tuple[tuple[float, float, float], tuple[float, float, float, float]]
"""A rigid body's pose in the mocap frame: position [m], orientation quaternion (x, y, z, w)."""


@dataclass
class MocapCounters:
    """What the server did: frames streamed, pose messages sent, clients connected (directly over TCP, or
    connected back after their UDP request) and dropped."""

    frames: int = 0
    poses: int = 0
    clients: int = 0
    connected_back: int = 0
    dropped_clients: int = 0


class _Client:
    def __init__(self, sock: socket.socket, bodies: tuple[str, ...], clock: Callable[[], float]) -> None:
        self.sock = sock
        self.lock = threading.Lock()
        sock.settimeout(2.0)
        sock.sendall(vrpn.COOKIE)
        peer = b""
        while len(peer) < vrpn.COOKIE_LEN:
            chunk = sock.recv(vrpn.COOKIE_LEN - len(peer))
            if not chunk:
                raise ConnectionError("the client closed before its cookie")
            peer += chunk
        if not vrpn.cookie_ok(peer):
            raise ConnectionError(f"not a VRPN 07 client: {peer!r}")
        sock.settimeout(None)
        now = clock()
        hello = [vrpn.description(now, vrpn.TYPE_DESCRIPTION, 0, vrpn.POS_QUAT)]
        hello += [vrpn.description(now, vrpn.SENDER_DESCRIPTION, i, name) for i, name in enumerate(bodies)]
        sock.sendall(b"".join(hello))
        threading.Thread(target=self._drain, name="vrpn-client-rx", daemon=True).start()

    def _drain(self) -> None:
        """Read (and drop) what the client sends: its own descriptions; ends when it closes."""
        try:
            while self.sock.recv(65536):
                pass
        except OSError:
            pass

    def send(self, data: bytes) -> bool:
        try:
            with self.lock:
                self.sock.sendall(data)
            return True
        except OSError:
            return False

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self.sock.close()


class VirtualMocap:
    """A VRPN server of rigid bodies on `host:port` (port 0: a free one, the same for TCP and UDP).

    Args:
        bodies: Every rigid body's name (the trackers a client is told about).
        poses: The poses now, by body name (in the mocap frame); a body left out is not seen this frame.
        rate_hz: Frames per second.
        clock: Wall clock for the messages' time stamps [s since the epoch].
    """

    def __init__(self, bodies: tuple[str, ...], poses: Callable[[], Mapping[str, Pose]], host: str = "127.0.0.1",
                 port: int = 0, rate_hz: float = 100.0, clock: Callable[[], float] = time.time) -> None:
        self.bodies, self.poses, self.rate_hz, self.clock = bodies, poses, rate_hz, clock
        self.counters = MocapCounters()
        self.paused = threading.Event()
        """Set: no frames go out (the mocap system stopped); cleared: they go out again."""
        self._stop = threading.Event()
        self._clients: list[_Client] = []
        self._lock = threading.Lock()
        self._tcp = socket.create_server((host, port))
        self.port: int = self._tcp.getsockname()[1]
        self._udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._udp.bind((host, self.port))
        self._udp.settimeout(0.2)
        self._tcp.settimeout(0.2)
        self._threads = [threading.Thread(target=f, name=f"vrpn-{f.__name__}", daemon=True)
                         for f in (self._accept, self._connect_back, self._stream)]

    @property
    def address(self) -> str:
        """`host:port`, as the mocap client's `hostname` takes it."""
        return f"{self._tcp.getsockname()[0]}:{self.port}"

    def start(self) -> Self:
        """Serve from now on (returns self)."""
        for t in self._threads:
            t.start()
        return self

    def stop(self) -> None:
        """Stop serving and close every connection."""
        self._stop.set()
        for t in self._threads:
            t.join(2.0)
        for s in (self._tcp, self._udp):
            s.close()
        with self._lock:
            for c in self._clients:
                c.close()
            self._clients.clear()

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *_: object) -> None:
        self.stop()

    def _add(self, sock: socket.socket, back: bool = False) -> None:
        try:
            client = _Client(sock, self.bodies, self.clock)
        except (OSError, ConnectionError) as e:
            log.warning("VRPN client refused: %s", e)
            sock.close()
            return
        with self._lock:
            self._clients.append(client)
            self.counters.clients += 1
            self.counters.connected_back += int(back)

    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                sock, _addr = self._tcp.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            self._add(sock)

    def _connect_back(self) -> None:
        while not self._stop.is_set():
            try:
                data, _addr = self._udp.recvfrom(512)
            except TimeoutError:
                continue
            except OSError:
                return
            where = vrpn.connect_back_request(data)
            if where is None:
                continue
            try:
                sock = socket.create_connection(where, timeout=2.0)
            except OSError as e:
                log.warning("cannot connect back to the VRPN client at %s:%d: %s", *where, e)
                continue
            self._add(sock, back=True)

    def _stream(self) -> None:
        period = 1.0 / self.rate_hz
        ids = {name: i for i, name in enumerate(self.bodies)}
        next_t = time.monotonic()
        seq = 0
        while not self._stop.is_set():
            next_t += period
            time.sleep(max(0.0, next_t - time.monotonic()))
            if self.paused.is_set():
                continue
            try:
                shown = dict(self.poses())
            except Exception as e:  # noqa: BLE001 - a pose source that fails is a mocap system that stops
                log.warning("pose source failed: %s", e)
                continue
            now = self.clock()
            msgs = []
            for name, (xyz, quat) in shown.items():
                if name in ids:
                    msgs.append(vrpn.pos_quat(now, ids[name], 0, xyz, quat))
                    seq += 1
            self.counters.frames += 1
            if not msgs:
                continue
            data = b"".join(msgs)
            with self._lock:
                clients = list(self._clients)
            for c in clients:
                if c.send(data):
                    self.counters.poses += len(msgs)
                else:
                    c.close()
                    with self._lock:
                        if c in self._clients:
                            self._clients.remove(c)
                            self.counters.dropped_clients += 1
