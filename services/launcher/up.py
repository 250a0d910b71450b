"""`marvel up`: the whole swarm on one machine, or this host's part of a mission spread over several. Opens a
router-mode Zenoh session in this process (or, with `connect`, joins the base station's router), starts the
services as child processes connected to it, shows the monitor, stops at coverage > 99 % (or Ctrl-C, or the time
limit) and writes a mission report.

Several hosts: each runs `marvel up --services ...` with the same run id (`--print-commands` prints the lines).
The host that runs the map server leads: it decides the end, lands the drones and sends `MissionEnd`, on which the
other hosts' launchers and every service stop. A host waits for the services it needs from other hosts (map server,
then sensor, arbiter and bridge) before it starts its own of the next stage. Every host supervises (restarts) its
own children, and writes its own run folder `out/<time>-<mission>-<host>/`.

Every setting is checked before any process starts (a bad one is a `SwarmError`). Each run writes to its own
folder `out/<time>-<mission>/` (`out/latest` points at it) and has a unique run id; its map server resumes only its
own snapshot (after a restart by the launcher), or, with `resume`, an earlier run's of the same mission and map.

Start-up order: map server (its token means it listens) -> sensor, arbiter, bridge -> the planners.
Take-off poses are the lockstep benchmark's start state for the same map and seed, so service-mode and lockstep
runs start alike. Shutdown: land-all, SIGINT to every child, SIGKILL after `grace_s`; nothing is left behind.
"""

from __future__ import annotations

import re
import shutil
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from services.fleet.settings import Fleet
from services.launcher.children import Children, wait_alive
from services.launcher.commands import service_commands
from services.launcher.ending import CommandEnd, End, LeadWatch, MissionEnds
from services.launcher.faults import RunFaults, drop_partial_json
from services.launcher.report import write_report
from services.launcher.run_folder import (
    REPORT_RESERVE_BYTES,
    check_out_folder,
    discard_run_folder,
    make_run_folder,
    point_latest,
    release_reserve,
    resolve_run,
)
from services.launcher.settings import SNAPSHOT_FILE, UpSettings
from services.launcher.team import start_poses
from services.lifetime import ORPHAN_GRACE_ENV
from services.monitor.recording import Recorder
from services.monitor.service import attach, open_recording, record_map_info
from services.monitor.view import MissionView
from services.priority import raise_loop_priority
from services.runtime import freeze_startup_objects
from shared.bus.exposure import check_exposure, open_to_local_users
from shared.bus.local import is_local_socket, local_endpoint
from shared.bus.streams import Streams
from shared.bus.zenoh_bus import Bus, BusSettings, free_tcp_endpoint
from shared.errors import SwarmError
from shared.msgs.codec import decode
from shared.msgs.identity import Resume, new_run_id, resume_choice
from shared.msgs.models import LandAll, MapInfo, MapSnapshot, MissionEnd, MissionIdentity
from shared.options import to_argv
from shared.world.mapspec import load_one

MISSION_END_REPEATS = 3
"""The lead sends `MissionEnd` this many times, 0.2 s apart."""
LAND_MARGIN_S = 6.0
"""A radio bridge whose launcher died gets its drones' landing time plus this long to land them and close its
links (`services.lifetime`) [s]: its own wait for the landed reports is the landing time plus 4 s."""
END_SETTLE_S = 5.0
"""After the mission end, services get this long to stop by themselves before the launcher signals them [s]."""


