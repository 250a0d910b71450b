"""Failover (RL-01, docs/reliability.md §1): a planner SIGKILLed mid-mission and not restarted. Its teammates see it
lost within 0.5 s and finish the map; with a standby planner on the bus, the standby takes the drones of the killed
process over (two drones in one planner process: the standby's gathering and the one-drone case run the same code)
and they fly again."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from helpers import await_for, client, spawn, start_up, stop
from safety import assert_safe

from services.bench.failover_bench import Heard, lost_lines, lost_times
from services.bench.procs import group_member_with
from shared.bus.streams import Streams
from shared.msgs.models import AgentState, Goal, Intent

TEAM = "cf1,cf2,cf3,cf4"


def spawn_module(module: str, *args: str, log: Path) -> subprocess.Popen[bytes]:
    with log.open("wb") as f:
        return subprocess.Popen([sys.executable, "-m", module, *args], stdout=f, stderr=subprocess.STDOUT,
                                start_new_session=True)


def _kill_planner(launcher: subprocess.Popen[bytes], needle: str) -> tuple[float, float]:
    """SIGKILL the launcher's planner process whose command line holds `needle`; when (monotonic, wall) [s]."""
    pid = group_member_with(launcher.pid, needle)
    assert pid is not None, needle
    os.kill(pid, signal.SIGKILL)
    return time.monotonic(), time.time()


def _finished(tmp_path: Path, rc: int) -> tuple[Path, dict[str, Any]]:
    """The run folder and report of a 4-drone generated:3 mission that exited `rc`, checked safe, exit 0 and
    ended at 99 % coverage."""
    run = tmp_path / "latest"
    report = json.loads((run / "report.json").read_text())
    assert_safe(run, "generated:3", 4)  # whatever failed, no drone came too close to another or left the fence
    assert rc == 0, (tmp_path / "up.log").read_text()[-2000:]
    assert report["end_reason"] == "coverage" and report["coverage"] > 0.99
    return run, report


@pytest.mark.timeout(400)
def test_that_a_killed_planner_is_detected_and_the_team_finishes(tmp_path: Path) -> None:
    mission = "fo0"
    proc, ep = start_up(tmp_path, mission, 4, "generated:3", "--speed", "20", "--max-time", "300",
                        "--max-restarts", "0", "--orphan-land", "3")
    procs = [proc]
    try:
        bus = client(ep, mission)
        heard = Heard()
        heard.attach(bus)
        cov, intents = heard.coverage, heard.intents
        modes: dict[str, set[str]] = {}
        bus.subscribe(Streams.STATE, lambda m, _k: modes.setdefault(m.agent, set()).add(m.mode)
                      if not cov or cov[-1] < 0.99 else None)  # until the mission's own landing
        await_for(lambda: bool(cov) and cov[-1] > 0.3, 200, "a third of the map")
        t_kill, wall_kill = _kill_planner(proc, "--agent cf2")
        rc = proc.wait(300)
        bus.close()
    finally:
        stop(procs)
    run, report = _finished(tmp_path, rc)
    assert report["exit_codes"]["planner-cf2"] == -signal.SIGKILL
    every = lost_times(run, "cf2")
    seen = [t for t in every if t >= wall_kill - 0.01]
    if len(seen) < len(every):  # a teammate that thought it lost while it was there (a loaded machine): reported
        print(f"false alarms before the kill: {len(every) - len(seen)}; lines: {lost_lines(run, 'cf2')}")
    assert len(seen) == 3, (seen, lost_lines(run, "cf2"))  # each teammate noticed it, once
    detect_s = max(seen) - wall_kill
    assert detect_s <= 0.5 + 0.01, detect_s  # (log stamps have 1 ms resolution)
    after = [t - t_kill for t, it in intents if t > t_kill and it.agent != "cf2"]
    print(f"detected after {detect_s:.3f} s (latest teammate); first teammate intent {min(after):.2f} s after the kill")
    arbiter_log = (run / "logs" / "arbiter.log").read_text()
    # the report's event log tells it: the planner's exit for good, then the orphan landing
    events = [(e["kind"], e["who"]) for e in report["events"]]
    md = (run / "report.md").read_text()
    assert ("exited_for_good", "planner-cf2") in events and "| exited_for_good | planner-cf2 | code -9 (SIGKILL)" in md
    assert ("orphan_landing", "cf2") in events and ("standby_takeover", "planner-cf2") not in events, report["events"]
    # held, then landed by the arbiter after --orphan-land 3 s; the others never
    assert "cf2: landing it (orphan landing: planner lost" in arbiter_log and "landed" in modes["cf2"]
    assert "taking it off again" not in arbiter_log  # its planner never came back
    assert all("landed" not in modes[a] for a in ("cf1", "cf3", "cf4")), modes


