"""bridge-sim's back-end: kinematic Crazyflies in simulated time, and the black box a restarted bridge resumes from.

Each drone is a `services.fleet.vehicle.Vehicle` (take-off, straight-line go_to with position and yaw interpolated
over the commanded duration, land, e-stop; thread-safe, and a stopped one refuses every later motion command) on a
`SimClock` that runs `time_scale` times faster than the wall clock. `SimBackend` is the `services.bridge.server`
`Backend` of these vehicles: it plays the fleet core's commands (arena frame) and its poses are read on demand
(`samples`); there are no links to lose, close or measure.

Restart (a SIGKILLed bridge-sim the launcher starts again): the simulated drones died with the process, and the truth
about them is what it published last. The service keeps every round of published states in a black box, one small
JSON file per mission run (`black_box_path`, `write_black_box`: replaced atomically); a box of this run written less
than `resume_max_age_s` ago resumes each of its drones from its last published pose and mode (`resume_states`,
`resume`; `FleetCore.resume`): in the air it hovers there (no take-off), landed it stays landed, e-stopped it stays
e-stopped, and its odometer goes on; drones it does not hold start at their take-off poses.
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from collections.abc import Mapping
from pathlib import Path

from services.bridge.server import PoseSample
from services.fleet.core import FleetCore
from services.fleet.fsm import Command, CommandKind
from services.fleet.settings import Fleet
from services.fleet.vehicle import Vehicle, VehicleSettings
from shared.bus.local import runtime_dir
from shared.msgs.models import AgentState, Header, LinkStats

log = logging.getLogger("marvel.bridge-sim")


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
    """The vehicles of the simulated fleet, executing the core's commands (arena frame).

    Args:
        fleet: The simulated fleet (`BridgeSimSettings.fleet`): each vehicle starts at its take-off pose.
        clock: The simulated clock the vehicles run on.
        resume_from: The last published states to resume drones from at `start` (`resume_states`).
    """

    def __init__(self, fleet: Fleet, clock: SimClock, resume_from: Mapping[str, AgentState] | None = None) -> None:
        self.clock = clock
        self.resume_from = dict(resume_from or {})
        self.vehicles = {d.name: Vehicle(VehicleSettings(x_m=d.initial_xyz_m[0], y_m=d.initial_xyz_m[1],
                                                         z_m=d.initial_xyz_m[2], yaw_deg=d.initial_yaw_deg),
                                         clock=clock)
                         for d in fleet.drones}

    def connect(self) -> None:
        """Nothing to open: the vehicles exist from the start."""

    def start(self, core: FleetCore) -> None:
        """Resume the drones of the black box's states, take the others off (`resume`)."""
        resume(core, self, self.clock, self.resume_from)

    def samples(self) -> list[PoseSample]:
        """Every vehicle's pose now [arena frame] (no battery)."""
        out = []
        for name, v in self.vehicles.items():
            p = v.pose()
            out.append(PoseSample(name, p.x_m, p.y_m, p.z_m, math.radians(p.yaw_deg), None))
        return out

    def execute(self, name: str, cmds: list[Command]) -> None:
        """Play high-level commands on one vehicle."""
        v = self.vehicles[name]
        for c in cmds:
            match c.kind:
                case CommandKind.ARM:
                    v.arm(True)
                case CommandKind.TAKEOFF:
                    v.takeoff(c.z_m, c.duration_s)
                case CommandKind.GO_TO:
                    v.go_to(c.x_m, c.y_m, c.z_m, math.degrees(c.yaw_rad), c.duration_s)
                case CommandKind.LAND:
                    v.land(c.z_m, c.duration_s)
                case CommandKind.STOP:
                    v.stop()
                case CommandKind.EMERGENCY_STOP:
                    v.emergency_stop()
                case CommandKind.WATCHDOG:
                    v.watchdog()

    def estop(self, names: tuple[str, ...]) -> list[str]:
        """Stop these vehicles now (any thread): every one is reached."""
        for n in names:
            self.vehicles[n].emergency_stop()
        return list(names)

    def reopen(self, name: str) -> None:
        """Never called: a vehicle has no link to close."""

    def link_stats(self, name: str, hdr: Header, reconnects: int) -> LinkStats | None:
        """None: no link to measure."""
        return None

    def close(self) -> None:
        """Nothing to close: the vehicles end with the process."""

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
