"""The simulated bridge's restart: its black box of last published states, and resuming drones from it."""

from __future__ import annotations

import math
from pathlib import Path

from services.bridge_sim.backend import SimBackend, SimClock, black_box_path, resume, resume_states, write_black_box
from services.bridge_sim.service import BridgeSimSettings, SimDroneSpec
from services.fleet.core import FleetCore
from shared.msgs.models import AgentState, Header

S = 1_000_000_000


def _state(agent: str, mode: str, x: float, y: float, z: float, path_m: float = 0.0) -> AgentState:
    return AgentState(hdr=Header(sender="bridge-sim", seq=1, t_mono_ns=1, t_wall_ns=1), agent=agent, x_m=x, y_m=y,
                      z_m=z, yaw_rad=0.5, mode=mode, path_m=path_m)  # type: ignore[arg-type]


def test_that_the_black_box_gives_back_our_drones_last_states_only_while_fresh(tmp_path: Path) -> None:
    box = tmp_path / "box.json"
    states = {"cf1": _state("cf1", "flying", 3.0, 4.0, 1.0, 12.0), "cf9": _state("cf9", "landed", 0.0, 0.0, 0.0)}
    write_black_box(box, states, 100 * S)
    got = resume_states(box.read_text(), ("cf1", "cf2"), 101 * S, max_age_s=30.0)
    assert list(got) == ["cf1"] and got["cf1"] == states["cf1"]
    assert resume_states(box.read_text(), ("cf1",), 200 * S, max_age_s=30.0) == {}  # another mission's past
    assert resume_states("{not json", ("cf1",), 101 * S, 30.0) == {}
    assert resume_states('{"t_wall_ns": 1, "states": {"cf1": {"agent": "cf1"}}}', ("cf1",), 1, 30.0) == {}
    assert black_box_path("m", None) is None  # started by hand: never resumes
    assert black_box_path("m", "run-1") != black_box_path("m", "run-2")


def test_that_resumed_drones_hover_or_stay_landed_where_they_were_and_the_others_take_off() -> None:
    settings = BridgeSimSettings(drones=tuple(SimDroneSpec(n, 0.0, float(i)) for i, n in enumerate(
        ("cf1", "cf2", "cf3", "cf4"))))
    fleet = settings.fleet()
    core = FleetCore(fleet)
    clock = SimClock(1.0)
    backend = SimBackend(fleet, clock)
    resume(core, backend, clock, {"cf1": _state("cf1", "flying", 3.0, 4.0, 1.0, 12.0),
                                  "cf2": _state("cf2", "landed", 5.0, 6.0, 0.0, 7.0),
                                  "cf3": _state("cf3", "estop", 8.0, 1.0, 0.0)})
    p1, p2 = backend.vehicles["cf1"].pose(), backend.vehicles["cf2"].pose()  # arena frame
    x1, y1, yaw1 = fleet.transform.to_map(p1.x_m, p1.y_m, math.radians(p1.yaw_deg))
    assert (x1, y1, p1.z_m) == (3.0, 4.0, 1.0) and math.isclose(yaw1, 0.5)
    assert backend.vehicles["cf1"].state().flying
    assert fleet.transform.to_map(p2.x_m, p2.y_m, 0.0)[:2] == (5.0, 6.0) and p2.z_m == 0.0
    assert not backend.vehicles["cf2"].state().flying
    now = clock()
    modes = {n: core.state_of(n, now).mode for n in ("cf1", "cf2", "cf3")}  # type: ignore[union-attr]
    assert modes == {"cf1": "flying", "cf2": "landed", "cf3": "estop"}
    assert core.state_of("cf1", now).path_m == 12.0  # type: ignore[union-attr]
    assert core.drones["cf4"].fsm.state == "takeoff" and backend.vehicles["cf4"].state().flying  # a fresh start