@pytest.mark.timeout(400)
def test_that_a_standby_takes_over_every_drone_of_a_killed_planner_process_that_served_two(tmp_path: Path) -> None:
    """Per-host planning: four drones in two planner processes (cf1,cf2 and cf3,cf4). SIGKILL of the second:
    one standby takes both drones over together, neither is landed as an orphan, and the team finishes."""
    mission = "fo3"
    proc, ep = start_up(tmp_path, mission, 4, "generated:3", "--speed", "20", "--max-time", "300",
                        "--max-restarts", "0", "--orphan-land", "3", "--planner-processes", "2")
    procs = [proc]
    try:
        bus = client(ep, mission)
        heard = Heard()
        heard.attach(bus)
        cov, intents, goals = heard.coverage, heard.intents, heard.goals
        procs.append(spawn("service", "planner", "--standby", "--team", TEAM, "--connect", ep, "--mission",
                           mission, log=tmp_path / "standby.log"))
        await_for(lambda: bool(cov) and cov[-1] > 0.3, 200, "a third of the map")
        assert group_member_with(proc.pid, "--agent cf") is None  # no process of a single drone
        t_kill, _wall = _kill_planner(proc, "--agents cf3,cf4")
        rc = proc.wait(300)
        bus.close()
    finally:
        stop(procs)
    run, report = _finished(tmp_path, rc)
    assert report["exit_codes"]["planner-cf3"] == -signal.SIGKILL and "planner-cf4" not in report["exit_codes"]
    standby_log = (tmp_path / "standby.log").read_text()
    assert "standby: taking over cf3" in standby_log and "standby: taking over cf4" in standby_log
    assert "landing it" not in (run / "logs" / "arbiter.log").read_text()  # no orphan landing
    events = [(e["kind"], e["who"]) for e in report["events"]]
    for agent in ("cf3", "cf4"):  # each drone's planner came back in the standby, and its drone flew on
        assert ("standby_takeover", f"planner-{agent}") in events, report["events"]
        new = {it.hdr.seq for t, it in intents if t > t_kill and it.agent == agent}
        taken = [t - t_kill for t, g in goals if t > t_kill and g.agent == agent and not g.hold
                 and g.intent_seq in new]
        assert taken, f"{agent} never flew again"
        print(f"standby: {agent}'s first approved goal {min(taken):.2f} s after the kill")
        assert min(taken) <= 2.0 + 1.0  # target 2 s; measured figure in the campaign


def _fair_share(paths: dict[str, float], agent: str) -> tuple[float, float]:
    """(agent's path, mean of its teammates') [m]."""
    others = [v for a, v in paths.items() if a != agent]
    return paths[agent], sum(others) / len(others)


