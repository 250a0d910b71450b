"""Missions over hosts made of network namespaces (base station, fleet host, planning hosts), each host
started from the line `marvel up --print-commands` prints for it, optionally with the network cut mid-mission;
and the figure: longest path over the hosts against the same mission on one host.

    sudo python -m services.bench.multihost --runs 3 --out deploy/results/multihost

A cut takes both the fleet and the planning host's switch ports down (every host is cut from every other) once the
map server's snapshot shows a given share of the free cells known (a third in the benchmark), for a given time,
then up again; a mission may have several cuts in turn. Measured from the base
station's recording (its clock is the test's: namespaces share CLOCK_MONOTONIC): when drone states and the first
approved goal come back after the heal, and whether a drone moved past its last approved goal while cut off.
The map server's snapshot before each cut is compared cell by cell with the final one (a known cell must stay
known).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import shlex
import statistics
import subprocess
import sys
import time
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from services.bench.netns import NetHosts
from services.launcher.print_commands import planning_host_names
from services.monitor.recording import read_recording
from shared.msgs.codec import decode
from shared.msgs.models import AgentState, Goal, MapSnapshot
from shared.world.cells import FREE, UNKNOWN
from shared.world.mapspec import load_one

PY = [sys.executable, "-m", "services.cli"]


@dataclass(frozen=True)
class MissionSpec:
    """One mission of the campaign (the `marvel up` options every host gets)."""

    map: str = "generated:3"
    agents: int = 4
    speed: float = 10.0
    seed: int = 0
    mission: str = "mh"
    max_time_s: float = 240.0
    security: str | None = None
    """The secure profile's folder (made for the base station's address), or None for plain TCP."""
    planning_hosts: int = 1
    """Planning hosts the planner processes are shared out over (`marvel up --print-commands --planning-hosts`)."""
    takeoff_field_m: float | None = None
    """`marvel up --takeoff-field` (a large team's take-off field)."""
    planner_processes: int | None = None
    """`marvel up --planner-processes` (None: its default split)."""

    def args(self) -> list[str]:
        return ["--map", self.map, "--agents", str(self.agents), "--speed", f"{self.speed:g}", "--seed",
                str(self.seed), "--mission", self.mission, *(["--security", self.security] if self.security else []),
                *(["--takeoff-field", f"{self.takeoff_field_m:g}"] if self.takeoff_field_m is not None else []),
                *(["--planner-processes", str(self.planner_processes)] if self.planner_processes else [])]

    @property
    def hosts(self) -> tuple[str, ...]:
        """The hosts' names, the base station first (as `--print-commands` names them)."""
        return ("base", "fleet", *planning_host_names(self.planning_hosts))

    @property
    def proto(self) -> str:
        return "tls" if self.security else "tcp"


@dataclass
class Cut:
    """One partition of a mission (both other hosts cut from the base station) and what it did."""

    cut_s: float
    at_coverage: float
    """Share of the free cells known in the map server's snapshot when the links went down."""
    regressed_cells: int | None = None
    """Cells known in the snapshot before the cut and unknown in the final one."""
    states_back_s: float | None = None
    goal_back_s: float | None = None
    held_violations: list[str] = field(default_factory=list)
    held_checked: int = 0
    states_during_cut: int = 0

    @property
    def resume_s(self) -> float | None:
        """Heal -> drone states and an approved goal both back at the base station [s]."""
        if self.states_back_s is None or self.goal_back_s is None:
            return None
        return max(self.states_back_s, self.goal_back_s)


@dataclass
class HostRun:
    """What one multi-host mission did."""

    exit_codes: dict[str, int | None]
    reports: dict[str, dict[str, object]]
    logs: dict[str, str]
    wall_s: float
    cuts: list[Cut] = field(default_factory=list)
    forged_sent: dict[str, int] = field(default_factory=dict)
    forged_received: dict[str, int] = field(default_factory=dict)

    @property
    def base(self) -> dict[str, object]:
        return self.reports.get("base", {})


@dataclass(frozen=True)
class Row:
    """One mission of the path comparison."""

    coverage: float
    max_path_m: float
    end_reason: str
    exit_codes: str
    wall_s: float

    @classmethod
    def of(cls, report: dict[str, object], exit_codes: str, wall_s: float) -> Row:
        """From a mission report."""
        return cls(float(str(report.get("coverage", 0.0))), float(str(report.get("max_path_m", "nan"))),
                   str(report.get("end_reason")), exit_codes, wall_s)


def host_commands(spec: MissionSpec, base_addr: str) -> dict[str, list[str]]:
    """The `marvel up --host H ...` arguments `--print-commands` prints, by host (without the leading `marvel`)."""
    r = subprocess.run([*PY, "up", "--print-commands", "--listen", f"{spec.proto}/{base_addr}:7447", *spec.args(),
                        "--planning-hosts", str(spec.planning_hosts)],
                       capture_output=True, text=True, timeout=60, check=False)
    if r.returncode != 0:
        raise RuntimeError(f"marvel up --print-commands failed: {r.stderr}")
    cmds = {}
    for line in r.stdout.splitlines():
        if line.startswith("marvel up --host "):
            argv = shlex.split(line)
            cmds[argv[3]] = argv[1:]
    return cmds


def _snapshot(path: Path) -> MapSnapshot | None:
    try:
        return decode(path.read_bytes(), MapSnapshot)
    except OSError:
        return None


def _grid(snap: MapSnapshot) -> np.ndarray:
    return np.frombuffer(zlib.decompress(snap.data), dtype=np.uint8)


def run_multihost(spec: MissionSpec, out: Path, subnet: int = 77, cuts: tuple[tuple[float, float], ...] = (),
                  hostile: bool = False, hostile_at_coverage: float = 0.3) -> HostRun:
    """Run `spec` over three namespace hosts (logs and run folders under `out/<host>`), cutting the network for
    each (coverage, seconds) of `cuts` in turn once that share of the free cells is known, and healing it. With
    `hostile` (and the secure profile), a planner `cf1` on the planning host writes 1,000 intents and goals as
    `cf2` and 1,000 e-stops once `hostile_at_coverage` is known, while a witness on the base station counts what
    arrives (`services.bench.hostile`)."""
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    snap_file = out / "base" / "latest" / "map.snapshot"
    befores: list[tuple[Cut, MapSnapshot, int, int, int]] = []  # cut, snapshot before it, t_cut, t_heal, wall
    with NetHosts(spec.hosts, subnet=subnet) as hosts:
        cmds = host_commands(spec, hosts.addr("base"))
        procs = {}
        for host in spec.hosts:  # the base station first, as the printed note says
            argv = [*PY, *cmds[host], "--out", str(out / host), "--max-time", f"{spec.max_time_s:g}",
                    "--join-timeout", "120"]
            procs[host] = hosts.popen(host, argv, log=out / f"{host}.out")
            time.sleep(0.5)
        n_free = load_one(spec.map).n_free if cuts or hostile else 0

        def known_at(share: float) -> MapSnapshot | None:
            """The first snapshot with more than `share` of the free cells known (None after 120 s)."""
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline:
                snap = _snapshot(snap_file)
                if snap is not None and (_grid(snap) == FREE).sum() > share * n_free:
                    return snap
                time.sleep(0.2)
            return None

        witness = forger = None
        if hostile:
            known_at(hostile_at_coverage)
            ep = f"{spec.proto}/{hosts.addr('base')}:7447"
            sec = ["--security", spec.security] if spec.security else []
            hostile_cmd = [sys.executable, "-m", "services.bench.hostile"]
            witness = hosts.popen("base", [*hostile_cmd, "count", "--connect", ep, "--mission", spec.mission,
                                           *sec, "--identity", "monitor/main", "--seconds", "20"],
                                  log=out / "witness.out")
            time.sleep(2.0)
            forger = hosts.popen(spec.hosts[2], [*hostile_cmd, "forge", "--connect", ep, "--mission",
                                                 spec.mission, *sec, "--identity", "planner/cf1", "--victim", "cf2"],
                                 log=out / "forger.out")
        for share, seconds in cuts:
            before = known_at(share)
            cut = Cut(seconds, share)
            t_cut = time.monotonic_ns()
            hosts.cut("fleet")
            fleet_cut_wall_ns = time.time_ns()  # no goal published after this reaches the drones in time
            for host in spec.hosts[2:]:  # the planning hosts
                hosts.cut(host)
            time.sleep(seconds)
            t_heal = time.monotonic_ns()
            for host in spec.hosts[1:]:
                hosts.heal(host)
            if before is not None:
                cut.at_coverage = float((_grid(before) == FREE).sum() / n_free)
                befores.append((cut, before, t_cut, t_heal, fleet_cut_wall_ns))
        deadline = time.monotonic() + spec.max_time_s + 60
        for helper in (witness, forger):
            if helper is not None:
                with contextlib.suppress(subprocess.TimeoutExpired):
                    helper.wait(60)
        for p in procs.values():
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.wait(max(0.0, deadline - time.monotonic()))
        codes = {h: p.poll() for h, p in procs.items()}
    reports = {}
    for host in spec.hosts:
        with contextlib.suppress(OSError, ValueError):
            reports[host] = json.loads((out / host / "latest" / "report.json").read_text())
    logs = {h: (out / f"{h}.out").read_text(errors="replace") for h in spec.hosts}
    run = HostRun(codes, reports, logs, time.monotonic() - t0)
    if hostile:
        for name, attr, key in (("forger", "forged_sent", "sent"), ("witness", "forged_received", "received")):
            for line in (out / f"{name}.out").read_text(errors="replace").splitlines():
                if line.startswith("{"):
                    setattr(run, attr, json.loads(line).get(key, {}))
    after = _snapshot(snap_file)
    for cut, before, t_cut, t_heal, wall in befores:
        if after is not None:
            cut.regressed_cells = int(((_grid(before) != UNKNOWN) & (_grid(after) == UNKNOWN)).sum())
        _analyse_cut(cut, out / "base" / "latest" / "mission.mcap", t_cut, t_heal, wall)
        run.cuts.append(cut)
    return run


def _analyse_cut(run: Cut, recording: Path, t_cut: int, t_heal: int, fleet_cut_wall_ns: int) -> None:
    """Resume times and the hold check from the base station's recording.

    `t_cut`/`t_heal` are this process's monotonic clock (the recording's receive times); `fleet_cut_wall_ns` is the
    wall time just after the fleet's link went down. Which goals the drones could have had is decided by the goals'
    own send stamps, not by when the base station's recorder got them: a loaded recorder may log a goal after the
    cut that the bridge received before it."""
    states: dict[str, list[tuple[int, AgentState]]] = {}
    goals: list[tuple[int, Goal]] = []
    for t, _w, key, payload in read_recording(recording):
        if key.endswith("/state"):
            st = decode(payload, AgentState)
            if st is not None:
                states.setdefault(st.agent, []).append((t, st))
        elif key.endswith("/goal"):
            g = decode(payload, Goal)
            if g is not None and not g.hold:
                goals.append((t, g))
    run.states_during_cut = sum(1 for seq in states.values() for t, _ in seq if t_cut + 2.5e9 < t < t_heal)
    back = [t for seq in states.values() for t, _ in seq if t > t_heal]
    gback = [t for t, _ in goals if t > t_heal]
    run.states_back_s = (min(back) - t_heal) / 1e9 if back else None
    run.goal_back_s = (min(gback) - t_heal) / 1e9 if gback else None
    # a drone cut off flies at most to its last approved goal, then hovers: every state heard after the heal
    # and before its next goal lies on the segment from where it was to that goal
    for agent, seq in states.items():
        last = [st for t, st in seq if st.hdr.t_wall_ns < fleet_cut_wall_ns]
        goal = [g for t, g in goals if g.hdr.t_wall_ns < fleet_cut_wall_ns and g.agent == agent]
        new_goal = min((g.hdr.t_wall_ns for t, g in goals if t > t_heal and g.agent == agent), default=None)
        held = [st for t, st in seq if t > t_heal and (new_goal is None or st.hdr.t_wall_ns < new_goal)]
        if not (last and goal and held):
            continue
        s_last = max(last, key=lambda st: st.hdr.t_wall_ns)
        p0 = np.array([s_last.x_m, s_last.y_m])
        g_last = max(goal, key=lambda g: g.hdr.t_wall_ns)
        seg = np.array([g_last.x_m, g_last.y_m]) - p0
        for st in held:
            p1 = np.array([st.x_m, st.y_m])
            u = 0.0 if not seg.any() else float(np.clip(np.dot(p1 - p0, seg) / np.dot(seg, seg), 0.0, 1.0))
            off = float(np.linalg.norm(p1 - (p0 + u * seg)))
            if off > 0.6:
                run.held_violations.append(f"{agent} at ({p1[0]:.1f}, {p1[1]:.1f}) is {off:.1f} m off its path")
        run.held_checked += 1


def run_one_host(spec: MissionSpec, out: Path) -> dict[str, object]:
    """The same mission with `marvel up` on this host (loopback); its report."""
    t0 = time.monotonic()
    r = subprocess.run([*PY, "up", *spec.args(), "--out", str(out), "--no-monitor", "--max-time",
                        f"{spec.max_time_s:g}"], capture_output=True, text=True,
                       timeout=spec.max_time_s + 120, check=False)
    rep: dict[str, object] = json.loads((out / "latest" / "report.json").read_text())
    rep["exit_code"] = r.returncode
    rep["bench_wall_s"] = time.monotonic() - t0
    return rep


def _f(v: float | None) -> str:
    return "-" if v is None else f"{v:.2f}"


def main(argv: list[str] | None = None) -> int:
    """Longest path over three namespace hosts against one host (same seed, `--runs` each), and the partitions."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--map", default="generated:3")
    p.add_argument("--speed", type=float, default=10.0)
    p.add_argument("--agents", type=int, default=4)
    p.add_argument("--planning-hosts", type=int, default=1, help="planning hosts the planner processes share")
    p.add_argument("--takeoff-field", type=float, default=None, metavar="M", help="marvel up --takeoff-field")
    p.add_argument("--max-time", type=float, default=240.0, help="wall-time limit of one mission [s]")
    p.add_argument("--planner-processes", type=int, default=None, help="marvel up --planner-processes")
    p.add_argument("--cuts", default="3,15", help="partition lengths [s], comma-separated ('' for none)")
    p.add_argument("--work", default="/tmp/marvel-multihost")
    p.add_argument("--out", default="deploy/results/multihost")
    a = p.parse_args(argv)
    t0 = time.monotonic()
    spec = MissionSpec(map=a.map, speed=a.speed, agents=a.agents, planning_hosts=a.planning_hosts,
                       takeoff_field_m=a.takeoff_field, max_time_s=a.max_time, planner_processes=a.planner_processes)
    work = Path(a.work)
    rows: dict[str, list[Row]] = {"three_hosts": [], "one_host": []}
    for i in range(a.runs):
        mh = run_multihost(spec, work / f"multi-{i}", subnet=80 + i)
        rows["three_hosts"].append(Row.of(mh.base, str(mh.exit_codes), mh.wall_s))
        one = run_one_host(spec, work / f"one-{i}")
        rows["one_host"].append(Row.of(one, str(one.get("exit_code")), float(str(one.get("bench_wall_s")))))
        print(f"run {i}: {len(spec.hosts)} hosts {rows['three_hosts'][-1].max_path_m:.1f} m, one host "
              f"{rows['one_host'][-1].max_path_m:.1f} m", flush=True)
    cut_runs: list[tuple[HostRun, Cut]] = []
    for j, cut_s in enumerate(float(x) for x in a.cuts.split(",") if x):
        cr = run_multihost(spec, work / f"cut-{cut_s:g}", subnet=90 + j, cuts=((0.3, cut_s),))
        c = cr.cuts[0] if cr.cuts else Cut(cut_s, float("nan"))
        cut_runs.append((cr, c))
        print(f"cut {cut_s:g} s: coverage {cr.base.get('coverage')}, resume {c.resume_s} s, regressed "
              f"{c.regressed_cells}", flush=True)
    multi = [r.max_path_m for r in rows["three_hosts"]]
    single = [r.max_path_m for r in rows["one_host"]]
    result = {"map": a.map, "agents": spec.agents, "planning_hosts": spec.planning_hosts, "speed": a.speed,
              "seed": spec.seed,
              "runs": {k: [asdict(r) for r in v] for k, v in rows.items()},
              "three_hosts_mean_m": statistics.mean(multi), "one_host_mean_m": statistics.mean(single),
              "delta_pct": 100 * (statistics.mean(multi) / statistics.mean(single) - 1),
              "cuts": [{**asdict(c), "coverage": cr.base.get("coverage"), "end_reason": cr.base.get("end_reason"),
                        "resume_s": c.resume_s} for cr, c in cut_runs],
              "wall_time_s": time.monotonic() - t0}
    outdir = Path(a.out)
    outdir.mkdir(parents=True, exist_ok=True)
    (outdir / "multihost.json").write_text(json.dumps(result, indent=1))
    n_hosts = len(spec.hosts)
    lines = [f"# Multi-host missions ({a.map}, {spec.agents} drones, explorer, --speed {a.speed:g}, seed 0)", "",
             f"`python -m services.bench.multihost {' '.join(sys.argv[1:])}`", "",
             (f"{n_hosts} network-namespace hosts (base: router, map server, arbiter, monitor; fleet: bridge, sensor; "
             f"{spec.planning_hosts} planning host(s): the planner processes) started from `marvel up "
             f"--print-commands`, against `marvel up` on one host. "
             f"Wall time of this report: {result['wall_time_s']:.0f} s on 2 cores."), "",
             f"| run | {n_hosts} hosts: coverage | longest path [m] | one host: coverage | longest path [m] |",
             "|---|---|---|---|---|"]
    for i, (m_, o_) in enumerate(zip(rows["three_hosts"], rows["one_host"], strict=True)):
        lines.append(f"| {i} | {100 * m_.coverage:.2f} % | {m_.max_path_m:.1f} | {100 * o_.coverage:.2f} % | "
                     f"{o_.max_path_m:.1f} |")
    lines += ["", (f"Mean longest path: {n_hosts} hosts {result['three_hosts_mean_m']:.1f} m, one host "
              f"{result['one_host_mean_m']:.1f} m ({result['delta_pct']:+.1f} %; target within 10 %).")]
    if cut_runs:
        lines += ["", "## Partitions (fleet and planning hosts cut from the base station at ~30 % of the free cells)",
                  "", ("| cut [s] | coverage | end | states back [s] | first approved goal [s] | resume [s] | "
                       "cells regressed | drones checked held | off-path states |"),
                  "|---|---|---|---|---|---|---|---|---|"]
    for cr, c in cut_runs:
        cov = float(str(cr.base.get("coverage", 0.0)))
        lines.append(f"| {c.cut_s:g} | {100 * cov:.2f} % | {cr.base.get('end_reason')} | {_f(c.states_back_s)} | "
                     f"{_f(c.goal_back_s)} | {_f(c.resume_s)} | {c.regressed_cells} | {c.held_checked} | "
                     f"{len(c.held_violations)} |")
    (outdir / "multihost.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
