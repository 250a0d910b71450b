"""The radio bridge's pure decision core: goals into the arena, link loss, battery, mission end, watchdog."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import pytest

from services.bridge_cf.fleet import load_fleet
from services.bridge_cf.placement import arena_placement, centred_origin, fleet_start_poses, map_fence
from services.fleet.core import FleetCore
from services.fleet.settings import Fleet
from services.fleet.transform import ArenaTransform
from shared.errors import SwarmError
from shared.world.mapgen import generate_map

FLEET = Path(__file__).parents[1] / "deploy" / "crazyflies.yaml"


def _flying(fleet: Fleet | None = None) -> tuple[FleetCore, float]:
    """A core whose cf1 has connected, sampled its pose at the arena origin and finished its take-off."""
    core = FleetCore(fleet or load_fleet(FLEET), ("cf1",))
    cmds = core.on_connected("cf1", 0.0)
    assert [c.kind for c in cmds] == ["arm", "takeoff"]
    core.on_sample("cf1", 0.0, 0.0, 0.5, 0.0, 4.0, 0.1)
    t = core.fleet.flight.takeoff_s + 0.1
    core.on_sample("cf1", 0.0, 0.0, 0.5, 0.0, 4.0, t)
    due = core.tick(t)
    assert all(c.kind == "watchdog" for c in due.get("cf1", [])) and core.drones["cf1"].fsm.state == "flying"
    return core, t


def test_that_a_map_goal_is_flown_in_the_arena_at_flight_height_and_reported_reached() -> None:
    # Fixture
    core, t = _flying()
    # Test: a goal 10 m east and 5 m "down" the map (map y grows down), facing +y (clockwise)
    assert core.on_goal("cf1", 10.0, 5.0, math.pi / 2, 7, t) == ""
    (go,) = core.tick(t)["cf1"]
    # Assert: scale 0.04, y mirrored, yaw mirrored; height from the fleet file; not at the goal before it is flown
    assert go.kind == "go_to" and go.x_m == pytest.approx(0.4) and go.y_m == pytest.approx(-0.2)
    assert go.yaw_rad == pytest.approx(-math.pi / 2) and go.z_m == core.fleet.flight.height_m
    assert core.state_of("cf1", t).at_goal is False
    core.on_sample("cf1", 0.4, -0.2, 0.5, -math.pi / 2, 4.0, t + go.duration_s)
    st = core.state_of("cf1", t + go.duration_s)
    assert st.at_goal is True and st.goal_id == 7
    assert st.x_m == pytest.approx(10.0) and st.y_m == pytest.approx(5.0) and st.path_m == pytest.approx(
        math.hypot(10.0, 5.0))


@pytest.mark.parametrize(("x", "y", "words"), [(float("nan"), 0.0, "not finite"), (100.0, 0.0, "geofence")])
def test_that_bad_goals_are_refused_and_counted(x: float, y: float, words: str) -> None:
    core, t = _flying()
    assert words in core.on_goal("cf1", x, y, 0.0, 1, t)
    assert core.tick(t) == {} and core.drones["cf1"].refused == 1
    assert any(words in e[2] for e in core.events)


def test_that_a_goal_just_outside_the_fence_is_clamped_inside() -> None:
    core, t = _flying()
    g = core.fleet.geofence
    x_map = (g.x_max - g.margin_m + 0.1) / core.fleet.transform.scale  # 10 cm past the margin
    assert core.on_goal("cf1", x_map, 0.0, 0.0, 1, t) == ""
    (go,) = core.tick(t)["cf1"]
    assert go.x_m == pytest.approx(g.x_max - g.margin_m)


def test_that_silence_longer_than_the_telemetry_timeout_makes_the_drone_lost_then_telemetry_brings_it_back() -> None:
    # Fixture
    core, t = _flying()
    timeout = core.fleet.telemetry_timeout_s
    # Test + Assert: just under the timeout nothing happens; just over, the drone is lost
    core.tick(t + timeout - 0.01)
    assert core.state_of("cf1", t + timeout - 0.01).mode == "flying"
    core.tick(t + timeout + 0.02)
    assert core.state_of("cf1", t + timeout + 0.02).mode == "lost"
    assert core.on_goal("cf1", 1.0, 1.0, 0.0, 2, t + 2) == "lost"
    # the link was never closed (hover policy): telemetry back -> flying again
    core.on_sample("cf1", 0.0, 0.0, 0.5, 0.0, 4.0, t + 3)
    assert core.state_of("cf1", t + 3).mode == "flying"


def test_that_under_the_watchdog_policy_the_bridge_renews_it_and_a_returning_drone_is_estopped() -> None:
    fleet = replace(load_fleet(FLEET), on_link_loss="emergency_stop_watchdog")
    core, t = _flying(fleet)
    kinds = [c.kind for step in range(1, 4) for c in core.tick(t + 0.3 * step).get("cf1", [])]
    assert kinds.count("watchdog") == 3  # one per 0.25 s period while telemetry flows
    core.tick(t + 5.0)  # silent: lost
    core.on_sample("cf1", 0.0, 0.0, 0.0, 0.0, 4.0, t + 6.0)
    assert core.state_of("cf1", t + 6.0).mode == "estop"


def test_that_a_closed_link_stays_lost() -> None:
    core, t = _flying()
    core.on_link_lost("cf1", "radio gone", t)
    core.on_sample("cf1", 0.0, 0.0, 0.5, 0.0, 4.0, t + 0.1)  # a late sample
    assert core.state_of("cf1", t + 0.1).mode == "lost"


def test_that_a_sustained_low_battery_lands_the_drone_and_refuses_its_goals() -> None:
    core, t = _flying()
    land_v = core.fleet.battery_land_v
    assert core.on_sample("cf1", 0.0, 0.0, 0.5, 0.0, land_v - 0.1, t + 0.1) == []
    cmds = core.on_sample("cf1", 0.0, 0.0, 0.5, 0.0, land_v - 0.1, t + 2.2)
    assert [c.kind for c in cmds] == ["land"]
    assert core.on_goal("cf1", 1.0, 1.0, 0.0, 3, t + 2.3) == "battery low"


def test_that_mission_completion_holds_the_drones_and_land_all_lands_them() -> None:
    core, t = _flying()
    assert core.mission_complete(t) == {}  # hovering at its last goal already: nothing to cut
    assert core.state_of("cf1", t).mode == "hovering"
    assert core.on_goal("cf1", 1.0, 1.0, 0.0, 4, t) == "mission complete"
    assert [c.kind for c in core.land_all(t)["cf1"]] == ["land"]
    end = t + core.fleet.flight.land_s + 0.1
    core.on_sample("cf1", 0.0, 0.0, 0.0, 0.0, 4.0, end - 0.05)
    core.tick(end)
    assert core.state_of("cf1", end).mode == "landed" and core.airborne() == []


def test_that_mission_completion_cuts_a_running_go_to_with_one_to_the_current_pose() -> None:
    core, t = _flying()
    assert core.on_goal("cf1", 10.0, 0.0, 0.0, 5, t) == ""
    (go,) = core.tick(t)["cf1"]
    assert go.kind == "go_to" and go.duration_s > 1.0
    core.on_sample("cf1", 0.1, 0.0, 0.5, 0.0, 4.0, t + 0.5)  # a quarter of the way
    (hold,) = core.mission_complete(t + 0.5)["cf1"]
    assert hold.kind == "go_to" and (hold.x_m, hold.y_m) == (0.1, 0.0) and hold.z_m == core.fleet.flight.height_m
    assert hold.duration_s == core.fleet.flight.min_goto_s  # never the firmware's `stop`, which drops a Crazyflie
    core.on_sample("cf1", 0.1, 0.0, 0.5, 0.0, 4.0, t + 0.5 + hold.duration_s)
    st = core.state_of("cf1", t + 0.5 + hold.duration_s)
    assert st is not None and st.mode == "hovering" and st.at_goal


def test_that_emergency_stop_reaches_every_drone_and_is_terminal() -> None:
    fleet = load_fleet(FLEET)
    core = FleetCore(fleet)
    for n in core.names:
        core.on_connected(n, 0.0)
    out = core.emergency_stop(0.5)
    assert sorted(out) == ["cf1", "cf2", "cf3", "cf4"] and all(c[0].kind == "emergency_stop" for c in out.values())
    assert core.on_goal("cf2", 0.0, 0.0, 0.0, 1, 0.6) == "estop"


def test_that_placement_centres_the_map_and_checks_the_drones_stand_in_free_space() -> None:
    # Fixture: generated map 0 and the shipped fleet with the origin that centres it
    grid = generate_map(0)
    fleet = load_fleet(FLEET)
    origin = centred_origin(grid, fleet.transform, 0.4)
    tr = ArenaTransform(fleet.transform.scale, origin, fleet.transform.yaw_offset_deg)
    # Test: the map centre lands on the arena centre; the fence fits the map inside the arena's margins
    h, w = grid.shape
    cx, cy = ((w - 1) / 2 - grid.start_cell[0]) * 0.4, ((h - 1) / 2 - grid.start_cell[1]) * 0.4
    assert tr.to_arena(cx, cy, 0.0)[:2] == pytest.approx((0.0, 0.0), abs=1e-9)
    centred = replace(fleet, transform=tr)
    x0, _, x1, _ = map_fence(centred, grid, 0.4)
    assert x1 - x0 == pytest.approx((fleet.geofence.x_max - fleet.geofence.x_min - 0.4) / 0.04)
    # drones put where `arena_placement` says pass the check; the shipped positions (map origin 0,0) do not
    starts = [("cf1", 0.0, 0.0, 90.0)]
    ((_, ax, ay, yaw),) = arena_placement(tr, starts)
    entry = replace(centred.drones[0], initial_xyz_m=(ax, ay, 0.0), initial_yaw_deg=yaw)
    ok = replace(centred, drones=(entry,))
    (pose,) = fleet_start_poses(ok, grid, 0.4)
    assert pose[1:3] == pytest.approx((0.0, 0.0), abs=1e-9) and pose[3] == pytest.approx(90.0)
    far = replace(entry, initial_xyz_m=(1.9, 1.9, 0.0))
    with pytest.raises(SwarmError, match="cf1"):
        fleet_start_poses(replace(centred, drones=(far,)), grid, 0.4)
