"""`marvel up --bridge crazyflie` end to end: real service processes, the bridge's real cflib code over `udp://`
links to four virtual Crazyflies in this process. Figures over repeated trials:
`python -m services.bench.radio_bench`."""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import pytest

from services.bench.procs import group_member_with
from services.bench.radio_mission import start_radio_mission, wait_for

NAMES = ("cf1", "cf2", "cf3", "cf4")


def _report(out: Path) -> dict:
    return json.loads((out / "report.json").read_text())


@pytest.mark.timeout(300)
def test_that_four_virtual_crazyflies_explore_a_generated_map_to_99_percent_and_land(tmp_path: Path) -> None:
    # Fixture
    m = start_radio_mission(tmp_path, mission="cfe2e", extra=("--max-time", "200"))
    try:
        m.connect()
        # Test: the mission runs to its end on its own, except that its bridge is SIGKILLed once mid-mission: the
        # launcher restarts it, and it takes the drones over in the air (their own estimates), with no take-off
        wait_for(lambda: m.watch.coverage > 0.3, 120, "30 % coverage", m.proc)
        pid = group_member_with(m.proc.pid, "bridge-crazyflie")
        assert pid is not None
        heights = {v.name: v.pose().z_m for v in m.fleet}
        os.kill(pid, signal.SIGKILL)
        m.proc.wait(240)
        log = (tmp_path / "up.log").read_text()
        # Assert: complete, every service exited cleanly, drones flew and then landed, no packet was refused
        assert m.proc.returncode == 0, log
        rep = _report(m.run_dir)
        assert rep["end_reason"] == "coverage" and rep["coverage"] > 0.99 and rep["bridge"] == "crazyflie"
        assert rep["restarts"] == {"bridge-crazyflie": 1}, rep["restarts"]
        assert set(rep["path_lengths_m"]) == set(NAMES) and min(rep["path_lengths_m"].values()) > 20
        assert all(code == 0 for code in rep["exit_codes"].values()), rep["exit_codes"]
        assert m.watch.coverage > 0.99 and all("flying" in [md for _, md in m.watch.modes[n]] for n in NAMES)
        bridge_log = (m.run_dir / "logs" / "bridge-crazyflie.log").read_text()
        print(f"heights at the bridge's kill {heights}; resumed in the air: "
              f"{bridge_log.count('already in the air (its own estimate)')}")
        for v in m.fleet:
            kinds = [e.kind for e in v.events()]
            flight = [k for k in kinds if k != "reset_estimation"]
            assert flight[:2] == ["arm", "takeoff"] and kinds.count("go_to") > 10 and "landed" in kinds, kinds[:5]
            assert flight.count("takeoff") == 1 and flight.count("arm") == 1, flight  # never taken off again
            assert kinds.count("reset_estimation") <= 1  # the restarted bridge left the flying drone's estimator
            assert f"{v.name}: already in the air" in bridge_log or heights[v.name] < 0.2, heights
            assert not v.state().flying and v.pose().z_m < 0.06
            c = v.counters()
            assert c.malformed == 0 and c.unknown == 0 and c.rejected == 0, c
    finally:
        m.close()


