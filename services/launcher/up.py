"""`marvel up`: the whole swarm on one machine. Opens a router-mode Zenoh session in this process, starts every
service as a child process connected to it, shows the monitor, stops at coverage > 99 % (or Ctrl-C, or the time
limit) and writes a mission report.

Every setting is checked before any process starts (a bad one is a `SwarmError`). Each run writes to its own
folder `out/<time>-<mission>/` (`out/latest` points at it) and has a unique run id; its map server resumes only its
own snapshot (after a restart by the launcher), or, with `resume`, an earlier run's of the same mission and map.

Start-up order: map server (its token means it listens) -> sensor, arbiter, bridge -> one planner per drone.
Take-off poses are the lockstep benchmark's start state for the same map and seed, so service-mode and lockstep
runs start alike. Shutdown: land-all, SIGINT to every child, SIGKILL after `grace_s`; nothing is left behind.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from services.bridge_cf.fleet import Fleet, load_fleet
from services.bridge_cf.placement import arena_placement, centred_origin, fleet_start_poses, fleet_yaml, map_fence
from services.bridge_cf.transform import ArenaTransform
from services.launcher.report import write_report
from services.launcher.run_folder import make_run_folder, resolve_run
from services.monitor.record import Recorder
from services.monitor.service import attach
from services.monitor.view import MissionView
from shared.bus.keys import check_id
from shared.bus.streams import Streams
from shared.bus.zenoh_bus import Bus, BusSettings, free_tcp_endpoint
from shared.errors import ConfigError, SwarmError
from shared.msgs.codec import decode
from shared.msgs.identity import Resume, new_run_id, resume_choice
from shared.msgs.models import LandAll, MapInfo, MapSnapshot, MissionIdentity
from shared.planning.registry import parse_planner_spec
from shared.world.config import WorldConfig
from shared.world.mapspec import load_one
from shared.world.replica import MapFrame
from shared.world.world import ExplorationWorld

SNAPSHOT_FILE = "map.snapshot"
"""The map server's snapshot in a run folder."""


@dataclass(frozen=True)
class UpSettings:
    """Settings of a one-machine mission.

    Attributes:
        agents: Number of drones.
        map: Map spec (file, folder's first map, `generated:SEED`).
        planner: Planner spec for every drone.
        fov_deg, range_m: Virtual sensor.
        seed: Start-state seed (the lockstep episode seed of the same start).
        time_scale: Simulated seconds per wall second (drones fly 1 m/s in simulated time).
        mission: Mission id (key scope).
        endpoint: Router endpoint (None: a free loopback port).
        out: Parent of the run folders: each run writes logs, snapshot, recording and report to its own
            `out/<time>-<mission>/`, and `out/latest` points at the newest.
        resume: Continue the belief of an earlier run of the same mission and map: its run folder (a path, a
            folder name under `out`, or `latest`) or its `map.snapshot` file. None: start from an empty belief.
        max_time_s: Wall-time limit [s].
        monitor: Redraw the live view on stdout.
        record: Record every message to `out/mission.rec`.
        done_coverage: Stop once coverage is above this.
        grace_s: Time children get to exit after SIGINT before SIGKILL [s].
        max_restarts: A service that exits is restarted after `restart_delay_s`, at most this many times (the
            map server resumes from its snapshot file, planners re-sync); then the mission ends.
        restart_delay_s: Wait before a restart [s].
        planner_nice: Planners run this many nice steps below the other services: they are the CPU-heavy ones,
            the map, sensor, arbiter and bridge carry the latency-critical message loop.
        stall_s: Stop when the coverage has not grown for this long [s] (nothing left the team can reach, or
            the drones block each other).
        bridge: `sim` (simulated drones) or `crazyflie` (the fleet of `crazyflies` over cflib; real time, the
            drones' count, names and take-off poses come from the fleet file).
        crazyflies: Fleet file for `bridge = crazyflie`.
    """

    agents: int = 4
    map: str = "generated:0"
    planner: str = "explorer"
    fov_deg: float = 120.0
    range_m: float = 10.0
    seed: int = 0
    time_scale: float = 1.0
    mission: str = "up"
    endpoint: str | None = None
    out: str = "runs/up"
    max_time_s: float = 1800.0
    monitor: bool = True
    record: bool = True
    done_coverage: float = 0.99
    grace_s: float = 4.0
    stall_s: float = 60.0
    planner_nice: int = 5
    max_restarts: int = 3
    restart_delay_s: float = 1.0
    bridge: Literal["sim", "crazyflie"] = "sim"
    crazyflies: str | None = None
    resume: str | None = None

    def __post_init__(self) -> None:
        """Check every value that needs no file: team size, sensor, planner spec, mission id, times.

        Raises:
            SwarmError: the first bad value, named.
        """
        if self.bridge not in ("sim", "crazyflie"):
            raise SwarmError(f"unknown bridge {self.bridge!r} (sim or crazyflie)")
        if self.bridge == "crazyflie" and not self.crazyflies:
            raise SwarmError("--bridge crazyflie needs --crazyflies FILE")
        if self.agents < 1:
            raise ConfigError(f"a mission needs at least one drone, got --agents {self.agents}")
        self.world_config()  # FoV and range
        parse_planner_spec(self.planner)
        check_id(self.mission, "mission id")
        for name in ("time_scale", "max_time_s", "grace_s", "stall_s"):
            value = getattr(self, name)
            if not 0.0 < value < float("inf"):
                raise ConfigError(f"{name} must be a positive number, got {value:g}")
        if not 0.0 < self.done_coverage <= 1.0:
            raise ConfigError(f"done_coverage must be within (0, 1], got {self.done_coverage:g}")
        if self.max_restarts < 0:
            raise ConfigError(f"max_restarts must be >= 0, got {self.max_restarts}")

    def world_config(self) -> WorldConfig:
        """The world settings of this mission's sensor."""
        return WorldConfig(fov_deg=self.fov_deg, range_m=self.range_m)

    def fleet(self) -> Fleet | None:
        """The radio bridge's fleet file, read and checked (None with the simulated bridge)."""
        return load_fleet(self.crazyflies) if self.bridge == "crazyflie" and self.crazyflies else None