@pytest.mark.timeout(400)
def test_that_a_killed_planner_arbiter_or_bridge_is_restarted_and_the_drones_go_on_from_where_they_are(
        tmp_path: Path) -> None:
    # three kills in one mission, each restarted by the launcher: cf2's planner (its drone is orphan-landed after
    # --orphan-land 0.5 s, before the new planner is up, and taken off again once it is), the arbiter (approves
    # nothing until it knows where the drones are), then the simulated bridge (its drones resume from their last
    # published states, not from their take-off poses)
    proc, ep = start_up(tmp_path, "fa", 4, "generated:3", "--speed", "20", "--max-time", "300",
                        "--orphan-land", "0.5")
    lock = threading.Lock()
    last: dict[str, AgentState] = {}
    firsts: dict[str, AgentState] = {}
    origin: dict[str, AgentState] = {}  # each drone's first state: its take-off pose
    bridge_killed = threading.Event()
    try:
        bus = client(ep, "fa")
        cov: list[float] = []
        goals: list[tuple[float, Goal]] = []

        def on_state(m: AgentState, _k: str) -> None:
            with lock:
                origin.setdefault(m.agent, m)
                if not bridge_killed.is_set():
                    last[m.agent] = m
                elif m.hdr.sender != last[m.agent].hdr.sender or m.hdr.seq < last[m.agent].hdr.seq:
                    firsts.setdefault(m.agent, m)  # the restarted bridge's first state of this drone

        bus.subscribe(Streams.MISSION, lambda m, _k: cov.append(m.coverage))
        bus.subscribe(Streams.GOAL, lambda m, _k: goals.append((time.monotonic(), m)))
        bus.subscribe(Streams.STATE, on_state)
        await_for(lambda: bool(cov) and cov[-1] > 0.15, 200, "mission under way")
        pid = group_member_with(proc.pid, "--agent cf2")
        assert pid is not None
        os.kill(pid, signal.SIGKILL)
        t_planner = time.monotonic()
        await_for(lambda: any(g.takeoff and g.agent == "cf2" for _, g in goals), 60, "cf2 taken off again")
        t_up = time.monotonic()
        with lock:
            at_up = {a: st.path_m for a, st in last.items()}
        await_for(lambda: bool(cov) and cov[-1] > 0.35, 200, "mission under way")
        pid = group_member_with(proc.pid, "service arbiter")
        assert pid is not None
        os.kill(pid, signal.SIGKILL)
        t_kill = time.monotonic()
        await_for(lambda: group_member_with(proc.pid, "service arbiter") not in (None, pid), 10, "arbiter restarted")
        t_back = time.monotonic()
        await_for(lambda: bool(cov) and cov[-1] > 0.6, 200, "most of the map")
        pid = group_member_with(proc.pid, "service bridge-sim")
        assert pid is not None
        with lock:
            os.kill(pid, signal.SIGKILL)
            bridge_killed.set()
        await_for(lambda: len(firsts) == 4, 30, "every drone's state from the restarted bridge")
        rc = proc.wait(300)
        bus.close()
    finally:
        stop([proc])
    run = tmp_path / "latest"
    report = json.loads((run / "report.json").read_text())
    assert_safe(run, "generated:3", 4)  # whatever failed, no drone came too close to another or left the fence
    assert rc == 0, (tmp_path / "up.log").read_text()[-2000:]
    assert report["end_reason"] == "coverage"
    assert report["restarts"] == {"planner-cf2": 1, "arbiter": 1, "bridge-sim": 1}, report["restarts"]
    orders = [(round(t - t_planner, 2), "land" if g.land else "takeoff", g.reason) for t, g in goals
              if g.agent == "cf2" and (g.land or g.takeoff)]
    gained = {a: report["path_lengths_m"][a] - at_up[a] for a in at_up}
    print(f"cf2's planner killed and restarted: the arbiter's orders {orders}; taken off again "
          f"{t_up - t_planner:.1f} s after the kill; paths from then to the end {gained}; whole mission "
          f"{report['path_lengths_m']}")
    assert [k for _, k, _ in orders][:2] == ["land", "takeoff"], orders
    mine, theirs = _fair_share(gained, "cf2")
    assert mine > 0.5 * theirs and mine > 10.0, gained  # it explored its share again
    assert not [g for t, g in goals if t_kill + 0.05 < t < t_back], "a goal was approved while no arbiter ran"
    after = [t - t_back for t, g in goals if t > t_back and not g.hold]
    assert after, "no goal after the restart"
    log = (run / "logs" / "arbiter.log").read_text()
    print(f"first approved goal {min(after):.2f} s after the restarted arbiter's process appeared")
    assert log.count("knows where every drone will be") == 2  # each arbiter's gate opened (intents waited)
    errors = {a: math.hypot(firsts[a].x_m - last[a].x_m, firsts[a].y_m - last[a].y_m) for a in firsts}
    home = {a: math.hypot(origin[a].x_m - last[a].x_m, origin[a].y_m - last[a].y_m) for a in firsts}
    print("bridge-sim restarted: each drone's first state against its last before the kill: "
          + ", ".join(f"{a} {last[a].mode}->{firsts[a].mode} {errors[a]:.3f} m off (its take-off pose "
                      f"{home[a]:.1f} m away; path {last[a].path_m:.1f}->{firsts[a].path_m:.1f} m)"
                      for a in sorted(firsts)))
    # where they were, not at their take-off poses: within one state period of flight (states go out at 20 Hz,
    # the black box is written after each round of them, at 1 m/s x the time scale of 20: 1 m a period)
    assert max(errors.values()) <= 1.5, errors
    assert sum(home.values()) > 4 * 3.0, home  # (the take-off poses are far: the check means something)
    assert all(firsts[a].mode in ("flying", "hovering") for a in firsts if last[a].mode in ("flying", "hovering"))
    assert all(firsts[a].z_m > 0.5 for a in firsts if last[a].mode == "flying")  # still in the air, no take-off
    assert all(firsts[a].path_m >= last[a].path_m - 1e-6 for a in firsts)  # odometers go on


