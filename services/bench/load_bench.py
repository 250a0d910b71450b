"""The safety path and the decision loop under CPU load: e-stop latency with busy loops on the cores, and the
planner's decision-loop latency with a training run on the same cores; each with its no-load baseline.

    python -m services.bench.load_bench estop --bridge crazyflie --trials 10 --hogs 2   # e-stop, radio path
    python -m services.bench.load_bench estop --bridge crazyflie --trials 10 --hogs 0   # its baseline
    python -m services.bench.load_bench estop --bridge sim --trials 10 --hogs 2         # e-stop, simulated bridge
    python -m services.bench.load_bench estop --bridge sim --agents 49 --map generated:3 --takeoff-field 25 \
        --speed 1 --trials 3 --hogs 2                                                   # 49 drones, real time
    python -m services.bench.load_bench loop --train idle                               # decision loop + training
    python -m services.bench.load_bench loop --train none                               # its baseline
    python -m services.bench.load_bench pool --label pairs_before deploy/results/load/pairs/before_*.json

The load:
* `--hogs N`: N processes `python -c "while True: pass"` at nice 0 (normal priority), started before the first
  mission and stopped after the last.
* `--train idle|nice|none`: a `marvel train` run (the shipped configs' two rollout workers and two torch threads,
  so it can use both cores): `idle` with `--idle` (SCHED_IDLE; its session's autogroup at nice 19 where it runs
  alone in its session), `nice` with `run.nice` `--train-nice` (15: the earlier measurement's), and no training
  with `none`. It is started before the first mission, given `--warmup` seconds, and killed after the last.
* `--sessions flat` (default): the mission, the load and this process share one session, so every process
  competes with every other by its own priority, as on a machine without the kernel's autogroup scheduling or
  with everything in one cgroup (one terminal; a desktop's terminal app). `separate`: the load and the mission
  each in sessions of their own, as from separate terminals with autogroup scheduling on (each session then is a
  scheduling group with an equal share of the CPU, whatever the nice of its processes).

What is measured:
* `estop --bridge crazyflie`: `services.bench.radio_mission` missions (`marvel up --bridge crazyflie` as a real
  process tree, four virtual Crazyflies over cflib `udp://` in this process, as `radio_bench` does); at
  `--estop-at` coverage an e-stop is published and the time until each virtual Crazyflie holds the e-stop packet
  is one drone-stop. Also the time until a subscriber here sees each drone's `estop` state, and the bridge's own
  log line saying how long after the e-stop's stamp it had sent the packets.
* `estop --bridge sim`: `marvel up --bridge sim` missions; a drone-stop is the time until a subscriber here sees
  the drone's `estop` state (the bridge publishes it at once; this includes the way back).
* `loop`: `marvel up` missions with the simulated bridge on generated maps, as `service_bench --no-lockstep`
  runs them in this process (the launcher's monitor measures): arrival state -> approved goal, minus the
  planner's compute (`loop_ms`), pooled over the missions.

Every result file (`deploy/results/load/<label>.json` and `.md`) records the wall time, the load average before
and after, the number of CPUs, the samples, the load processes' CPU time (proof that they ran) and their
scheduling policy and nice as the kernel reported them.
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
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from services.bench.procs import cpu_seconds, group_pids
from services.bench.radio_mission import RadioWatch, start_radio_mission, wait_for
from shared.bus.streams import Streams
from shared.bus.zenoh_bus import Bus, BusSettings, free_tcp_endpoint
from shared.msgs.models import EStop

NAMES = ("cf1", "cf2", "cf3", "cf4")
HOG = "while True: pass"
POLICY_NAMES = {os.SCHED_OTHER: "SCHED_OTHER", os.SCHED_IDLE: "SCHED_IDLE", os.SCHED_BATCH: "SCHED_BATCH",
                os.SCHED_RR: "SCHED_RR", os.SCHED_FIFO: "SCHED_FIFO"}
TRAIN_TOML = """# load_bench's training load: by default the shipped configs' parallelism (2 workers, 2 threads)
workers = {cores}

