"""RL-01 and RL-04 campaign: one planner SIGKILLed (no restart) at 30 % of the mission, on val maps, against the
same mission untouched; the same kill with a standby planner on the bus; and the mission with 5 % drops, 5 %
duplicates and 10 % reorders on every stream of every service.

    python -m services.bench.failover_bench --maps ../shared/maps/marvel_val --limit 20 --out deploy/results/failover

Per map: the baseline mission (`marvel up`, 4 drones, explorer), the kill mission (`--max-restarts 0`; planner
`cf2` SIGKILLed once the map server reports 30 % coverage) and the standby mission (the same kill with
`marvel service planner --standby` running). Figures: detection (kill -> the last teammate's "is lost" log line),
re-planning (kill -> the first teammate intent after the detection), coverage, longest path against
baseline x N/(N-1) x 1.15, for the standby the time from the kill to cf2's first goal approved for an intent
of the standby, for the lossy mission its longest path against the baseline and the scans the map server had to
ask for again, and for every mission the separation and geofence from its recording.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from dataclasses import asdict, dataclass
from datetime import datetime
from pathlib import Path

import numpy as np

from shared.bus.streams import Streams
from shared.bus.zenoh_bus import Bus, BusSettings, free_tcp_endpoint
from shared.msgs.models import Goal, Intent, Mission
from shared.world.mapspec import resolve_maps

PY = [sys.executable, "-m", "services.cli"]
TEAM = ("cf1", "cf2", "cf3", "cf4")


@dataclass
class Run:
    """Figures of one mission of the campaign."""

    map: str
    coverage: float
    max_path_m: float
    end_reason: str
    exit_code: int | None
    detected_by: int = 0
    detect_s: float | None = None
    replan_s: float | None = None
    standby_flies_s: float | None = None
    scans_recovered: int | None = None
    scans_lost: int | None = None
    min_separation_m: float | None = None
    separation_violations: int | None = None
    fence_violations: int | None = None


def _children(pid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(stat[1]) == pid:
                out.append(int(d.name))
    return out


def _planner_pid(launcher: int, agent: str) -> int | None:
    for pid in _children(launcher):
        try:
            if f"--agent {agent}" in Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode():
                return pid
        except OSError:
            continue
    return None


def lost_times(run: Path, agent: str, watchers: tuple[str, ...] = ()) -> list[float]:
    """Wall times [s] of the teammates' (or only `watchers'`) "the planner of AGENT is lost" log lines."""
    out = []
    for f in (run / "logs").glob("planner-*.log"):
        if watchers and f.stem.removeprefix("planner-") not in watchers:
            continue
        for line in f.read_text(errors="replace").splitlines():
            m = re.match(r"(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3}) .*the planner of " + agent + " is lost", line)
            if m:
                out.append(datetime.strptime(m.group(1), "%Y-%m-%d %H:%M:%S,%f").timestamp())
    return out


def join_when_up(ep: str, mission: str, instance: str, timeout_s: float = 60.0) -> Bus:
    """A monitor session on the router `marvel up` is starting at `ep`, retried until it listens."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return Bus(BusSettings(mission=mission, connect=(ep,)), "monitor", instance)
        except Exception:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.3)


def run_mission(map_path: str, out: Path, speed: float, kill_at: float | None, standby: bool,
                faults: str | None = None) -> Run:
    """One mission (killing `cf2`'s planner at coverage `kill_at`, with a standby if asked, with message `faults`
    on every stream if given); its figures, the safety invariants from its recording included."""
    ep = free_tcp_endpoint()
    mission = "fb"
    out.mkdir(parents=True, exist_ok=True)
    log = (out / "up.log").open("wb")
    proc = subprocess.Popen([*PY, "up", "--agents", "4", "--map", map_path, "--speed", f"{speed:g}", "--listen", ep,
                             "--mission", mission, "--no-monitor", "--out", str(out), "--max-time", "600",
                             "--max-restarts", "0", *(["--faults", faults] if faults else [])],
                            stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    extra: list[subprocess.Popen[bytes]] = []
    cov: list[float] = []
    intents: list[tuple[float, Intent]] = []
    goals: list[tuple[float, Goal]] = []
    lock = threading.Lock()
    t_kill = wall_kill = None
    bus = None
    try:
        bus = join_when_up(ep, mission, "failover")

        def on_intent(m: Intent, _k: str) -> None:
            with lock:
                intents.append((time.monotonic(), m))

        def on_goal(m: Goal, _k: str) -> None:
            with lock:
                goals.append((time.monotonic(), m))

        def on_mission(m: Mission, _k: str) -> None:
            cov.append(m.coverage)

        bus.subscribe(Streams.MISSION, on_mission)
        bus.subscribe(Streams.INTENT, on_intent)
        bus.subscribe(Streams.GOAL, on_goal)
        if standby:
            extra.append(subprocess.Popen([*PY, "service", "planner", "--standby", "--team", ",".join(TEAM),
                                           "--connect", ep, "--mission", mission],
                                          stdout=(out / "standby.log").open("wb"), stderr=subprocess.STDOUT))
        while kill_at is not None and t_kill is None and proc.poll() is None:
            if cov and cov[-1] >= kill_at:
                pid = _planner_pid(proc.pid, "cf2")
                if pid is not None:
                    os.kill(pid, signal.SIGKILL)
                    t_kill, wall_kill = time.monotonic(), time.time()
            time.sleep(0.05)
        proc.wait(900)
    finally:
        if bus is not None:
            bus.close()
        for p in (*extra, proc):
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
        log.close()
    report = json.loads((out / "latest" / "report.json").read_text())
    fig = Run(Path(map_path).stem, float(report["coverage"]), float(report["max_path_m"]), str(report["end_reason"]),
              proc.returncode)
    _safety(fig, out / "latest", map_path)
    m = re.search(r"scans: (\d+) asked for again and merged, (\d+) given up",
                  (out / "latest" / "logs" / "map-server.log").read_text(errors="replace"))
    if m is not None:
        fig.scans_recovered, fig.scans_lost = int(m.group(1)), int(m.group(2))
    if t_kill is not None and wall_kill is not None:
        seen = lost_times(out / "latest", "cf2")
        fig.detected_by = len(seen)
        fig.detect_s = max(seen) - wall_kill if seen else None
        t_detect = t_kill + (fig.detect_s or 0.0)
        mates = [t for t, it in intents if t >= t_detect and it.agent != "cf2"]
        fig.replan_s = min(mates) - t_kill if mates else None
        if standby:
            seqs = {it.hdr.seq for t, it in intents if t > t_kill and it.agent == "cf2"}
            back = [t for t, g in goals if t > t_kill and g.agent == "cf2" and not g.hold and g.intent_seq in seqs]
            fig.standby_flies_s = min(back) - t_kill if back else None
    return fig


def _safety(fig: Run, run: Path, map_path: str) -> None:
    """Separation (1 m) and geofence from the mission's recorded states, into `fig`."""
    from services.launcher.commands import service_commands
    from services.launcher.settings import UpSettings
    from services.monitor.invariants import check_recording

    args = dict(service_commands(UpSettings(map=map_path, agents=4), "tcp/127.0.0.1:7447", "run"))["arbiter"]
    fence = next(a.split("=", 1)[1] for a in args if a.startswith("--fence="))
    rep = check_recording(run / "mission.rec", 1.0, fence)
    fig.min_separation_m = rep.min_distance_m
    fig.separation_violations = len(rep.close_encounters)
    fig.fence_violations = len(rep.fence_violations)


FAULTS = "drop=0.05,duplicate=0.05,reorder=0.1"
"""RL-04's faults, on every stream of every service."""


def main(argv: list[str] | None = None) -> int:
    """Run the campaign and write `failover.json` / `.md` (rewritten after every map)."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--maps", default="../shared/maps/marvel_val")
    p.add_argument("--limit", type=int, default=20)
    p.add_argument("--speed", type=float, default=10.0)
    p.add_argument("--work", default="/tmp/marvel-failover")
    p.add_argument("--out", default="deploy/results/failover")
    a = p.parse_args(argv)
    t0 = time.monotonic()
    rows: list[tuple[Run, Run, Run, Run]] = []
    for i, src in enumerate(resolve_maps(a.maps, a.limit)):
        spec = src.path if src.path is not None else f"generated:{src.seed}"
        name = src.name
        base = run_mission(spec, Path(a.work) / name / "base", a.speed, None, False)
        kill = run_mission(spec, Path(a.work) / name / "kill", a.speed, 0.3, False)
        stand = run_mission(spec, Path(a.work) / name / "standby", a.speed, 0.3, True)
        lossy = run_mission(spec, Path(a.work) / name / "faults", a.speed, None, False, f"{FAULTS},seed={i}")
        rows.append((base, kill, stand, lossy))
        print(json.dumps([asdict(base), asdict(kill), asdict(stand), asdict(lossy)]), flush=True)
        write_results(rows, a, time.monotonic() - t0)
    return 0


def write_results(rows: list[tuple[Run, Run, Run, Run]], a: argparse.Namespace, wall: float) -> None:
    """`failover.json` and `failover.md` for the maps done so far."""

    def bound(base: Run) -> float:
        return base.max_path_m * 4 / 3 * 1.15

    kills = [k for _, k, _, _ in rows] + [s for _, _, s, _ in rows]
    detect = [r.detect_s for r in kills if r.detect_s is not None]
    replan = [k.replan_s for _, k, _, _ in rows if k.replan_s is not None]
    flies = [s.standby_flies_s for _, _, s, _ in rows if s.standby_flies_s is not None]
    within = sum(k.max_path_m <= bound(b) for b, k, _, _ in rows)
    detect_p99 = float(np.percentile(detect, 99)) if detect else None
    missed_detect = sum(r.detect_s is None for r in kills)
    missed_standby = sum(s.standby_flies_s is None for _, _, s, _ in rows)
    cov_min = min((r.coverage for r in kills), default=None)
    lossy = [f for *_, f in rows]
    lossy_ratio = [f.max_path_m / b.max_path_m for b, *_, f in rows if b.max_path_m > 0]
    everything = [r for row in rows for r in row]
    sep_bad = sum(r.separation_violations or 0 for r in everything)
    fence_bad = sum(r.fence_violations or 0 for r in everything)
    min_sep = min((r.min_separation_m for r in everything if r.min_separation_m is not None), default=None)
    result = {"rows": [{"baseline": asdict(b), "kill": asdict(k), "standby": asdict(s), "faults": asdict(f),
                        "bound_m": bound(b)} for b, k, s, f in rows],
              "speed": a.speed, "wall_time_s": wall, "maps": a.maps, "faults": FAULTS, "detect_p99_s": detect_p99,
              "replan_max_s": max(replan, default=None), "standby_flies_max_s": max(flies, default=None),
              "coverage_min": cov_min, "within_bound": within,
              "faults_coverage_min": min((f.coverage for f in lossy), default=None),
              "faults_path_ratio_max": max(lossy_ratio, default=None),
              "faults_path_ratio_mean": float(np.mean(lossy_ratio)) if lossy_ratio else None,
              "faults_scans_lost": sum(f.scans_lost or 0 for f in lossy),
              "separation_violations": sep_bad, "fence_violations": fence_bad, "min_separation_m": min_sep,
              "missed": {"detections": missed_detect, "standby": missed_standby}}
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "failover.json").write_text(json.dumps(result, indent=1))

    def f(v: float | None) -> str:
        return "-" if v is None else f"{v:.2f}"

    def pct(v: float | None) -> str:
        return "-" if v is None else f"{100 * (v - 1):+.1f} %"

    lines = [(f"# RL-01 and RL-04: a planner SIGKILLed at 30 %, and lossy links ({len(rows)} maps of {a.maps}, "
              f"4 drones, explorer, --speed {a.speed:g})"), "",
             f"`python -m services.bench.failover_bench --maps {a.maps} --limit {a.limit} --speed {a.speed:g}`", "",
             f"{wall:.0f} s wall time on {os.cpu_count()} CPUs.", "",
             (f"* detection (kill -> the last teammate's log line): p99 {f(detect_p99)} s over {len(detect)} kills, "
             f"{missed_detect} missed (target <= 0.5 s)"),
             (f"* first teammate intent after the detection: at most {f(max(replan, default=None))} s after the "
             "kill (target: the area re-planned within 1 s)"),
             f"* lowest coverage of a kill mission: {f(cov_min)} (target 0.99 on every run)",
             f"* longest path within baseline x 4/3 x 1.15: {within} of {len(rows)} maps",
             (f"* standby: cf2 flies again at most {f(max(flies, default=None))} s after the kill, "
             f"{missed_standby} never (target 2 s)"),
             (f"* RL-04, `{FAULTS}` on every stream: lowest coverage {f(result['faults_coverage_min'])}, longest path "
              f"against the baseline {pct(result['faults_path_ratio_mean'])} on average, "
              f"{pct(result['faults_path_ratio_max'])} at worst (target <= +10 %), "
              f"{result['faults_scans_lost']} scans given up"),
             (f"* safety over all {len(everything)} missions: {sep_bad} separation encounters below 1 m, "
              f"{fence_bad} states outside the fence, minimum separation {f(min_sep)} m"), "",
             ("| map | baseline [m] | kill [m] | bound [m] | kill coverage | detect [s] | re-plan [s] | "
              "standby [m] | standby flies [s] | faults [m] | faults coverage | scans recovered / lost |"),
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for b, k, s, x in rows:
        lines.append(f"| {b.map} | {b.max_path_m:.1f} | {k.max_path_m:.1f} | {bound(b):.1f} | {k.coverage:.4f} | "
                     f"{f(k.detect_s)} | {f(k.replan_s)} | {s.max_path_m:.1f} | {f(s.standby_flies_s)} | "
                     f"{x.max_path_m:.1f} | {x.coverage:.4f} | {x.scans_recovered} / {x.scans_lost} |")
    (out / "failover.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines[:12]), flush=True)


if __name__ == "__main__":
    raise SystemExit(main())
