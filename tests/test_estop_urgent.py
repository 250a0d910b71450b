"""The e-stop's safety path: handled on the Zenoh callback thread (`Runtime.subscribe_urgent`), so it reaches the
drones while the bridge's service loop is busy; and the bridges' real-time priority (`priority.raise_priority`).

The bridge tests run the real bridge processes with their service loop made to sleep 3 s on a goal: before the
urgent path, the e-stop waited in the inbox behind it.
"""

from __future__ import annotations

import ctypes
import json
import os
import resource
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from helpers import await_for, sentinel_round_trip

from services.bench.radio_mission import FAST_FLIGHT, free_udp_ports
from services.runtime import Received, Runtime
from shared.bus.streams import Streams
from shared.bus.zenoh_bus import Bus, BusSettings, free_tcp_endpoint
from shared.msgs.models import AgentState, EStop, Goal

ROOT = Path(__file__).resolve().parents[1]
PR_CAPBSET_DROP, CAP_SYS_NICE = 24, 23
BLOCK_S = 3.0
"""How long the patched service loop sleeps on a goal [s]."""
BLOCKING_BRIDGE = """
import sys, time, pathlib
import services.bridge.server as s
marker, rest = pathlib.Path(sys.argv[1]), sys.argv[2:]
original = s._handle
def slow(*args):
    if isinstance(args[2].msg, s.Goal):  # the service loop sleeps on every goal
        marker.write_text(str(time.monotonic()))
        time.sleep({block_s})
    original(*args)
s._handle = slow
from services.cli import main
sys.exit(main(["service", *rest]))
"""


@pytest.fixture
def router() -> Iterator[tuple[Bus, str]]:
    ep = free_tcp_endpoint()
    bus = Bus(BusSettings(mission="urgent", listen=(ep,), mode="router"), "tester", "main")
    yield bus, ep
    bus.close()


def _goal(bus: Bus, agent: str) -> Goal:
    return Goal(hdr=bus.stamp(), agent=agent, goal_id=1, x_m=0.5, y_m=0.5, z_m=1.0, yaw_rad=0.0, intent_seq=0)


def _spawn_blocking(module: str, marker: Path, log: Path, *args: str) -> subprocess.Popen[bytes]:
    code = BLOCKING_BRIDGE.format(module=module, block_s=BLOCK_S)
    with log.open("wb") as f:
        return subprocess.Popen([sys.executable, "-c", code, str(marker), *args], stdout=f, stderr=subprocess.STDOUT,
                                cwd=ROOT, start_new_session=True)


def _stop(p: subprocess.Popen[bytes]) -> None:
    if p.poll() is None:
        p.terminate()
        try:
            p.wait(15)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5)


@pytest.mark.timeout(30)
def test_that_an_urgent_handler_runs_on_arrival_and_what_it_declines_or_fails_on_reaches_the_inbox(
        router: tuple[Bus, str]) -> None:
    # Fixture: a runtime on a client session of the router
    pub, ep = router
    rt = Runtime(Bus(BusSettings(mission="urgent", connect=(ep,), mode="client"), "bridge", "unit"))
    ran: list[tuple[str, str]] = []

    def handler(item: Received[EStop]) -> bool:
        ran.append((threading.current_thread().name, item.msg.reason))
        if item.msg.reason == "boom":
            raise RuntimeError("handler bug")
        return item.msg.reason == "handled"

    try:
        rt.subscribe_urgent(Streams.ESTOP, handler)
        sentinel_round_trip(rt.bus, pub)
        # Test
        for reason in ("handled", "declined", "boom"):
            pub.publish(Streams.ESTOP, EStop(hdr=pub.stamp(), reason=reason))
        await_for(lambda: len(ran) == 3, 5, "three handler calls")
        inbox: list[str] = []  # the failed one reaches the inbox after its handler raised: wait for both
        await_for(lambda: inbox.extend(i.msg.reason for i in rt.drain(0.05)) or len(inbox) >= 2, 5, "inbox items")
        # Assert: the handler ran off the main thread for each; the declined and the failed ones are in the inbox
        assert [r for _, r in ran] == ["handled", "declined", "boom"]
        assert all(name != threading.main_thread().name for name, _ in ran)
        assert inbox == ["declined", "boom"]
    finally:
        rt.bus.close()


@pytest.mark.timeout(30)
def test_that_the_sim_bridge_stops_its_drones_while_its_service_loop_is_blocked(router: tuple[Bus, str],
                                                                                tmp_path: Path) -> None:
    # Fixture: the real bridge-sim process, its loop made to sleep 3 s on a goal
    bus, ep = router
    states: list[tuple[float, AgentState]] = []
    bus.subscribe(Streams.STATE, lambda m, _k: states.append((time.monotonic(), m)))
    marker = tmp_path / "blocked"
    p = _spawn_blocking("bridge_sim", marker, tmp_path / "bridge.log", "bridge-sim", "--connect", ep, "--mission",
                        "urgent", "--drones", "cf1:0,0,0;cf2:2,0,0", "--time-scale", "2")
    try:
        await_for(lambda: {s.agent for _, s in states if s.mode == "flying"} == {"cf1", "cf2"}, 20, "both flying")
        bus.publish(Streams.GOAL, _goal(bus, "cf1"), agent="cf1")
        await_for(marker.exists, 5, "the loop blocked on the goal")
        time.sleep(0.1)
        # Test: e-stop while the loop sleeps
        t0 = time.monotonic()
        bus.publish(Streams.ESTOP, EStop(hdr=bus.stamp(), reason="test"))
        await_for(lambda: {s.agent for t, s in states if t >= t0 and s.mode == "estop"} == {"cf1", "cf2"}, 2.0,
                  "estop states")
        took = max(min(t for t, s in states if t >= t0 and s.mode == "estop" and s.agent == a) for a in ("cf1", "cf2"))
        # Assert: both stopped long before the loop woke up, in the callback; nothing flies afterwards
        assert took - t0 < 0.5
        assert time.monotonic() - float(marker.read_text()) < BLOCK_S  # the loop still sleeps
        time.sleep(BLOCK_S)
        last = {s.agent: s.mode for _, s in states}
        assert last == {"cf1": "estop", "cf2": "estop"}
    finally:
        _stop(p)
    log = (tmp_path / "bridge.log").read_text()
    assert "e-stop: 2 drones stopped in the callback" in log