@pytest.mark.timeout(400)
def test_that_a_stopped_or_hung_planner_is_detected_within_3_heartbeat_periods_and_its_drone_flies_again(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # two faults in one mission (RL-02, docs/reliability.md §1): cf4's planner busy-loops for 8 s early on
    # (`fault_planners`: connected, token alive, no heartbeats), and once it is back, cf2's is SIGSTOPped for 7 s (at a
    # fifth of the map at least). Both are lost for longer than --orphan-land (2 s): the arbiter lands their drones, and
    # takes each off again once its planner is back; the drone then explores on. The fresh mission's first goal is timed
    # too. (Speed 10, not 20: at 20 an idle machine finished the map while cf2 was still stopped.)
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(Path(__file__).parent), os.environ.get("PYTHONPATH", "")]))
    proc, ep = start_up(tmp_path, "fs", 4, "generated:3", "--speed", "10", "--max-time", "300",
                        "--planner", "fault_planners:HangingExplorer")
    lock = threading.Lock()
    intents: list[float] = []
    goals: list[tuple[float, Goal]] = []
    states: dict[str, list[tuple[float, str, float]]] = {}  # agent -> (time, mode, path_m)
    try:
        bus = client(ep, "fs")
        cov: list[float] = []
        bus.subscribe(Streams.MISSION, lambda m, _k: cov.append(m.coverage))

        def on_intent(_m: Intent, _k: str) -> None:
            with lock:
                intents.append(time.monotonic())

        def on_goal(m: Goal, _k: str) -> None:
            with lock:
                goals.append((time.monotonic(), m))

        def on_state(m: AgentState, _k: str) -> None:
            with lock:
                states.setdefault(m.agent, []).append((time.monotonic(), m.mode, m.path_m))

        bus.subscribe(Streams.INTENT, on_intent)
        bus.subscribe(Streams.GOAL, on_goal)
        bus.subscribe(Streams.STATE, on_state)
        cf1_log = tmp_path / "latest" / "logs" / "planner-cf1.log"
        await_for(lambda: cf1_log.is_file() and "the planner of cf4 is back" in cf1_log.read_text(), 200,
                  "cf4's planner back from its hang")
        await_for(lambda: bool(cov) and cov[-1] > 0.2, 200, "a fifth of the map")
        pid = group_member_with(proc.pid, "--agent cf2")
        assert pid is not None
        os.kill(pid, signal.SIGSTOP)  # connected, but its loop (and its heartbeats) stop
        wall_stop = time.time()
        time.sleep(7.0)  # lost within 3 s, landed 2 s later
        os.kill(pid, signal.SIGCONT)
        t_cont = time.monotonic()
        with lock:
            at_cont = {a: rows[-1][2] for a, rows in states.items()}
        rc = proc.wait(300)
        t_end = time.monotonic()
        bus.close()
    finally:
        stop([proc])
    run = tmp_path / "latest"
    report = json.loads((run / "report.json").read_text())
    assert_safe(run, "generated:3", 4)  # whatever failed, no drone came too close to another or left the fence
    assert rc == 0 and report["end_reason"] == "coverage", (tmp_path / "up.log").read_text()[-2000:]
    assert report["restarts"] == {}  # neither was restarted: both came back by themselves
    # a fresh mission: the first goal within 1 s of the planners' first intents (the start-up gate does not wait
    # its 10 s for drones that take off without a goal)
    first_goal = min(t for t, g in goals if not g.hold and not g.land and not g.takeoff)
    print(f"fresh mission: first approved goal {first_goal - min(intents):.2f} s after the first intent")
    assert first_goal - min(intents) <= 1.0
    seen = lost_times(run, "cf2")
    assert len(seen) == 3, lost_lines(run, "cf2")
    detect_s = max(seen) - wall_stop
    print(f"a SIGSTOPped planner: detected by every teammate within {detect_s:.2f} s")
    # RL-02 (docs/reliability.md §1): 3 periods of a 1 Hz heartbeat (ours is 2 Hz, timeout 3 s)
    assert detect_s <= 3.0 + 0.1
    logs = {a: (run / "logs" / f"planner-{a}.log").read_text() for a in ("cf1", "cf2", "cf3", "cf4")}
    assert sum(logs[a].count("the planner of cf2 is back") for a in ("cf1", "cf3", "cf4")) == 3
    hang = [float(line.rsplit(" ", 1)[1]) for line in logs["cf4"].splitlines() if "hanging at wall time" in line]
    assert len(hang) == 1, "cf4's planner did not hang"
    seen = lost_times(run, "cf4")
    assert len(seen) == 3, lost_lines(run, "cf4")
    hang_s = max(seen) - hang[0]
    print(f"a busy-looping planner: detected within {hang_s:.2f} s")
    assert hang_s <= 3.0 + 0.1
    assert all(logs[a].count("the planner of cf4 is back") == 1 for a in ("cf1", "cf2", "cf3"))
    # each orphan was landed and taken off again, on the bus: the arbiter's goals (land / takeoff, with reasons)
    # and the drone's modes
    for agent in ("cf2", "cf4"):
        orders = [(t, "land" if g.land else "takeoff", g.reason) for t, g in goals
                  if g.agent == agent and (g.land or g.takeoff)]
        print(f"{agent}: {orders}")
        kinds = [k for _, k, _ in orders]
        assert kinds[:2] == ["land", "takeoff"], orders
        assert orders[0][2].startswith("orphan landing") and orders[1][2].startswith("re-take-off"), orders
        modes = [m for t, m, _ in states[agent] if t > orders[0][0]]
        assert "landed" in modes and "flying" in modes[modes.index("landed"):], agent
        assert "flies again after a landing" in logs[agent]
    lengths = report["path_lengths_m"]
    after = {a: lengths[a] - at_cont.get(a, 0.0) for a in lengths}
    mine, theirs = _fair_share(after, "cf2")
    print(f"paths (whole mission) {lengths}; after cf2's planner came back: cf2 {mine:.1f} m, teammates' mean "
          f"{theirs:.1f} m ({after})")
    t_up = next(t for t, g in goals if g.agent == "cf2" and g.takeoff)
    since_up = {a: lengths[a] - max((p for t, _, p in states[a] if t <= t_up), default=0.0) for a in lengths}
    mine, theirs = _fair_share(since_up, "cf2")
    print(f"from cf2's re-take-off to the end: cf2 {mine:.1f} m, teammates' mean {theirs:.1f} m ({since_up})")
    assert mine >= 0.5 * theirs and mine > 5.0, since_up  # it flew its share again, not 0 m
    print(f"cf2's planner resumed {t_end - t_cont:.0f} s before the end of the run")