def start_poses(settings: UpSettings) -> list[tuple[str, float, float, float]]:
    """Drone ids and take-off poses (x_m, y_m, yaw_deg) in the map frame: the lockstep start for the seed, or,
    with the radio bridge, where the fleet file's drones stand (checked to be free map cells)."""
    grid = load_one(settings.map)
    fleet = settings.fleet()
    if fleet is not None:
        return fleet_start_poses(fleet, grid, WorldConfig().cell_size_m)
    cfg = settings.world_config()
    world = ExplorationWorld(grid, settings.agents, cfg, settings.seed)
    frame = MapFrame(grid.start_cell, cfg.cell_size_m)
    out = []
    for i in range(settings.agents):
        x, y = frame.to_m(world.graph.xy[int(world.nodes[i])])
        out.append((f"cf{i + 1}", x, y, float(world.headings[i])))
    return out


def virtual_fleet_text(map_spec: str, agents: int, base_port: int = 19850, seed: int = 0,
                       flight: dict[str, float] | None = None, link: dict[str, object] | None = None,
                       scale: float = 0.04, uris: list[str] | None = None) -> str:
    """A fleet file for `agents` virtual Crazyflies on `udp://127.0.0.1:base_port+i` (or `uris`): the map centred
    in a 4 m arena, each drone at the benchmark's start pose for `seed`, so `--bridge crazyflie` starts like
    `--bridge sim`."""
    grid = load_one(map_spec)
    cell = WorldConfig().cell_size_m
    tr = ArenaTransform(scale, centred_origin(grid, ArenaTransform(scale), cell))
    poses = start_poses(UpSettings(agents=agents, map=map_spec, seed=seed))
    uris = uris or [f"udp://127.0.0.1:{base_port + i}" for i in range(agents)]
    return fleet_yaml(arena_placement(tr, poses), uris, tr, flight, link)


def service_commands(settings: UpSettings, endpoint: str, run_id: str, snapshot: str | None = None,
                     resume: bool = False) -> list[tuple[str, list[str]]]:
    """Every service of a mission as `marvel service ...` arguments, in start-up order (name, args).

    The sensor settings and the team go to the map server only; it publishes them in `MapInfo`, and the sensor and
    the planners take them from there.

    Loads the map and places the team on it, so a map that cannot be read or a team that does not fit fails
    here, before any process starts.
    """
    grid = load_one(settings.map)
    drones = start_poses(settings)
    cell = WorldConfig().cell_size_m
    (h, w), (sc, sr) = grid.shape, grid.start_cell
    fence = f"{-sc * cell:g},{-sr * cell:g},{(w - 1 - sc) * cell:g},{(h - 1 - sr) * cell:g}"
    common = ["--connect", endpoint, "--mission", settings.mission]
    team = ",".join(d[0] for d in drones)
    fleet = settings.fleet()
    if fleet is not None and settings.crazyflies:
        fence = ",".join(f"{v:g}" for v in map_fence(fleet, grid, cell))  # the map cut to the arena
        bridge = ("bridge-crazyflie", ["bridge-crazyflie", *common, "--crazyflies", settings.crazyflies,
                                       "--cache-dir", str(Path(settings.out) / "cf-toc-cache")])
    else:
        bridge = ("bridge-sim", ["bridge-sim", *common, "--time-scale", f"{settings.time_scale:g}",
                                 "--drones=" + ";".join(f"{a}:{x:g},{y:g},{yaw:g}" for a, x, y, yaw in drones)])
    cmds: list[tuple[str, list[str]]] = [
        ("map-server", ["map-server", *common, "--map", settings.map, "--run-id", run_id, "--team", team,
                        "--fov", f"{settings.fov_deg:g}", "--range", f"{settings.range_m:g}",
                        *(["--snapshot", snapshot] if snapshot else []), *(["--resume"] if resume else [])]),
        ("sensor-sim", ["sensor-sim", *common, "--map", settings.map]),  # its sensor: the map server's
        ("arbiter", ["arbiter", *common, f"--fence={fence}"]),
        bridge,
    ]
    for i, (a, *_pose) in enumerate(drones):
        cmds.append((f"planner-{a}", ["planner", *common, "--agent", a, "--team", team, "--planner",
                                      settings.planner, "--seed", str(settings.seed + i)]))
    return cmds


