"""bridge-sim: simulated Crazyflies behind the same fleet core as the radio bridge; the same bus contract.

In: `Streams.GOAL` (approved goals), `ESTOP`, `LAND_ALL`, `MISSION`. Out: `STATE` at `state_hz`, one liveliness
token per drone.

The decisions (goals into the fence, at-goal, e-stop, land-all, mission-complete hover) are the fleet core's
(`services.fleet.core`), exactly as for real drones; this back-end only moves its drones: each is a kinematic
Crazyflie (`services.fleet.vehicle`: take-off, straight-line go_to with position and yaw interpolated over the
commanded duration, land, e-stop) that executes the core's high-level commands. Time: the core and the vehicles
run on a simulated clock that goes `time_scale` times faster than the wall clock (1 = real time); a go_to lasts
as long as the speed (`speed_m_s`) and yaw-rate (`yaw_rate_deg_s`) limits need. The drones are placed in the map
frame through a unit-scale arena transform, so the geofence is effectively open (the arbiter fences the map).

Decisions (the e-stop path, as in the radio bridge):
* An e-stop is handled on the Zenoh callback thread that receives it (`Runtime.subscribe_urgent`), without the
  core: every vehicle is stopped at once (`Vehicle` is thread-safe; a stopped one refuses every later motion
  command) and the drones' `estop` states are published from the vehicles' poses, not at the next state tick.
  The loop then brings the core to the same state, as soon as it sees the callback's flag or the message in its
  inbox (the fallback if the callback fails).
* Restart (a SIGKILLed bridge-sim the launcher starts again): the simulated drones died with the process, and the
  truth about them is what it published last. So every tick the published states also go to a black box, one small
  JSON file per mission run (`black_box_path`: the temp folder, keyed by mission and run id; replaced atomically).
  On start, a black box of this run written less than `resume_max_age_s` ago resumes each of its drones from its
  last published pose and mode (`resume_states`; `FleetCore.resume`): in the air it hovers there (no take-off),
  landed it stays landed, e-stopped it stays e-stopped, and its odometer goes on; drones it does not hold start at
  their take-off poses. A bridge started without a run id (by hand) never resumes. The bus holds no copy of the
  states while no bridge runs (the state stream is the bridges' alone; an arbiter-served last-states queryable
  would need a new stream in `shared.bus.streams` and the access-control list).
* SCHED_RR where permitted (`priority.raise_priority`), else normal priority and a log line; `--no-realtime` or
  MARVEL_PRIORITY=0 keeps normal priority.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

from services.fleet.core import FleetCore
from services.fleet.fsm import Command, FlightSettings
from services.fleet.safety import Geofence
from services.fleet.settings import DroneEntry, Fleet
from services.fleet.transform import ArenaTransform
from services.fleet.vehicle import Vehicle, VehicleSettings
from services.priority import RT_PRIORITY, priority_levers_on, raise_priority
from services.runtime import Received, service_runtime
from shared.bus.local import runtime_dir
from shared.bus.streams import Streams
from shared.bus.zenoh_bus import Bus, BusSettings
from shared.msgs.models import AgentState, EStop, Goal, LandAll, Mission, goal_expired
from shared.options import add_options, from_options, number_text, option

log = logging.getLogger("marvel.bridge-sim")
OPEN_FENCE_M = 1e6
"""Half-width of the simulated arena [m]: no map comes near it."""


@dataclass(frozen=True)
class SimDroneSpec:
    """One simulated drone: id and take-off pose [map frame, m / rad]."""

    agent: str
    x_m: float
    y_m: float
    yaw_rad: float = 0.0


@dataclass(frozen=True)
class BridgeSimSettings:
    """Settings of the simulated bridge.

    Attributes:
        drones: The drones it simulates.
        speed_m_s: Cruise speed [m/s].
        yaw_rate_deg_s: Largest yaw rate [deg/s].
        state_hz: State publication rate, wall clock [Hz].
        time_scale: Simulated seconds per wall second.
        height_m: Flight height [m].
        takeoff_s: Take-off duration, simulated time [s].
        land_s: Landing duration, simulated time [s].
        realtime: Run under SCHED_RR where permitted (default: on unless MARVEL_PRIORITY=0).
        rt_priority: Its real-time priority (1..99).
        resume_max_age_s: A black box older than this is another mission's past, never resumed [s].
    """

    drones: tuple[SimDroneSpec, ...] = option(flag="--drones", parse=lambda t: parse_drones(t),  # noqa: PLW0108
                                              show=lambda d: show_drones(d),  # noqa: PLW0108 (both defined below)
                                              metavar="ID:X,Y,YAW;...",
                                              help="take-off poses id:x_m,y_m,yaw_deg;... in the map frame")
    speed_m_s: float = option(1.0, flag="--speed", help="cruise speed", unit="m/s")
    yaw_rate_deg_s: float = option(35.0, flag="--yaw-rate", help="largest yaw rate", unit="deg/s")
    state_hz: float = option(20.0, flag="--state-hz", help="state rate, wall clock", unit="Hz")
    time_scale: float = option(1.0, flag="--time-scale", help="simulated seconds per wall second")
    height_m: float = option(1.0, flag="--height", help="flight height", unit="m")
    takeoff_s: float = option(0.5, flag="--takeoff-time", help="take-off duration, simulated time", unit="s")
    land_s: float = option(2.0, flag="--land-time", help="landing duration, simulated time", unit="s")
    realtime: bool = option(flag="--no-realtime", factory=priority_levers_on,
                            help="keep normal priority (default: SCHED_RR where permitted, unless MARVEL_PRIORITY=0)")
    rt_priority: int = option(RT_PRIORITY, flag="--rt-priority", help="SCHED_RR priority (1..99)")
    resume_max_age_s: float = option(30.0, flag="--resume-max-age", unit="s",
                                     help="a black box older than this is another mission's past, never resumed")

    def fleet(self) -> Fleet:
        """The simulated drones as a fleet for the fleet core: unit-scale transform, open fence, no battery or
        link loss, go_tos as short as the limits allow."""
        transform = ArenaTransform(scale=1.0)
        drones = []
        for d in self.drones:
            x, y, yaw = transform.to_arena(d.x_m, d.y_m, d.yaw_rad)
            drones.append(DroneEntry(d.agent, f"sim://{d.agent}", (x, y, 0.0), math.degrees(yaw)))
        flight = FlightSettings(height_m=self.height_m, speed_m_s=self.speed_m_s, yaw_rate_deg_s=self.yaw_rate_deg_s,
                                takeoff_s=self.takeoff_s, land_s=self.land_s, min_goto_s=0.0)
        fence = Geofence(x_min=-OPEN_FENCE_M, x_max=OPEN_FENCE_M, y_min=-OPEN_FENCE_M, y_max=OPEN_FENCE_M,
                         z_max=max(2.0, 2 * self.height_m), margin_m=0.0)
        return Fleet(drones=tuple(drones), geofence=fence, transform=transform, flight=flight,
                     battery_warn_v=0.0, battery_land_v=0.0, telemetry_timeout_s=math.inf)


class SimClock:
    """Simulated seconds since start: the wall clock times `time_scale`."""

    def __init__(self, time_scale: float) -> None:
        self.scale = time_scale
        self.t0 = time.monotonic()

    def __call__(self) -> float:
        """Now [simulated s]."""
        return (time.monotonic() - self.t0) * self.scale

    def of(self, wall_s: float) -> float:
        """A wall-clock monotonic time [s] in simulated seconds."""
        return (wall_s - self.t0) * self.scale


class SimBackend:
    """The vehicles of the simulated fleet, executing the core's commands (arena frame)."""

    def __init__(self, fleet: Fleet, clock: SimClock) -> None:
        self.vehicles = {d.name: Vehicle(VehicleSettings(x_m=d.initial_xyz_m[0], y_m=d.initial_xyz_m[1],
                                                         z_m=d.initial_xyz_m[2], yaw_deg=d.initial_yaw_deg),
                                         clock=clock)
                         for d in fleet.drones}

    def execute(self, name: str, cmds: list[Command]) -> None:
        """Play high-level commands on one vehicle."""
        v = self.vehicles[name]
        for c in cmds:
            match c.kind:
                case "arm":
                    v.arm(True)
                case "takeoff":
                    v.takeoff(c.z_m, c.duration_s)
                case "go_to":
                    v.go_to(c.x_m, c.y_m, c.z_m, math.degrees(c.yaw_rad), c.duration_s)
                case "land":
                    v.land(c.z_m, c.duration_s)
                case "stop":
                    v.stop()
                case "emergency_stop":
                    v.emergency_stop()
                case "watchdog":
                    v.watchdog()

    def execute_all(self, cmds: dict[str, list[Command]]) -> None:
        """Play the commands of several vehicles."""
        for name, c in cmds.items():
            self.execute(name, c)

    def place(self, name: str, x_m: float, y_m: float, z_m: float, yaw_rad: float, mode: str,
              clock: SimClock) -> None:
        """Put a vehicle where a resumed drone is [arena frame]: in the air (armed, holding) unless `landed` or
        `estop`."""
        v = Vehicle(VehicleSettings(x_m=x_m, y_m=y_m, z_m=z_m if mode not in ("landed", "estop") else 0.0,
                                    yaw_deg=math.degrees(yaw_rad)), clock=clock)
        if mode == "estop":
            v.emergency_stop()
        elif mode != "landed":
            v.arm(True)
            v.takeoff(z_m, 0.0)  # already at that height: flying, holding there
        self.vehicles[name] = v


