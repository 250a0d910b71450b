"""A mission over three hosts made of network namespaces, each host started from the line `marvel up
--print-commands` prints for it: base station (router, map server, arbiter, monitor), fleet host (bridge, sensor),
planning host (planners), with the network cut for 3 s and 15 s mid-mission (RL-03, docs/reliability.md §7), and in
the secure profile.

Needs root and iproute2 (CI has both); skipped elsewhere. The figures (3 runs against one host, resume times) are
`python -m services.bench.multihost`'s.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from services.bench.multihost import HostRun, MissionSpec, run_multihost
from services.bench.netns import netns_available
from services.launcher.settings import UpSettings

pytestmark = pytest.mark.skipif(netns_available() is not None, reason=str(netns_available()))


def _check_split_mission(run: HostRun, secure: bool = False, spec: MissionSpec | None = None) -> None:
    """What every split mission must show: each host exits 0, the team reaches 99 %, the hosts that do not lead
    heard the lead's mission end and stopped their services, and each host ran its own part (the planning hosts
    together: every planner process once)."""
    spec = spec or MissionSpec()
    hosts = spec.hosts
    assert run.exit_codes == dict.fromkeys(hosts, 0), {h: run.logs[h][-800:] for h in hosts}
    assert run.base["end_reason"] == "coverage" and float(str(run.base["coverage"])) > 0.99
    for host in hosts[1:]:  # they heard the lead's mission end and stopped their services
        rep = run.reports[host]
        assert rep["end_reason"] == "coverage", rep["end_reason"]
        assert "mission ended by launcher-base" in run.logs[host]
        assert all(c is not None for c in rep["exit_codes"].values()), rep["exit_codes"]
    assert sorted(run.reports["fleet"]["exit_codes"]) == ["bridge-sim", "sensor-sim"]
    planners = sorted(name for h in hosts if h.startswith("planning") for name in run.reports[h]["exit_codes"])
    up = UpSettings(agents=spec.agents, map=spec.map, planner_processes=spec.planner_processes)
    assert planners == sorted(f"planner-{g[0]}" for g in up.planner_groups([f"cf{i + 1}" for i in range(spec.agents)]))
    # the secure profile runs the base station's router as a process of its own (its denial log)
    assert sorted(run.reports["base"]["exit_codes"]) == ["arbiter", "map-server", *(["router"] if secure else [])]


def test_partitions_of_3_s_and_15_s_heal_without_map_regression(tmp_path: Path) -> None:
    # one mission, cut twice (the first cut healed before the second): it is also the plain three-host mission's
    # test (cuts that heal leave it the same mission)
    # twelve drones in three planner processes (four each) over two planning hosts
    spec = MissionSpec(mission="mp", speed=20.0, agents=12, planning_hosts=2, planner_processes=3)
    run = run_multihost(spec, tmp_path, subnet=72, cuts=((0.25, 3.0), (0.5, 15.0)))
    _check_split_mission(run, spec=spec)
    assert sorted(run.reports["planning-1"]["exit_codes"]) == ["planner-cf1", "planner-cf5"]
    assert sorted(run.reports["planning-2"]["exit_codes"]) == ["planner-cf9"]
    assert "INSECURE: the mission's router listens on tcp/10.77.7" in run.logs["base"]  # --insecure, said
    assert [c.cut_s for c in run.cuts] == [3.0, 15.0]
    for c in run.cuts:
        print(f"cut {c.cut_s:g} s at {100 * c.at_coverage:.0f} % known: states back {c.states_back_s} s, first "
              f"approved goal {c.goal_back_s} s; resume {c.resume_s} s")
        assert c.regressed_cells == 0, f"{c.regressed_cells} cells known before the cut are unknown after it"
        assert c.states_during_cut == 0, "states crossed a cut link"
        assert c.resume_s is not None and c.resume_s < 10.0  # the <= 2 s target is the benchmark's figure
        assert c.held_checked >= 1 and not c.held_violations, c.held_violations  # drones held while cut off
    assert run.cuts[1].at_coverage > run.cuts[0].at_coverage  # the mission went on between the cuts
    assert "GONE" in run.logs["base"] and "STALE" in run.logs["base"]  # the monitor showed the partition


def test_secure_mission_over_three_namespace_hosts_refuses_a_planner_that_writes_as_another(tmp_path: Path) -> None:
    import subprocess
    import sys

    subnet = 74
    sec = tmp_path / "sec"
    made = subprocess.run([sys.executable, "-m", "services.cli", "security", "init", str(sec), "--hosts",
                           f"10.77.{subnet}.1", "--launchers", "base,fleet,planning"], capture_output=True, text=True,
                          timeout=60, check=False)
    assert made.returncode == 0, made.stderr
    run = run_multihost(MissionSpec(mission="ms", security=str(sec), speed=20.0), tmp_path / "run", subnet=subnet,
                        hostile=True, hostile_at_coverage=0.15)
    _check_split_mission(run, secure=True)
    assert run.forged_sent == {"intent": 1000, "goal": 1000, "estop": 1000}
    assert run.forged_received == {"intent": 0, "goal": 0, "estop": 0}
    router_log = (tmp_path / "run" / "base" / "latest" / "logs" / "router.log").read_text(errors="replace")
    # the router logs each denied put: "Using cached result: <zid> is unauthorized to Put (ingress) on KEY", the
    # zid being the session that the first decision on that key named by certificate and user
    zids = set(re.findall(r"([0-9a-f]{16,32}) on [^ ]*CertCommonName\(planner/cf1\)", router_log))
    denied = re.findall(r"Using cached result: ([0-9a-f]+) is unauthorized to Put \(ingress\) on marvel/ms/"
                        r"(agent/cf2/intent|agent/cf2/goal|estop)", router_log)
    assert zids and len([k for z, k in denied if z in zids]) >= 2997, (zids, len(denied))
    assert "INSECURE" not in run.logs["base"] and "insecure bus" not in run.logs["base"]