@pytest.mark.timeout(300)
def test_that_a_dropped_link_is_lost_in_1_5_s_a_closed_one_reopened_a_low_battery_lands_and_the_team_finishes(
        tmp_path: Path) -> None:
    # Fixture
    m = start_radio_mission(tmp_path, mission="cfloss", extra=("--max-time", "200"))
    try:
        m.connect()
        wait_for(lambda: m.watch.coverage > 0.2, 120, "20 % coverage", m.proc)
        # Test 1: cf2's radio goes silent mid-mission; cf4's port closes, so cflib's udp driver closes its link
        t0 = time.monotonic()
        cf4 = m.fleet.by_name("cf4")
        m.fleet.by_name("cf2").drop_link(True)
        cf4.close_port(True)
        latency = m.watch.wait_first("cf2", "lost", t0, 5, "cf2 published lost", m.proc) - t0
        m.watch.wait_first("cf4", "lost", t0, 5, "cf4 published lost", m.proc)
        # Test 2: then cf3's battery falls below the fleet file's land_v (3.3 V) and stays there
        t1 = time.monotonic()
        m.fleet.by_name("cf3").set_vbat(3.2)
        # Test 3: cf4 answers again 1.5 s after its port closed; the bridge reopens the link (back-off from 0.5 s)
        time.sleep(max(0.0, t0 + 1.5 - time.monotonic()))
        cf4.close_port(False)
        t_open = time.monotonic()
        t_back = m.watch.wait_first("cf4", "flying", t_open, 15, "cf4 flying again", m.proc)
        wait_for(lambda: any(e.kind == "land" and e.t_s >= t1 for e in m.fleet.by_name("cf3").events()), 10,
                 "cf3 told to land")
        t_land = min(e.t_s for e in m.fleet.by_name("cf3").events() if e.kind == "land" and e.t_s >= t1)
        m.proc.wait(240)
        # Assert: the link loss detected and published within 1.5 s; cf3 landed after the 2 s the voltage must
        # stay low (motor-load dips do not count); cf4 came back without a second take-off or estimator reset and
        # flew goals again; cf1 and cf4 completed the mission
        assert latency <= 1.5, latency
        assert 2.0 <= t_land - t1 <= 3.0, t_land - t1
        assert m.watch.first("cf3", "landed", t1) is not None
        assert m.proc.returncode == 0, (tmp_path / "up.log").read_text()
        rep = _report(m.run_dir)
        assert rep["end_reason"] == "coverage" and rep["coverage"] > 0.99
        assert m.watch.mode("cf2") == "lost"
        kinds = [e.kind for e in cf4.events()]
        assert kinds.count("takeoff") == 1 and kinds.count("reset_estimation") == 1, kinds
        assert any(e.kind == "go_to" and e.t_s > t_back for e in cf4.events())
        log = (m.run_dir / "logs" / "bridge-crazyflie.log").read_text()
        assert "cf2: lost" in log and "cf4: link reopened" in log
        # what the bridge decided on its own is in the report's events too (its notes), not only in its log
        notes = [(e["who"], e["detail"]) for e in rep["events"] if e["kind"] == "bridge"]
        assert any(w == "cf4" and d.startswith("link reopened") for w, d in notes), notes
        assert any(w == "cf3" and d.startswith("battery ") and d.endswith(" at 3.20 V") for w, d in notes), notes
        # every drone's link latency is in the report: cflib's pings, 10 Hz, answered within milliseconds here
        link = rep["link"]
        assert set(link) == set(NAMES) and link["cf4"]["reconnects"] == 1, link
        assert all(f["pings"] > 20 and 0 < f["latency_ms_p50"] <= f["latency_ms_p95"] < 100 for f in link.values())
        assert "radio links" in (m.run_dir / "report.md").read_text()
    finally:
        m.close()


@pytest.mark.timeout(300)
def test_that_an_emergency_stop_reaches_every_virtual_crazyflie_within_100_ms(tmp_path: Path) -> None:
    # Fixture: all four in the air, exploring
    m = start_radio_mission(tmp_path, mission="cfstop", extra=("--max-time", "200"))
    try:
        m.connect()
        wait_for(lambda: all(m.watch.mode(n) == "flying" for n in NAMES), 120, "four drones flying", m.proc)
        time.sleep(2.0)  # mid-mission, past the start-up burst of four planners building their first graphs
        # Test
        t0 = m.estop()
        wait_for(lambda: all(any(e.kind == "estop" and e.t_s >= t0 for e in v.events()) for v in m.fleet), 5,
                 "e-stop at every virtual Crazyflie")
        # Assert: every vehicle got it within 100 ms, its motors are off and it reports estop
        latencies = {v.name: min(e.t_s for e in v.events() if e.kind == "estop" and e.t_s >= t0) - t0
                     for v in m.fleet}
        assert max(latencies.values()) <= 0.100, latencies
        assert all(v.state().locked and not v.state().flying for v in m.fleet)
        wait_for(lambda: all(m.watch.mode(n) == "estop" for n in NAMES), 5, "estop states", m.proc)
    finally:
        m.close()
