"""RL-01, RL-04 and RL-14 campaign (docs/reliability.md §1, §5, §2): one planner SIGKILLed (no restart) at 30 % of
the mission, on val maps, against the same mission untouched; the same kill with a standby planner on the bus; the
arbiter SIGKILLed at 50 % (the launcher restarts it); and the mission with 5 % drops, 5 % duplicates and 10 %
reorders on every stream of every service.

    python -m services.bench.failover_bench --maps ../shared/maps/marvel_val --limit 20 --out deploy/results/failover

Per map: the baseline mission (`marvel up`, 4 drones, explorer), the kill mission (`--max-restarts 0`; planner
`cf2` SIGKILLed once the map server reports 30 % coverage) and the standby mission (the same kill with
`marvel service planner --standby` running). Figures: detection (kill -> the last teammate's "is lost" log line),
re-planning (kill -> the first teammate intent after the detection), coverage, longest path against
baseline x N/(N-1) x 1.15, for the standby the time from the kill to cf2's first goal approved for an intent
of the standby, for the arbiter kill the goals approved while no arbiter ran (must be none) and the time from the
restarted arbiter's process to its first approved goal, for the lossy mission its longest path against the
baseline and the scans the map server had to ask for again, and for every mission the separation and geofence
from its recording.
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
from dataclasses import asdict, dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np

from services.bench.procs import child_with
from shared.bus.streams import Streams
from shared.bus.zenoh_bus import Bus, BusSettings, free_tcp_endpoint
from shared.msgs.models import Goal, Intent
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
    """Standby: from the kill to cf2's first approved goal (not a hold) for an intent the standby sent after its
    "taking over" line [s]."""
    standby_up_s: float | None = None
    """Standby: its first log line, from the kill [s] (negative: it was up before)."""
    standby_takeover_s: float | None = None
    """Standby: its "taking over cf2" line, from the kill [s]."""
    scans_recovered: int | None = None
    scans_lost: int | None = None
    min_separation_m: float | None = None
    separation_violations: int | None = None
    fence_violations: int | None = None
    false_alarms: int = 0
    """Teammates' "the planner of X is lost" lines for a planner that was there (every line, without a kill)."""
    goals_while_gone: int | None = None
    """Arbiter kill: goals approved (not holds) between the kill and the restarted arbiter's process."""
    arbiter_back_s: float | None = None
    """Arbiter kill: from the restarted arbiter's process to its first approved goal [s]."""
    deltas_asked: int | None = None
    """Map revisions the planners asked the map server for again (a delta lost on the way)."""
    resyncs: int | None = None
    """Snapshot re-syncs of the planners' replicas after a gap."""


def lost_lines(run: Path, agent: str, watchers: tuple[str, ...] = ()) -> list[str]:
    """The teammates' (or only `watchers'`) "the planner of AGENT is lost (why)" log lines."""
    out = []
    for f in sorted((run / "logs").glob("planner-*.log")):
        if watchers and f.stem.removeprefix("planner-") not in watchers:
            continue
        out += [line for line in f.read_text(errors="replace").splitlines()
                if f"the planner of {agent} is lost" in line]
    return out


def _stamp(line: str) -> float | None:
    """The wall time [s] a log line starts with (None for an unstamped line)."""
    m = re.match(r"(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3}) ", line)
    return datetime.strptime(m.group(1), "%Y-%m-%d %H:%M:%S,%f").timestamp() if m else None


def _log_times(path: Path, needle: str = "") -> list[float]:
    """Wall times [s] of a log's lines that hold `needle` (every stamped line with an empty one)."""
    if not path.is_file():
        return []
    stamps = (_stamp(line) for line in path.read_text(errors="replace").splitlines() if needle in line)
    return [t for t in stamps if t is not None]


