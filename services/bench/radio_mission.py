"""A `marvel up --bridge crazyflie` mission against virtual Crazyflies, for the radio-bridge tests and benchmark.

The virtual fleet runs in this process (its fault switches and event clocks are at hand: `time.monotonic`, the
same clock the bus callbacks here stamp with); `marvel up` runs as a real process tree, its bridge reaching the
virtual drones through cflib's `udp://` driver. A `RadioWatch` follows the mission from a Zenoh client session.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from services.launcher.team import virtual_fleet_text
from services.virtual_cf.fleet import VirtualFleet, fleet_settings
from services.virtual_mocap.fleet import MocapOfFleet, serve_fleet_mocap
from services.virtual_mocap.server import VirtualMocap
from shared.bus.streams import Streams
from shared.bus.zenoh_bus import Bus, BusSettings, free_tcp_endpoint
from shared.msgs.models import AgentState, EStop, Mission

FAST_FLIGHT = {"speed_m_s": 1.0, "yaw_rate_deg_s": 360.0, "takeoff_s": 1.0, "land_s": 1.0, "min_goto_s": 0.1}
"""Flight envelope of the test missions: faster than a first real flight (0.3 m/s) so a mission takes seconds; the
radio timings measured (link loss, e-stop) do not depend on it."""


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free a moment ago (the virtual mocap's, TCP and UDP)."""
    with socket.socket() as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def free_udp_ports(n: int, host: str = "127.0.0.1") -> list[int]:
    """`n` distinct UDP ports that were free a moment ago."""
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(n)]
    try:
        for s in socks:
            s.bind((host, 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


@dataclass
class RadioWatch:
    """States and coverage of a mission as a subscriber sees them (receive times on `time.monotonic`)."""

    modes: dict[str, list[tuple[float, str]]] = field(default_factory=dict)
    coverage: float = 0.0
    lock: threading.Lock = field(default_factory=threading.Lock)

    def on_state(self, s: AgentState, _key: str) -> None:
        with self.lock:
            seq = self.modes.setdefault(s.agent, [])
            if not seq or seq[-1][1] != s.mode:
                seq.append((time.monotonic(), s.mode))

    def on_mission(self, m: Mission, _key: str) -> None:
        with self.lock:
            self.coverage = max(self.coverage, m.coverage)

    def mode(self, agent: str) -> str:
        with self.lock:
            seq = self.modes.get(agent)
            return seq[-1][1] if seq else ""

    def first(self, agent: str, mode: str, after_s: float) -> float | None:
        """Receive time of the first state of `agent` in `mode` at or after `after_s`."""
        with self.lock:
            return next((t for t, m in self.modes.get(agent, []) if m == mode and t >= after_s), None)

    def wait_first(self, agent: str, mode: str, after_s: float, timeout_s: float, what: str,
                   proc: subprocess.Popen[bytes] | None = None) -> float:
        """Wait (as `wait_for`) for the first state of `agent` in `mode` at or after `after_s`; its receive time."""
        seen: list[float] = []

        def arrived() -> bool:
            t = self.first(agent, mode, after_s)
            if t is not None:
                seen.append(t)
            return t is not None

        wait_for(arrived, timeout_s, what, proc)
        return seen[-1]


def wait_for(cond: Callable[[], bool], timeout_s: float, what: str, proc: subprocess.Popen[bytes] | None = None,
             ) -> None:
    """Poll `cond` every 10 ms; raise TimeoutError naming `what` (or the mission process's exit)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"marvel up exited ({proc.returncode}) while waiting for {what}")
        time.sleep(0.01)
    raise TimeoutError(f"timed out after {timeout_s:g} s waiting for {what}")


@dataclass
class RadioMission:
    """A running mission: the virtual fleet, the `marvel up` process, a client bus and its watch."""

    out: Path
    fleet: VirtualFleet
    proc: subprocess.Popen[bytes]
    endpoint: str
    mission: str
    fleet_path: Path
    bus: Bus | None = None
    watch: RadioWatch = field(default_factory=RadioWatch)
    mocap: VirtualMocap | None = None
    """The virtual motion capture the drones are positioned by (`start_radio_mission(mocap=True)`)."""
    mocap_source: MocapOfFleet | None = None
    """What that motion capture sees (its `cut` hides drones)."""

    @property
    def run_dir(self) -> Path:
        """The newest run folder `marvel up` wrote under `out` (report, logs, recording)."""
        return self.out / "latest"

    def connect(self, timeout_s: float = 30.0) -> Bus:
        """A client session on the mission's router, subscribed to states and mission."""
        deadline = time.monotonic() + timeout_s
        while self.bus is None:
            try:
                self.bus = Bus(BusSettings(mission=self.mission, connect=(self.endpoint,), mode="client",
                                           connect_timeout_ms=1000), "tester", "radio")
            except Exception:
                if time.monotonic() > deadline or self.proc.poll() is not None:
                    raise
                time.sleep(0.3)
        self.bus.subscribe(Streams.STATE, self.watch.on_state)
        self.bus.subscribe(Streams.MISSION, self.watch.on_mission)
        return self.bus

    def estop(self, reason: str = "test") -> float:
        """Publish an e-stop; returns the time just before publishing."""
        assert self.bus is not None
        t0 = time.monotonic()
        self.bus.publish(Streams.ESTOP, EStop(hdr=self.bus.stamp(), reason=reason))
        return t0

    def close(self, grace_s: float = 15.0) -> int | None:
        """Stop `marvel up` (SIGINT, SIGKILL after `grace_s`), then the virtual fleet; returns its exit code."""
        if self.bus is not None:
            self.bus.close()
            self.bus = None
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGINT)
        try:
            self.proc.wait(grace_s)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(5)
        if self.mocap is not None:
            self.mocap.stop()
        self.fleet.stop()
        return self.proc.returncode


def start_radio_mission(out: Path, map_spec: str = "generated:0", agents: int = 4, mission: str = "radio",
                        flight: dict[str, float] | None = None, link: dict[str, object] | None = None,
                        extra: tuple[str, ...] = (), new_session: bool = True, mocap: bool = False,
                        mocap_hz: float = 100.0) -> RadioMission:
    """Start the virtual fleet (drones at the benchmark's start poses) and `marvel up --bridge crazyflie` (in a
    session of its own, or with `new_session=False` in this process's session: one scheduling group with it).
    With `mocap`, the drones are positioned by a virtual VRPN motion capture of their true poses at `mocap_hz`
    (`MocapOfFleet`; the fleet file's `mocap` section names it), which the bridge reads with the real client."""
    out.mkdir(parents=True, exist_ok=True)
    uris = [f"udp://127.0.0.1:{p}" for p in free_udp_ports(agents)]
    path = out / "crazyflies.yaml"
    from services.bridge_cf.fleet import LinkSpec
    from services.fleet.fsm import FlightSettings

    hostname = f"127.0.0.1:{free_tcp_port()}" if mocap else None
    path.write_text(virtual_fleet_text(map_spec, agents, flight=FlightSettings(**(flight or FAST_FLIGHT)),
                                       link=LinkSpec.model_validate(link) if link else None, uris=uris,
                                       mocap_hostname=hostname))
    fleet = VirtualFleet(fleet_settings(path)).start()
    server, source = serve_fleet_mocap(fleet, hostname, mocap_hz) if hostname is not None else (None, None)
    ep = free_tcp_endpoint()
    log = (out / "up.log").open("wb")
    proc = subprocess.Popen([sys.executable, "-m", "services.cli", "up", "--bridge", "crazyflie", "--crazyflies",
                             str(path), "--map", map_spec, "--listen", ep, "--mission", mission, "--no-monitor",
                             "--out", str(out), *extra], stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=new_session, process_group=None if new_session else 0)
    log.close()
    return RadioMission(out, fleet, proc, ep, mission, path, mocap=server, mocap_source=source)