def black_box_path(mission: str, run_id: str | None) -> Path | None:
    """Where a bridge-sim of this mission run keeps its last published states (None without a run id)."""
    if run_id is None:
        return None
    return runtime_dir() / f"bridge-sim-{mission}-{run_id}.json"  # this user's private directory


def write_black_box(path: Path, states: Mapping[str, AgentState], wall_ns: int) -> None:
    """Replace the black box with these states (atomically: a kill mid-write leaves the previous one)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".{os.getpid()}.tmp")
    tmp.write_text(json.dumps({"t_wall_ns": wall_ns, "states": {n: st.model_dump(mode="json")
                                                                for n, st in states.items()}}))
    os.replace(tmp, path)


def resume_states(text: str, names: tuple[str, ...], wall_ns: int, max_age_s: float) -> dict[str, AgentState]:
    """The last published states of our drones from a black box's text, if it was written less than `max_age_s`
    before `wall_ns` (a corrupt box, or a state that does not validate, is ignored)."""
    try:
        box = json.loads(text)
        age_s = (wall_ns - int(box["t_wall_ns"])) / 1e9
        raw = box["states"]
    except (ValueError, KeyError, TypeError):
        return {}
    if not 0.0 <= age_s <= max_age_s or not isinstance(raw, dict):
        return {}
    out = {}
    for n in names:
        try:
            st = AgentState.model_validate_json(json.dumps(raw[n]))
        except (KeyError, ValueError):
            continue
        if st.agent == n:
            out[n] = st
    return out


def resume(core: FleetCore, backend: SimBackend, clock: SimClock, states: Mapping[str, AgentState]) -> None:
    """Take every drone with a last published state over from there (`FleetCore.resume`); the others connect and
    take off as on a fresh start."""
    now = clock()
    t = core.fleet.transform
    for n in core.names:
        st = states.get(n)
        if st is None or st.mode not in ("takeoff", "flying", "hovering", "landing", "landed", "estop"):
            backend.execute(n, core.on_connected(n, now))
            continue
        ax, ay, ayaw = t.to_arena(st.x_m, st.y_m, st.yaw_rad)
        z = st.z_m * t.scale if st.mode not in ("landed", "estop") else 0.0
        mode = "flying" if st.mode == "takeoff" else st.mode
        backend.place(n, ax, ay, z, ayaw, mode, clock)
        backend.execute(n, core.resume(n, mode, ax, ay, z, ayaw, st.path_m, now))
        log.warning("%s: resumed %s at (%.2f, %.2f, %.2f) [map frame] from the last published state", n, mode,
                    st.x_m, st.y_m, st.z_m)


@dataclass
class EStopPath:
    """What the e-stop callback and the service loop share: the callback's flag and the states last published.

    Attributes:
        seen: Set by the callback; the loop applies the core's e-stop when it sees it.
        published: The last state published per drone (written by the loop, read by the callback).
    """

    seen: threading.Event = field(default_factory=threading.Event)
    published: dict[str, AgentState] = field(default_factory=dict)


def estop_now(backend: SimBackend, fleet: Fleet, path: EStopPath, bus: Bus, item: Received[EStop]) -> bool:
    """The e-stop callback: every vehicle stopped now and its `estop` state published (once); returns False, so
    the loop also applies it to the core."""
    first = not path.seen.is_set()
    path.seen.set()
    for v in backend.vehicles.values():
        v.emergency_stop()
    if first:
        age_ms = (time.time_ns() - item.msg.hdr.t_wall_ns) / 1e6
        for name, v in backend.vehicles.items():
            st = path.published.get(name)
            if st is None:
                continue
            p = v.pose()
            x, y, yaw = fleet.transform.to_map(p.x_m, p.y_m, math.radians(p.yaw_deg))
            bus.publish(Streams.STATE, st.model_copy(update={
                "hdr": bus.stamp(), "mode": "estop", "at_goal": False, "x_m": x, "y_m": y,
                "z_m": p.z_m / fleet.transform.scale, "yaw_rad": yaw}), agent=name)
        log.warning("e-stop: %d drones stopped in the callback %.1f ms after it was sent (%s: %s)",
                    len(backend.vehicles), age_ms, item.msg.hdr.sender, item.msg.reason)
    return False


def _handle(core: FleetCore, backend: SimBackend, item: Received[object], clock: SimClock) -> None:
    now = clock.of(item.t_s)
    match item.msg:
        case Goal() as g if g.agent in core.drones and goal_expired(g, time.time_ns()):
            log.warning("%s: goal %d refused: stale (%.1f s old)", g.agent, g.goal_id,
                        (time.time_ns() - g.hdr.t_wall_ns) / 1e9)
        case Goal(land=True) as g if g.agent in core.drones:
            backend.execute(g.agent, core.land(g.agent, now))
        case Goal(takeoff=True) as g if g.agent in core.drones:
            log.warning("%s: taking off again on the arbiter's order (%s)", g.agent, g.reason)
            backend.execute(g.agent, core.take_off_again(g.agent, now))
        case Goal() as g if g.agent in core.drones:
            core.on_goal(g.agent, g.x_m, g.y_m, g.yaw_rad, g.goal_id, now)
        case EStop():
            backend.execute_all(core.emergency_stop(now))
        case LandAll():
            backend.execute_all(core.land_all(now))
        case Mission(state="complete"):
            backend.execute_all(core.mission_complete(now))


def _tick(core: FleetCore, backend: SimBackend, bus: Bus, now: float, path: EStopPath,
          box: Path | None = None) -> None:
    """Feed every vehicle's pose to the core, play what it decides, publish the states (and keep them in the
    black box)."""
    for name, v in backend.vehicles.items():
        p = v.pose()
        backend.execute(name, core.on_sample(name, p.x_m, p.y_m, p.z_m, math.radians(p.yaw_deg), None, now))
    backend.execute_all(core.tick(now))
    for name in core.names:
        st = core.state_of(name, now)
        if st is not None:
            msg = st.agent_state(bus.stamp())
            path.published[name] = msg
            bus.publish(Streams.STATE, msg, agent=name)
    if box is not None and path.published:
        try:
            write_black_box(box, path.published, time.time_ns())
        except OSError as e:
            log.warning("black box not written (%s): a restart would start from the take-off poses", e)


def main(settings: BridgeSimSettings, bus_settings: BusSettings, stop: threading.Event | None = None) -> int:
    """Fly the simulated drones until stopped."""
    log.info("%s", raise_priority(settings.rt_priority) if settings.realtime else "real-time priority off")
    fleet = settings.fleet()
    core = FleetCore(fleet)
    unique = tuple(("drone", n) for n in core.names)
    with service_runtime(bus_settings, "bridge", "sim", stop, unique=unique) as rt:
        bus = rt.bus
        clock = SimClock(settings.time_scale)
        backend = SimBackend(fleet, clock)
        path = EStopPath()
        box = black_box_path(bus_settings.mission, bus_settings.run_id)
        saved: dict[str, AgentState] = {}
        if box is not None and box.is_file():
            saved = resume_states(box.read_text(), core.names, time.time_ns(), settings.resume_max_age_s)
        if saved:
            log.warning("restarted: resuming %d drones from their last published states", len(saved))
        resume(core, backend, clock, saved)
        rt.subscribe_urgent(Streams.ESTOP, lambda item: estop_now(backend, fleet, path, bus, item))
        for stream in (Streams.GOAL, Streams.LAND_ALL, Streams.MISSION):
            rt.subscribe(stream)
        rt.announce()
        for n in core.names:
            bus.declare_alive("drone", n)
        period = 1.0 / settings.state_hz
        next_tick = time.monotonic()
        caught_up = False
        while not rt.stop.is_set():
            for item in rt.drain(max(0.0, next_tick - time.monotonic())):
                _handle(core, backend, item, clock)
            if path.seen.is_set() and not caught_up:  # the callback stopped the vehicles: the core follows at once
                caught_up = True
                backend.execute_all(core.emergency_stop(clock()))
            if time.monotonic() >= next_tick:
                next_tick = time.monotonic() + period
                _tick(core, backend, bus, clock(), path, box)
        if rt.ended is not None:  # the mission's end (not a signal: a launcher gone or Ctrl-C wants it now)
            _land_before_exit(core, backend, bus, clock, path)
        if box is not None:  # a clean stop: nothing to resume (a killed process leaves its box behind)
            box.unlink(missing_ok=True)
    return 0


LAND_BEFORE_EXIT_S = 3.0
"""Wall time a stopping bridge-sim gives its drones to touch down (within the launcher's grace) [s]."""


def _land_before_exit(core: FleetCore, backend: SimBackend, bus: Bus, clock: SimClock, path: EStopPath,
                      limit_s: float = LAND_BEFORE_EXIT_S) -> None:
    """Land every airborne drone and publish its states until all are down (landed or e-stopped) or `limit_s`
    has passed, as the radio bridge does: the last states say where the drones really ended."""
    backend.execute_all(core.land_all(clock()))
    deadline = time.monotonic() + limit_s
    while time.monotonic() < deadline:
        _tick(core, backend, bus, clock(), path)
        modes = {n: st.mode for n in core.names if (st := core.state_of(n, clock())) is not None}
        if all(m in ("landed", "estop", "idle") for m in modes.values()):
            return
        time.sleep(0.05)
    airborne = sorted(n for n in core.names if (st := core.state_of(n, clock())) is not None
                      and st.mode not in ("landed", "estop", "idle"))
    log.warning("stopping with drones not yet down after %.1f s: %s", limit_s, ", ".join(airborne))


def parse_drones(text: str) -> tuple[SimDroneSpec, ...]:
    """Drones from `id:x,y,yaw_deg;id:x,y,yaw_deg` [m, deg]."""
    out = []
    for part in text.split(";"):
        if not part.strip():
            continue
        agent, _, pose = part.partition(":")
        x, y, yaw = (float(v) for v in pose.split(","))
        out.append(SimDroneSpec(agent.strip(), x, y, math.radians(yaw)))
    return tuple(out)


def show_drones(drones: tuple[SimDroneSpec, ...]) -> str:
    """Drones as `parse_drones` reads them (yaw in degrees)."""
    return ";".join(f"{d.agent}:{number_text(d.x_m)},{number_text(d.y_m)},{number_text(math.degrees(d.yaw_rad))}"
                    for d in drones)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """CLI options of the simulated bridge (from `BridgeSimSettings`)."""
    add_options(p, BridgeSimSettings)


def settings_from(args: argparse.Namespace) -> BridgeSimSettings:
    """Settings from parsed CLI options."""
    return from_options(BridgeSimSettings, args)
