"""The bridge server's own logic (`services.bridge.server`) over a fake back-end that records what it is asked: the
e-stop path on the callback thread, the loop's catch-up after it, and the landing before the links close."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import pytest

from services.bridge.server import (
    BridgeServer,
    EStopPath,
    MonotonicClock,
    PoseSample,
    ServerSettings,
    estop_now,
    land_before_close,
)
from services.bridge_sim.service import BridgeSimSettings, SimDroneSpec
from services.fleet.core import FleetCore
from services.fleet.fsm import Command, CommandKind
from services.fleet.settings import Fleet
from services.runtime import Received
from shared.bus.streams import Streams
from shared.msgs.models import AgentState, EStop, Header, LinkStats, MissionEnd

LOG = logging.getLogger("marvel.bridge-test")
NAMES = ("cf1", "cf2", "cf3")


def _fleet(land_s: float = 0.2) -> Fleet:
    f = BridgeSimSettings(drones=tuple(SimDroneSpec(n, float(i), 0.0) for i, n in enumerate(NAMES))).fleet()
    return replace(f, flight=replace(f.flight, height_m=0.5, takeoff_s=0.1, land_s=land_s))


class FakeBackend:
    """Drones that go where they are told at once [arena frame]: a take-off puts one at its height, a landing on
    the ground (except for the drones in `stuck`, which stay where they are); every call is recorded."""

    def __init__(self, fleet: Fleet, unreachable: tuple[str, ...] = (), stuck: tuple[str, ...] = ()) -> None:
        self.clock = MonotonicClock()
        self.z = {d.name: 0.0 for d in fleet.drones}
        self.xy = {d.name: d.initial_xyz_m[:2] for d in fleet.drones}
        self.unreachable, self.stuck = unreachable, stuck
        self.sent: dict[str, list[CommandKind]] = {n: [] for n in self.z}
        self.estops: list[tuple[str, ...]] = []
        self.calls: list[str] = []

    def connect(self) -> None:
        self.calls.append("connect")

    def start(self, core: FleetCore) -> None:
        self.calls.append("start")
        now = self.clock()
        for n in core.names:
            self.execute(n, core.start(n, now))

    def samples(self) -> list[PoseSample]:
        return [PoseSample(n, *self.xy[n], z, 0.0, None) for n, z in self.z.items()]

    def execute(self, name: str, cmds: list[Command]) -> None:
        for c in cmds:
            self.sent[name].append(c.kind)
            if c.kind == CommandKind.TAKEOFF:
                self.z[name] = c.z_m
            elif c.kind == CommandKind.LAND and name not in self.stuck:
                self.z[name] = 0.0

    def estop(self, names: tuple[str, ...]) -> list[str]:
        self.estops.append(names)
        return [n for n in names if n not in self.unreachable]

    def reopen(self, name: str) -> None:
        self.calls.append(f"reopen {name}")

    def link_stats(self, name: str, hdr: Header, reconnects: int) -> LinkStats | None:
        return None

    def close(self) -> None:
        self.calls.append("close")


class FakeBus:
    """What the server uses of a `Bus`: stamps, publications (recorded), liveliness."""

    def __init__(self) -> None:
        self.seq = 0
        self.published: list[tuple[str, Any, dict[str, str]]] = []
        self.alive: list[str] = []

    def stamp(self) -> Header:
        self.seq += 1
        return Header(sender="bridge-test", seq=self.seq, t_mono_ns=time.monotonic_ns(), t_wall_ns=time.time_ns())

    def publish(self, stream: Any, msg: Any, **parts: str) -> int:
        self.published.append((stream.name, msg, parts))
        return 1

    def declare_alive(self, role: str, instance: str) -> None:
        self.alive.append(instance)

    def states(self, mode: str) -> list[AgentState]:
        return [m for s, m, _ in self.published if s == Streams.STATE.name and m.mode == mode]


class FakeRuntime:
    """What the server uses of a `Runtime`: an inbox, the urgent handler it registers, the stop flag."""

    def __init__(self) -> None:
        self.bus = FakeBus()
        self.stop = threading.Event()
        self.ended: MissionEnd | None = None
        self.urgent: Callable[[Received[Any]], bool] | None = None
        self.inbox: list[Received[Any]] = []
        self.lock = threading.Lock()

    def subscribe_urgent(self, stream: Any, handler: Callable[[Received[Any]], bool]) -> None:
        self.urgent = handler

    def subscribe(self, stream: Any) -> None:
        pass

    def announce(self) -> None:
        pass

    def post(self, msg: object) -> None:
        with self.lock:
            self.inbox.append(Received(msg, time.monotonic()))

    def drain(self, timeout_s: float) -> list[Received[Any]]:
        time.sleep(min(timeout_s, 0.01))
        with self.lock:
            out, self.inbox = self.inbox, []
        return out


def _estop(bus: FakeBus) -> Received[EStop]:
    return Received(EStop(hdr=bus.stamp(), reason="test"), time.monotonic())


def test_that_the_estop_callback_reaches_every_drone_each_time_and_publishes_their_states_once(
        caplog: pytest.LogCaptureFixture) -> None:
    # Fixture: three drones with published states; cf3's link is gone (the back-end cannot reach it)
    fleet = _fleet()
    backend = FakeBackend(fleet, unreachable=("cf3",))
    backend.z["cf1"] = 0.7  # where cf1 is now, higher than at its last publication
    bus, path = FakeBus(), EStopPath()
    for n in NAMES:
        path.published[n] = AgentState(hdr=bus.stamp(), agent=n, x_m=1.0, y_m=2.0, z_m=0.5, yaw_rad=0.0,
                                       mode="flying", at_goal=True)
    # Test: the e-stop arrives twice (the arbiter relays a latched one)
    with caplog.at_level("WARNING", logger=LOG.name):
        first = estop_now(backend, NAMES, fleet.transform, path, bus, _estop(bus), LOG)  # type: ignore[arg-type]
        second = estop_now(backend, NAMES, fleet.transform, path, bus, _estop(bus), LOG)  # type: ignore[arg-type]
    # Assert: every drone asked both times; the reached ones' states published once, as estop, where they are now
    assert backend.estops == [NAMES, NAMES] and not first and not second and path.seen.is_set()
    stopped = bus.states("estop")
    assert [s.agent for s in stopped] == ["cf1", "cf2"] and not any(s.at_goal for s in stopped)
    x, y, _ = fleet.transform.to_map(*backend.xy["cf1"], 0.0)
    assert (stopped[0].x_m, stopped[0].y_m, stopped[0].z_m) == pytest.approx((x, y, 0.7))
    assert [r.getMessage().split(" in the callback")[0] for r in caplog.records] == ["e-stop: 2 drones stopped"]


def test_that_the_landing_before_close_names_the_drone_that_never_landed(caplog: pytest.LogCaptureFixture) -> None:
    # Fixture: three drones in the air; cf2 ignores its landing
    fleet = _fleet(land_s=0.2)
    core = FleetCore(fleet)
    backend = FakeBackend(fleet, stuck=("cf2",))
    now = backend.clock()
    for n in NAMES:
        core.on_sample(n, *backend.xy[n], 0.0, 0.0, None, now)
        backend.execute(n, core.start(n, now))
    rounds: list[float] = []
    # Test
    t0 = time.monotonic()
    with caplog.at_level("INFO", logger=LOG.name):
        land_before_close(core, backend, FakeRuntime(), LOG, 1.0,  # type: ignore[arg-type]
                          lambda wall, _now: rounds.append(wall))
    took = time.monotonic() - t0
    # Assert: every drone told to land once; the whole wait for cf2; cf1 and cf3 down, cf2 named in the one error
    assert all(backend.sent[n] == [CommandKind.ARM, CommandKind.TAKEOFF, CommandKind.LAND] for n in NAMES)
    assert 1.0 <= took < 1.5 and len(rounds) > 10
    logged = [(r.levelname, r.getMessage()) for r in caplog.records]
    assert ("INFO", "cf1: landed") in logged and ("INFO", "cf3: landed") in logged
    errors = [m for lvl, m in logged if lvl == "ERROR"]
    assert len(errors) == 1 and errors[0].startswith("cf2: not landed") and "z 0.50 m" in errors[0], errors


def test_that_the_server_starts_after_the_estop_path_is_live_catches_up_and_lands_before_closing() -> None:
    # Fixture: the server over the fake back-end, on a thread of its own
    fleet = _fleet()
    core = FleetCore(fleet)
    backend, rt = FakeBackend(fleet), FakeRuntime()
    server = BridgeServer(backend, core, rt, LOG, ServerSettings(tick_hz=50.0, state_hz=20.0,  # type: ignore[arg-type]
                                                                land_wait_s=2.0))
    codes: list[int] = []
    t = threading.Thread(target=lambda: codes.append(server.run()), daemon=True)
    t.start()
    deadline = time.monotonic() + 5.0
    while not all(core.drones[n].fsm.state == "flying" for n in NAMES) and time.monotonic() < deadline:
        time.sleep(0.02)
    # Test: the e-stop on the callback thread (the handler the server registered), then a stop signal
    assert rt.urgent is not None and backend.calls[:2] == ["connect", "start"]
    assert not rt.urgent(_estop(rt.bus))
    while not all(core.drones[n].fsm.state == "estop" for n in NAMES) and time.monotonic() < deadline:
        time.sleep(0.02)
    rt.stop.set()
    t.join(5.0)
    # Assert: stopped by the callback, the core caught up on its own (the message never reached the inbox), every
    # drone sent one e-stop command after that; nothing left to land; the links closed; published and announced
    assert codes == [0] and backend.estops == [NAMES] and backend.calls[-1] == "close"
    assert all(backend.sent[n] == [CommandKind.ARM, CommandKind.TAKEOFF, CommandKind.EMERGENCY_STOP] for n in NAMES)
    assert {s.agent for s in rt.bus.states("estop")} == set(NAMES) and rt.bus.alive == list(NAMES)


def test_that_a_team_state_goes_out_at_its_rate_and_at_once_on_every_change() -> None:
    from services.bridge.server import TeamStateTimer
    from shared.msgs.models import AgentState, Header

    def st(mode: str = "flying", goal: int = 3, at: bool = False, seq: int = 1) -> AgentState:
        return AgentState(hdr=Header(sender="bridge-sim", seq=seq, t_mono_ns=seq, t_wall_ns=seq), agent="cf1",
                          x_m=0.0, y_m=0.0, z_m=1.0, yaw_rad=0.0, mode=mode, goal_id=goal, at_goal=at)

    t = TeamStateTimer(hz=2.0)
    sent = [now for now in (0.0, 0.05, 0.1, 0.45, 0.5, 0.55) if t.due(st(), now)]
    assert sent == [0.0, 0.5]  # 20 Hz in, 2 Hz out
    assert t.due(st(at=True), 0.6)  # an arrival: at once
    assert not t.due(st(at=True), 0.65)
    assert t.due(st(goal=4), 0.7)  # a new goal: at once
    assert t.due(st(mode="landing", goal=4), 0.75)  # a mode change: at once
    other = AgentState(hdr=Header(sender="bridge-sim", seq=9, t_mono_ns=9, t_wall_ns=9), agent="cf2", x_m=0.0,
                       y_m=0.0, z_m=1.0, yaw_rad=0.0)
    assert t.due(other, 0.76)  # each drone on its own clock


def test_that_the_fleet_cores_own_decisions_go_out_as_notes_and_a_repeat_only_every_5_s() -> None:
    from services.bridge.notes import REPEAT_S, NoteFilter

    # Fixture: cf1 idles at 3.5 V under its warning level 3.8 V, cf2 at 3.5 V under its minimum 3.7 V
    fleet = _fleet()
    drones = tuple(replace(d, preflight_warn_v=3.8) if d.name == "cf1" else
                   replace(d, preflight_min_v=3.7) if d.name == "cf2" else d for d in fleet.drones)
    fleet = replace(fleet, drones=drones)
    core = FleetCore(fleet)

    class Batteries(FakeBackend):
        def samples(self) -> list[PoseSample]:
            return [PoseSample(n, *self.xy[n], z, 0.0, 3.5) for n, z in self.z.items()]

    backend, rt = Batteries(fleet), FakeRuntime()
    server = BridgeServer(backend, core, rt, LOG, ServerSettings(tick_hz=50.0, state_hz=20.0,  # type: ignore[arg-type]
                                                                land_wait_s=1.0, first_sample_s=1.0))
    t = threading.Thread(target=server.run, daemon=True)
    t.start()
    deadline = time.monotonic() + 5.0
    while core.drones["cf1"].fsm.state != "flying" and time.monotonic() < deadline:
        time.sleep(0.02)
    time.sleep(0.2)
    rt.stop.set()
    t.join(5.0)
    # Assert: both checks are notes on the drone's key, cf2 never armed, cf1 and cf3 flew
    notes = [(parts["agent"], m.what) for s, m, parts in rt.bus.published if s == Streams.NOTE.name]
    assert ("cf2", "take-off refused: idle battery 3.50 V below the pre-flight minimum 3.70 V") in notes, notes
    assert ("cf1", "idle battery 3.50 V below the pre-flight warning level 3.80 V: taking off") in notes, notes
    assert backend.sent["cf2"] == [] and CommandKind.TAKEOFF in backend.sent["cf1"] + backend.sent["cf3"]
    # the filter: the same text for the same drone once per REPEAT_S; an event for every drone is no note
    f = NoteFilter()
    events = [(0.0, "cf1", "non-finite pose sample ignored"), (0.0, "cf2", "non-finite pose sample ignored"),
              (0.0, "*", "emergency stop")]
    assert f.due(events, 10.0) == [("cf1", events[0][2]), ("cf2", events[1][2])]
    assert f.due(events[:1], 10.0 + REPEAT_S - 0.1) == [] and f.suppressed == 1
    assert f.due(events[:1], 10.0 + REPEAT_S) == [("cf1", events[0][2])]
