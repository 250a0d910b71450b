"""What a mission costs as the team grows: `marvel up` at a given speed (real time by default) with each team size,
every service its own process on this host, and the lockstep episode of the same start for the longest path.

For each team size and map: coverage and the time to 99 %, the decision loop's p50 / p99 and the planners'
decision p95 (the mission report's), CPU seconds per process kind and per drone-minute, peak RSS per process kind
and in total (each process's high-water mark, read from /proc once a second), messages per second (the recording's:
every message published on the mission's keys once), the drones' moving share (path flown over what the mission's
time at the commanded speed allows) and the longest path against the lockstep run of the same start.

    python -m services.bench.scale_bench --teams 4,8,16,32,49 --maps generated:3 --takeoff-field 25 \
        --out deploy/results/scale/before
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from services.bench.procs import cmdline, group_pids, read_proc
from services.monitor.recording import RecordingReader
from shared.bus.streams import Streams
from shared.eval.bench import episode_seed
from shared.eval.episode import run_episode
from shared.planning.registry import make_planner
from shared.world.config import WorldConfig
from shared.world.mapspec import load_one

KINDS = ("planner", "map-server", "arbiter", "sensor-sim", "bridge-sim", "monitor", "dashboard", "router")
"""Process kinds, by the `marvel service KIND` in their command line; the rest is the launcher (its router and
recorder run in it)."""


def kind_of(cmd: str) -> str:
    """A process's kind from its command line."""
    for k in KINDS:
        if f"service {k}" in cmd or f"cli {k} " in cmd:
            return k
    return "launcher"


def peak_rss_mb(pid: int) -> float:
    """A process's peak resident set so far (VmHWM) [MiB]; 0 once it is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return 0.0


@dataclass
class ProcWatch:
    """CPU time and peak RSS of every process of a group, sampled until stopped."""

    pgid: int
    period_s: float = 1.0
    cpu_s: dict[int, float] = field(default_factory=dict)
    rss_mb: dict[int, float] = field(default_factory=dict)
    kind: dict[int, str] = field(default_factory=dict)
    stop: threading.Event = field(default_factory=threading.Event)

    def run(self) -> None:
        """Sample until `stop` is set."""
        while not self.stop.wait(self.period_s):
            self.sample()

    def sample(self) -> None:
        """One round over the group's live processes."""
        for pid in group_pids(self.pgid):
            p = read_proc(pid)
            if p is None:
                continue
            if pid not in self.kind:
                self.kind[pid] = kind_of(cmdline(pid))
            self.cpu_s[pid] = max(self.cpu_s.get(pid, 0.0), p.cpu_s)
            self.rss_mb[pid] = max(self.rss_mb.get(pid, 0.0), peak_rss_mb(pid))

    def by_kind(self) -> dict[str, dict[str, float]]:
        """Per kind: processes, CPU seconds, peak RSS summed and the largest one [MiB]."""
        out: dict[str, dict[str, float]] = {}
        for pid, k in self.kind.items():
            row = out.setdefault(k, {"processes": 0, "cpu_s": 0.0, "rss_mb": 0.0, "rss_max_mb": 0.0})
            row["processes"] += 1
            row["cpu_s"] += self.cpu_s.get(pid, 0.0)
            row["rss_mb"] += self.rss_mb.get(pid, 0.0)
            row["rss_max_mb"] = max(row["rss_max_mb"], self.rss_mb.get(pid, 0.0))
        return out


def stream_rates(recording: Path, duration_s: float) -> dict[str, dict[str, float]]:
    """Per stream of the recording (`Streams.for_key`): messages per second over the mission and mean payload
    [bytes]; every message published on the mission's keys once, as the monitor received it."""
    counts: dict[str, list[int]] = {}
    for sample in RecordingReader(recording).samples():
        stream = Streams.for_key(sample.key)
        row = counts.setdefault(stream.name if stream is not None else "other", [0, 0])
        row[0] += 1
        row[1] += len(sample.payload)
    return {name: {"per_s": n / duration_s if duration_s > 0 else 0.0, "bytes": b / n}
            for name, (n, b) in sorted(counts.items())}


def time_to(curve: list[list[float]], level: float) -> float | None:
    """The first time the coverage curve ([t_s, coverage] pairs) passes `level` [s]."""
    return next((t for t, c in curve if c >= level), None)