@dataclass(frozen=True)
class MissionResult:
    """How a mission ended, and its report's figures.

    Attributes:
        end_reason: `coverage`, `interrupted`, `estop` or `land-all` (an operator's, `services.launcher.ending`),
            `stalled`, `time_limit`, `service exited: ...` or `error`.
        run_id: The run's unique id.
        run_dir: The run folder (report, logs, recording, snapshot).
        figures: Everything written to `report.json` (coverage, path lengths, latencies, samples, ...).
    """

    end_reason: str
    run_id: str
    run_dir: Path
    figures: dict[str, Any]
    failing: tuple[str, ...] = ()
    """Planners whose decisions failed more often than `UpSettings.max_error_share` (`cf1: 12/40`)."""

    @property
    def coverage(self) -> float:
        """Final coverage (known free cells over the ground truth's)."""
        return float(self.figures["coverage"])

    @property
    def max_path_m(self) -> float:
        """Longest path flown by one drone [m]."""
        return float(self.figures["max_path_m"])

    @property
    def ok(self) -> bool:
        """Whether the mission ended as asked (coverage reached, or interrupted by the user) with no failing
        planner, and its report was written (`marvel up` exits non-zero when it could not be)."""
        return self.end_reason in ("coverage", "interrupted") and not self.failing and not self.figures.get(
            "report_error")

    @property
    def exit_code(self) -> int:
        """`marvel up`'s exit code: 0 the mission ended as asked (`ok`); 3 an operator's e-stop or land-all ended
        it and every drone confirmed; 1 anything else (stalled, time limit, a service exited, failing planners,
        a drone that did not confirm an operator's command). Settings refused before the start exit 2."""
        if self.ok:
            return 0
        command = self.figures.get("operator_command") or {}
        if self.end_reason in ("estop", "land-all") and not command.get("unconfirmed") and not self.failing:
            return 3
        return 1


def failing_planners(errors: dict[str, dict[str, int]], max_share: float) -> tuple[str, ...]:
    """The planners (`sender: errors/decisions`) whose decisions failed more often than `max_share`, from the
    counts of their last heartbeats (`MissionView.summary()["planner_errors"]`)."""
    return tuple(f"{who}: {e['errors']}/{e['decisions']}" for who, e in sorted(errors.items())
                 if e["errors"] > max_share * max(e["decisions"], 1))


def up(settings: UpSettings, stop: threading.Event | None = None) -> MissionResult:
    """Run one mission on this machine."""
    stop = stop or threading.Event()
    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):  # SIGHUP: the terminal was closed
            previous[sig] = signal.signal(sig, lambda *_: stop.set())
    try:
        return _run(settings, stop)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def resume_source(settings: UpSettings, team: tuple[str, ...]) -> Path | None:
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
    current = MissionIdentity(mission=settings.mission, run_id="new", map_name=grid.name, map_sha256=grid.sha256(),
                              cell_m=cfg.cell_size_m, fov_deg=cfg.fov_deg, range_m=cfg.range_m, team=list(team))
    decision = resume_choice(snap.identity, current, resume_asked=True, path=str(path))
    if decision.choice is not Resume.RESUME:
        raise SwarmError(f"--resume: {decision.reason}")
    return path


STAGES: tuple[tuple[tuple[str, str], ...], ...] = (
    (("map-server", "main"),),
    (("sensor-sim", "main"), ("arbiter", "main"), ("bridge", "*")),
)
"""Start-up order: every service of a stage is up (on this host or another) before the next stage starts; the
planners come last."""


def _nice_of(name: str, settings: UpSettings) -> int:
    """Nice steps below the launcher of a service command name: the planners' and the dashboard's."""
    if name.startswith("planner-"):
        return settings.planner_nice
    return settings.dashboard_nice if name == "dashboard" else 0


def _stage_of(name: str) -> int:
    """The start-up stage of a service command name (`bridge-sim`, `planner-cf1`, ...)."""
    if name == "dashboard":
        return 0  # with the map server: the page shows the mission from its start
    role = "bridge" if name.startswith("bridge-") else name
    for i, stage in enumerate(STAGES):
        if any(r == role for r, _ in stage):
            return i
    return len(STAGES)


def _child_endpoint(endpoint: str) -> str:
    """Where this host's children connect to a router that listens on `endpoint` (a wildcard address: loopback)."""
    return endpoint.replace("/0.0.0.0:", "/127.0.0.1:").replace("/[::]:", "/[::1]:")


def _identities(settings: UpSettings, team: list[str]) -> list[tuple[str, str]]:
    """The (role, instance) of every session this host opens: its launcher, the router it hosts, its services."""
    out = [("launcher", settings.host_id)]
    if not settings.connect:
        out.append(("router", "base"))
    fixed = {"map-server": ("map-server", "main"), "sensor-sim": ("sensor-sim", "main"),
             "arbiter": ("arbiter", "main"),
             "bridge-sim" if settings.bridge == "sim" else "bridge-crazyflie":
                 ("bridge", "sim" if settings.bridge == "sim" else settings.bridge_instance)}
    out += [ident for name, ident in fixed.items() if settings.runs(name)]
    return out + [("planner", a) for g in settings.planner_groups(team) if settings.runs(f"planner-{g[0]}")
                  for a in g]


