"""The radio bridge's motion capture: the mocap system's rigid bodies, read with the `motioncapture` client, sent to
each tracked drone as its external pose (cflib's `extpos.send_extpose`, or `send_extpos` where the body has no
usable orientation) on the drone's own link, at the fleet's `mocap.rate_hz`.

A reader thread takes each frame (`MocapWatch.frame`: the mocap frame turned into the arena's, jumps refused, the
rate kept); a checker thread looks every `CHECK_S` whether a body has been unseen for `lost_s` (its drone lands:
`MocapLost` into the bridge's inbox) or the whole system has sent nothing for `system_lost_s` (every drone lands),
because a client waiting for a frame that never comes would not notice. A refused jump is a `MocapJump`.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any, Protocol

from services.bridge.server import MocapJump, MocapLost
from services.fleet.mocap import MocapSettings, MocapWatch, Quat

log = logging.getLogger("marvel.bridge-cf")

CHECK_S = 0.05
"""How often the checker looks for lost bodies and a silent system [s]."""


class ExtposeSender(Protocol):
    """What the feed needs of a drone's link: cflib's `Crazyflie.extpos`."""

    def send_extpose(self, x: float, y: float, z: float, qx: float, qy: float, qz: float, qw: float) -> None: ...

    def send_extpos(self, x: float, y: float, z: float) -> None: ...


def _connect(system: str, hostname: str) -> Any:
    import motioncapture

    return motioncapture.connect(system, {"hostname": hostname})


def rigid_bodies(mc: Any) -> dict[str, tuple[tuple[float, float, float], Quat]]:
    """The bodies of the client's current frame: name -> (position [m], quaternion x, y, z, w)."""
    out = {}
    for name, rb in mc.rigidBodies.items():
        p, q = rb.position, rb.rotation
        out[str(name)] = ((float(p[0]), float(p[1]), float(p[2])), (float(q.x), float(q.y), float(q.z), float(q.w)))
    return out


class MocapFeed:
    """Reads the mocap and feeds every tracked drone its external pose (two daemon threads, `start` / `stop`).

    Args:
        settings: The fleet's motion capture.
        senders: Each tracked drone's link (cflib's `cf.extpos`).
        post: Where `MocapLost` / `MocapJump` go (the bridge runtime's inbox).
        connect: Opens the client (system, hostname) -> object with `waitForNextFrame()` and `rigidBodies`.
        clock: Monotonic seconds.
    """

    def __init__(self, settings: MocapSettings, senders: Mapping[str, ExtposeSender], post: Callable[[object], None],
                 connect: Callable[[str, str], Any] = _connect, clock: Callable[[], float] = time.monotonic) -> None:
        self.settings, self.senders, self.post, self._connect, self.clock = settings, senders, post, connect, clock
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self.watch: MocapWatch | None = None
        self.connected = threading.Event()
        self.send_errors = 0
        """External poses cflib could not send (a link it was closing)."""
        self._down_said = False
        self._threads: list[threading.Thread] = []

    def start(self, timeout_s: float = 10.0) -> None:
        """Connect the client and start both threads. A client that cannot connect within `timeout_s` is a system
        that is gone: `MocapLost("*")` (the drones do not take off without poses)."""
        reader = threading.Thread(target=self._read, name="mocap-read", daemon=True)
        self._threads = [reader, threading.Thread(target=self._check, name="mocap-check", daemon=True)]
        reader.start()
        if not self.connected.wait(timeout_s):
            log.error("motion capture: no %s client at %s within %.0f s", self.settings.system,
                      self.settings.hostname, timeout_s)
        self._threads[1].start()

    def stop(self) -> None:
        """Stop both threads (the reader may sit in the client's wait for one frame more)."""
        self._stop.set()
        for t in self._threads:
            t.join(1.0)

    def _read(self) -> None:
        s = self.settings
        try:
            mc = self._connect(s.system, s.hostname)
        except Exception as e:  # noqa: BLE001 - the client raises plain RuntimeErrors of its SDKs
            self.post(MocapLost("*", f"cannot connect to {s.system} at {s.hostname}: {e}"))
            self.connected.set()
            return
        watch = MocapWatch(s, self.clock())
        with self._lock:
            self.watch = watch
        self.connected.set()
        log.info("motion capture: %s at %s, %d bodies tracked", s.system, s.hostname, len(s.bodies))
        while not self._stop.is_set():
            try:
                mc.waitForNextFrame()
                bodies = rigid_bodies(mc)
            except Exception as e:  # noqa: BLE001 - a broken connection: the checker sees the silence
                log.error("motion capture: reading a frame failed: %s", e)
                self._stop.wait(0.1)
                continue
            with self._lock:
                out = watch.frame(bodies, self.clock())
            for drone, (x, y, z), q in out.send:
                try:
                    if q is None:
                        self.senders[drone].send_extpos(x, y, z)
                    else:
                        self.senders[drone].send_extpose(x, y, z, *q)
                except Exception:  # noqa: BLE001 - a link cflib is closing: the link's own loss handles it
                    self.send_errors += 1
            for drone in out.jumped:
                self.post(MocapJump(drone))
            self._say_lost(out.lost)

    def _say_lost(self, lost: list[str]) -> None:
        s = self.settings
        for drone in lost:
            self.post(MocapLost(drone, f"body {s.bodies[drone]} unseen for {s.lost_s:g} s"))

    def _check(self) -> None:
        while not self._stop.wait(CHECK_S):
            with self._lock:
                if self.watch is None:
                    continue
                lost = self.watch.check(self.clock())
                down = self.watch.down
            self._say_lost(lost)
            if down and not self._down_said:
                self._down_said = True
                self.post(MocapLost("*", f"no frame from {self.settings.system} at {self.settings.hostname} for "
                                         f"{self.settings.system_lost_s:g} s"))
            elif not down:
                self._down_said = False

    def not_ready(self, drone: str) -> str | None:
        """Why the drone must not take off now (no recent pose of its body), None when it may."""
        s = self.settings
        with self._lock:
            track = None if self.watch is None else self.watch.tracks.get(drone)
            if track is None:
                return f"no {s.system} client at {s.hostname}" if drone in s.bodies else None
            unseen = track.unseen_s(self.clock())
        if unseen > s.lost_s:
            return f"no pose of body {s.bodies[drone]}" + ("" if unseen == float("inf") else f" for {unseen:.1f} s")
        return None

    def wait_ready(self, timeout_s: float) -> None:
        """Wait until every tracked drone has a recent pose, at most `timeout_s` [s]."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and any(self.not_ready(d) for d in self.settings.bodies):
            time.sleep(0.05)

    def counts(self) -> dict[str, tuple[int, int]]:
        """Per tracked drone: (external poses sent, jumps refused)."""
        with self._lock:
            if self.watch is None:
                return {}
            return {d: (self.watch.sent[d], t.jumps) for d, t in self.watch.tracks.items()}