def lost_times(run: Path, agent: str, watchers: tuple[str, ...] = ()) -> list[float]:
    """Wall times [s] of the teammates' (or only `watchers'`) "the planner of AGENT is lost" log lines."""
    stamps = (_stamp(line) for line in lost_lines(run, agent, watchers))
    return [t for t in stamps if t is not None]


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


@dataclass
class Heard:
    """What a watcher of a mission heard: the coverage of each mission message, and every intent and goal with
    its arrival time [s, monotonic clock]."""

    coverage: list[float] = field(default_factory=list)
    intents: list[tuple[float, Intent]] = field(default_factory=list)
    goals: list[tuple[float, Goal]] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def attach(self, bus: Bus) -> None:
        """Subscribe `bus` to the mission, intent and goal streams."""
        bus.subscribe(Streams.MISSION, lambda m, _k: self.coverage.append(m.coverage))
        bus.subscribe(Streams.INTENT, lambda m, _k: self._add(self.intents, m))
        bus.subscribe(Streams.GOAL, lambda m, _k: self._add(self.goals, m))

    def _add(self, into: list[Any], msg: object) -> None:
        with self.lock:
            into.append((time.monotonic(), msg))


def run_mission(map_path: str, out: Path, speed: float, kill_at: float | None, standby: bool,
                faults: str | None = None, arbiter_kill_at: float | None = None) -> Run:
    """One mission (killing `cf2`'s planner at coverage `kill_at`, with a standby if asked, with message `faults`
    on every stream if given, killing the arbiter at coverage `arbiter_kill_at` and letting the launcher restart
    it); its figures, the safety invariants from its recording included."""
    ep = free_tcp_endpoint()
    mission = "fb"
    out.mkdir(parents=True, exist_ok=True)
    log = (out / "up.log").open("wb")
    proc = subprocess.Popen([*PY, "up", "--agents", "4", "--map", map_path, "--speed", f"{speed:g}", "--listen", ep,
                             "--mission", mission, "--no-monitor", "--out", str(out), "--max-time", "600",
                             "--max-restarts", "1" if arbiter_kill_at is not None else "0",
                             *(["--faults", faults] if faults else [])],
                            stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    extra: list[subprocess.Popen[bytes]] = []
    heard = Heard()
    cov, intents, goals = heard.coverage, heard.intents, heard.goals
    t_kill = wall_kill = None
    t_arbiter_kill = t_arbiter_back = None
    old: int | None = None
    bus = None
    try:
        bus = join_when_up(ep, mission, "failover")
        heard.attach(bus)
        if standby:
            extra.append(subprocess.Popen([*PY, "service", "planner", "--standby", "--team", ",".join(TEAM),
                                           "--connect", ep, "--mission", mission],
                                          stdout=(out / "standby.log").open("wb"), stderr=subprocess.STDOUT))
        while arbiter_kill_at is not None and t_arbiter_back is None and proc.poll() is None:
            if t_arbiter_kill is None and cov and cov[-1] >= arbiter_kill_at:
                old = child_with(proc.pid, "service arbiter")
                if old is not None:
                    os.kill(old, signal.SIGKILL)
                    t_arbiter_kill = time.monotonic()
            elif t_arbiter_kill is not None and child_with(proc.pid, "service arbiter") not in (None, old):
                t_arbiter_back = time.monotonic()
            time.sleep(0.02)
        while kill_at is not None and t_kill is None and proc.poll() is None:
            if cov and cov[-1] >= kill_at:
                pid = child_with(proc.pid, "--agent cf2")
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
    for f in (out / "latest" / "logs").glob("planner-*.log"):
        d = re.search(r"map deltas: (\d+) revisions asked for again, (\d+) snapshot re-syncs",
                      f.read_text(errors="replace"))
        if d is not None:
            fig.deltas_asked = (fig.deltas_asked or 0) + int(d.group(1))
            fig.resyncs = (fig.resyncs or 0) + int(d.group(2))
    fig.false_alarms = sum(len(lost_times(out / "latest", a)) for a in TEAM if a != "cf2" or wall_kill is None)
    if t_arbiter_kill is not None and t_arbiter_back is not None:
        fig.goals_while_gone = sum(1 for t, g in goals if t_arbiter_kill + 0.05 < t < t_arbiter_back and not g.hold)
        after = [t - t_arbiter_back for t, g in goals if t > t_arbiter_back and not g.hold]
        fig.arbiter_back_s = min(after) if after else None
    if t_kill is not None and wall_kill is not None:
        every = lost_times(out / "latest", "cf2")
        seen = [t for t in every if t >= wall_kill - 0.01]
        fig.false_alarms += len(every) - len(seen)
        fig.detected_by = len(seen)
        fig.detect_s = max(seen) - wall_kill if seen else None
        t_detect = t_kill + (fig.detect_s or 0.0)
        mates = [t for t, it in intents if t >= t_detect and it.agent != "cf2"]
        fig.replan_s = min(mates) - t_kill if mates else None
        if standby:
            stamps = _log_times(out / "standby.log")
            take = _log_times(out / "standby.log", "standby: taking over cf2")
            fig.standby_up_s = stamps[0] - wall_kill if stamps else None
            if take:
                fig.standby_takeover_s = take[0] - wall_kill
                t_take = t_kill + fig.standby_takeover_s - 0.002  # (log stamps have 1 ms resolution)
                seqs = {it.hdr.seq for t, it in intents if t > t_take and it.agent == "cf2"}
                back = [t for t, g in goals if t > t_take and g.agent == "cf2" and not g.hold
                        and g.intent_seq in seqs]
                fig.standby_flies_s = min(back) - t_kill if back else None
    return fig


def _safety(fig: Run, run: Path, map_path: str) -> None:
    """Separation (1 m) and geofence from the mission's recorded states, into `fig`."""
    from services.launcher.commands import mission_fence
    from services.launcher.settings import UpSettings
    from services.monitor.invariants import check_recording

    fence = mission_fence(UpSettings(map=map_path, agents=4))
    rep = check_recording(run / "mission.mcap", 1.0, fence)
    fig.min_separation_m = rep.min_distance_m
    fig.separation_violations = len(rep.close_encounters)
    fig.fence_violations = len(rep.fence_violations)


FAULTS = "drop=0.05,duplicate=0.05,reorder=0.1"
"""RL-04's faults (docs/reliability.md §5), on every stream of every service."""


@dataclass
class MapRuns:
    """Every mission of one map: `repeats` untouched baselines and lossy missions, one planner kill, one with a
    standby, one arbiter kill."""

    baselines: list[Run]
    kill: Run | None
    standby: Run | None
    faults: list[Run]
    arbiter: Run | None = None

    def baseline_m(self) -> float:
        """Mean longest path of the baselines [m]."""
        return float(np.mean([b.max_path_m for b in self.baselines]))

    def bound_m(self) -> float:
        """RL-01's bound on the kill mission's longest path (docs/reliability.md §1): mean baseline x N/(N-1) x
        1.15 [m]."""
        return self.baseline_m() * 4 / 3 * 1.15

    def faults_ratio(self) -> float:
        """Mean longest path of the lossy missions over the baselines' mean."""
        return float(np.mean([f.max_path_m for f in self.faults])) / self.baseline_m()

    def all(self) -> list[Run]:
        """Every mission of the map."""
        return [*self.baselines, *([self.kill] if self.kill else []), *([self.standby] if self.standby else []),
                *([self.arbiter] if self.arbiter else []), *self.faults]


def _run(d: dict[str, object] | None) -> Run | None:
    return None if d is None else Run(**{k: v for k, v in d.items() if k in Run.__dataclass_fields__})  # type: ignore[arg-type]


def load_results(path: Path) -> dict[str, MapRuns]:
    """The maps a previous campaign finished, from its `failover.json` (a file of one baseline and one lossy
    mission per map, the first format, too)."""
    if not path.is_file():
        return {}
    out = {}
    def many(v: object) -> list[Run]:
        return [r for r in map(_run, v if isinstance(v, list) else [v]) if r is not None]

    for row in json.loads(path.read_text())["rows"]:
        runs = MapRuns(many(row.get("baselines", row.get("baseline"))), _run(row.get("kill")),
                       _run(row.get("standby")), many(row.get("faults")), _run(row.get("arbiter")))
        out[(runs.baselines or runs.faults)[0].map] = runs
    return out


def main(argv: list[str] | None = None) -> int:
    """Run the campaign and write `failover.json` / `.md` (rewritten after every mission)."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--maps", default="../shared/maps/marvel_val")
    p.add_argument("--limit", type=int, default=20)
    p.add_argument("--speed", type=float, default=10.0)
    p.add_argument("--repeats", type=int, default=2, help="baseline and lossy missions per map (the noise)")
    p.add_argument("--resume", action="store_true", help="keep the missions of --out's failover.json, run the rest")
    p.add_argument("--redo", default="", help="with --resume: run these kinds of mission again (comma separated: "
                   "baselines, kill, standby, arbiter, faults), e.g. after a fix")
    p.add_argument("--work", default="/tmp/marvel-failover")
    p.add_argument("--out", default="deploy/results/failover")
    a = p.parse_args(argv)
    redo = [k.strip() for k in a.redo.split(",") if k.strip()]
    if set(redo) - set(MapRuns.__dataclass_fields__):
        p.error(f"--redo: unknown mission kinds {sorted(set(redo) - set(MapRuns.__dataclass_fields__))}")
    t0 = time.monotonic()
    done = load_results(Path(a.out) / "failover.json") if a.resume else {}
    wall0 = float(json.loads((Path(a.out) / "failover.json").read_text()).get("wall_time_s", 0.0)) if done else 0.0
    rows: dict[str, MapRuns] = {}
    for i, src in enumerate(resolve_maps(a.maps, a.limit)):
        spec = src.path if src.path is not None else f"generated:{src.seed}"
        work = Path(a.work) / src.name
        runs = rows[src.name] = done.get(src.name, MapRuns([], None, None, []))
        for kind in redo:
            setattr(runs, kind, [] if kind in ("baselines", "faults") else None)

        def save() -> None:
            write_results(list(rows.values()), a, wall0 + time.monotonic() - t0)

        while len(runs.baselines) < a.repeats:
            runs.baselines.append(run_mission(spec, work / f"base{len(runs.baselines)}", a.speed, None, False))
            save()
        if runs.kill is None:
            runs.kill = run_mission(spec, work / "kill", a.speed, 0.3, False)
            save()
        if runs.standby is None:
            runs.standby = run_mission(spec, work / "standby", a.speed, 0.3, True)
            save()
        if runs.arbiter is None:
            runs.arbiter = run_mission(spec, work / "arbiter", a.speed, None, False, arbiter_kill_at=0.5)
            save()
        while len(runs.faults) < a.repeats:
            k = len(runs.faults)
            runs.faults.append(run_mission(spec, work / f"faults{k}", a.speed, None, False,
                                           f"{FAULTS},seed={i + 1000 * k}"))
            save()
        print(json.dumps({src.name: [asdict(r) for r in runs.all()]}), flush=True)
    return 0


def write_results(rows: list[MapRuns], a: argparse.Namespace, wall: float) -> None:
    """`failover.json` and `failover.md` for the missions done so far (maps with every mission done count)."""
    full = [r for r in rows if len(r.baselines) >= a.repeats and r.kill and r.standby and r.arbiter
            and len(r.faults) >= a.repeats]
    kills = [r for m in full for r in (m.kill, m.standby) if r is not None]
    detect = [r.detect_s for r in kills if r.detect_s is not None]
    replan = [m.kill.replan_s for m in full if m.kill and m.kill.replan_s is not None]
    flies = [m.standby.standby_flies_s for m in full if m.standby and m.standby.standby_flies_s is not None]
    within = sum(m.kill.max_path_m <= m.bound_m() for m in full if m.kill)
    detect_p99 = float(np.percentile(detect, 99)) if detect else None
    missed_detect = sum(r.detect_s is None for r in kills)
    missed_standby = sum(m.standby.standby_flies_s is None for m in full if m.standby)
    cov_min = min((r.coverage for r in kills), default=None)
    lossy = [f for m in full for f in m.faults]
    ratios = [m.faults_ratio() for m in full]
    runs_over = sum(f.max_path_m > 1.1 * m.baseline_m() for m in full for f in m.faults)
    spread = [max(b.max_path_m for b in m.baselines) / min(b.max_path_m for b in m.baselines) for m in full]
    everything = [r for m in full for r in m.all()]
    sep_bad = sum(r.separation_violations or 0 for r in everything)
    fence_bad = sum(r.fence_violations or 0 for r in everything)
    false_alarms = sum(r.false_alarms for r in everything)
    min_sep = min((r.min_separation_m for r in everything if r.min_separation_m is not None), default=None)
    arbiters = [m.arbiter for m in full if m.arbiter is not None]
    gone_goals = sum(r.goals_while_gone or 0 for r in arbiters)
    missed_arbiter = sum(r.goals_while_gone is None for r in arbiters)
    arbiter_back = [r.arbiter_back_s for r in arbiters if r.arbiter_back_s is not None]
    result = {"rows": [{"baselines": [asdict(b) for b in m.baselines], "kill": m.kill and asdict(m.kill),
                        "standby": m.standby and asdict(m.standby), "faults": [asdict(f) for f in m.faults],
                        "arbiter": m.arbiter and asdict(m.arbiter),
                        "bound_m": m.bound_m() if m.baselines else None} for m in rows],
              "speed": a.speed, "repeats": a.repeats, "wall_time_s": wall, "maps": a.maps, "faults": FAULTS,
              "maps_done": len(full), "detect_p99_s": detect_p99,
              "replan_max_s": max(replan, default=None), "standby_flies_max_s": max(flies, default=None),
              "coverage_min": cov_min, "within_bound": within,
              "faults_coverage_min": min((f.coverage for f in lossy), default=None),
              "faults_path_ratio_max": max(ratios, default=None),
              "faults_path_ratio_mean": float(np.mean(ratios)) if ratios else None,
              "faults_runs_over_10pct": runs_over, "baseline_spread_mean": float(np.mean(spread)) if spread else None,
              "faults_scans_lost": sum(f.scans_lost or 0 for f in lossy), "false_alarms": false_alarms,
              "separation_violations": sep_bad, "fence_violations": fence_bad, "min_separation_m": min_sep,
              "arbiter_goals_while_gone": gone_goals, "arbiter_back_max_s": max(arbiter_back, default=None),
              "arbiter_coverage_min": min((r.coverage for r in arbiters), default=None),
              "missed": {"detections": missed_detect, "standby": missed_standby, "arbiter_restarts": missed_arbiter}}
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "failover.json").write_text(json.dumps(result, indent=1))

    def f(v: float | None) -> str:
        return "-" if v is None else f"{v:.2f}"

    def pct(v: float | None) -> str:
        return "-" if v is None else f"{100 * (v - 1):+.1f} %"

    def paths(rs: list[Run]) -> str:
        return " / ".join(f"{r.max_path_m:.1f}" for r in rs)

    lines = [("# RL-01, RL-04, RL-14 (docs/reliability.md §1, §5, §2): a planner SIGKILLed at 30 %, the arbiter at "
              f"50 %, and lossy links ({len(full)} maps of {a.maps}, 4 drones, explorer, --speed {a.speed:g})"), "",
             (f"`python -m services.bench.failover_bench --maps {a.maps} --limit {a.limit} --speed {a.speed:g} "
              f"--repeats {a.repeats}` (`--resume` keeps the missions already in failover.json)"), "",
             f"{wall:.0f} s wall time on {os.cpu_count()} CPUs, {len(everything)} missions.", "",
             (f"* detection (kill -> the last teammate's log line): p99 {f(detect_p99)} s over {len(detect)} kills, "
              f"{missed_detect} missed (target <= 0.5 s); {false_alarms} false alarms (a live planner taken for "
              "lost) in all missions"),
             (f"* first teammate intent after the detection: at most {f(max(replan, default=None))} s after the "
              "kill (target: the area re-planned within 1 s)"),
             f"* lowest coverage of a kill mission: {f(cov_min)} (target 0.99 on every run)",
             f"* longest path within the baselines' mean x 4/3 x 1.15: {within} of {len(full)} maps",
             (f"* standby: cf2 flies again at most {f(max(flies, default=None))} s after the kill, "
              f"{missed_standby} never (target 2 s)" + (": " + "; ".join(
                  f"{m.standby.map}: standby up {f(m.standby.standby_up_s)} s after the kill, took over "
                  f"{f(m.standby.standby_takeover_s)} s after" for m in full
                  if m.standby and m.standby.standby_flies_s is None) if missed_standby else "")),
             (f"* RL-14 (docs/reliability.md §2), the arbiter SIGKILLed at 50 % and restarted: {gone_goals} goals "
              f"approved while it was gone (target 0), {missed_arbiter} restarts not seen; its first approved goal at "
              f"most {f(max(arbiter_back, default=None))} s after its process appeared; lowest coverage "
              f"{f(result['arbiter_coverage_min'])}"),
             (f"* RL-04 (docs/reliability.md §5), `{FAULTS}` on every stream: lowest coverage "
              f"{f(result['faults_coverage_min'])}; longest path, lossy mean against the baselines' mean: "
              f"{pct(result['faults_path_ratio_mean'])} on average, "
              f"{pct(result['faults_path_ratio_max'])} on the worst map (target <= +10 %); {runs_over} of "
              f"{len(lossy)} lossy runs over +10 %; {result['faults_scans_lost']} scans given up; "
              f"{sum(x.deltas_asked or 0 for x in lossy)} map revisions asked for again by the planners, "
              f"{sum(x.resyncs or 0 for x in lossy)} snapshot re-syncs"),
             (f"* noise: the longer of a map's {a.repeats} untouched baselines is "
              f"{pct(result['baseline_spread_mean'])} over the shorter on average"),
             (f"* safety over all {len(everything)} missions: {sep_bad} separation encounters below 1 m, "
              f"{fence_bad} states outside the fence, minimum separation {f(min_sep)} m"), "",
             ("| map | baselines [m] | kill [m] | bound [m] | kill coverage | detect [s] | re-plan [s] | "
              "standby [m] | standby flies [s] | arbiter kill [m] | arbiter back [s] | faults [m] | "
              "faults / baselines | scans recovered / lost |"),
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for m in full:
        k, s, ar = m.kill, m.standby, m.arbiter
        assert k is not None and s is not None and ar is not None
        lines.append(f"| {m.baselines[0].map} | {paths(m.baselines)} | {k.max_path_m:.1f} | {m.bound_m():.1f} | "
                     f"{k.coverage:.4f} | {f(k.detect_s)} | {f(k.replan_s)} | {s.max_path_m:.1f} | "
                     f"{f(s.standby_flies_s)} | {ar.max_path_m:.1f} | {f(ar.arbiter_back_s)} | {paths(m.faults)} | "
                     f"{pct(m.faults_ratio())} | "
                     f"{' / '.join(f'{x.scans_recovered}-{x.scans_lost}' for x in m.faults)} |")
    (out / "failover.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines[:15]), flush=True)


if __name__ == "__main__":
    raise SystemExit(main())