def _check_credentials(settings: UpSettings, team: list[str]) -> None:
    """Every certificate, key and credential this host needs is in the security folder (before anything starts).

    Raises:
        ConfigError: the first one missing, named with the command that issues it.
    """
    from shared.bus.security import secure_config_entries

    assert settings.security is not None
    for role, inst in _identities(settings, team):
        secure_config_entries(settings.security, role, inst, router=role == "router")


def refuse_foreign_services(bus: Bus, settings: UpSettings, team: list[str]) -> None:
    """Refuse to start when services this host would start (on the lead: any fixed service, bridge, drone or
    team planner of the mission) are already on the bus before any of this run's: they belong to another run
    (a launcher that is still running, or one whose services did not end with it), and this run must not adopt
    them, nor fly beside them.

    Raises:
        SwarmError: naming the foreign services.
    """
    mine = set(_identities(settings, team)) - {("launcher", settings.host_id), ("router", "base")}
    if settings.leads:
        mine |= {(r, "*") for r in ("map-server", "sensor-sim", "arbiter", "bridge")} | {("drone", a) for a in team}
    live: set[tuple[str, str, str]] = set()
    for attempt in range(3):  # a fresh session's first query can miss tokens the router holds: ask again
        if attempt:
            time.sleep(0.3)
        live |= set(bus.live_tokens(timeout_s=2.0))
    foreign = sorted({f"{r}/{i}" for r, i, _z in live if (r, i) in mine or (r, "*") in mine})
    if foreign:
        raise _foreign(settings, foreign)


def _foreign(settings: UpSettings, foreign: list[str]) -> SwarmError:
    """The one error for a mission whose services another run already holds."""
    return SwarmError(f"mission {settings.mission!r} already has services on this bus ({', '.join(foreign)}): "
                      "another run is going on; end it (marvel estop --land, or stop its launcher) or use "
                      "another --mission")


_DUPLICATE = re.compile(r"marvel: error: (\S+) '([^']+)' is already running \(session")


def _duplicates_in(error: SwarmError) -> list[str]:
    """The services a child refused to duplicate, from the launcher's start-up error (empty if none)."""
    return sorted({f"{m.group(1)}/{m.group(2)}" for m in _DUPLICATE.finditer(str(error))})


@dataclass(frozen=True)
class BusPlan:
    """How this launcher joins its mission's bus.

    Attributes:
        endpoint: The router's endpoint (`_child_endpoint` of it is what children connect to).
        bus: The launcher's own bus settings (a router itself, or a client of the router process or another host).
        router_argv: `marvel router` arguments when the router runs as a child process (the secure profile).
        notice: The line that tells the operator where the bus is and who can join it.
    """

    endpoint: str
    bus: BusSettings
    router_argv: list[str] | None
    notice: str | None


def plan_bus(settings: UpSettings) -> BusPlan:
    """The bus of a mission: another host's router (`connect`), else this user's private socket, else (the secure
    profile) TLS on a loopback port with the router as a child process."""
    sec = settings.security
    if settings.connect:
        return BusPlan(settings.connect, BusSettings(mission=settings.mission, connect=(settings.connect,),
                                                     run_id=settings.run_id, security=sec), None, None)
    # one host by default: this user's private socket, or with the secure profile TLS on a loopback port
    endpoint = settings.endpoint or (local_endpoint(settings.mission) if sec is None else free_tcp_endpoint())
    if sec is not None and endpoint.startswith("tcp/"):
        endpoint = "tls/" + endpoint[4:]
    if check_exposure([endpoint], settings.insecure, secured=sec is not None):
        notice = (f"INSECURE: the mission's router listens on {endpoint}, reachable from other hosts with no TLS, "
                  "authentication or access control")
    elif open_to_local_users(endpoint):
        notice = (f"INSECURE: the mission's router listens on {endpoint}: any user of this host can command the "
                  "drones (without --listen the bus is a socket of this user's only)")
    elif sec is None:
        notice = f"bus: {endpoint} (this user only; from another terminal: marvel estop --mission {settings.mission})"
    else:
        notice = (f"bus: {endpoint} (secure profile; from another terminal: marvel estop --security {sec} "
                  f"--connect {_child_endpoint(endpoint)} --mission {settings.mission})")
    if sec is None:
        return BusPlan(endpoint, BusSettings(mission=settings.mission, listen=(endpoint,), mode="router",
                                             run_id=settings.run_id), None, notice)
    # its own process, as router/base, logging its access-control decisions to logs/router.log
    router = [*to_argv(BusSettings(mission=settings.mission, listen=(endpoint,), security=sec)),
              "--name", "base", *(["--realtime"] if settings.realtime else [])]
    return BusPlan(endpoint, BusSettings(mission=settings.mission, connect=(_child_endpoint(endpoint),),
                                         run_id=settings.run_id, security=sec, connect_timeout_ms=15000),
                   router, notice)