[run]
out = "{out}"
seed = 0
torch_threads = {cores}
checkpoint_every = 1000
nice = {nice}

[net]
dim = 64
layers = 4
heads = 4

[env]
maps = "generated:200"
n_agents = 4

[imitation]
episodes = 5000
dataset_size = 30000
batch_size = 64
updates_per_episode = 8

[validation]
maps = "generated:5000-5001"
n_maps = 1
every = 5000
"""


# ---------------------------------------------------------------------------------------------------- processes
def sched_of(pid: int) -> dict[str, Any]:
    """Scheduling policy, nice and autogroup of a process as the kernel reports them."""
    try:
        policy = POLICY_NAMES.get(os.sched_getscheduler(pid) & 0xFF, "?")
        nice = os.getpriority(os.PRIO_PROCESS, pid)
    except OSError:
        return {"pid": pid, "gone": True}
    try:
        group = Path(f"/proc/{pid}/autogroup").read_text().strip()
    except OSError:
        group = ""
    return {"pid": pid, "policy": policy, "nice": nice, "autogroup": group}


@dataclass
class Load:
    """The load processes of one benchmark run, and what they did.

    Attributes:
        what: Description for the report.
        procs: The processes started.
        groups: Whether each process leads a process group of its own (its workers are in it).
    """

    what: str
    procs: list[subprocess.Popen[bytes]] = field(default_factory=list)
    groups: bool = True
    cpu_s: float = 0.0
    cpu0_s: float = 0.0
    held_s: float = 0.0
    sched: list[dict[str, Any]] = field(default_factory=list)
    started_s: float = field(default_factory=time.monotonic)

    def pids(self) -> list[int]:
        """Live processes of the load (with `groups`, the members of their process groups)."""
        out: set[int] = set()
        for p in self.procs:
            if p.poll() is None:
                out.update(group_pids(p.pid) if self.groups else [p.pid])
        return sorted(out)

    def start_clock(self) -> None:
        """Count CPU time and hold time from now."""
        self.started_s, self.cpu0_s = time.monotonic(), sum(cpu_seconds(q) for q in self.pids())

    def sample(self) -> None:
        """Record the load's CPU time since `start_clock` and its scheduling, before it is stopped."""
        pids = self.pids()
        self.cpu_s = sum(cpu_seconds(q) for q in pids) - self.cpu0_s
        self.sched = [sched_of(q) for q in pids]
        self.held_s = time.monotonic() - self.started_s

    def summary(self) -> dict[str, Any]:
        """JSON-ready description."""
        return {"what": self.what, "processes": len(self.sched), "cpu_s": round(self.cpu_s, 1),
                "held_s": round(self.held_s, 1), "cpu_share": round(self.cpu_s / max(self.held_s, 1e-9), 2),
                "sched": self.sched}


def _stop(p: subprocess.Popen[bytes], group: bool) -> None:
    """SIGTERM (then SIGKILL) a load process, with its process group when it leads one."""
    def send(sig: int) -> None:
        try:
            if group:
                os.killpg(p.pid, sig)
            else:
                p.send_signal(sig)
        except ProcessLookupError:
            pass

    if p.poll() is not None:
        return
    send(signal.SIGTERM)
    try:
        p.wait(10)
    except subprocess.TimeoutExpired:
        send(signal.SIGKILL)
        p.wait(5)


def _session(separate: bool) -> dict[str, Any]:
    """Popen arguments: a session of its own (`separate`), else a process group of its own in this session."""
    return {"start_new_session": True} if separate else {"process_group": 0}


@contextmanager
def busy_loops(n: int, separate: bool) -> Iterator[Load]:
    """`n` processes spinning in Python at nice 0, each in a session of its own (`separate`) or in this one's."""
    load = Load(f"{n} busy loops at nice 0 ({'own sessions' if separate else 'same session'})" if n else "no load",
                groups=False)
    try:
        for _ in range(n):
            load.procs.append(subprocess.Popen([sys.executable, "-c", HOG], stdin=subprocess.DEVNULL,
                                               **_session(separate)))
        load.start_clock()
        yield load
    finally:
        load.sample()
        for p in load.procs:
            _stop(p, False)