class Children:
    """The launched service processes."""

    def __init__(self, log_dir: Path) -> None:
        self.log_dir = log_dir
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.specs: dict[str, tuple[list[str], int]] = {}
        self.restarts: dict[str, int] = {}
        self._died_at: dict[str, float] = {}

    def supervise(self, now: float, max_restarts: int, delay_s: float) -> list[str]:
        """Restart children that exited, `delay_s` after they did, at most `max_restarts` times each; returns the
        names of those that exited for good."""
        gone = []
        for name, p in list(self.procs.items()):
            if p.poll() is None:
                continue
            if self.restarts.get(name, 0) >= max_restarts:
                gone.append(name)
                continue
            died = self._died_at.setdefault(name, now)
            if now - died >= delay_s:
                args, nice = self.specs[name]
                self.restarts[name] = self.restarts.get(name, 0) + 1
                del self._died_at[name]
                self.start(name, args, nice)
        return gone

    def start(self, name: str, args: list[str], nice: int = 0) -> None:
        """Start `marvel service ...` as a child process logging to `log_dir/name.log`, `nice` steps below this
        process's priority."""
        self.log_dir.mkdir(parents=True, exist_ok=True)
        log = (self.log_dir / f"{name}.log").open("ab")
        self.specs[name] = (args, nice)
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        extra = ["--nice", str(nice)] if nice > 0 else []
        self.procs[name] = subprocess.Popen([sys.executable, "-m", "services.cli", "service", *args[:1], *extra,
                                             *args[1:]], stdout=log, stderr=subprocess.STDOUT,
                                            stdin=subprocess.DEVNULL, env=env)
        log.close()

    def dead(self) -> list[str]:
        """Children that exited."""
        return [n for n, p in self.procs.items() if p.poll() is not None]

    def stop(self, grace_s: float) -> dict[str, int | None]:
        """SIGINT every child, SIGKILL those still running after `grace_s`; exit codes by name."""
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        deadline = time.monotonic() + grace_s
        for p in self.procs.values():
            try:
                p.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(2.0)
        return {n: p.returncode for n, p in self.procs.items()}


def _wait_alive(bus: Bus, role: str, instance: str, timeout_s: float, children: Children) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if bus.live_instances(role, instance, timeout_s=0.5):
            return
        if children.dead():
            break
        time.sleep(0.1)
    raise SwarmError(f"{role} {instance} did not come up (logs: {children.log_dir}); exited: {children.dead()}")


def up(settings: UpSettings, stop: threading.Event | None = None) -> dict[str, object]:
    """Run one mission on this machine; returns the report's figures."""
    stop = stop or threading.Event()
    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *_: stop.set())
    try:
        return _run(settings, stop)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def resume_source(settings: UpSettings) -> Path | None:
    """The snapshot file `settings.resume` names (a run folder, `latest`, or a file), checked to belong to the same
    mission, map and sensor settings; None without `resume`.

    Raises:
        SwarmError: no such run or snapshot, or it belongs to another mission or map (both named).
    """
    if settings.resume is None:
        return None
    spec = Path(settings.resume)
    if spec.is_file():
        path = spec
    else:
        try:
            path = resolve_run(Path(settings.out), settings.resume) / SNAPSHOT_FILE
        except FileNotFoundError:
            raise SwarmError(f"--resume {settings.resume}: no such run folder or snapshot file") from None
        if not path.is_file():
            raise SwarmError(f"--resume {settings.resume}: {path} does not exist (the run wrote no snapshot)")
    snap = decode(path.read_bytes(), MapSnapshot)
    if snap is None:
        raise SwarmError(f"--resume: {path} is not a readable map snapshot")
    grid = load_one(settings.map)
    cfg = settings.world_config()
    team = tuple(d[0] for d in start_poses(settings))
    current = MissionIdentity(mission=settings.mission, run_id="new", map_name=grid.name, map_sha256=grid.sha256(),
                              cell_m=cfg.cell_size_m, fov_deg=cfg.fov_deg, range_m=cfg.range_m, team=list(team))
    decision = resume_choice(snap.identity, current, resume_asked=True, path=str(path))
    if decision.choice is not Resume.RESUME:
        raise SwarmError(f"--resume: {decision.reason}")
    return path


