"""A mission over three hosts made of network namespaces, each host started from the line `marvel up
--print-commands` prints for it: base station (router, map server, arbiter, monitor), fleet host (bridge, sensor),
planning host (planners). Then the same with the network cut for 3 s and 15 s mid-mission (RL-03).

Needs root and iproute2 (CI has both); skipped elsewhere.
"""

from __future__ import annotations

import json
import shlex
import subprocess
import sys
import time
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from services.bench.netns import NetHosts, netns_available
from services.monitor.record import read_recording
from shared.msgs.codec import decode
from shared.msgs.models import AgentState, Goal, MapSnapshot
from shared.world.cells import UNKNOWN
from shared.world.mapspec import load_one

pytestmark = pytest.mark.skipif(netns_available() is not None, reason=str(netns_available()))

HOSTS = ("base", "fleet", "planning")
MAP = "generated:3"
PY = [sys.executable, "-m", "services.cli"]


@dataclass
class Mission:
    """A mission running over namespace hosts."""

    hosts: NetHosts
    procs: dict[str, subprocess.Popen[bytes]]
    out: Path

    def run_dir(self, host: str) -> Path:
        return self.out / host / "latest"

    def wait(self, timeout_s: float) -> dict[str, int | None]:
        deadline = time.monotonic() + timeout_s
        for p in self.procs.values():
            try:
                p.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
        return {h: p.poll() for h, p in self.procs.items()}

    def report(self, host: str) -> dict:
        return json.loads((self.run_dir(host) / "report.json").read_text())

    def logs(self, host: str) -> str:
        return (self.out / f"{host}.out").read_text()