def _open_bus(plan: BusPlan, settings: UpSettings, children: Children, out: Path) -> Bus:
    """The launcher's session; a refused one (a busy port, the mission already running here) leaves no run
    folder and no child behind."""
    if plan.router_argv is not None:
        children.start("router", plan.router_argv, command="router")
    if plan.bus.mode == "router":  # this process routes every message; before the bus, for Zenoh's threads
        print(f"router: {raise_loop_priority(settings.realtime)}", file=sys.stderr, flush=True)
    try:
        return Bus(plan.bus, "launcher", settings.host_id)
    except SwarmError as e:
        children.stop(2.0)
        discard_run_folder(out)  # a refused start (a busy port) leaves no empty run folder
        if is_local_socket(plan.endpoint) and "Unable to acquire lock" in str(e):
            raise SwarmError(f"mission {settings.mission!r} is already running on this host (its bus "
                             f"{plan.endpoint} is held): end it (marvel estop --land --mission {settings.mission}) "
                             "or use another --mission") from None
        raise


def _start_services(bus: Bus, settings: UpSettings, cmds: dict[str, list[str]], children: Children,
                    fleet: Fleet | None, stop: threading.Event, rec: Recorder | None) -> MapInfo | None:
    """Start this host's services stage by stage, each stage once the previous one's services are alive (here or
    on other hosts); returns the map server's `MapInfo` (None on a host that does not wait for it)."""
    info: MapInfo | None = None
    radio = fleet is not None
    for i, stage in enumerate((*STAGES, ())):
        for name, args in cmds.items():
            if _stage_of(name) != i:
                continue
            if name == "dashboard":  # a per-run key, in its environment (argv is world-readable)
                from services.dashboard.access import KEY_ENV, login_url, new_key

                key = new_key()
                children.start(name, args, nice=_nice_of(name, settings), env={KEY_ENV: key})
                print(f"dashboard: {login_url('127.0.0.1', int(settings.dashboard_port or 0), key)}",
                      file=sys.stderr, flush=True)
            elif name == "bridge-crazyflie" and fleet is not None:  # lands its drones if this process dies
                children.start(name, args, nice=_nice_of(name, settings),
                               env={ORPHAN_GRACE_ENV: f"{fleet.flight.land_s + LAND_MARGIN_S:g}"})
            else:
                children.start(name, args, nice=_nice_of(name, settings))
        for role, inst in stage:
            here = any(_stage_of(n) == i and (n == role or n.startswith(f"{role}-")) for n in cmds)
            if not here:
                print(f"waiting for {role} (another host)", file=sys.stderr, flush=True)
            timeout = (90.0 if radio else 60.0) if here else settings.join_timeout_s
            try:
                wait_alive(bus, role, inst, timeout, children, stop)
            except SwarmError as e:  # a service that found its twin on the bus: the same refusal as above
                twins = _duplicates_in(e)
                raise (_foreign(settings, twins) if twins else e) from None
        if i == 0:
            info = bus.query(Streams.MAP_INFO, timeout_s=5.0)
            if info is None:
                raise SwarmError("the map server does not answer map-info queries")
            if rec is not None:
                record_map_info(bus, rec, info)
    return info


def _supervise(children: Children, settings: UpSettings, now: float) -> End | None:
    """Restart what exited (`Children.supervise`); a planner out of restarts is left out while others plan, any
    other service out of restarts ends the mission."""
    gone = children.supervise(now, settings.max_restarts, settings.restart_delay_s)
    planners_left = [n for n in children.procs if n.startswith("planner-") and n not in gone]
    for name in [g for g in gone if g.startswith("planner-")] if planners_left else []:
        # the team goes on without it: its drone holds (the arbiter lands it after a while unless a standby
        # planner takes it over) and the teammates re-plan its area
        print(f"{name} exited for good (code {children.forget(name)}): the mission goes on without it",
              file=sys.stderr, flush=True)
        gone.remove(name)
    return End(f"service exited: {','.join(gone)}") if gone else None