@pytest.mark.timeout(30)
def test_that_the_radio_bridge_sends_the_estop_to_every_crazyflie_while_its_service_loop_is_blocked(
        router: tuple[Bus, str], tmp_path: Path) -> None:
    # Fixture: two virtual Crazyflies here, the real bridge-crazyflie process, its loop made to sleep on a goal
    from services.bridge_cf.fleet import LinkSpec
    from services.fleet.fsm import FlightSettings
    from services.launcher.team import virtual_fleet_text
    from services.virtual_cf.fleet import VirtualFleet, fleet_settings

    bus, ep = router
    path = tmp_path / "crazyflies.yaml"
    path.write_text(virtual_fleet_text("generated:0", 2, flight=FlightSettings(**FAST_FLIGHT), link=LinkSpec(),
                                       uris=[f"udp://127.0.0.1:{p}" for p in free_udp_ports(2)]))
    states: list[AgentState] = []
    bus.subscribe(Streams.STATE, lambda m, _k: states.append(m))
    marker = tmp_path / "blocked"
    with VirtualFleet(fleet_settings(path)) as fleet:
        p = _spawn_blocking("bridge_cf", marker, tmp_path / "bridge.log", "bridge-crazyflie", "--connect", ep,
                            "--mission", "urgent", "--crazyflies", str(path), "--cache-dir", str(tmp_path / "toc"))
        try:
            await_for(lambda: {s.agent for s in states if s.mode == "flying"} == {"cf1", "cf2"}, 20, "both flying")
            bus.publish(Streams.GOAL, _goal(bus, "cf1"), agent="cf1")
            await_for(marker.exists, 5, "the loop blocked on the goal")
            time.sleep(0.1)
            # Test
            t0 = time.monotonic()
            bus.publish(Streams.ESTOP, EStop(hdr=bus.stamp(), reason="test"))
            await_for(lambda: all(any(e.kind == "estop" and e.t_s >= t0 for e in v.events()) for v in fleet), 2.0,
                      "the e-stop packet at both")
            took = max(min(e.t_s for e in v.events() if e.kind == "estop" and e.t_s >= t0) for v in fleet) - t0
            # Assert: both packets out long before the loop woke up, by the callback
            assert took < 0.5
            assert time.monotonic() - float(marker.read_text()) < BLOCK_S
        finally:
            _stop(p)
    assert "e-stop: 2 drones stopped in the callback" in (tmp_path / "bridge.log").read_text()


PRIORITY_PROBE = """
import json, os, threading
from services.priority import raise_priority
line = raise_priority(7)
later = []
t = threading.Thread(target=lambda: later.append(os.sched_getscheduler(0)))
t.start(); t.join()
def policy(tid):
    try:
        return os.sched_getscheduler(int(tid)) & 0xFF
    except ProcessLookupError:  # a thread that ended between the listing and the query
        return None
tasks = [p for p in map(policy, os.listdir("/proc/self/task")) if p is not None]
print(json.dumps({"line": line, "tasks": tasks, "later": later[0] & 0xFF, "prio": os.sched_getparam(0).sched_priority,
                  "RR": os.SCHED_RR, "OTHER": os.SCHED_OTHER}))
"""


def _probe(preexec: Callable[[], None] | None = None) -> dict[str, Any]:
    out = subprocess.run([sys.executable, "-c", PRIORITY_PROBE], check=False, capture_output=True, text=True,
                         cwd=ROOT, timeout=20, preexec_fn=preexec, env=dict(os.environ, PYTHONDONTWRITEBYTECODE="1"))
    assert out.returncode == 0, out.stderr
    r: dict[str, Any] = json.loads(out.stdout)
    return r


@pytest.mark.timeout(30)
@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() != 0, reason="needs root (CAP_SYS_NICE)")
def test_that_raise_priority_puts_every_thread_under_sched_rr_where_permitted() -> None:
    r = _probe()
    assert r["line"] == f"real-time priority: SCHED_RR 7 on {len(r['tasks'])} threads"
    assert set(r["tasks"]) == {r["RR"]} and r["later"] == r["RR"] and r["prio"] == 7


def _without_sys_nice() -> None:
    """In the child before exec: no rtprio limit, and CAP_SYS_NICE dropped from the bounding set (so the exec'd
    process lacks it even as root)."""
    resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
    if ctypes.CDLL(None, use_errno=True).prctl(PR_CAPBSET_DROP, CAP_SYS_NICE, 0, 0, 0) != 0:
        os._exit(97)


@pytest.mark.timeout(30)
@pytest.mark.skipif(sys.platform != "linux", reason="Linux scheduling")
def test_that_raise_priority_keeps_normal_priority_and_says_so_when_not_permitted() -> None:
    r = _probe(_without_sys_nice if os.geteuid() == 0 else None)
    assert "real-time priority not permitted" in str(r["line"]) and "CAP_SYS_NICE" in str(r["line"])
    assert set(r["tasks"]) == {r["OTHER"]} and r["later"] == r["OTHER"]