def run_one(map_spec: str, agents: int, planner: str, speed: float, max_time_s: float, out: Path,
            lockstep: bool, field_m: float | None, drones_per_planner: int | None = None) -> dict[str, Any]:
    """One mission (and its lockstep twin) at one team size, its run folder and log under `out`; the figures.
    `drones_per_planner`: drones per planner process (`marvel up --planner-processes`; None: marvel's default)."""
    grid = load_one(map_spec)
    seed = episode_seed(grid.name)
    run_dir = out / f"n{agents}-{grid.name}"
    cmd = [sys.executable, "-m", "services.cli", "up", "--agents", str(agents), "--map", map_spec, "--planner",
           planner, "--seed", str(seed), "--speed", f"{speed:g}", "--mission", f"scale{agents}", "--no-monitor",
           "--out", str(run_dir), "--max-time", f"{max_time_s:g}",
           *(["--takeoff-field", f"{field_m:g}"] if field_m is not None else []),
           *(["--planner-processes", str(math.ceil(agents / drones_per_planner))] if drones_per_planner else [])]
    t0 = time.monotonic()
    with (out / f"n{agents}-{grid.name}.log").open("wb") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        watch = ProcWatch(proc.pid)
        sampler = threading.Thread(target=watch.run, daemon=True)
        sampler.start()
        code = proc.wait()
        watch.stop.set()
        sampler.join()
    wall_s = time.monotonic() - t0
    report = json.loads((run_dir / "latest" / "report.json").read_text())
    duration_s = float(report["duration_s"])
    paths = [float(v) for v in report["path_lengths_m"].values()]
    flight_s = duration_s * speed  # simulated seconds the mission lasted
    kinds = watch.by_kind()
    cpu_total = sum(r["cpu_s"] for r in kinds.values())
    row: dict[str, Any] = {
        "agents": agents, "planner_processes": kinds.get("planner", {}).get("processes"),
        "map": map_spec, "seed": seed, "planner": planner, "speed": speed, "exit_code": code,
        "end": report["end_reason"], "coverage": report["coverage"], "wall_s": wall_s, "duration_s": duration_s,
        "time_to_99_s": time_to(report["coverage_curve"], 0.99),
        "loop_ms_p50": report.get("loop_ms_p50"), "loop_ms_p99": report.get("loop_ms_p99"),
        "plan_ms_p95": report.get("plan_ms_p95"), "max_path_m": report["max_path_m"],
        "moving_share": sum(paths) / (agents * flight_s) if flight_s > 0 else None,
        "messages": report["recording"]["messages"] if report.get("recording") else None,
        "messages_per_s": (report["recording"]["messages"] / duration_s
                           if report.get("recording") and duration_s > 0 else None),
        "by_kind": kinds, "cpu_s": cpu_total,
        "cpu_s_per_drone_minute": cpu_total / (agents * duration_s / 60.0) if duration_s > 0 else None,
        "rss_mb": sum(r["rss_mb"] for r in kinds.values()),
    }
    mcap = run_dir / "latest" / "mission.mcap"
    row["streams"] = stream_rates(mcap, duration_s) if mcap.exists() else {}
    if lockstep:
        lock = run_episode(grid, make_planner(planner), agents, WorldConfig(takeoff_field_m=field_m), seed)[0]
        row["lockstep_m"] = lock.trajectory_length_m
        row["lockstep_success"] = lock.success
        row["path_vs_lockstep"] = report["max_path_m"] / lock.trajectory_length_m
    return row


def _f(v: Any, fmt: str = ".1f") -> str:
    return "-" if v is None else format(v, fmt)


