"""bridge-sim: simulated Crazyflies behind the same fleet core and bridge server as the radio bridge; the same bus
contract.

In: `Streams.GOAL` (approved goals), `ESTOP`, `LAND_ALL`, `MISSION`. Out: `STATE` at `state_hz`, one liveliness
token per drone.

The decisions (goals into the fence, at-goal, e-stop, land-all, mission-complete hover) are the fleet core's
(`services.fleet.core`), exactly as for real drones; the service loop, the e-stop path and the landing at the end
are the bridge server's (`services.bridge.server`), as for the radio bridge. This service only builds the back-end
(`services.bridge_sim.backend`): each drone is a kinematic Crazyflie (`services.fleet.vehicle`: take-off,
straight-line go_to with position and yaw interpolated over the commanded duration, land, e-stop) that executes the
core's high-level commands. Time: the core and the vehicles run on a simulated clock that goes `time_scale` times
faster than the wall clock (1 = real time); a go_to lasts as long as the speed (`speed_m_s`) and yaw-rate
(`yaw_rate_deg_s`) limits need. The drones are placed in the map frame through a unit-scale arena transform, so the
geofence is effectively open (the arbiter fences the map).

Decisions:
* The e-stop path (the bridge server's): an e-stop is handled on the Zenoh callback thread that receives it
  (`Runtime.subscribe_urgent`), without the core: every vehicle is stopped at once (`Vehicle` is thread-safe; a
  stopped one refuses every later motion command) and the drones' `estop` states are published from the vehicles'
  poses, not at the next state tick. The loop then brings the core to the same state, as soon as it sees the
  callback's flag or the message in its inbox (the fallback if the callback fails).
* Restart (a SIGKILLed bridge-sim the launcher starts again): the simulated drones died with the process, and the
  truth about them is what it published last. So every round of published states also goes to a black box, one
  small JSON file per mission run (`black_box_path`: the temp folder, keyed by mission and run id; replaced
  atomically). On start, a black box of this run written less than `resume_max_age_s` ago resumes each of its drones
  from its last published pose and mode (`resume_states`; `FleetCore.resume`): in the air it hovers there (no
  take-off), landed it stays landed, e-stopped it stays e-stopped, and its odometer goes on; drones it does not hold
  start at their take-off poses. A bridge started without a run id (by hand) never resumes. The bus holds no copy of
  the states while no bridge runs (the state stream is the bridges' alone; an arbiter-served last-states queryable
  would need a new stream in `shared.bus.streams` and the access-control list). A clean stop removes the box.
* At the mission's end the drones land before the service exits, their states published until each reports landed
  (at most `LAND_BEFORE_EXIT_S`; one still not down is named in an error); a signal (a launcher gone, Ctrl-C) ends
  it at once: simulated drones end with the process.
* SCHED_RR where permitted (`priority.raise_priority`), else normal priority and a log line; `--no-realtime` or
  MARVEL_PRIORITY=0 keeps normal priority.
"""

from __future__ import annotations

import argparse
import logging
import math
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from services.bridge.server import BridgeServer, ServerSettings
from services.bridge_sim.backend import SimBackend, SimClock, black_box_path, resume_states, write_black_box
from services.fleet.core import FleetCore
from services.fleet.fsm import FlightSettings
from services.fleet.safety import Geofence
from services.fleet.settings import DroneEntry, Fleet
from services.fleet.transform import ArenaTransform
from services.priority import RT_PRIORITY, priority_levers_on, raise_priority
from services.runtime import service_runtime
from shared.bus.zenoh_bus import BusSettings
from shared.msgs.models import AgentState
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



LAND_BEFORE_EXIT_S = 3.0
"""Wall time a stopping bridge-sim gives its drones to touch down (within the launcher's grace) [s]; below time
scale 1 the landing itself (`land_s` simulated seconds, plus one) takes longer, and gets that."""


def main(settings: BridgeSimSettings, bus_settings: BusSettings, stop: threading.Event | None = None) -> int:
    """Fly the simulated drones until stopped."""
    log.info("%s", raise_priority(settings.rt_priority) if settings.realtime else "real-time priority off")
    fleet = settings.fleet()
    core = FleetCore(fleet)
    unique = tuple(("drone", n) for n in core.names)
    with service_runtime(bus_settings, "bridge", "sim", stop, unique=unique) as rt:
        clock = SimClock(settings.time_scale)
        box = black_box_path(bus_settings.mission, bus_settings.run_id)
        saved: dict[str, AgentState] = {}
        if box is not None and box.is_file():
            saved = resume_states(box.read_text(), core.names, time.time_ns(), settings.resume_max_age_s)
        if saved:
            log.warning("restarted: resuming %d drones from their last published states", len(saved))
        backend = SimBackend(fleet, clock, resume_from=saved)
        server = BridgeServer(backend, core, rt, log, ServerSettings(
            tick_hz=settings.state_hz, state_hz=settings.state_hz,
            land_wait_s=max(LAND_BEFORE_EXIT_S, (settings.land_s + 1.0) / settings.time_scale),
            land_on_signal=False), on_states=None if box is None else lambda states: _keep(box, states))
        code = server.run()
        if box is not None and code == 0:  # a clean stop: nothing to resume (a killed process leaves its box behind)
            box.unlink(missing_ok=True)
    return code


def _keep(box: Path, states: Mapping[str, AgentState]) -> None:
    """The published states into the black box (a failure is logged: a restart would start from scratch)."""
    try:
        write_black_box(box, states, time.time_ns())
    except OSError as e:
        log.warning("black box not written (%s): a restart would start from the take-off poses", e)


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