def printed_host_commands(base_addr: str, mission: str, subnet: int) -> dict[str, list[str]]:
    """The `marvel up --host H ...` lines of `--print-commands`, by host."""
    r = subprocess.run([*PY, "up", "--print-commands", "--listen", f"tcp/{base_addr}:7447", "--map", MAP,
                        "--agents", "4", "--speed", "10", "--mission", mission], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stderr
    cmds = {}
    for line in r.stdout.splitlines():
        if line.startswith("marvel up --host "):
            argv = shlex.split(line)
            cmds[argv[3]] = argv[1:]
    assert set(cmds) == set(HOSTS), r.stdout
    return cmds


def start_mission(hosts: NetHosts, tmp: Path, mission: str) -> Mission:
    cmds = printed_host_commands(hosts.addr("base"), mission, hosts.subnet)
    procs = {}
    for host in HOSTS:  # base station first, as the printed note says
        argv = [*PY, *cmds[host], "--out", str(tmp / host), "--max-time", "240", "--join-timeout", "120"]
        procs[host] = hosts.popen(host, argv, log=tmp / f"{host}.out")
        time.sleep(0.5)
    return Mission(hosts, procs, tmp)


def known(snap: MapSnapshot) -> np.ndarray:
    grid = np.frombuffer(zlib.decompress(snap.data), dtype=np.uint8)
    return grid != UNKNOWN


def read_snapshot(path: Path) -> MapSnapshot | None:
    try:
        return decode(path.read_bytes(), MapSnapshot)
    except OSError:
        return None


def test_mission_over_three_namespace_hosts(tmp_path: Path) -> None:
    with NetHosts(HOSTS, subnet=71) as hosts:
        m = start_mission(hosts, tmp_path, "mh")
        codes = m.wait(240)
        assert codes == {"base": 0, "fleet": 0, "planning": 0}, {h: m.logs(h)[-800:] for h in HOSTS}
        base = m.report("base")
        assert base["end_reason"] == "coverage" and base["coverage"] > 0.99
        for host in ("fleet", "planning"):  # they heard the lead's mission end and stopped their services
            rep = m.report(host)
            assert rep["end_reason"] == "coverage", rep["end_reason"]
            assert all(c is not None for c in rep["exit_codes"].values()), rep["exit_codes"]
            assert "mission ended by launcher-base" in m.logs(host)
        assert sorted(m.report("fleet")["exit_codes"]) == ["bridge-sim", "sensor-sim"]
        assert sorted(m.report("planning")["exit_codes"]) == [f"planner-cf{i}" for i in range(1, 5)]


@pytest.mark.parametrize("cut_s", [3.0, 15.0])
def test_partition_heals_without_map_regression(tmp_path: Path, cut_s: float) -> None:
    n_free = load_one(MAP).n_free
    with NetHosts(HOSTS, subnet=72 if cut_s < 5 else 73) as hosts:
        m = start_mission(hosts, tmp_path, "mp")
        snap_file = m.run_dir("base") / "map.snapshot"
        deadline = time.monotonic() + 120
        before = None
        while time.monotonic() < deadline:  # cut at about a third of the map
            before = read_snapshot(snap_file)
            if before is not None:
                grid = np.frombuffer(zlib.decompress(before.data), dtype=np.uint8)
                if (grid == 255).sum() > 0.3 * n_free:
                    break
            time.sleep(0.2)
        assert before is not None, m.logs("base")[-2000:]
        t_cut = time.monotonic_ns()
        hosts.cut("fleet")
        hosts.cut("planning")
        time.sleep(cut_s)
        t_heal = time.monotonic_ns()
        hosts.heal("fleet")
        hosts.heal("planning")
        codes = m.wait(240)
        assert codes == {"base": 0, "fleet": 0, "planning": 0}, {h: m.logs(h)[-800:] for h in HOSTS}
        base = m.report("base")
        assert base["end_reason"] == "coverage" and base["coverage"] > 0.99
        after = read_snapshot(snap_file)
        assert after is not None and after.rev > before.rev
        regressed = int((known(before) & ~known(after)).sum())
        assert regressed == 0, f"{regressed} cells known before the cut are unknown after it"

        # the base station saw the partition and the mission resume: states and approved goals after the heal
        states: dict[str, list[tuple[int, AgentState]]] = {}
        goals: list[tuple[int, Goal]] = []
        for t, _w, key, payload in read_recording(m.run_dir("base") / "mission.rec"):
            if key.endswith("/state"):
                st = decode(payload, AgentState)
                if st is not None:
                    states.setdefault(st.agent, []).append((t, st))
            elif key.endswith("/goal"):
                g = decode(payload, Goal)
                if g is not None and not g.hold:
                    goals.append((t, g))
        gap = [t for a in states for t, _ in states[a] if t_cut + 2.5e9 < t < t_heal]
        assert not gap, "states crossed a cut link"
        state_back = min(t for a in states for t, _ in states[a] if t > t_heal)
        goal_back = min(t for t, _ in goals if t > t_heal)
        resume_s = (max(state_back, goal_back) - t_heal) / 1e9
        print(f"cut {cut_s:g} s: states back {(state_back - t_heal) / 1e9:.2f} s, first approved goal "
              f"{(goal_back - t_heal) / 1e9:.2f} s after the heal; resume {resume_s:.2f} s")
        assert resume_s < 10.0
        # drones held while cut off: every state the base hears after the heal, until the drone's first new goal,
        # puts it between where it was and its last approved goal before the cut (it flew at most to that goal,
        # then hovered)
        checked = 0
        for agent, seq in states.items():
            last_before = [st for t, st in seq if t < t_cut]
            goal_before = [g for t, g in goals if t < t_cut and g.agent == agent]
            new_goal = min((t for t, g in goals if t > t_heal and g.agent == agent), default=None)
            held = [st for t, st in seq if t > t_heal and (new_goal is None or t < new_goal)]
            if not (last_before and goal_before and held):
                continue
            p0 = np.array([last_before[-1].x_m, last_before[-1].y_m])
            g = np.array([goal_before[-1].x_m, goal_before[-1].y_m])
            seg = g - p0
            for st in held:
                p1 = np.array([st.x_m, st.y_m])
                u = 0.0 if not seg.any() else float(np.clip(np.dot(p1 - p0, seg) / np.dot(seg, seg), 0, 1))
                assert np.linalg.norm(p1 - (p0 + u * seg)) < 0.6, (agent, p0, g, p1)
            checked += 1
        assert checked >= 1
        assert "GONE" in m.logs("base") or "STALE" in m.logs("base")
