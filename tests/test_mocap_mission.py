"""A mission in a motion-capture arena without hardware: four virtual Crazyflies that estimate their poses only from
the external poses they are sent, a virtual VRPN mocap of their true poses (1 mm noise) read by the bridge with the
real `motioncapture` client, `marvel up --bridge crazyflie` as real processes; one rigid body is cut for 2 s."""

from __future__ import annotations

import json
import re
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from services.bench.radio_mission import start_radio_mission, wait_for

NAMES = ("cf1", "cf2", "cf3", "cf4")


@pytest.mark.timeout(300)
def test_that_mocap_positioned_drones_explore_to_99_percent_and_a_body_cut_for_2_s_is_lost_then_landed(
        tmp_path: Path) -> None:
    m = start_radio_mission(tmp_path, mission="cfmocap", extra=("--max-time", "200"), mocap=True)
    errors: dict[str, list[float]] = {n: [] for n in NAMES}
    stop = threading.Event()

    def sample() -> None:  # every drone's estimate against its body, while it flies on external poses
        while not stop.wait(0.05):
            for v in m.fleet.vehicles:
                if v.state().flying and v.name not in (m.mocap_source.cut if m.mocap_source else ()):
                    errors[v.name].append(v.vehicle.estimate_error_m())

    try:
        assert m.mocap_source is not None and m.mocap is not None
        m.connect()
        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        wait_for(lambda: m.watch.coverage > 0.3, 120, "30 % coverage", m.proc)
        before = {v.name: v.counters().extposes for v in m.fleet.vehicles}
        t0 = time.monotonic()
        time.sleep(2.0)
        rates = {v.name: (v.counters().extposes - before[v.name]) / (time.monotonic() - t0) for v in m.fleet.vehicles}
        # Test: cf2's rigid body is not seen for 2 s
        m.mocap_source.cut = {"cf2"}
        t_cut = time.monotonic()
        time.sleep(2.0)
        m.mocap_source.cut = set()
        cut_errors = list(errors["cf2"])
        m.proc.wait(240)
        stop.set()
        sampler.join(1.0)
        log = (tmp_path / "up.log").read_text()
        rep = json.loads((m.run_dir / "report.json").read_text())
        cf2 = m.fleet.by_name("cf2")
        land = [e.t_s - t_cut for e in cf2.events() if e.kind == "land" and e.t_s >= t_cut]
        landed = [e.t_s - t_cut for e in cf2.events() if e.kind == "landed" and e.t_s >= t_cut]
        flown = {n: np.array(errors[n] if n != "cf2" else cut_errors) * 1000 for n in NAMES}
        print(f"extpose rate at each drone (Hz): { {n: round(r, 1) for n, r in rates.items()} }; cf2 told to land "
              f"{land[0]:.2f} s after the cut, landed {landed[0]:.2f} s after it; pose error [mm] p50/p99: "
              + ", ".join(f"{n} {np.percentile(e, 50):.1f}/{np.percentile(e, 99):.1f} ({len(e)})"
                          for n, e in flown.items()))
        # Assert: the team finished without cf2, every drone got its external poses at the fleet's 50 Hz
        assert m.proc.returncode == 0, log[-3000:]
        assert rep["end_reason"] == "coverage" and rep["coverage"] > 0.99, rep["end_reason"]
        assert all(45.0 <= r <= 55.0 for r in rates.values()), rates
        # the estimates held to the bodies: 1 mm of mocap noise, and the body's motion at 1 m/s during the few
        # milliseconds from the mocap frame to the pose's arrival (the Kalman-like pull has no prediction)
        for n, e in flown.items():
            assert len(e) > 40 and np.percentile(e, 50) < 5.0 and np.percentile(e, 99) < 20.0, (n, e.max())
        # cf2: lost 0.5 s after its body went, landed where it was, and stayed down; the report says so
        assert land and 0.5 <= land[0] <= 0.8 and landed, (land, landed)
        assert [e.kind for e in cf2.events() if e.t_s > t_cut].count("takeoff") == 0
        notes = [(e["who"], e["detail"]) for e in rep["events"] if e["kind"] == "bridge"]
        assert ("cf2", "motion capture lost (body cf2 unseen for 0.5 s): landing") in notes, notes
        assert rep["final_modes"]["cf2"] == "landed" and m.watch.first("cf2", "landing", t_cut) is not None
        bridge_log = (m.run_dir / "logs" / "bridge-crazyflie.log").read_text()
        assert "cf2: motion capture lost: body cf2 unseen for 0.5 s: landing" in bridge_log
        counts = re.findall(r"(cf\d): (\d+) external poses sent, (\d+) jumps refused", bridge_log)
        assert sorted(n for n, _, _ in counts) == list(NAMES) and all(j == "0" for _, _, j in counts), counts
        assert (m.mocap.counters.clients, m.mocap.counters.connected_back) == (1, 1)  # one client, the whole mission
    finally:
        stop.set()
        m.close()