def _run(settings: UpSettings, stop: threading.Event) -> dict[str, object]:
    # everything that can be wrong is found before a folder is made or a process starts
    start_poses(settings)  # the map loads, the fleet file reads, the team fits on the map
    source = resume_source(settings)
    endpoint = settings.endpoint or free_tcp_endpoint()
    run_id = new_run_id()
    out = make_run_folder(Path(settings.out), settings.mission)
    snapshot = out / SNAPSHOT_FILE
    if source is not None:
        shutil.copyfile(source, snapshot)
    cmds = dict(service_commands(settings, endpoint, run_id, str(snapshot), resume=source is not None))
    fleet = settings.fleet()
    bus = Bus(BusSettings(mission=settings.mission, listen=(endpoint,), mode="router"), "launcher", "main")
    view, lock = MissionView(), threading.Lock()
    rec = Recorder(out / "mission.rec") if settings.record else None
    children = Children(out / "logs")
    end_reason = "error"
    info: MapInfo | None = None
    snap: MapSnapshot | None = None
    t_start = time.monotonic()
    try:
        bus.claim()
        attach(bus, view, lock, rec)
        children.start("map-server", cmds.pop("map-server"))
        _wait_alive(bus, "map-server", "main", 60.0, children)
        info = bus.query(Streams.MAP_INFO, timeout_s=5.0)
        if info is None:
            raise SwarmError("the map server does not answer map-info queries")
        planners = {n: c for n, c in cmds.items() if n.startswith("planner-")}
        for name, args in cmds.items():
            if name not in planners:
                children.start(name, args)
        radio = fleet is not None
        for name, inst in (("sensor-sim", "main"), ("arbiter", "main"), ("bridge", "crazyflie" if radio else "sim")):
            _wait_alive(bus, name, inst, 90.0 if radio else 60.0, children)
        for name, args in planners.items():
            children.start(name, args, nice=settings.planner_nice)
        t_start = time.monotonic()
        best_cov, last_change = -1.0, time.monotonic()
        next_draw = 0.0
        while True:
            if stop.wait(0.2):
                end_reason = "interrupted"
                break
            now = time.monotonic()
            with lock:
                m = view.mission
                text = view.render() if settings.monitor and now >= next_draw else None
            if text is not None:
                sys.stdout.write(("\x1b[H\x1b[2J" if sys.stdout.isatty() else "") + text + "\n\n")
                sys.stdout.flush()
                next_draw = now + 1.0
            if m is not None and m.coverage > settings.done_coverage:
                end_reason = "coverage"
                break
            if m is not None and m.coverage > best_cov:
                best_cov, last_change = m.coverage, now
            elif now - last_change > settings.stall_s:
                end_reason = "stalled"
                break
            if now - t_start > settings.max_time_s:
                end_reason = "time_limit"
                break
            gone = children.supervise(now, settings.max_restarts, settings.restart_delay_s)
            if gone:
                end_reason = f"service exited: {','.join(gone)}"
                break
        bus.publish(Streams.LAND_ALL, LandAll(hdr=bus.stamp(), reason=f"mission end: {end_reason}"))
        snap = bus.query(Streams.MAP_SNAPSHOT, timeout_s=2.0)
    finally:
        # the radio bridge lands its drones before it exits: give it the landing time
        grace = settings.grace_s + (fleet.flight.land_s + 3.0 if fleet is not None else 0.0)
        codes = children.stop(grace)
        bus.close()
        if rec is not None:
            rec.close()
    with lock:
        figures = write_report(out, view, info, snap, {
            "mission": settings.mission, "map": settings.map, "agents": settings.agents,
            "planner": settings.planner, "seed": settings.seed, "time_scale": settings.time_scale,
            "end_reason": end_reason, "wall_time_s": time.monotonic() - t_start, "exit_codes": codes,
            "restarts": children.restarts,
            "fov_deg": settings.fov_deg, "range_m": settings.range_m, "bridge": settings.bridge,
            "run_id": run_id, "run_dir": str(out), "resumed_from": str(source) if source is not None else None,
        })
    return figures