def write(out: Path, rows: list[dict[str, Any]], args: argparse.Namespace) -> None:
    """scale.json and scale.md: one row per mission, and the mean per team size."""
    (out / "scale.json").write_text(json.dumps({"args": vars(args), "rows": rows}, indent=1))
    lines = [f"# Cost against team size: `marvel up`, {args.planner}, speed {args.speed:g}, maps {args.maps}", "",
             f"`python -m services.bench.scale_bench {' '.join(sys.argv[1:])}`", "",
             ("| drones | map | end | coverage | to 99 % [s] | loop p50 / p99 [ms] | plan p95 [ms] | moving share | "
              "longest path [m] | lockstep [m] | ratio | messages/s | CPU s | CPU s / drone-min | RSS [MiB] |"),
             "|---:|---|---|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    lines.extend(f"| {r['agents']} | {r['map']} | {r['end']} | {100 * r['coverage']:.2f} | "
                 f"{_f(r['time_to_99_s'])} | {_f(r['loop_ms_p50'])} / {_f(r['loop_ms_p99'])} | "
                 f"{_f(r['plan_ms_p95'])} | {_f(r['moving_share'], '.3f')} | {r['max_path_m']:.1f} | "
                 f"{_f(r.get('lockstep_m'))} | {_f(r.get('path_vs_lockstep'), '.3f')} | "
                 f"{_f(r['messages_per_s'], '.0f')} | {r['cpu_s']:.0f} | "
                 f"{_f(r['cpu_s_per_drone_minute'], '.2f')} | {r['rss_mb']:.0f} |" for r in rows)
    lines += ["", "CPU seconds and peak RSS per process kind (summed over the kind's processes; largest process):", "",
              "| drones | map | " + " | ".join(k for k in ("launcher", *KINDS)) + " |",
              "|---:|---|" + "---|" * (len(KINDS) + 1)]
    for r in rows:
        cells = []
        for k in ("launcher", *KINDS):
            v = r["by_kind"].get(k)
            cells.append("-" if v is None else f"{v['cpu_s']:.0f} s, {v['rss_mb']:.0f} MiB ({v['rss_max_mb']:.0f})")
        lines.append(f"| {r['agents']} | {r['map']} | " + " | ".join(cells) + " |")
    streams = sorted({k for r in rows for k in r.get("streams", {})})
    if streams:
        lines += ["", "Messages per second on each stream (mean payload in bytes), from each mission's recording:", "",
                  "| drones | " + " | ".join(streams) + " |", "|---:|" + "---:|" * len(streams)]
        for r in rows:
            st = r.get("streams", {})
            lines.append(f"| {r['agents']} | " + " | ".join(
                f"{st[k]['per_s']:.1f} ({st[k]['bytes']:.0f} B)" if k in st else "-" for k in streams) + " |")
    teams = sorted({r["agents"] for r in rows})
    if any(len([r for r in rows if r["agents"] == n]) > 1 for n in teams):
        lines += ["", "Mean per team size:", "",
                  ("| drones | coverage | loop p99 [ms] | plan p95 [ms] | ratio to lockstep | CPU s / drone-min "
                  "| RSS [MiB] |"),
                  "|---:|---:|---:|---:|---:|---:|---:|"]
        for n in teams:
            rs = [r for r in rows if r["agents"] == n]

            def mean(key: str, rs: list[dict[str, Any]] = rs) -> float | None:
                vals = [r[key] for r in rs if r.get(key) is not None]
                return statistics.fmean(vals) if vals else None

            lines.append(f"| {n} | {_f(mean('coverage'), '.4f')} | {_f(mean('loop_ms_p99'))} | "
                         f"{_f(mean('plan_ms_p95'))} | {_f(mean('path_vs_lockstep'), '.3f')} | "
                         f"{_f(mean('cpu_s_per_drone_minute'), '.2f')} | {_f(mean('rss_mb'), '.0f')} |")
    (out / "scale.md").write_text("\n".join(lines) + "\n")


def main(argv: list[str] | None = None) -> int:
    """Run the missions and write the tables (a row is written as soon as its mission ends)."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--teams", default="4,8,16", help="team sizes, comma-separated")
    p.add_argument("--maps", default="generated:3", help="map specs, comma-separated (each team flies each)")
    p.add_argument("--planner", default="explorer")
    p.add_argument("--speed", type=float, default=1.0, help="simulated seconds per wall second (1: real time)")
    p.add_argument("--max-time", type=float, default=900.0, help="wall-time limit of one mission [s]")
    p.add_argument("--takeoff-field", type=float, default=None, metavar="M",
                   help="take-off field radius for every team size (marvel up --takeoff-field; the lockstep twin too)")
    p.add_argument("--drones-per-planner", type=int, default=None, metavar="K",
                   help="drones per planner process at every team size (default: marvel up's own split)")
    p.add_argument("--no-lockstep", action="store_true", help="skip the lockstep twin of each mission")
    p.add_argument("--out", default="runs/scale", help="folder for scale.json and scale.md")
    p.add_argument("--runs", default="runs/scale", help="folder for the missions' run folders and logs")
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    Path(args.runs).mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any]] = []
    for n in (int(v) for v in args.teams.split(",")):
        for m in args.maps.split(","):
            rows.append(run_one(m, n, args.planner, args.speed, args.max_time, Path(args.runs), not args.no_lockstep,
                                args.takeoff_field, args.drones_per_planner))
            r = rows[-1]
            print(f"{n} drones on {m}: {r['end']}, {100 * r['coverage']:.2f} %, loop p99 {_f(r['loop_ms_p99'])} ms, "
                  f"plan p95 {_f(r['plan_ms_p95'])} ms, longest {r['max_path_m']:.1f} m "
                  f"(lockstep {_f(r.get('lockstep_m'))}), CPU {r['cpu_s']:.0f} s, RSS {r['rss_mb']:.0f} MiB",
                  flush=True)
            write(out, rows, args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