def _run(settings: UpSettings, stop: threading.Event) -> MissionResult:
    # everything that can be wrong is found before a folder is made or a process starts
    drones = start_poses(settings)  # the map loads, the fleet file reads, the team fits on the map
    team = [d[0] for d in drones]
    settings.check_planner_names(team)
    source = resume_source(settings, tuple(team)) if settings.leads else None
    if settings.security is not None:
        _check_credentials(settings, team)
    check_out_folder(Path(settings.out))  # --out is usable: one error line, not a traceback after the start
    plan = plan_bus(settings)
    if plan.notice is not None:
        print(plan.notice, file=sys.stderr, flush=True)
    run_id = settings.run_id or new_run_id()
    # an unusable --out is a SwarmError here, before any process starts; `latest` moves once the mission started
    out = make_run_folder(Path(settings.out), settings.mission if not settings.services
                          else f"{settings.mission}-{settings.host_id}", latest=False,
                          reserve_bytes=REPORT_RESERVE_BYTES)
    snapshot = out / SNAPSHOT_FILE
    if source is not None:
        shutil.copyfile(source, snapshot)
    cmds = {n: c for n, c in service_commands(settings, _child_endpoint(plan.endpoint), run_id, str(snapshot),
                                              resume=source is not None, drones=drones)
            if settings.runs(n)}
    fleet = settings.fleet()
    children = Children(out / "logs")
    bus = _open_bus(plan, settings, children, out)
    freeze_startup_objects()  # this process routes every message (its router) and runs the monitor
    view, lock = MissionView(), threading.Lock()
    rec = open_recording(out / "mission.mcap") if settings.record and settings.runs("monitor") else None
    ended: list[MissionEnd] = []
    operator = CommandEnd(me="launcher")
    end_sent = False
    end_reason = "error"
    info: MapInfo | None = None
    snap: MapSnapshot | None = None
    t_start = time.monotonic()
    faults = RunFaults(t_start)  # what fails at the end is noted here, and the report is still written
    started = False
    try:
        bus.claim()
        attach(bus, view, lock, rec)
        bus.subscribe(Streams.MISSION_END, lambda m, _k: ended.append(m) if m.run_id == run_id else None)
        refuse_foreign_services(bus, settings, team)
        lead = LeadWatch()
        if not settings.leads:
            def on_alive(key: str, alive: bool) -> None:  # marvel/<mission>/alive/map-server/main/<zid>
                if "/alive/map-server/main/" in key:
                    lead.on_token(key.rsplit("/", 1)[-1], alive, time.monotonic())

            bus.watch_alive(on_alive)
        commands: list[tuple[str, str, str, float]] = []  # operators' e-stops and land-alls, as seen
        bus.subscribe(Streams.ESTOP, lambda m, _k: commands.append(("estop", m.hdr.sender, m.reason,
                                                                    time.monotonic())))
        bus.subscribe(Streams.LAND_ALL, lambda m, _k: commands.append(("land", m.hdr.sender, m.reason,
                                                                       time.monotonic())))
        info = _start_services(bus, settings, cmds, children, fleet, stop, rec)
        t_start = faults.t0_s = time.monotonic()
        point_latest(out)  # every service is up: only a mission that started moves `latest`
        started = True
        operator.me = bus.stamp.sender
        ends = MissionEnds(settings.leads, settings.done_coverage, settings.stall_s, settings.max_time_s,
                           settings.lead_lost_s, t_start, operator)
        next_draw = 0.0
        while True:
            stopped = stop.wait(0.2)
            now = time.monotonic()
            with lock:
                m = view.mission
                modes = {a: row.state.mode for a, row in view.agents.items() if row.state is not None}
                draw = settings.monitor and settings.runs("monitor") and now >= next_draw and not stopped
                text = view.render() if draw else None
            if text is not None:
                sys.stdout.write(("\x1b[H\x1b[2J" if sys.stdout.isatty() else "") + text + "\n\n")
                sys.stdout.flush()
                next_draw = now + 1.0
            while settings.leads and commands:  # the lead decides the end: on another host the lead's end counts
                kind, sender, reason, t_seen = commands.pop(0)
                operator.on_command(kind, sender, reason, t_seen - t_start)
            end = ends.check(now, stopped=stopped, lead_end=(ended[0].hdr.sender, ended[0].reason) if ended else None,
                             lead_gone_s=lead.gone_for_s(now), coverage=m.coverage if m is not None else None,
                             modes=modes, team=team) or _supervise(children, settings, now)
            if end is not None:
                end_reason = end.reason
                if end.message:
                    print(end.message, file=sys.stderr, flush=True)
                break
        if settings.leads:
            snap = _announce_end(bus, run_id, end_reason, faults)
            end_sent = True
    finally:
        # the radio bridge lands its drones before it exits: give it the landing time
        grace = settings.grace_s + (fleet.flight.land_s + 3.0 if fleet is not None else 0.0)
        # children that heard the mission end exit by themselves; after Ctrl-C they get SIGINT at once
        settle = END_SETTLE_S if (ended or end_sent) and end_reason != "interrupted" else 0.0
        no_codes: dict[str, int | None] = {}
        codes = faults.attempt("stopping the services", lambda: children.stop(grace, settle_s=settle), no_codes)
        faults.attempt("closing the bus", bus.close, None)
        if rec is not None:
            rec.close()  # never raises: a recording that stopped early (disk full) is a fault in the report
        if not started:
            discard_run_folder(out)  # a refused start: no reserve left behind, no empty folder
    return _report(settings, out, run_id, source, view, lock, info, snap, children, codes, operator, team, faults,
                   rec, end_reason, t_start)


