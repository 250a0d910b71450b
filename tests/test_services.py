"""The services as real processes on real Zenoh over loopback (explicit endpoints, multicast scouting off).

Every process runs in its own session and is torn down with SIGINT, then SIGKILL; every wait has a deadline.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import threading
import time
from collections import defaultdict
from collections.abc import Iterator
from pathlib import Path

import msgpack
import pytest
from helpers import await_for, client, run_mission, spawn, start_up, stop

from services.bench.procs import group_member_with, group_pids
from shared.bus.streams import Streams
from shared.bus.zenoh_bus import Bus, BusSettings, free_tcp_endpoint
from shared.msgs.codec import decode, encode
from shared.msgs.models import AgentState, Header, Heartbeat, Intent, Mission, Observation

HDR = Header(sender="test", seq=1, t_mono_ns=1, t_wall_ns=1)


@pytest.fixture
def router() -> Iterator[tuple[Bus, str]]:
    ep = free_tcp_endpoint()
    bus = Bus(BusSettings(mission="t", listen=(ep,), mode="router"), "router", "test")
    yield bus, ep
    bus.close()


@pytest.mark.timeout(500)
def test_that_the_readme_main_command_explores_to_99_percent_seen_through_subscriptions_and_again_from_empty(
        tmp_path: Path) -> None:
    # the README's main command (faster drones, no drawing, a loopback endpoint this test listens on) in an empty
    # folder to the end; then the same command again in the same folder for 8 s, enough to show it starts a
    # mission of its own from an empty map
    ep = free_tcp_endpoint()
    proc = spawn("up", "--speed", "20", "--no-monitor", "--listen", ep, "--max-time", "300", log=tmp_path / "up0.log",
                 cwd=tmp_path)
    try:
        bus = client(ep, "up")  # the default mission id
        agents: set[str] = set()
        coverage = [0.0]  # the highest coverage published
        lock = threading.Lock()

        def on_mission(m: Mission, _k: str) -> None:
            with lock:
                coverage[0] = max(coverage[0], m.coverage)

        def on_state(s: AgentState, _k: str) -> None:
            with lock:
                agents.add(s.agent)

        bus.subscribe(Streams.MISSION, on_mission)
        bus.subscribe(Streams.STATE, on_state)
        rc = proc.wait(360)
        bus.close()
    finally:
        stop([proc])
    log = (tmp_path / "up0.log").read_text()
    assert rc == 0, log
    assert agents == {"cf1", "cf2", "cf3", "cf4"}
    assert coverage[0] > 0.99
    run = (tmp_path / "runs" / "up" / "latest").resolve()
    assert str(run.relative_to(tmp_path)) + "/report.md" in log  # the command names its own run folder
    report = json.loads((run / "report.json").read_text())
    assert report["end_reason"] == "coverage" and report["coverage"] > 0.99 and report["resumed_from"] is None
    assert set(report["path_lengths_m"]) == {"cf1", "cf2", "cf3", "cf4"} and report["max_path_m"] > 20
    assert all(code == 0 for code in report["exit_codes"].values()), report["exit_codes"]
    assert (run / "map.png").stat().st_size > 0 and (run / "coverage.png").stat().st_size > 0
    assert report["n_deltas"] > 0 and report["intents"] > 0
    # the safety invariants from the recorded states; the recording's two clocks give the same answer
    from safety import assert_safe

    from services.monitor.invariants import check_recording

    inv = assert_safe(run, "generated:0", 4, min_samples=4 * 20 * 5)  # at least 5 s of 20 Hz states per drone
    assert inv.rejected == 0 and inv.unknown < 0.05 * inv.comparisons  # states came without long gaps
    sent = check_recording(run / "mission.mcap", 1.0, None, clock="sent")
    assert abs(sent.min_distance_m - inv.min_distance_m) < 0.2
    # the same command again in the same folder
    again = spawn("up", "--speed", "20", "--no-monitor", "--max-time", "8", log=tmp_path / "up1.log", cwd=tmp_path)
    try:
        rc = again.wait(240)
    finally:
        stop([again])
    out = (tmp_path / "up1.log").read_text()
    assert rc == 1, out  # a mission stopped by its time limit exits 1
    run_b = (tmp_path / "runs" / "up" / "latest").resolve()
    assert str(run_b.relative_to(tmp_path)) + "/report.md" in out
    b = json.loads((run_b / "report.json").read_text())
    assert run_b != run and b["run_id"] != report["run_id"] and b["resumed_from"] is None
    assert b["end_reason"] == "time_limit" and b["coverage"] < report["coverage"]
    log_b = (run_b / "logs" / "map-server.log").read_text()
    assert "starting from an empty belief" in log_b and "resum" not in log_b
    assert json.loads((run / "report.json").read_text()) == report  # the first run's files are untouched


def _bad_payloads(valid_other: bytes) -> list[bytes]:
    unknown_version = msgpack.packb({"kind": "agent_state_v9", "hdr": HDR.model_dump()}, use_bin_type=True)
    wrong_type = msgpack.packb({**AgentState(hdr=HDR, agent="cf1", x_m=0, y_m=0, z_m=0, yaw_rad=0).model_dump(),
                                "x_m": "far"}, use_bin_type=True)
    return [b"\xc1", b"", b"\x00" * (5 * 1024 * 1024), unknown_version, wrong_type, valid_other]


@pytest.mark.timeout(240)
def test_that_bad_messages_on_every_key_are_counted_and_change_nothing(router, tmp_path: Path) -> None:
    bus, ep = router
    common = ["--connect", ep, "--mission", "t"]
    procs = [
        spawn("service", "map-server", *common, "--map", "generated:1", log=tmp_path / "map.log"),
        spawn("service", "sensor-sim", *common, "--map", "generated:1", log=tmp_path / "sensor.log"),
        spawn("service", "arbiter", *common, log=tmp_path / "arbiter.log"),
        spawn("service", "bridge-sim", *common, "--drones=", log=tmp_path / "bridge.log"),
        spawn("service", "planner", *common, "--agent", "cf1", "--team", "cf1", log=tmp_path / "planner.log"),
    ]
    try:
        k = bus.keys
        for role, inst in (("map-server", "main"), ("sensor-sim", "main"), ("arbiter", "main"), ("bridge", "sim"),
                           ("planner", "cf1")):
            await_for(lambda r=role, i=inst: bool(bus.live_instances(r, i, 0.3)), 60, f"{role} up")
        beats: dict[str, Heartbeat] = {}
        traffic: dict[str, int] = defaultdict(int)
        bus.subscribe(Streams.HEARTBEAT, lambda m, _k: beats.__setitem__(m.hdr.sender, m))
        bus.subscribe_raw(k.everything(), lambda _p, key: traffic.__setitem__(key.split("/")[-1], traffic[key.split(
            "/")[-1]] + 1))
        await_for(lambda: len(beats) >= 5, 30, "heartbeats")
        snap0 = bus.query(Streams.MAP_SNAPSHOT)
        await_for(lambda: (s := bus.query(Streams.MAP_SNAPSHOT)) is not None and s.rev >= 1, 30,
                  "initial scan")
        snap1 = bus.query(Streams.MAP_SNAPSHOT)
        assert snap1 is not None
        rev0 = snap1.rev
        assert snap0 is not None
        time.sleep(0.5)
        before = dict(traffic)
        intent = encode(Intent(hdr=HDR, agent="cf1", x_m=1.0, y_m=1.0, yaw_rad=0.0))
        state = encode(AgentState(hdr=HDR, agent="cf1", x_m=0, y_m=0, z_m=0, yaw_rad=0))
        bad_obs = encode(Observation(hdr=HDR, agent="cf1", cells=b"not zlib", values=b""))
        targets = {
            k.of(Streams.OBSERVATION, agent="cf1"): [*_bad_payloads(state), bad_obs],
            k.of(Streams.STATE, agent="cf1"): _bad_payloads(intent),
            k.of(Streams.TEAM_STATE, agent="cf1"): _bad_payloads(intent),
            k.of(Streams.INTENT, agent="cf1"): _bad_payloads(state),
            k.of(Streams.GOAL, agent="cf1"): _bad_payloads(state),
            k.of(Streams.MAP_DELTA): _bad_payloads(state),
            k.of(Streams.MAP_DELTA_NACK, agent="cf1"): _bad_payloads(state),
            k.of(Streams.MISSION): _bad_payloads(state),
            k.of(Streams.ESTOP): _bad_payloads(state),
            k.of(Streams.LAND_ALL): _bad_payloads(state),
        }
        for key, payloads in targets.items():
            for p in payloads:
                bus.put_raw(key, p)
        # each service counts the keys it listens to: the map server observations and delta nacks; the planner
        # team states, intents, goals, deltas and the mission; the arbiter intents, states, e-stop, land-all and the
        # mission (whose completion ends its re-take-offs of orphan-landed drones)
        expected = {"map-server-main": 7 + 6, "sensor-sim-main": 6, "arbiter-main": 6 * 5, "bridge-sim": 6 * 4,
                    "planner-cf1": 6 * 5}
        await_for(lambda: all(beats.get(s) is not None and beats[s].rejected >= n for s, n in expected.items()), 30,
                  f"rejections counted {({s: b.rejected for s, b in beats.items()})}")
        for s, n in expected.items():
            assert beats[s].rejected == n, (s, beats[s].rejected)
        time.sleep(0.5)
        assert all(p.poll() is None for p in procs), "a service died"
        snap = bus.query(Streams.MAP_SNAPSHOT)
        assert snap is not None and snap.rev == rev0  # the map did not change
        after = dict(traffic)
        for stream in ("goal", "intent", "observation", "delta"):  # nothing was produced from bad input
            assert after.get(stream, 0) - before.get(stream, 0) == sum(
                len(v) for key, v in targets.items() if key.endswith(stream)), stream
    finally:
        stop(procs)
    assert all(p.returncode == 0 for p in procs), [p.returncode for p in procs]


@pytest.mark.timeout(120)
def test_that_a_second_service_claiming_an_existing_agent_id_is_refused(router, tmp_path: Path) -> None:
    bus, ep = router
    common = ["--connect", ep, "--mission", "t"]
    first = spawn("service", "planner", *common, "--agent", "cf1", "--team", "cf1,cf2", log=tmp_path / "a.log")
    try:
        await_for(lambda: bool(bus.live_instances("planner", "cf1", 0.3)), 60, "first planner")
        second = spawn("service", "planner", *common, "--agent", "cf1", "--team", "cf1,cf2", log=tmp_path / "b.log")
        rc = second.wait(60)
        assert rc == 2
        assert "already running" in (tmp_path / "b.log").read_text()
        assert first.poll() is None and len(bus.live_instances("planner", "cf1", 0.5)) == 1
    finally:
        stop([first])


@pytest.mark.timeout(200)
def scheduling(pid: int) -> set[tuple[int, int]]:
    """(policy, real-time priority) of every thread of a process."""
    out = set()
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            out.add((os.sched_getscheduler(int(task.name)) & 0xFF, os.sched_getparam(int(task.name)).sched_priority))
        except OSError:  # a thread that ended meanwhile
            continue
    return out


def role_of(pid: int) -> str:
    """The `marvel service ROLE` of a process (`up` for the launcher, `router` for a router process)."""
    argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    i = argv.index(b"services.cli")
    return (argv[i + 2] if argv[i + 1] == b"service" else argv[i + 1]).decode()


def test_that_ctrl_c_stops_every_process_within_5_s(tmp_path: Path) -> None:
    proc, ep = start_up(tmp_path, "stop", 2, "generated:2")
    try:
        bus = client(ep, "stop")
        states: list[AgentState] = []
        bus.subscribe(Streams.STATE, lambda m, _k: states.append(m))
        await_for(lambda: len({s.agent for s in states}) == 2 and len(states) > 40, 120, "drones flying")
        # launcher + map, sensor, arbiter, bridge, 2 planners (the planners start once the bridge is up)
        await_for(lambda: len(group_pids(proc.pid)) >= 7, 30, f"every service started {group_pids(proc.pid)}")
        await_for(lambda: len(bus.live_instances("planner", "*", 0.3)) == 2, 60, "both planners live")
        if os.geteuid() == 0:  # the decision loop's light services and the router (the launcher) under SCHED_RR 5,
            # the bridge under SCHED_RR 10, the planners at normal priority
            sched = {role_of(p): scheduling(p) for p in group_pids(proc.pid)}
            rr, other = os.SCHED_RR, os.SCHED_OTHER
            assert {r: sched[r] for r in ("map-server", "sensor-sim", "arbiter")} == {
                r: {(rr, 5)} for r in ("map-server", "sensor-sim", "arbiter")}, sched
            assert sched["up"] == {(rr, 5)}, sched  # the launcher routes the mission
            assert sched["bridge-sim"] == {(rr, 10)} and sched["planner"] == {(other, 0)}, sched
        # (an e-stop now ends the mission by itself: tests/test_operator_safety.py)
        bus.close()
        t0 = time.monotonic()
        proc.send_signal(signal.SIGINT)  # the launcher alone: it must stop its children itself
        proc.wait(10)
        took = time.monotonic() - t0
        await_for(lambda: not group_pids(proc.pid), 2.0, "no process left")
    finally:
        stop([proc])
    assert took <= 5.0, took
    report = json.loads((tmp_path / "latest" / "report.json").read_text())
    assert report["end_reason"] == "interrupted"
    assert all(code == 0 for code in report["exit_codes"].values()), report["exit_codes"]


def test_that_decode_of_the_recorded_stream_matches(tmp_path: Path) -> None:
    from services.monitor.recording import Recorder, read_recording

    r = Recorder(tmp_path / "m.mcap")
    msg = encode(Mission(hdr=HDR, rev=1, coverage=0.5, state="running"))
    r.write(1, 2, "marvel/t/mission", msg)
    r.write(3, 4, "marvel/t/mission", b"\xc1")
    r.close()
    recs = list(read_recording(tmp_path / "m.mcap"))
    assert [(a, b, c) for a, b, c, _ in recs] == [(1, 2, "marvel/t/mission"), (3, 4, "marvel/t/mission")]
    assert decode(recs[0][3]) is not None and recs[1][3] == b"\xc1"


@pytest.mark.timeout(180)
def test_that_a_restarted_map_server_resumes_its_own_snapshot_and_refuses_another_maps(router, tmp_path: Path
                                                                                      ) -> None:
    bus, ep = router
    common = ["--connect", ep, "--mission", "t"]
    snap_file = tmp_path / "map.snapshot"

    def map_server(map_spec: str, run_id: str, log: str) -> subprocess.Popen[bytes]:
        return spawn("service", "map-server", *common, "--map", map_spec, "--snapshot", str(snap_file),
                     "--snapshot-every", "0.2", "--run-id", run_id, log=tmp_path / log)

    first = map_server("generated:1", "run-a", "a.log")
    sensor = spawn("service", "sensor-sim", *common, "--map", "generated:1", log=tmp_path / "s.log")
    try:
        await_for(lambda: (s := bus.query(Streams.MAP_SNAPSHOT, 0.5)) is not None and s.rev >= 1,
                  60, "initial scan merged")
        before = bus.query(Streams.MAP_SNAPSHOT)
        assert before is not None and before.identity is not None and before.identity.run_id == "run-a"
    finally:
        stop([sensor, first])
    assert first.returncode == 0 and snap_file.exists()
    stored = snap_file.read_bytes()

    # the same run restarted (the launcher's restart, or the same command by hand): resumes
    second = map_server("generated:1", "run-a", "b.log")
    try:
        await_for(lambda: bool(bus.live_instances("map-server", "main", 0.3)), 60, "restarted map server")
        after = bus.query(Streams.MAP_SNAPSHOT)
        assert after is not None and after.rev == before.rev and after.data == before.data
    finally:
        stop([second])
    assert "resuming this mission's own snapshot" in (tmp_path / "b.log").read_text()
    stored = snap_file.read_bytes()

    # a mission on another map finds the file: refused with an error naming both maps; the file is untouched
    other = map_server("generated:2", "run-b", "c.log")
    assert other.wait(60) == 2
    err = (tmp_path / "c.log").read_text()
    assert "marvel: error: map server: refusing snapshot" in err and "gen-1" in err and "gen-2" in err, err
    assert snap_file.read_bytes() == stored

    # a new run of the same mission and map: starts empty, the old run's file is kept aside
    fresh = map_server("generated:1", "run-c", "d.log")
    try:
        await_for(lambda: bool(bus.live_instances("map-server", "main", 0.3)), 60, "new run's map server")
        new = bus.query(Streams.MAP_SNAPSHOT)
        assert new is not None and new.rev == 0 and new.identity is not None and new.identity.run_id == "run-c"
    finally:
        stop([fresh])
    assert "starting from an empty belief" in (tmp_path / "d.log").read_text()
    assert (tmp_path / "map.snapshot.run-run-a").read_bytes() == stored


@pytest.mark.timeout(400)
def test_that_the_shipped_marvel_policy_flies_a_service_mission(tmp_path: Path) -> None:
    weights = Path(__file__).parents[1] / "policy_weights" / "marvel" / "policy.pt"
    if not weights.is_file():
        pytest.skip("no shipped marvel weights in this checkout")
    rc, report = run_mission(tmp_path, "pol", 2, "generated:4", "--planner", "marvel", "--speed", "20",
                             "--max-time", "300")
    assert rc == 0, (tmp_path / "up.log").read_text()
    assert report["end_reason"] == "coverage" and report["planner"] == "marvel" and report["intents"] > 10


@pytest.mark.timeout(400)
def test_that_the_predictive_planner_flies_a_4_drone_mission_with_the_shipped_predictor(tmp_path: Path) -> None:
    # each planner process runs the learned map predictor on its own replica of the map
    rc, report = run_mission(tmp_path, "prd", 4, "generated:0", "--planner", "predictive", "--speed", "10",
                             "--max-time", "300")
    assert rc == 0, (tmp_path / "up.log").read_text()
    assert report["end_reason"] == "coverage" and report["coverage"] >= 0.99 and report["planner"] == "predictive"
    assert all(p["errors"] == 0 for p in report["planner_errors"].values()) and len(report["planner_errors"]) == 4
    assert report["intents"] > 20 and report["plan_ms_p95"] > 0


@pytest.mark.timeout(400)
def test_that_a_killed_map_server_is_restarted_and_the_mission_completes(tmp_path: Path) -> None:
    proc, ep = start_up(tmp_path, "rl13", 3, "generated:5", "--speed", "20", "--max-time", "300")
    try:
        bus = client(ep, "rl13")
        cov: list[float] = []
        bus.subscribe(Streams.MISSION, lambda m, _k: cov.append(m.coverage))
        await_for(lambda: bool(cov) and cov[-1] > 0.4, 200, "mission under way")
        pid = group_member_with(proc.pid, "service map-server")
        assert pid is not None
        before = cov[-1]
        os.kill(pid, signal.SIGKILL)
        t_kill = time.monotonic()
        await_for(lambda: group_member_with(proc.pid, "service map-server") not in (None, pid), 10,
                  "map server restarted")
        n = len(cov)
        await_for(lambda: len(cov) > n, 10, "mission state again")
        resumed_s = time.monotonic() - t_kill
        await_for(lambda: cov[-1] >= before, 10, "coverage back to where it was")  # no map regression kept
        rc = proc.wait(300)
        bus.close()
    finally:
        stop([proc])
    report = json.loads((tmp_path / "latest" / "report.json").read_text())
    assert rc == 0, (tmp_path / "up.log").read_text()
    assert report["end_reason"] == "coverage" and report["restarts"] == {"map-server": 1}
    # the report's event log tells the restart: when it exited (SIGKILL) and when the launcher restarted it
    md = (tmp_path / "latest" / "report.md").read_text()
    ev = {e["kind"]: e for e in report["events"] if e["who"] == "map-server"}
    assert set(ev) == {"exited", "restarted"}, report["events"]
    assert 0 < ev["exited"]["t_s"] <= ev["restarted"]["t_s"] < ev["exited"]["t_s"] + 3.0, ev
    for kind, says in (("exited", "| exited | map-server | code -9 (SIGKILL); restarted"),
                       ("restarted", "| restarted | map-server | restart 1 ")):
        rows = [line for line in md.splitlines() if says in line]
        # the table shows the time to a tenth (rounded from the unrounded time, the JSON keeps milliseconds)
        assert len(rows) == 1 and abs(float(rows[0].split("|")[1]) - ev[kind]["t_s"]) <= 0.051, (rows, ev)
    assert "* restarts: map-server 1" in md and "| end | launcher | coverage |" in md, md
    assert resumed_s < 6.0, resumed_s
    log = (tmp_path / "latest" / "logs" / "map-server.log").read_text()
    assert log.count("resuming this mission's own snapshot") == 1, log  # the restart, not the first start


@pytest.mark.timeout(180)
def test_that_a_planner_or_sensor_that_disagrees_with_the_map_servers_mission_exits_naming_both(router, tmp_path: Path
                                                                                              ) -> None:
    bus, ep = router
    common = ["--connect", ep, "--mission", "t"]
    server = spawn("service", "map-server", *common, "--map", "generated:1", "--fov", "120", "--range", "10",
                   "--team", "cf1,cf2", log=tmp_path / "map.log")
    try:
        await_for(lambda: bool(bus.live_instances("map-server", "main", 0.3)), 60, "map server up")
        info = bus.query(Streams.MAP_INFO)
        assert info is not None and info.identity is not None and info.identity.fov_deg == 120.0
        cases = {
            "fov": (["planner", "--agent", "cf1", "--team", "cf1,cf2", "--fov", "90"],
                    "field of view 90 deg differs from the mission's 120 deg"),
            "range": (["planner", "--agent", "cf2", "--team", "cf1,cf2", "--range", "12"],
                      "sensor range 12 m differs from the mission's 10 m"),
            # each planner case flies its own id: two cases on one id race for it ("already running")
            "team": (["planner", "--agent", "cf3", "--team", "cf1,cf3,cf2"], "team cf1,cf3,cf2 differs"),
            "sensor-map": (["sensor-sim", "--map", "generated:2"], "is not the mission's gen-1"),
            "sensor-fov": (["sensor-sim", "--map", "generated:1", "--fov", "90"], "field of view 90 deg differs"),
        }
        procs = {name: spawn("service", args[0], *common, *args[1:], log=tmp_path / f"{name}.log")
                 for name, (args, _says) in cases.items()}
        try:
            for name, (_args, says) in cases.items():
                assert procs[name].wait(60) == 2, name
                log = (tmp_path / f"{name}.log").read_text()
                assert "marvel: error: " in log and says in log, (name, log)
        finally:
            stop(list(procs.values()))
        # agreeing services run: the planner takes the mission's sensor from the map server
        ok = spawn("service", "planner", *common, "--agent", "cf1", "--team", "cf1,cf2", log=tmp_path / "ok.log")
        try:
            await_for(lambda: bool(bus.live_instances("planner", "cf1", 0.3)), 60, "agreeing planner up")
            time.sleep(1.0)
            assert ok.poll() is None, (tmp_path / "ok.log").read_text()
        finally:
            stop([ok])
    finally:
        stop([server])


def test_that_only_the_decision_loops_light_services_are_started_realtime() -> None:
    from services.launcher.commands import service_commands
    from services.launcher.settings import UpSettings
    from services.priority import REALTIME_ROLES

    on = dict(service_commands(UpSettings(agents=2, map="generated:0"), "tcp/127.0.0.1:7447", "run"))
    assert {n for n, a in on.items() if "--realtime" in a} == set(REALTIME_ROLES) == {"sensor-sim", "map-server",
                                                                                       "arbiter"}
    assert all(on[n][:2] == [n, "--realtime"] for n in REALTIME_ROLES)  # right after the service name
    off = service_commands(UpSettings(agents=2, map="generated:0", realtime=False), "tcp/127.0.0.1:7447", "run")
    assert not any("--realtime" in a for _, a in off)


def test_that_marvel_priority_0_keeps_a_realtime_service_at_normal_priority(monkeypatch: pytest.MonkeyPatch) -> None:
    from services.priority import raise_loop_priority

    before = os.sched_getscheduler(0)
    monkeypatch.setenv("MARVEL_PRIORITY", "0")
    assert raise_loop_priority(True) == "real-time priority off (MARVEL_PRIORITY=0)"
    assert raise_loop_priority(False) == "normal priority"
    assert os.sched_getscheduler(0) == before