@contextmanager
def training_run(mode: str, work: Path, nice: int, warmup_s: float, separate: bool, cores: int = 2
                 ) -> Iterator[Load]:
    """A `marvel train` run (`idle`: with `--idle`; `nice`: `run.nice = nice`) with `cores` rollout workers and
    torch threads, in a process group of its own, in its own session with `separate`, killed at the end with its
    workers; `none`: nothing."""
    if mode == "none":
        load = Load("no load")
        load.start_clock()
        yield load
        load.sample()
        return
    work.mkdir(parents=True, exist_ok=True)
    cfg = work / "train.toml"
    cfg.write_text(TRAIN_TOML.format(out=(work / "run").as_posix(), nice=nice, cores=cores))
    args = [sys.executable, "-m", "services.cli", "train", "--config", str(cfg), "--quiet",
            *(["--idle"] if mode == "idle" else [])]
    log = (work / "train.log").open("ab")
    p = subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, **_session(separate))
    log.close()
    what = "--idle" if mode == "idle" else f"run.nice {nice}"
    load = Load(f"marvel train ({what}; {cores} rollout workers, {cores} torch threads; "
                f"{'own session' if separate else 'same session'})", [p])
    try:
        deadline = time.monotonic() + warmup_s
        while time.monotonic() < deadline:
            if p.poll() is not None:
                raise RuntimeError(f"the training run exited ({p.returncode}); see {work / 'train.log'}")
            time.sleep(0.5)
        load.start_clock()
        yield load
    finally:
        load.sample()
        _stop(p, True)


# ---------------------------------------------------------------------------------------------------- figures
def stats_ms(values_s: list[float]) -> dict[str, float | int]:
    """p50/p95/p99/max [ms] and the count of samples given in seconds."""
    v = np.asarray(values_s, dtype=float) * 1e3
    if v.size == 0:
        return {"n": 0}
    return {"n": int(v.size), "p50_ms": round(float(np.percentile(v, 50)), 2),
            "p95_ms": round(float(np.percentile(v, 95)), 2), "p99_ms": round(float(np.percentile(v, 99)), 2),
            "max_ms": round(float(v.max()), 2)}


def machine() -> dict[str, Any]:
    """CPUs, load average and the kernel's autogroup setting."""
    try:
        autogroup = Path("/proc/sys/kernel/sched_autogroup_enabled").read_text().strip() == "1"
    except OSError:
        autogroup = False
    return {"cpus": os.cpu_count(), "loadavg": [round(x, 2) for x in os.getloadavg()], "autogroup": autogroup,
            "kernel": os.uname().release}


