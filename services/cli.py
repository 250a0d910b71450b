"""The `marvel` command line: one entry point, one subcommand per job.

    marvel sim      one team exploration in the lockstep world (about a second), summary + picture
    marvel bench    the lockstep benchmark over many maps, team sizes and seeds
    marvel train    train the MARVEL policy (imitation, then SAC) or the map predictor, resumable
    marvel report   rebuild a benchmark report from its episode files (e.g. after merging runs)
    marvel perf     speed and memory figures of the exploration core
    marvel maps     generate reference-format maps, or check map files
    marvel planners list the registered planners
    marvel up       the whole swarm on this machine (the main job): Zenoh router + every service as a process,
                    live monitor, mission report
    marvel service  one service process (map-server, planner, arbiter, bridge-sim, bridge-crazyflie, sensor-sim,
                    monitor, dashboard, foxglove)
    marvel virtual-cf  virtual Crazyflies over udp:// for `marvel up --bridge crazyflie` without hardware
    marvel router   a Zenoh router for a base station (services connect to it)
    marvel fleet    check a fleet file (ours or Crazyswarm2's crazyflies.yaml): its notes and radio plan
    marvel dashboard  the live web dashboard of a mission (map, drones, coverage, health, e-stop)
    marvel foxglove a live, read-only view of a mission for the Foxglove or Lichtblick app (Foxglove WebSocket)
    marvel estop    emergency-stop every drone of a mission (or land them: --land)
    marvel replay   summarise a mission recording, or publish it back into Zenoh at any speed
    marvel recording  check a recording for damage, convert the first format to MCAP
    marvel render   pictures of a run: a recording's GIF/MP4, final map and coverage, or re-run episodes as GIFs
    marvel security the secure profile's CA, certificates, credentials and router ACL (init, add; deploy/security.md)
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import typing
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

from services.lifetime import bind_to_launcher
from services.priority import reset_inherited_priority
from shared.errors import SwarmError
from shared.options import add_options, from_options

if TYPE_CHECKING:
    from shared.bus.zenoh_bus import BusSettings

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # one core per process; parallelism comes from worker processes


class _Parser(argparse.ArgumentParser):
    """argparse with its errors as one `marvel: error: ...` line (and exit 2), like every other refused setting."""

    def error(self, message: str) -> typing.NoReturn:
        """Print the error on one line and exit 2."""
        command = self.prog.removeprefix("marvel").strip()
        self.exit(2, f"marvel: error: {command + ': ' if command else ''}{message} (see {self.prog} --help)\n")


class _Help(argparse.HelpFormatter):
    """Help that shows each option's default (the settings' own options say theirs already)."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        if (not action.option_strings or "default" in text or text == argparse.SUPPRESS
                or action.default is None or action.default is False or action.default == ""
                or action.default is argparse.SUPPRESS):
            return action.help
        return f"{text} (default: %(default)s)"


