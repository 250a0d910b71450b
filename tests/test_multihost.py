"""A mission over three hosts made of network namespaces, each host started from the line `marvel up
--print-commands` prints for it: base station (router, map server, arbiter, monitor), fleet host (bridge, sensor),
planning host (planners). Then the same with the network cut for 3 s and 15 s mid-mission (RL-03).

Needs root and iproute2 (CI has both); skipped elsewhere. The figures (3 runs against one host, resume times) are
`python -m services.bench.multihost`'s.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from services.bench.multihost import HOSTS, MissionSpec, run_multihost
from services.bench.netns import netns_available

pytestmark = pytest.mark.skipif(netns_available() is not None, reason=str(netns_available()))


def test_mission_over_three_namespace_hosts(tmp_path: Path) -> None:
    run = run_multihost(MissionSpec(mission="mh"), tmp_path, subnet=71)
    assert run.exit_codes == {"base": 0, "fleet": 0, "planning": 0}, {h: run.logs[h][-800:] for h in HOSTS}
    assert run.base["end_reason"] == "coverage" and float(str(run.base["coverage"])) > 0.99
    for host in ("fleet", "planning"):  # they heard the lead's mission end and stopped their services
        rep = run.reports[host]
        assert rep["end_reason"] == "coverage", rep["end_reason"]
        assert "mission ended by launcher-base" in run.logs[host]
        assert all(c is not None for c in rep["exit_codes"].values()), rep["exit_codes"]
    assert sorted(run.reports["fleet"]["exit_codes"]) == ["bridge-sim", "sensor-sim"]
    assert sorted(run.reports["planning"]["exit_codes"]) == [f"planner-cf{i}" for i in range(1, 5)]
    assert sorted(run.reports["base"]["exit_codes"]) == ["arbiter", "map-server"]


@pytest.mark.parametrize("cut_s", [3.0, 15.0])
def test_partition_heals_without_map_regression(tmp_path: Path, cut_s: float) -> None:
    run = run_multihost(MissionSpec(mission="mp"), tmp_path, subnet=72 if cut_s < 5 else 73, cut_s=cut_s)
    assert run.exit_codes == {"base": 0, "fleet": 0, "planning": 0}, {h: run.logs[h][-800:] for h in HOSTS}
    assert run.base["end_reason"] == "coverage" and float(str(run.base["coverage"])) > 0.99
    assert run.regressed_cells == 0, f"{run.regressed_cells} cells known before the cut are unknown after it"
    assert run.states_during_cut == 0, "states crossed a cut link"
    print(f"cut {cut_s:g} s: states back {run.states_back_s} s, first approved goal {run.goal_back_s} s; "
          f"resume {run.resume_s} s")
    assert run.resume_s is not None and run.resume_s < 10.0  # the <= 2 s target is the benchmark's figure
    assert run.held_checked >= 1 and not run.held_violations, run.held_violations  # drones held while cut off
    assert "GONE" in run.logs["base"] and "STALE" in run.logs["base"]  # the monitor showed the partition