@pytest.mark.timeout(400)
def test_that_a_flood_of_bad_input_on_every_key_changes_nothing_and_is_counted(tmp_path: Path) -> None:
    proc, ep = start_up(tmp_path, "ff", 4, "generated:3", "--speed", "10", "--max-time", "300")
    procs = [proc]
    try:
        bus = client(ep, "ff")
        cov: list[float] = []
        bus.subscribe(Streams.MISSION, lambda m, _k: cov.append(m.coverage))
        await_for(lambda: bool(cov) and cov[-1] > 0.1, 200, "mission under way")
        bus.close()
        flood = spawn_module("services.bench.hostile", "flood", "--connect", ep, "--mission", "ff", "--identity",
                             "monitor/hostile", "--rate", "1000", "--seconds", "10", log=tmp_path / "flood.log")
        procs.append(flood)
        assert flood.wait(60) == 0, (tmp_path / "flood.log").read_text()
        rc = proc.wait(300)
    finally:
        stop(procs)
    sent = json.loads((tmp_path / "flood.log").read_text().strip().splitlines()[-1])["sent"]
    # 1 kHz is the sender's aim: on a loaded 2-core machine it gets out fewer (4,567 at load average 15)
    assert sum(sent.values()) > 3000 and sent.get("replay", 0) > 0 and sent.get("oversize", 0) > 0, sent
    report = json.loads((tmp_path / "latest" / "report.json").read_text())
    assert_safe(tmp_path / "latest", "generated:3", 4)
    assert rc == 0 and report["end_reason"] == "coverage", (tmp_path / "up.log").read_text()[-2000:]
    assert report["restarts"] == {} and all(c == 0 for c in report["exit_codes"].values()), report["exit_codes"]
    rejected = report["service_rejections"]
    print(f"flood sent {sent}; rejected by services {rejected}")
    assert all(rejected[s] > 0 for s in ("map-server-main", "arbiter-main", "planner-cf1", "bridge-sim")), rejected