def _announce_end(bus: Bus, run_id: str, end_reason: str, faults: RunFaults) -> MapSnapshot | None:
    """The lead's end: land every drone, take the final map, and tell every host (`MissionEnd`, repeated)."""
    bus.publish(Streams.LAND_ALL, LandAll(hdr=bus.stamp(), reason=f"mission end: {end_reason}"))
    snap: MapSnapshot | None = faults.attempt("the final map snapshot query",
                                              lambda: bus.query(Streams.MAP_SNAPSHOT, timeout_s=2.0), None)
    for _ in range(MISSION_END_REPEATS):  # a host that misses one still hears the next
        bus.publish(Streams.MISSION_END, MissionEnd(hdr=bus.stamp(), run_id=run_id, reason=end_reason))
        time.sleep(0.2)
    return snap


def _report(settings: UpSettings, out: Path, run_id: str, source: Path | None, view: MissionView,
            lock: threading.Lock, info: MapInfo | None, snap: MapSnapshot | None, children: Children,
            codes: dict[str, int | None], operator: CommandEnd, team: list[str], faults: RunFaults,
            rec: Recorder | None, end_reason: str, t_start: float) -> MissionResult:
    """Write the run's report whatever failed before (a report that cannot be written is one error line) and
    return the mission's result."""
    faults.recording(rec)
    release_reserve(out)  # the room kept for the report
    with lock:
        faults.services(view)
        extra = {
            "mission": settings.mission, "map": settings.map, "agents": settings.agents,
            "planner": settings.planner, "seed": settings.seed, "time_scale": settings.time_scale,
            "planner_processes": [list(g) for g in settings.planner_groups(team)],
            "end_reason": end_reason, "wall_time_s": time.monotonic() - t_start, "exit_codes": codes,
            "restarts": children.restarts,
            "fov_deg": settings.fov_deg, "range_m": settings.range_m, "bridge": settings.bridge,
            "operator_command": operator.figures(team),
            "run_id": run_id, "run_dir": str(out), "resumed_from": str(source) if source is not None else None,
            "host": settings.host_id, "services": list(settings.services) or "all",
            "faults": faults.items, "recording": rec.status() if rec is not None else None,
        }
        try:
            figures = write_report(out, view, info, snap, extra, child_exits=children.exits)
        except OSError as e:  # a full disk: one line, the mission's figures still go to the summary and exit code
            why = e.strerror or str(e)
            print(f"marvel: error: cannot write the report to {out}: {why}", file=sys.stderr, flush=True)
            drop_partial_json(out / "report.json")
            figures = {**extra, **view.summary(), "report_error": why}
    return MissionResult(end_reason, run_id, out, figures,
                         failing_planners(figures["planner_errors"], settings.max_error_share))