def _write(out: Path, label: str, doc: dict[str, Any], lines: list[str]) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{label}.json").write_text(json.dumps(doc, indent=1, default=float))
    (out / f"{label}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines), flush=True)


def _fmt(s: dict[str, float | int]) -> str:
    if not s.get("n"):
        return "no samples"
    return (f"p50 {s['p50_ms']:.1f} ms, p95 {s['p95_ms']:.1f} ms, p99 {s['p99_ms']:.1f} ms, max {s['max_ms']:.1f} ms "
            f"({s['n']} samples)")


# ---------------------------------------------------------------------------------------------------- e-stop
BRIDGE_LINE = re.compile(r"e-stop: (\d+) drones? stopped in the (\w+) ([0-9.]+) ms after")


def _bridge_line(log: Path) -> tuple[str, float] | None:
    """(where, ms) of the bridge's e-stop log line."""
    if not log.is_file():
        return None
    found = BRIDGE_LINE.search(log.read_text(errors="replace"))
    return (found.group(2), float(found.group(3))) if found else None


def radio_trial(work: Path, map_spec: str, k: int, estop_at: float, separate: bool) -> dict[str, Any]:
    """One radio mission: e-stop at `estop_at` coverage; per drone, packet-at-the-virtual-Crazyflie and
    state-at-a-subscriber latencies [s]."""
    m = start_radio_mission(work, map_spec=map_spec, mission=f"loadbench{k}", extra=("--max-time", "300"),
                            new_session=separate)
    try:
        m.connect(60.0)
        wait_for(lambda: m.watch.coverage > estop_at, 240, f"{100 * estop_at:.0f} % coverage", m.proc)
        t0 = m.estop("load bench")
        wait_for(lambda: all(any(e.kind == "estop" and e.t_s >= t0 for e in v.events()) for v in m.fleet), 10,
                 "e-stop at every virtual Crazyflie")
        packet = {v.name: min(e.t_s for e in v.events() if e.kind == "estop" and e.t_s >= t0) - t0 for v in m.fleet}
        wait_for(lambda: all(m.watch.first(n, "estop", t0) is not None for n in packet), 10, "estop states", m.proc)
        state = {n: float(m.watch.first(n, "estop", t0) or 0.0) - t0 for n in packet}
    finally:
        m.close()
    line = _bridge_line(m.run_dir / "logs" / "bridge-crazyflie.log")
    return {"trial": k, "packet_s": packet, "state_s": state, "coverage": m.watch.coverage,
            "bridge_where": line[0] if line else None, "bridge_ms": line[1] if line else None}


def sim_trial(work: Path, map_spec: str, k: int, estop_at: float, speed: float, separate: bool, agents: int = 4,
              extra: tuple[str, ...] = ()) -> dict[str, Any]:
    """One `marvel up --bridge sim` mission of `agents` drones (`extra`: more `marvel up` options): e-stop at
    `estop_at` coverage; per drone, state-at-a-subscriber latency [s]."""
    work.mkdir(parents=True, exist_ok=True)
    ep, mission = free_tcp_endpoint(), f"loadsim{k}"
    log = (work / "up.log").open("wb")
    names = [f"cf{i + 1}" for i in range(agents)]
    proc = subprocess.Popen([sys.executable, "-m", "services.cli", "up", "--bridge", "sim", "--agents", str(agents),
                             "--map", map_spec, "--speed", f"{speed:g}", "--listen", ep, "--mission", mission,
                             "--no-monitor", "--no-record", "--out", str(work), "--max-time", "300", *extra],
                            stdout=log, stderr=subprocess.STDOUT, **_session(separate))
    log.close()
    watch, bus = RadioWatch(), None
    try:
        deadline = time.monotonic() + 60
        while bus is None:
            try:
                bus = Bus(BusSettings(mission=mission, connect=(ep,), mode="client", connect_timeout_ms=1000),
                          "tester", "load")
            except Exception:
                if time.monotonic() > deadline or proc.poll() is not None:
                    raise
                time.sleep(0.3)
        bus.subscribe(Streams.STATE, watch.on_state)
        bus.subscribe(Streams.MISSION, watch.on_mission)
        wait_for(lambda: watch.coverage > estop_at, 240, f"{100 * estop_at:.0f} % coverage", proc)
        t0 = time.monotonic()
        bus.publish(Streams.ESTOP, EStop(hdr=bus.stamp(), reason="load bench"))
        wait_for(lambda: all(watch.first(n, "estop", t0) is not None for n in names), 10, "estop states", proc)
        state = {n: float(watch.first(n, "estop", t0) or 0.0) - t0 for n in names}
    finally:
        if bus is not None:
            bus.close()
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGINT)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)
    line = _bridge_line(work / "latest" / "logs" / "bridge-sim.log")
    return {"trial": k, "state_s": state, "coverage": watch.coverage,
            "bridge_where": line[0] if line else None, "bridge_ms": line[1] if line else None}