def test_that_a_cut_off_watcher_declares_nobody_lost() -> None:
    from shared.coord.liveness import PeerWatch

    w = PeerWatch()
    for peer in ("planner/cf1", "planner/cf2", "map-server/main"):
        w.on_token(peer, True, now=0.0)
        w.on_heartbeat(peer, 1, now=0.0)
    w.on_token("planner/cf2", False, now=1.0)  # cf2 goes, the rest is still heard
    assert w.lost(now=1.3, among="planner/", me="planner/cf1") == {"planner/cf2": "liveliness token gone"}
    w.on_token("map-server/main", False, now=1.0)  # our link goes: everyone else vanishes at once
    assert w.lost(now=1.3, among="planner/", me="planner/cf1") == {}  # our own token proves nothing
    assert w.lost(now=5.0, among="planner/", me="planner/cf1") == {}  # nor our own heartbeats


def test_that_a_watcher_that_was_stopped_itself_blames_nobody_for_its_own_pause() -> None:
    from shared.coord.liveness import PeerWatch

    w = PeerWatch(heartbeat_timeout_s=3.0, stall_s=1.0)
    for peer in ("planner/cf1", "planner/cf3", "planner/cf4"):
        w.on_token(peer, True, now=0.0)
        w.on_heartbeat(peer, 1, now=0.0)
    for t in (0.5, 1.0, 1.5):
        assert w.lost(now=t, among="planner/", me="planner/cf2") == {}
    # cf2 (the watcher) is SIGSTOPped from 1.5 s to 6.5 s; on waking, cf1's and cf3's queued heartbeats come in
    # first and cf4's is still on its way: without the stall rule cf4 would be declared lost (6.5 s old)
    w.on_heartbeat("planner/cf1", 2, now=6.5)
    w.on_heartbeat("planner/cf3", 2, now=6.5)
    assert w.lost(now=6.5, among="planner/", me="planner/cf2") == {}
    w.on_heartbeat("planner/cf4", 2, now=6.6)
    assert w.lost(now=6.7, among="planner/", me="planner/cf2") == {}
    # a peer that really stops after that is still found out on time
    for t in (7.0, 8.0, 9.0, 9.5):
        w.on_heartbeat("planner/cf1", int(t), now=t)
        w.on_heartbeat("planner/cf3", int(t), now=t)
        assert w.lost(now=t, among="planner/", me="planner/cf2") == {}
    assert w.lost(now=9.8, among="planner/", me="planner/cf2") == {"planner/cf4": "no heartbeat for 3.2 s"}