def _version() -> str:
    """The installed distribution's version."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("marvel-swarm")
    except PackageNotFoundError:
        return "unknown (not installed)"


def cmd_sim(args: argparse.Namespace) -> int:
    """Run one episode, print a summary, write episode.json and run.png."""
    from pathlib import Path

    from shared.eval.episode import run_episode
    from shared.eval.picture import draw_world
    from shared.planning.registry import make_planner
    from shared.world.config import WorldConfig
    from shared.world.mapspec import resolve_maps

    source = resolve_maps(args.map)[0]
    grid = source.load()
    cfg = WorldConfig(fov_deg=args.fov, range_m=args.range)
    metrics, world = run_episode(grid, make_planner(args.planner), args.agents, cfg, args.seed, keep_world=True)
    assert world is not None
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "episode.json").write_text(json.dumps(metrics.to_dict(), indent=1))
    pic = draw_world(world, out / "run.png")
    m = metrics
    print(f"map {m.map_name} ({grid.n_free} free cells), {m.n_agents} agents, planner {m.planner}, "
          f"FoV {m.fov_deg:g} deg, range {m.range_m:g} m, seed {m.seed}")
    print(f"explored {100 * m.explored_rate:.1f} % in {m.steps} steps ({m.end_reason}); success: {m.success}")
    print(f"longest path {m.trajectory_length_m:.1f} m, sum of paths {m.sum_length_m:.1f} m, "
          f"90 % coverage at {m.dist_to_90_m if m.dist_to_90_m is None else round(m.dist_to_90_m, 1)} m")
    print("per agent: " + ", ".join(f"{v:.1f} m" for v in m.agent_lengths_m))
    print(f"mean overlap ratio {m.mean_overlap:.3f}; wall time {m.wall_time_s:.2f} s")
    print(f"wrote {out / 'episode.json'} and {pic}")
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    """Run the benchmark and print the report table."""
    from shared.eval.bench import BenchSettings, run_bench
    from shared.eval.report import markdown_table

    s = from_options(BenchSettings, args)
    summary = run_bench(s, progress=not args.quiet)
    print(markdown_table(summary["rows"]))
    print(f"wrote {s.out}/summary.json, report.md, coverage.png and episodes/ in {summary['wall_time_s']:.0f} s")
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    """Rebuild summary.json, report.md and the plots of a benchmark folder from its episodes/*.json."""
    from pathlib import Path

    from shared.eval.report import markdown_table, write_report

    out = Path(args.dir)
    files = sorted((out / "episodes").glob("*.json"))
    if not files:
        raise SwarmError(f"{out}/episodes holds no episode files")
    episodes = [json.loads(f.read_text()) for f in files]
    old = out / "summary.json"
    settings = json.loads(old.read_text()).get("settings", {}) if old.is_file() else {}
    settings["planners"] = sorted({e["planner"] for e in episodes})
    settings.setdefault("maps", str(out))
    summary = write_report(episodes, out, settings, episodes_from=str(out / "episodes"), cpu_count=os.cpu_count())
    print(markdown_table(summary["rows"]))
    print(f"rebuilt {out}/summary.json, report.md and plots from {len(episodes)} episodes")
    return 0


def _is_predictor_config(path: str | None) -> bool:
    """Whether a training config is the map predictor's: it has the `[data]` or `[selection]` section that only the
    predictor's configs have (`services/trainer/predictor_config.py`; a policy's has `[env]`, `[imitation]` ...)."""
    import tomllib

    if path is None:
        return False
    try:
        with open(path, "rb") as f:
            table = tomllib.load(f)
    except (OSError, tomllib.TOMLDecodeError):
        return False  # the policy trainer's loader says what is wrong with it
    return "data" in table or "selection" in table


def cmd_train(args: argparse.Namespace) -> int:
    """Train (or resume) a policy, or the map predictor, from a TOML config."""
    from services.trainer.config import load_config
    from services.trainer.train import main as train_main

    if _is_predictor_config(args.config):  # deploy/train/predictor*.toml (services/trainer/predictor_config.py)
        from services.trainer.predictor_train import main as predictor_main

        return predictor_main(["--config", args.config, *(["--quiet"] if args.quiet else [])])
    cfg = load_config(args.config)
    if args.ray:
        import dataclasses

        cfg = dataclasses.replace(cfg, ray_address=args.ray)
    res = train_main(cfg, progress=not args.quiet, idle=args.idle)
    last = res["curve"][-1] if res["curve"] else {}
    c = res["counters"]
    print(f"trained {res['episodes']} episodes in {res['train_time_s']:.0f} s; last validation: "
          f"{last.get('val_length_m', float('nan')):.1f} m, success {last.get('val_success', float('nan')):.2f}; "
          f"{c['env_steps'] / max(c['rollout_s'], 1e-9):.1f} decisions/s collecting, "
          f"{c['updates'] / max(c['update_s'], 1e-9):.2f} updates/s learning "
          f"({c['samples'] / max(c['update_s'], 1e-9):.1f} samples/s through a gradient step)")
    return 0


def cmd_perf(args: argparse.Namespace) -> int:
    """Print the speed and memory figures as JSON."""
    from shared.eval.perf import bench_policy, run_perf
    from shared.world.mapspec import resolve_maps

    if args.policy_only:
        res = bench_policy([src.load() for src in resolve_maps(args.maps, args.limit)])
        if args.out:
            Path(args.out).write_text(json.dumps(res, indent=1))
    else:
        res = run_perf(args.maps, args.limit, args.out)
    print(json.dumps(res, indent=1))
    return 0


def cmd_maps(args: argparse.Namespace) -> int:
    """Generate maps or check map files."""
    from shared.errors import MapError
    from shared.world.mapgen import write_generated_maps
    from shared.world.maps import load_map
    from shared.world.mapspec import resolve_maps

    if args.maps_cmd == "generate":
        paths = write_generated_maps(range(args.start, args.start + args.count), args.out)
        print(f"wrote {len(paths)} maps to {args.out}")
        return 0
    bad = 0
    sources = resolve_maps(args.spec)
    for src in sources:
        try:
            g = load_map(src.path) if src.path else src.load()
            if args.verbose:
                print(f"ok {src.name}: start {g.start_cell}, {g.n_free} free cells")
        except MapError as exc:
            bad += 1
            print(f"bad {exc}")
    print(f"{len(sources) - bad} good, {bad} bad")
    return 1 if bad else 0


def cmd_planners(args: argparse.Namespace) -> int:
    """List planner names."""
    from shared.planning.registry import planner_names

    print("\n".join(planner_names()))
    return 0


def _bus_settings(args: argparse.Namespace) -> BusSettings:
    """The bus settings of the parsed `BusSettings` options; without an endpoint or config file, a client joins
    this user's mission on this host (shared/bus/local.py)."""
    from shared.bus.zenoh_bus import BusSettings

    s = from_options(BusSettings, args)
    if not s.connect and not s.listen and not s.config_file and s.mode in (None, "client"):
        from shared.bus.local import local_mission_endpoint

        s = replace(s, connect=(local_mission_endpoint(s.mission),))
    return s


def _add_bus_arguments(p: argparse.ArgumentParser) -> None:
    from shared.bus.zenoh_bus import BusSettings

    add_options(p, BusSettings)


def cmd_service(args: argparse.Namespace) -> int:
    """Run one service process."""
    import importlib
    import logging

    from services import SERVICES

    logging.basicConfig(level=os.environ.get("MARVEL_LOG", "INFO"),
                        format=f"%(asctime)s {args.service} %(levelname)s %(message)s")
    from services.priority import raise_loop_priority

    mod = importlib.import_module(SERVICES[args.service])
    if args.nice > 0:
        os.nice(args.nice)
    if args.realtime:  # before the bus opens, so that Zenoh's threads inherit it
        logging.getLogger("marvel.cli").info("%s", raise_loop_priority(True))
    return int(mod.main(mod.settings_from(args), _bus_settings(args)))


def cmd_up(args: argparse.Namespace) -> int:
    """Run a whole mission on this machine (or print its service commands for several machines)."""
    from services.launcher.print_commands import print_commands, print_placement
    from services.launcher.settings import UpSettings
    from services.launcher.up import up

    given: dict[str, object] = {}
    if args.bridge == "crazyflie":
        from services.bridge_cf.radio_plan import read_checked

        if not args.crazyflies:
            print("marvel up: --bridge crazyflie needs --crazyflies FILE", file=sys.stderr)
            return 2
        loaded, plan = read_checked(args.crazyflies)  # duplicate addresses refused here, before any process
        for warning in [n.text for n in loaded.notes if n.level == "warning"] + plan.warnings:
            print(f"marvel up: {args.crazyflies}: warning: {warning}", file=sys.stderr)
        given.update(agents=len(loaded.fleet.drones), time_scale=1.0)  # real drones fly in real time
    if args.dashboard and args.dashboard_port is None:
        from shared.bus.zenoh_bus import free_tcp_endpoint

        given["dashboard_port"] = int(free_tcp_endpoint().rsplit(":", 1)[1])
    s = from_options(UpSettings, args, **given)
    if args.placement:
        return print_placement(s)
    if args.print_commands:
        return print_commands(s, args.planning_hosts)
    fig = up(s)
    print(f"mission {s.mission}: {fig.end_reason}, coverage {100 * fig.coverage:.2f} %, longest path "
          f"{fig.max_path_m:.1f} m, " + ("no report (see the error above)" if fig.figures.get("report_error")
                                          else f"report {fig.run_dir}/report.md"))
    if fig.failing:
        print(f"marvel up: planners failed more than {100 * s.max_error_share:g} % of their decisions: "
              f"{', '.join(fig.failing)}", file=sys.stderr)
    return fig.exit_code


def cmd_router(args: argparse.Namespace) -> int:
    """Run a Zenoh router (the base station's) until Ctrl-C (`services/launcher/router.py`)."""
    from services.launcher.router import run_router

    return run_router(args)


def cmd_fleet(args: argparse.Namespace) -> int:
    """`marvel fleet check FILE`: read a fleet file of either format, print the loader's notes and the radio plan;
    exit 1 when the plan has errors (duplicate addresses), 2 when the file cannot be used."""
    from services.bridge_cf.fleet import read_fleet
    from services.bridge_cf.radio_plan import plan_radios

    loaded = read_fleet(args.file, args.mocap)
    version = f", fileversion {loaded.fileversion}" if loaded.fileversion is not None else ""
    drones = loaded.fleet.drones
    print(f"{args.file}: {'Crazyswarm2' if loaded.format == 'crazyswarm2' else 'marvel'} format{version}, "
          f"{len(drones)} drone{'s' if len(drones) != 1 else ''}: {', '.join(d.name for d in drones)}")
    for note in loaded.notes:
        print(f"{note.level}: {note.text}")
    mc = loaded.fleet.mocap
    if mc is None:
        print("motion capture: none (the drones estimate their poses themselves)")
    else:
        bodies = ", ".join(f"{d} <- {b}{' (position only)' if d in mc.position_only else ''}"
                           for d, b in mc.bodies.items())
        print(f"motion capture: {mc.system} at {mc.hostname}; external pose {mc.rate_hz:g} Hz per drone, lost after "
              f"{mc.lost_s:g} s unseen, jumps over {mc.max_speed_m_s:g} m/s refused; bodies: {bodies or 'none'}")
    plan = plan_radios(drones, mc)
    for line in plan.lines():
        print(line)
    return 1 if plan.errors else 0


def cmd_virtual_cf(args: argparse.Namespace) -> int:
    """Serve virtual Crazyflies over udp:// (writing their fleet file first with --write), and with --mocap a
    virtual VRPN motion capture of their bodies, which positions them."""
    from services.virtual_cf.server import main as serve

    path = args.crazyflies
    if args.write:
        from services.fleet.fsm import FlightSettings
        from services.launcher.team import virtual_fleet_text

        flight = FlightSettings(speed_m_s=args.speed_m_s) if args.speed_m_s else None
        text = virtual_fleet_text(args.map, args.agents, base_port=args.base_port, seed=args.seed, flight=flight,
                                  mocap_hostname=f"127.0.0.1:{args.mocap_port}" if args.mocap else None)
        Path(args.write).parent.mkdir(parents=True, exist_ok=True)
        Path(args.write).write_text(text)
        print(f"wrote {args.write}: marvel up --bridge crazyflie --crazyflies {args.write} --map {args.map}",
              flush=True)
        path = args.write
    if not path:
        print("marvel virtual-cf: needs --crazyflies FILE or --write FILE", file=sys.stderr)
        return 2
    extra = ["--control-port", str(args.control_port)] if args.control_port is not None else []
    return serve(["--crazyflies", str(path), "--speedup", f"{args.speedup:g}", *extra],
                 with_fleet=_virtual_mocap(Path(path)) if args.mocap else None)


def _virtual_mocap(path: Path) -> typing.Callable[[typing.Any], typing.Callable[[], None]]:
    """What `marvel virtual-cf --mocap` starts beside the fleet: a VRPN mocap of its bodies at the fleet file's
    `mocap.hostname` (the file must have a vrpn mocap)."""
    def start(fleet: typing.Any) -> typing.Callable[[], None]:
        from services.bridge_cf.fleet import load_fleet
        from services.virtual_mocap.fleet import serve_fleet_mocap

        mc = load_fleet(path).mocap
        if mc is None or mc.system != "vrpn":
            raise SwarmError(f"{path}: --mocap needs a mocap section with system vrpn (--write --mocap writes one)")
        server, _seen = serve_fleet_mocap(fleet, mc.hostname)
        print(f"virtual-mocap vrpn {server.address}: {', '.join(server.bodies)}", flush=True)
        return server.stop
    return start


def cmd_estop(args: argparse.Namespace) -> int:
    """Send an emergency stop (or land-all) to a mission and wait for every drone to confirm it
    (`services/estop.py`: exit 0 all confirmed, 1 not all or nothing alive)."""
    from services.estop import run_estop
    from shared.bus.zenoh_bus import Bus

    with Bus(_bus_settings(args), "operator", "cli") as bus:
        return run_estop(bus, args.land, args.reason, args.timeout, extra_drones=args.drone or ())


def _run_viewer(args: argparse.Namespace, name: str) -> int:
    """A viewer service (`dashboard`, `foxglove`) as a command of its own, on any host: its module's `main`."""
    import importlib
    import logging

    from services import SERVICES

    logging.basicConfig(level=os.environ.get("MARVEL_LOG", "INFO"),
                        format=f"%(asctime)s {name} %(levelname)s %(message)s")
    mod = importlib.import_module(SERVICES[name])
    return int(mod.main(mod.settings_from(args), _bus_settings(args)))


def _add_viewer_arguments(p: argparse.ArgumentParser, name: str) -> None:
    """The bus options, then the viewer service's own."""
    import importlib

    from services import SERVICES

    _add_bus_arguments(p)
    importlib.import_module(SERVICES[name]).add_arguments(p)


def cmd_dashboard(args: argparse.Namespace) -> int:
    """Serve the live dashboard of a mission (the `dashboard` service, from any host)."""
    return _run_viewer(args, "dashboard")


def add_dashboard_arguments(p: argparse.ArgumentParser) -> None:
    """Options of `marvel dashboard`."""
    _add_viewer_arguments(p, "dashboard")


def cmd_foxglove(args: argparse.Namespace) -> int:
    """Serve the live Foxglove view of a mission (Foxglove's WebSocket protocol, read-only; from any host)."""
    return _run_viewer(args, "foxglove")


def add_foxglove_arguments(p: argparse.ArgumentParser) -> None:
    """Options of `marvel foxglove`."""
    _add_viewer_arguments(p, "foxglove")


def cmd_replay(args: argparse.Namespace) -> int:
    """Print the figures of a mission recording, or (with --connect/--listen) publish it into a mission."""
    from services.monitor.recording import RecordingReader
    from services.monitor.view import MissionView

    if hasattr(args, "connect") or hasattr(args, "listen"):
        from services.monitor.replay import replay

        settings = _bus_settings(args)
        if settings.listen and settings.mode is None:
            settings = replace(settings, mode="router")
        st = replay(args.file, settings, args.speed)
        for problem in st.problems:
            print(f"damaged recording: {problem}", file=sys.stderr)
        print(f"replayed {st.messages} messages of {st.recorded_s:.1f} s in {st.replayed_s:.1f} s "
              f"(x{args.speed:g}) into mission {args.mission}; latest message {st.late_s_max * 1e3:.0f} ms late")
        return 0
    view = MissionView()
    reader = RecordingReader(Path(args.file))
    for s in reader.samples():
        view.feed(s.key, s.payload, s.t_mono_ns)
    for problem in reader.problems:
        print(f"damaged recording: {problem}", file=sys.stderr)
    sm = view.summary()
    print(view.render(view.t0_ns + int(1e9 * float(sm["duration_s"])) if view.t0_ns else None))
    print(json.dumps({k: v for k, v in sm.items() if k != "messages"}, indent=1, default=float))
    return 0


def cmd_recording(args: argparse.Namespace) -> int:
    """Check a recording for damage, or convert a first-format recording to MCAP."""
    from collections import Counter

    from services.monitor.foxglove import FoxgloveViews
    from services.monitor.recording import RAW_ENCODING, RecordingReader, convert_legacy

    if args.action == "convert":
        if args.out is None:
            raise SwarmError("marvel recording convert SRC --out DST.mcap")
        n = convert_legacy(args.file, args.out, FoxgloveViews)
        print(f"{args.out}: {n} messages")
        return 0
    reader = RecordingReader(Path(args.file))
    if reader.is_mcap():
        kinds = Counter("mission" if ch.message_encoding == RAW_ENCODING else "view" for ch, _, _ in reader.messages())
        what = f"MCAP, {sum(kinds.values())} messages ({kinds['mission']} of the mission, {kinds['view']} of the views)"
    else:
        what = f"first format (msgpack), {sum(1 for _ in reader.samples())} messages"
    for problem in reader.problems:
        print(f"damaged: {problem}")
    print(f"{args.file}: {what}, {len(reader.problems)} problems")
    return 1 if reader.problems else 0


def cmd_render(args: argparse.Namespace) -> int:
    """Draw a mission recording (GIF, MP4 with ffmpeg, final map, coverage) or re-run a results folder's episodes
    as GIFs; damage and mismatches go to stderr."""
    from services.monitor.render import RenderSettings, render

    s = from_options(RenderSettings, args)
    result = render(Path(args.target), None if args.out is None else Path(args.out), s)
    for f in result.files:
        frames = result.frames.get(f.name)
        note = f", {frames} frames" if frames is not None else ""
        print(f"wrote {f} ({f.stat().st_size / 1e3:.0f} kB{note})")
    return 0


def add_sim_arguments(p: argparse.ArgumentParser) -> None:
    """Options of `marvel sim`."""
    from shared.world.config import WorldConfig

    p.add_argument("--map", default="generated:0-0", help="map file, folder (first map) or generated:A-A")
    p.add_argument("--agents", type=int, default=4, help="team size")
    p.add_argument("--planner", default="nearest", help="planner spec (see `marvel planners`)")
    p.add_argument("--fov", type=float, default=WorldConfig.fov_deg, help="field of view [deg]")
    p.add_argument("--range", type=float, default=WorldConfig.range_m, help="sensor range [m]")
    p.add_argument("--seed", type=int, default=0, help="episode seed")
    p.add_argument("--out", default="runs/sim", help="folder for episode.json and run.png")


def add_bench_arguments(p: argparse.ArgumentParser) -> None:
    """Options of `marvel bench`: `BenchSettings`' own, and the progress bar."""
    from shared.eval.bench import BenchSettings

    add_options(p, BenchSettings)
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def add_train_arguments(p: argparse.ArgumentParser) -> None:
    """Options of `marvel train`."""
    p.add_argument("--config", default=None, help="TOML file (fields: services/trainer/config.py)")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--ray", default=None, metavar="ADDRESS",
                   help="run the rollout workers on an existing Ray cluster (e.g. HEAD_IP:6379)")
    p.add_argument("--idle", action="store_true", help="idle scheduling: SCHED_IDLE, and the session's autogroup at "
                   "nice 19 when the session runs only the training (for a machine that also flies missions)")


def add_report_arguments(p: argparse.ArgumentParser) -> None:
    """Options of `marvel report`."""
    p.add_argument("dir", help="benchmark output folder (with episodes/)")


def add_perf_arguments(p: argparse.ArgumentParser) -> None:
    """Options of `marvel perf`."""
    p.add_argument("--maps", default="generated:10")
    p.add_argument("--limit", type=int, default=10)
    p.add_argument("--out", default=None, help="also write the JSON here")
    p.add_argument("--policy-only", action="store_true",
                   help="only the policy's inference time (one torch thread; pin it: taskset -c 1 marvel perf ...)")


def add_maps_arguments(p: argparse.ArgumentParser) -> None:
    """Options of `marvel maps generate|check`."""
    msub = p.add_subparsers(dest="maps_cmd", required=True)
    g = msub.add_parser("generate", help="write generated maps as <seed>.png")
    g.add_argument("--count", type=int, default=10)
    g.add_argument("--start", type=int, default=0)
    g.add_argument("--out", required=True)
    c = msub.add_parser("check", help="validate map files")
    c.add_argument("spec", help="DIR | FILE | generated:N")
    c.add_argument("-v", "--verbose", action="store_true")


def add_planners_arguments(p: argparse.ArgumentParser) -> None:
    """`marvel planners` takes no options."""


def add_service_arguments(p: argparse.ArgumentParser, service: str | None = None) -> None:
    """`marvel service NAME`: the bus options, then each service module's own `add_arguments` (with `service`,
    only that one's module is imported)."""
    import importlib

    from services import SERVICES

    svs = p.add_subparsers(dest="service", required=True)
    for name, module in SERVICES.items():
        sp = svs.add_parser(name, help=f"the {name} service", description=f"The {name} service.",
                            formatter_class=_Help)
        if service is None or name == service:
            _add_bus_arguments(sp)
            sp.add_argument("--nice", type=int, default=0, help=argparse.SUPPRESS)  # the launcher's, for planners
            _add_realtime_argument(sp)
            importlib.import_module(module).add_arguments(sp)


def add_up_arguments(p: argparse.ArgumentParser) -> None:
    """Options of `marvel up`: `UpSettings`' own, and what to do with them."""
    from services.launcher.settings import UpSettings

    add_options(p, UpSettings)
    p.add_argument("--dashboard", action="store_true", help="serve the live web dashboard on a free loopback port "
                   "(printed)")
    p.add_argument("--placement", action="store_true",
                   help="with --crazyflies: print where the map lies in the arena and where to put each drone")
    p.add_argument("--print-commands", action="store_true",
                   help="print this mission's commands for three hosts (and one per service) and exit")
    p.add_argument("--planning-hosts", type=int, default=1, metavar="N",
                   help="with --print-commands: share the planner processes out over N planning hosts")


def add_fleet_arguments(p: argparse.ArgumentParser) -> None:
    """Options of `marvel fleet check`."""
    sub = p.add_subparsers(dest="fleet_cmd", required=True)
    c = sub.add_parser("check", help="read a fleet file (ours or Crazyswarm2's crazyflies.yaml), print its notes "
                       "and radio plan (drones per radio, channels, rates); exit 1 on duplicate addresses")
    c.add_argument("file", help="fleet file")
    c.add_argument("--mocap", default=None, metavar="FILE", help="Crazyswarm2's motion_capture.yaml for a Crazyswarm2 "
                   "file (default: the one beside it, if any)")


def add_virtual_cf_arguments(p: argparse.ArgumentParser) -> None:
    """Options of `marvel virtual-cf`."""
    p.add_argument("--crazyflies", default=None, help="serve the udp:// drones of this fleet file")
    p.add_argument("--write", default=None, help="first write a fleet file for --map/--agents here, then serve it")
    p.add_argument("--map", default="generated:0", help="with --write: the mission's map (centred in the arena)")
    p.add_argument("--agents", type=int, default=4, help="with --write: number of drones")
    p.add_argument("--seed", type=int, default=0, help="with --write: start-state seed")
    p.add_argument("--base-port", type=int, default=19850, help="with --write: UDP port of the first drone")
    p.add_argument("--speed-m-s", type=float, default=None, help="with --write: flight speed [m/s, arena]")
    p.add_argument("--speedup", type=float, default=1.0,
                   help="virtual drones fly commanded durations X times faster")
    p.add_argument("--control-port", type=int, default=None, help="UDP port for JSON fault switches and queries")
    p.add_argument("--mocap", action="store_true", help="position the drones by a virtual VRPN motion capture of "
                   "their bodies, at the fleet file's mocap.hostname (with --write: a mocap section is written)")
    p.add_argument("--mocap-port", type=int, default=3883, help="with --write --mocap: the virtual mocap's port")


def _add_realtime_argument(p: argparse.ArgumentParser) -> None:
    from services.priority import LOOP_RT_PRIORITY

    p.add_argument("--realtime", action="store_true",
                   help=f"run under SCHED_RR {LOOP_RT_PRIORITY} where permitted (root or CAP_SYS_NICE), below the "
                   "bridges: for the light services on the decision loop, which `marvel up` starts so (sensor, "
                   "map server, arbiter, router); MARVEL_PRIORITY=0 in the environment keeps normal priority")


def add_router_arguments(p: argparse.ArgumentParser) -> None:
    """Options of `marvel router`: the bus options a router uses, its name and the exposure switch."""
    from shared.bus.zenoh_bus import BusSettings

    _add_realtime_argument(p)
    add_options(p, BusSettings, skip=("mode", "lease_ms", "connect_timeout_ms", "extra", "run_id", "faults"))
    p.add_argument("--insecure", action="store_true",
                   help="allow listening on a non-loopback address without TLS or authentication")
    p.add_argument("--name", default="base", help="instance id of this router (its identity in --security DIR)")


def add_estop_arguments(p: argparse.ArgumentParser) -> None:
    """Options of `marvel estop`."""
    _add_bus_arguments(p)
    p.add_argument("--land", action="store_true", help="land instead of cutting the motors")
    p.add_argument("--reason", default="operator")
    p.add_argument("--timeout", type=float, default=3.0,
                   help="how long to wait for every drone's bridge to confirm [s]; exit 1 if one does not")
    p.add_argument("--drone", action="append", metavar="AGENT",
                   help="a drone that must confirm even if its bridge holds no token now (repeatable)")


def add_replay_arguments(p: argparse.ArgumentParser) -> None:
    """Options of `marvel replay`."""
    p.add_argument("file", help="mission recording (mission.mcap, or a first-format mission.rec)")
    p.add_argument("--speed", type=float, default=1.0, help="replay pace against the recorded one (with --connect)")
    _add_bus_arguments(p)


def add_recording_arguments(p: argparse.ArgumentParser) -> None:
    """Options of `marvel recording`."""
    p.add_argument("action", choices=("check", "convert"), help="check: report damage; convert: old format -> MCAP")
    p.add_argument("file")
    p.add_argument("--out", default=None, help="the MCAP file to write (convert)")


def add_render_arguments(p: argparse.ArgumentParser) -> None:
    """Options of `marvel render` (defaults: `RenderSettings`'s)."""
    from services.monitor.render import RenderSettings

    p.add_argument("target", metavar="FILE|RESULTS_DIR",
                   help="mission recording (mission.mcap / .rec), or a `marvel sim` / `marvel bench` output folder")
    p.add_argument("--out", default=None, help="folder for the pictures (default: render/ beside the recording, "
                                               "or inside RESULTS_DIR)")
    add_options(p, RenderSettings)


def _add_security_arguments(p: argparse.ArgumentParser) -> None:
    """Options of `marvel security init|add` (services/security_cli.py)."""
    from services.security_cli import add_security_arguments

    add_security_arguments(p)


def _cmd_security(args: argparse.Namespace) -> int:
    """`marvel security init|add` (services/security_cli.py)."""
    from services.security_cli import cmd_security

    return cmd_security(args)


Handler = typing.Callable[[argparse.Namespace], int]
COMMANDS: dict[str, tuple[str, typing.Callable[[argparse.ArgumentParser], None], Handler]] = {
    "sim": ("one simulated team exploration (default: 4 drones on generated map 0)", add_sim_arguments, cmd_sim),
    "bench": ("lockstep benchmark", add_bench_arguments, cmd_bench),
    "train": ("train the MARVEL policy (imitation of explorer, then SAC) or the map predictor (resumable)",
              add_train_arguments, cmd_train),
    "report": ("rebuild a benchmark report from its episode files", add_report_arguments, cmd_report),
    "perf": ("speed and memory figures", add_perf_arguments, cmd_perf),
    "maps": ("generate or check maps", add_maps_arguments, cmd_maps),
    "planners": ("list planners", add_planners_arguments, cmd_planners),
    "service": ("run one service process", add_service_arguments, cmd_service),
    "up": ("a whole mission on this machine (router + every service + monitor)", add_up_arguments, cmd_up),
    "virtual-cf": ("virtual Crazyflies over udp:// for --bridge crazyflie without hardware",
                   add_virtual_cf_arguments, cmd_virtual_cf),
    "fleet": ("check a fleet file (ours or Crazyswarm2's): notes and radio plan", add_fleet_arguments, cmd_fleet),
    "router": ("a Zenoh router for a base station (services connect to it)", add_router_arguments, cmd_router),
    "estop": ("emergency-stop (or --land) every drone of a mission", add_estop_arguments, cmd_estop),
    "replay": ("summarise a mission recording, or publish it into a mission (--connect/--listen, --speed)",
               add_replay_arguments, cmd_replay),
    "dashboard": ("serve the live web dashboard of a mission (connects to its router)", add_dashboard_arguments,
                  cmd_dashboard),
    "foxglove": ("serve a live view of a mission to the Foxglove or Lichtblick app (Foxglove WebSocket, read-only)",
                 add_foxglove_arguments, cmd_foxglove),
    "recording": ("check a recording for damage, or convert the first format to MCAP", add_recording_arguments,
                  cmd_recording),
    "render": ("pictures of a run: a recording's GIF, final map and coverage, or episodes re-run as GIFs",
               add_render_arguments, cmd_render),
    "security": ("the secure profile: make a CA, certificates, credentials and the router's ACL (init, add)",
                 _add_security_arguments, _cmd_security),
}
"""Subcommand -> (help, options, handler)."""


def build_parser(only: str | None = None, service: str | None = None) -> argparse.ArgumentParser:
    """The argument parser of `marvel`. With `only`, just that subcommand's options are built, and with `service`
    just that service's, so a service child does not import every other service to parse its command line."""
    p = _Parser(prog="marvel", description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--version", action="version", version=f"marvel (marvel-swarm) {_version()}")
    sub = p.add_subparsers(dest="cmd", required=True, parser_class=_Parser)
    for name, (help_text, add_arguments, handler) in COMMANDS.items():
        sp = sub.add_parser(name, help=help_text, description=help_text[:1].upper() + help_text[1:] + ".",
                            formatter_class=_Help)
        if name == "service" and (only is None or only == name):
            add_service_arguments(sp, service)
        elif only is None or name == only:
            add_arguments(sp)
        sp.set_defaults(func=handler)
    return p


def _stop_quietly_while_starting() -> None:
    """A service told to stop (SIGINT/SIGTERM) while it is still importing exits 0, not with a traceback; the
    service's own runtime replaces these handlers once it runs."""
    import signal

    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: sys.exit(0))


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `marvel` console script."""
    argv = list(sys.argv[1:] if argv is None else argv)
    bind_to_launcher()  # a launcher's child ends with its launcher (services/lifetime.py)
    reset_inherited_priority()  # a service started by a real-time launcher: its own priority, not the launcher's
    if argv[:1] == ["service"]:
        _stop_quietly_while_starting()
    only = argv[0] if argv and argv[0] in COMMANDS else None
    service = argv[1] if only == "service" and len(argv) > 1 else None
    args = build_parser(only, service).parse_args(argv)
    try:
        return int(args.func(args))
    except SwarmError as exc:
        print(f"marvel: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