def run_estop(args: argparse.Namespace) -> int:
    """E-stop trials under `--hogs` busy loops; writes `<label>.json` / `.md`."""
    separate = args.sessions == "separate"
    label = args.label or f"estop_{args.bridge}_hogs{args.hogs}_{args.sessions}{'_noprio' if args.no_priority else ''}"
    work = Path(args.work) / label
    before = machine()
    t_start = time.monotonic()
    rows: list[dict[str, Any]] = []
    with busy_loops(args.hogs, separate) as load:
        for k in range(args.trials):
            if args.bridge == "crazyflie":
                r = radio_trial(work / f"trial{k}", args.map, k, args.estop_at, separate)
            else:
                extra = ("--takeoff-field", f"{args.takeoff_field:g}") if args.takeoff_field is not None else ()
                r = sim_trial(work / f"trial{k}", args.map, k, args.estop_at, args.speed, separate, args.agents,
                              extra)
            rows.append(r)
            worst = max((r.get("packet_s") or r["state_s"]).values())
            print(f"trial {k}: worst drone {1e3 * worst:.1f} ms, bridge {r['bridge_where']} {r['bridge_ms']} ms",
                  flush=True)
    wall = time.monotonic() - t_start
    packet = [v for r in rows for v in r.get("packet_s", {}).values()]
    state = [v for r in rows for v in r["state_s"].values()]
    bridge = [r["bridge_ms"] / 1e3 for r in rows if r["bridge_ms"] is not None]
    figures = {"packet": stats_ms(packet), "state": stats_ms(state), "bridge": stats_ms(bridge)}
    doc = {"label": label, "bridge": args.bridge, "sessions": args.sessions, "priority_levers": not args.no_priority,
           "trials": rows, "figures": figures,
           "load": load.summary(),
           "machine_before": before, "machine_after": machine(), "wall_s": round(wall, 1),
           "command": " ".join(["python -m services.bench.load_bench", *sys.argv[1:]])}
    what = ("e-stop published -> e-stop packet at each virtual Crazyflie" if args.bridge == "crazyflie"
            else "e-stop published -> `estop` state of each drone at a subscriber (round trip)")
    lines = [f"# E-stop under load: {args.bridge} bridge, {load.what}", "",
             f"`{doc['command']}`", "",
             (f"{len(rows)} missions on {args.map}, {len(rows[0]['state_s']) if rows else 0} drones, e-stop at "
              f"{100 * args.estop_at:.0f} % coverage; "
              f"{wall:.0f} s wall time on {before['cpus']} CPUs (autogroup {'on' if before['autogroup'] else 'off'}); "
              f"load average before {before['loadavg']}, after {doc['machine_after']['loadavg']}"), "",
             (f"* {what}: {_fmt(figures['packet'] if args.bridge == 'crazyflie' else figures['state'])} "
              "(target p99 <= 100 ms)")]
    if args.bridge == "crazyflie":
        lines.append(f"* e-stop published -> `estop` state at a subscriber: {_fmt(figures['state'])}")
    lines.append(f"* the bridge's own figure (e-stop stamp -> packets sent, from its log): {_fmt(figures['bridge'])}"
                 f"; handled in: {sorted({str(r['bridge_where']) for r in rows})}")
    ls = load.summary()
    lines.append(f"* load: {ls['what']}, {ls['cpu_s']:.0f} CPU s over {ls['held_s']:.0f} s "
                 f"({ls['cpu_share']:.2f} cores); scheduling: "
                 f"{sorted({(s.get('policy'), s.get('nice')) for s in ls['sched'] if not s.get('gone')})}")
    _write(Path(args.out), label, doc, lines)
    return 0


