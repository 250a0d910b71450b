"""RL-01 campaign: one planner SIGKILLed (no restart) at 30 % of the mission, on val maps, against the same
mission untouched; and the same kill with a standby planner on the bus.

    python -m services.bench.failover_bench --maps ../shared/maps/marvel_val --limit 20 --out deploy/results/failover

Per map: the baseline mission (`marvel up`, 4 drones, explorer), the kill mission (`--max-restarts 0`; planner
`cf2` SIGKILLed once the map server reports 30 % coverage) and the standby mission (the same kill with
`marvel service planner --standby` running). Figures: detection (kill -> the last teammate's "is lost" log line),
re-planning (kill -> the first teammate intent after the detection), coverage, longest path against
baseline x N/(N-1) x 1.15, and for the standby the time from the kill to cf2's first goal approved for an intent
of the standby.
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


def run_mission(map_path: str, out: Path, speed: float, kill_at: float | None, standby: bool) -> Run:
    """One mission (killing `cf2`'s planner at coverage `kill_at`, with a standby if asked); its figures."""
    ep = free_tcp_endpoint()
    mission = "fb"
    out.mkdir(parents=True, exist_ok=True)
    log = (out / "up.log").open("wb")
    proc = subprocess.Popen([*PY, "up", "--agents", "4", "--map", map_path, "--speed", f"{speed:g}", "--listen", ep,
                             "--mission", mission, "--no-monitor", "--out", str(out), "--max-time", "600",
                             "--max-restarts", "0"], stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    extra: list[subprocess.Popen[bytes]] = []
    cov: list[float] = []
    intents: list[tuple[float, Intent]] = []
    goals: list[tuple[float, Goal]] = []
    lock = threading.Lock()
    t_kill = wall_kill = None
    bus = None
    try:
        deadline = time.monotonic() + 60
        while bus is None:
            try:
                bus = Bus(BusSettings(mission=mission, connect=(ep,)), "monitor", "failover")
            except Exception:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.3)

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


def main(argv: list[str] | None = None) -> int:
    """Run the campaign and write `failover.json` / `.md`."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--maps", default="../shared/maps/marvel_val")
    p.add_argument("--limit", type=int, default=20)
    p.add_argument("--speed", type=float, default=10.0)
    p.add_argument("--work", default="/tmp/marvel-failover")
    p.add_argument("--out", default="deploy/results/failover")
    a = p.parse_args(argv)
    t0 = time.monotonic()
    rows: list[tuple[Run, Run, Run]] = []
    for src in resolve_maps(a.maps, a.limit):
        spec = src.path if src.path is not None else f"generated:{src.seed}"
        name = src.name
        base = run_mission(spec, Path(a.work) / name / "base", a.speed, None, False)
        kill = run_mission(spec, Path(a.work) / name / "kill", a.speed, 0.3, False)
        stand = run_mission(spec, Path(a.work) / name / "standby", a.speed, 0.3, True)
        rows.append((base, kill, stand))
        print(json.dumps([asdict(base), asdict(kill), asdict(stand)]), flush=True)

    def bound(base: Run) -> float:
        return base.max_path_m * 4 / 3 * 1.15

    kills = [k for _, k, _ in rows] + [s for _, _, s in rows]
    detect = [r.detect_s for r in kills if r.detect_s is not None]
    replan = [k.replan_s for _, k, _ in rows if k.replan_s is not None]
    flies = [s.standby_flies_s for _, _, s in rows if s.standby_flies_s is not None]
    within = sum(k.max_path_m <= bound(b) for b, k, _ in rows)
    detect_p99 = float(np.percentile(detect, 99)) if detect else None
    missed_detect = sum(r.detect_s is None for r in kills)
    missed_standby = sum(s.standby_flies_s is None for _, _, s in rows)
    cov_min = min((r.coverage for r in kills), default=None)
    wall = time.monotonic() - t0
    result = {"rows": [{"baseline": asdict(b), "kill": asdict(k), "standby": asdict(s), "bound_m": bound(b)}
                       for b, k, s in rows],
              "speed": a.speed, "wall_time_s": wall, "maps": a.maps, "detect_p99_s": detect_p99,
              "replan_max_s": max(replan, default=None), "standby_flies_max_s": max(flies, default=None),
              "coverage_min": cov_min, "within_bound": within,
              "missed": {"detections": missed_detect, "standby": missed_standby}}
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "failover.json").write_text(json.dumps(result, indent=1))

    def f(v: float | None) -> str:
        return "-" if v is None else f"{v:.2f}"

    lines = [(f"# RL-01: a planner SIGKILLed at 30 % ({len(rows)} maps of {a.maps}, 4 drones, explorer, "
             f"--speed {a.speed:g})"), "", f"{wall:.0f} s wall time on {os.cpu_count()} CPUs.", "",
             (f"* detection (kill -> the last teammate's log line): p99 {f(detect_p99)} s over {len(detect)} kills, "
             f"{missed_detect} missed (target <= 0.5 s)"),
             (f"* first teammate intent after the detection: at most {f(max(replan, default=None))} s after the "
             "kill (target: the area re-planned within 1 s)"),
             f"* lowest coverage of a kill mission: {f(cov_min)} (target 0.99 on every run)",
             f"* longest path within baseline x 4/3 x 1.15: {within} of {len(rows)} maps",
             (f"* standby: cf2 flies again at most {f(max(flies, default=None))} s after the kill, "
             f"{missed_standby} never (target 2 s)"), "",
             ("| map | baseline [m] | kill [m] | bound [m] | kill coverage | detect [s] | re-plan [s] | "
             "standby [m] | standby flies [s] |"), "|---|---|---|---|---|---|---|---|---|"]
    for b, k, s in rows:
        lines.append(f"| {b.map} | {b.max_path_m:.1f} | {k.max_path_m:.1f} | {bound(b):.1f} | {k.coverage:.4f} | "
                     f"{f(k.detect_s)} | {f(k.replan_s)} | {s.max_path_m:.1f} | {f(s.standby_flies_s)} |")
    (out / "failover.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