# ---------------------------------------------------------------------------------------------------- decision loop
def run_loop(args: argparse.Namespace) -> int:
    """Service missions with a training run (or none) on the same cores; writes `<label>.json` / `.md`."""
    from services.launcher.settings import UpSettings
    from services.launcher.up import up
    from shared.eval.bench import episode_seed
    from shared.world.mapspec import resolve_maps

    label = args.label or f"loop_train_{args.train}_{args.sessions}{'_noprio' if args.no_priority else ''}"
    work = Path(args.work) / label
    before = machine()
    t_start = time.monotonic()
    rows: list[dict[str, Any]] = []
    pooled: dict[str, list[float]] = {}
    with training_run(args.train, work / "train", args.train_nice, args.warmup, args.sessions == "separate",
                      args.train_cores) as load:
        t_missions = time.monotonic()
        for src in resolve_maps(args.maps):
            grid = src.load()
            t0 = time.monotonic()
            res = up(UpSettings(agents=4, map=f"generated:{src.seed}" if src.path is None else str(src.path),
                                planner="explorer", seed=episode_seed(grid.name), time_scale=args.speed,
                                mission=f"load-{grid.name}"[:32].lower(), out=str(work / grid.name), monitor=False,
                                record=False, max_time_s=900.0))
            f = res.figures
            rows.append({"map": grid.name, "end": res.end_reason, "coverage": res.coverage, "wall_s": time.monotonic()
                         - t0, **{k: f.get(k) for k in ("loop_ms_p50", "loop_ms_p99", "plan_ms_p50", "plan_ms_p95",
                                                        "hops_ms")}})
            for name in ("loop_ms", "loop_total_ms", "plan_ms"):
                pooled.setdefault(name, []).extend(f["samples"].get(name, []))
            print(f"{grid.name}: {res.end_reason}, coverage {100 * res.coverage:.2f} %, loop p99 {f.get('loop_ms_p99')}"
                  f" ms", flush=True)
            if res.end_reason == "interrupted":
                print("interrupted: stopping the benchmark", flush=True)
                break
        missions_s = time.monotonic() - t_missions
    wall = time.monotonic() - t_start
    figures = {k: stats_ms([x / 1e3 for x in v]) for k, v in pooled.items()}
    doc = {"label": label, "sessions": args.sessions, "priority_levers": not args.no_priority, "missions": rows,
           "figures": figures, "samples_ms": {k: [round(x, 3) for x in v] for k, v in pooled.items()},
           "load": load.summary(),
           "machine_before": before,
           "machine_after": machine(), "wall_s": round(wall, 1), "missions_s": round(missions_s, 1),
           "command": " ".join(["python -m services.bench.load_bench", *sys.argv[1:]])}
    ls = load.summary()
    lines = [f"# Decision loop under load: {load.what}", "", f"`{doc['command']}`", "",
             (f"{len(rows)} missions on {args.maps}, 4 drones, explorer, time scale {args.speed:g}; {missions_s:.0f} s"
              f" of missions, {wall:.0f} s wall time in all on {before['cpus']} CPUs (autogroup "
              f"{'on' if before['autogroup'] else 'off'}); load average before {before['loadavg']}, after "
              f"{doc['machine_after']['loadavg']}"), "",
             (f"* decision loop (arrival state -> approved goal, minus planning): {_fmt(figures.get('loop_ms', {}))} "
              "(target p99 <= 20 ms)"),
             f"* the same with planning: {_fmt(figures.get('loop_total_ms', {}))}",
             f"* planner decision (compute): {_fmt(figures.get('plan_ms', {}))}",
             "* missions: " + ", ".join(f"{r['map']} {r['end']} {100 * r['coverage']:.1f} %" for r in rows),
             (f"* load: {ls['what']}, {ls['cpu_s']:.0f} CPU s over {ls['held_s']:.0f} s ({ls['cpu_share']:.2f} cores);"
              f" scheduling: {sorted({(s.get('policy'), s.get('nice')) for s in ls['sched'] if not s.get('gone')})}")]
    _write(Path(args.out), label, doc, lines)
    return 0


def run_pool(args: argparse.Namespace) -> int:
    """Pool the decision-loop samples of several `loop` result files (interleaved runs of two configurations, so
    that the other load on a shared machine falls on both alike); writes `<label>.json` / `.md`."""
    docs = [json.loads(Path(f).read_text()) for f in args.files]
    pooled: dict[str, list[float]] = {}
    for d in docs:
        for k, v in d["samples_ms"].items():
            pooled.setdefault(k, []).extend(v)
    figures = {k: stats_ms([x / 1e3 for x in v]) for k, v in pooled.items()}
    loads = [d["machine_before"]["loadavg"][0] for d in docs] + [d["machine_after"]["loadavg"][0] for d in docs]
    doc = {"label": args.label, "files": [str(f) for f in args.files], "figures": figures,
           "runs": [{"label": d["label"], "command": d["command"], "loop_ms": d["figures"]["loop_ms"],
                     "load": d["load"]["what"], "load_cores": d["load"]["cpu_share"],
                     "loadavg": [d["machine_before"]["loadavg"], d["machine_after"]["loadavg"]]} for d in docs],
           "wall_s": round(sum(d["wall_s"] for d in docs), 1)}
    lines = [f"# Decision loop, pooled over {len(docs)} runs: {docs[0]['load']['what']}", "",
             f"`python -m services.bench.load_bench pool --label {args.label} {' '.join(map(str, args.files))}`", "",
             (f"{doc['wall_s']:.0f} s wall time in all on {docs[0]['machine_before']['cpus']} CPUs; load average "
              f"{min(loads):.1f} to {max(loads):.1f} at the runs' starts and ends"), "",
             (f"* decision loop (arrival state -> approved goal, minus planning): {_fmt(figures.get('loop_ms', {}))} "
              "(target p99 <= 20 ms)"),
             f"* per run p99 [ms]: {', '.join(str(r['loop_ms'].get('p99_ms')) for r in doc['runs'])}",
             f"* load cores per run: {', '.join(str(r['load_cores']) for r in doc['runs'])}"]
    _write(Path(args.out), args.label, doc, lines)
    return 0


def main(argv: list[str] | None = None) -> int:
    """Parse the command line and run one benchmark."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="what", required=True)
    e = sub.add_parser("estop", help="e-stop latency with busy loops on the cores")
    e.add_argument("--bridge", choices=("crazyflie", "sim"), default="crazyflie")
    e.add_argument("--trials", type=int, default=10, help="missions (4 drone-stops each)")
    e.add_argument("--hogs", type=int, default=2, help="busy loops at nice 0")
    e.add_argument("--estop-at", type=float, default=0.2, help="coverage at which the e-stop is sent")
    e.add_argument("--map", default="generated:0")
    e.add_argument("--speed", type=float, default=10.0, help="time scale of the simulated bridge")
    e.add_argument("--agents", type=int, default=4, help="team size (--bridge sim)")
    e.add_argument("--takeoff-field", type=float, default=None, metavar="M",
                   help="marvel up --takeoff-field (a take-off field for a large team; --bridge sim)")
    lp = sub.add_parser("loop", help="decision-loop latency with a training run on the cores")
    lp.add_argument("--train", choices=("idle", "nice", "none"), default="idle")
    lp.add_argument("--train-nice", type=int, default=15, help="run.nice of `--train nice`")
    lp.add_argument("--warmup", type=float, default=20.0, help="seconds the training runs before the missions")
    lp.add_argument("--train-cores", type=int, default=2, choices=(1, 2),
                    help="rollout workers and torch threads of the training run (2: the shipped configs')")
    lp.add_argument("--maps", default="generated:3")
    lp.add_argument("--speed", type=float, default=10.0, help="simulated seconds per wall second")
    pp = sub.add_parser("pool", help="pool the decision-loop samples of several `loop` result files")
    pp.add_argument("files", nargs="+", type=Path)
    pp.add_argument("--label", required=True)
    pp.add_argument("--out", default="deploy/results/load")
    for sp in (e, lp):
        sp.add_argument("--sessions", choices=("flat", "separate"), default="flat",
                        help="flat: mission and load in this session; separate: each in a session of its own")
        sp.add_argument("--no-priority", action="store_true",
                        help="the missions' bridges keep normal priority (MARVEL_PRIORITY=0: no SCHED_RR), to "
                        "measure that lever")
        sp.add_argument("--label", default=None, help="result file name (default from the load)")
        sp.add_argument("--out", default="deploy/results/load")
        sp.add_argument("--work", default="runs/load_bench", help="folder for the missions' logs")
    args = p.parse_args(argv)
    if args.what == "pool":
        return run_pool(args)
    if args.no_priority:
        os.environ["MARVEL_PRIORITY"] = "0"  # inherited by `marvel up` and its children
    threading.current_thread().name = "load-bench"
    return run_estop(args) if args.what == "estop" else run_loop(args)


if __name__ == "__main__":
    raise SystemExit(main())
