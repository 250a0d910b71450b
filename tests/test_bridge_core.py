"""The radio bridge's pure decision core: goals into the arena, link loss, battery, mission end, watchdog."""

from __future__ import annotations

import itertools
import math
from dataclasses import replace
from pathlib import Path

import pytest

from services.bridge_cf.fleet import load_fleet
from services.bridge_cf.placement import arena_placement, centred_origin, fleet_start_poses, map_fence
from services.fleet.core import EVENTS_KEPT, RECONNECT_FIRST_S, RECONNECT_MAX_S, Backoff, FleetCore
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


def test_that_a_closed_link_stays_lost_until_it_is_reopened() -> None:
    core, t = _flying()
    core.on_link_lost("cf1", "radio gone", t)
    core.on_sample("cf1", 0.0, 0.0, 0.5, 0.0, 4.0, t + 0.1)  # a late sample
    assert core.state_of("cf1", t + 0.1).mode == "lost"


def test_that_the_reconnect_back_off_starts_at_half_a_second_and_doubles_to_four() -> None:
    assert [Backoff().delay_s(k) for k in range(6)] == [0.5, 1.0, 2.0, 4.0, 4.0, 4.0]
    assert Backoff().delay_s(10_000) == 4.0 and (RECONNECT_FIRST_S, RECONNECT_MAX_S) == (0.5, 4.0)


def test_that_a_closed_link_is_reopened_with_back_off_and_the_drone_rejoins_without_a_new_take_off() -> None:
    # Fixture: cf1 flies goal 3, then cflib closes its link
    core, t = _flying()
    assert core.on_goal("cf1", 10.0, 0.0, 0.0, 3, t) == ""
    (go,) = core.tick(t)["cf1"]
    core.on_link_lost("cf1", "udp: connection refused", t + 0.1)
    # Test + Assert: the first attempt 0.5 s after the loss, one at a time; each failure doubles the wait to 4 s
    assert core.reconnects_due(t + 0.59) == [] and core.reconnects_due(t + 0.6) == ["cf1"]
    assert core.reconnects_due(t + 10.0) == []  # the attempt is still under way
    tries = [t + 0.6]
    for _ in range(4):
        core.on_reconnect_failed("cf1", "connection refused", tries[-1] + 0.2)
        wait = core.backoff.delay_s(core.drones["cf1"].reopen_failures)
        assert core.reconnects_due(tries[-1] + 0.2 + wait - 0.01) == []
        assert core.reconnects_due(tries[-1] + 0.2 + wait) == ["cf1"]
        tries.append(tries[-1] + 0.2 + wait)
    assert [round(b - a - 0.2, 6) for a, b in itertools.pairwise(tries)] == [1.0, 2.0, 4.0, 4.0]
    assert core.state_of("cf1", tries[-1]).mode == "lost" and core.tick(tries[-1] + 0.1) == {}
    back = tries[-1] + 0.3
    assert core.on_link_back("cf1", back) == []  # no arming, no take-off: it is still in the air
    assert core.state_of("cf1", back).mode == "lost"  # until its telemetry is in
    # the firmware finished the go_to and hovers at its end: the next sample brings it back, at its goal
    assert core.on_sample("cf1", go.x_m, go.y_m, 0.5, 0.0, 4.0, back + 0.05) == []
    st = core.state_of("cf1", back + 0.05)
    assert st.mode == "flying" and st.at_goal and st.goal_id == 3
    core.tick(back + 0.06)
    assert core.state_of("cf1", back + 0.06).goal_id == 3  # reached: kept
    assert core.on_goal("cf1", 0.0, 0.0, 0.0, 4, back + 0.1) == ""  # its planner plans for it again
    assert [c.kind for c in core.tick(back + 0.1)["cf1"]] == ["go_to"]
    assert core.drones["cf1"].reconnects == 1 and core.reconnects_due(back + 60.0) == []
    assert any("link reopened" in e[2] for e in core.events)


def test_that_a_go_to_the_link_lost_is_dropped_after_rejoining_so_the_planner_asks_again() -> None:
    # Fixture: goal 5 sent, and the link closes before the drone heard it (it hovers where it was)
    core, t = _flying()
    assert core.on_goal("cf1", 10.0, 0.0, 0.0, 5, t) == ""
    (go,) = core.tick(t)["cf1"]
    core.on_link_lost("cf1", "udp: connection refused", t + 0.05)
    core.reconnects_due(t + 0.6)
    core.on_link_back("cf1", t + 0.7)
    core.on_sample("cf1", 0.0, 0.0, 0.5, 0.0, 4.0, t + 0.75)
    # Test + Assert: while the go_to's time runs, goal 5 stands (it may be on its way); then it is dropped
    assert core.state_of("cf1", t + 0.8).goal_id == 5
    done = t + go.duration_s + 0.01
    core.on_sample("cf1", 0.0, 0.0, 0.5, 0.0, 4.0, done - 0.02)
    assert core.tick(done) == {}  # never re-flown on its own: its reservation went with the link
    st = core.state_of("cf1", done)
    assert (st.mode, st.goal_id, st.at_goal) == ("flying", -1, False)
    assert any("goal 5 not reached" in e[2] for e in core.events)
    assert core.on_goal("cf1", 10.0, 0.0, 0.0, 6, done) == "" and core.tick(done)["cf1"][0].kind == "go_to"


def test_that_a_telemetry_timeout_alone_is_not_reopened_and_a_landed_drone_is_not_either() -> None:
    core, t = _flying()
    core.tick(t + core.fleet.telemetry_timeout_s + 0.1)  # silent, but cflib kept the link open
    assert core.state_of("cf1", t + 2.0).mode == "lost" and core.reconnects_due(t + 10.0) == []
    landed, t2 = _flying()
    landed.land_all(t2)
    down = t2 + landed.fleet.flight.land_s + 0.1
    landed.on_sample("cf1", 0.0, 0.0, 0.0, 0.0, 4.0, down - 0.05)
    landed.tick(down)
    landed.on_link_lost("cf1", "closed at the end", t2 + 5.0)
    assert landed.reconnects_due(t2 + 10.0) == [] and landed.closed_links() == []


def test_that_an_estop_given_while_the_link_was_closed_is_sent_when_it_comes_back() -> None:
    core, t = _flying()
    core.on_link_lost("cf1", "radio gone", t)
    assert "cf1" not in core.emergency_stop(t + 0.2)  # nothing reaches it now
    assert core.reconnects_due(t + 0.5) == ["cf1"]  # reopened all the same: it may still be flying
    assert [c.kind for c in core.on_link_back("cf1", t + 0.7)] == ["emergency_stop"]
    core.on_sample("cf1", 0.0, 0.0, 0.5, 0.0, 4.0, t + 0.75)
    assert core.state_of("cf1", t + 0.75).mode == "estop"


def test_that_a_drone_back_after_land_all_or_lost_in_its_landing_lands_and_one_lost_in_take_off_finishes_it() -> None:
    core, t = _flying()
    core.on_link_lost("cf1", "radio gone", t)
    assert core.land_all(t + 0.1) == {"cf1": []}  # cannot be told now
    core.on_link_back("cf1", t + 1.0)
    assert [c.kind for c in core.on_sample("cf1", 0.0, 0.0, 0.5, 0.0, 4.0, t + 1.05)] == ["land"]
    assert core.state_of("cf1", t + 1.05).mode == "landing"
    # lost while landing (its land command may never have arrived): asked to land again when it is back
    down, t2 = _flying()
    assert [c.kind for c in down.land("cf1", t2)] == ["land"]
    down.on_link_lost("cf1", "radio gone", t2 + 0.01)
    down.on_link_back("cf1", t2 + 1.0)
    assert [c.kind for c in down.on_sample("cf1", 0.0, 0.0, 0.5, 0.0, 4.0, t2 + 1.05)] == ["land"]
    # lost during its take-off: the firmware goes on with it; back in `takeoff`, flying once its time is up
    up = FleetCore(load_fleet(FLEET), ("cf1",))
    up.on_connected("cf1", 0.0)
    up.on_link_lost("cf1", "radio gone", 0.5)
    up.on_link_back("cf1", 1.0)
    up.on_sample("cf1", 0.0, 0.0, 0.4, 0.0, 4.0, 1.05)
    assert up.state_of("cf1", 1.05).mode == "takeoff"
    done = up.fleet.flight.takeoff_s + 0.01
    up.on_sample("cf1", 0.0, 0.0, 0.5, 0.0, 4.0, done - 0.05)
    up.tick(done)
    assert up.state_of("cf1", done).mode == "flying"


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


def _landed_by_the_arbiter() -> tuple[FleetCore, float]:
    core, t = _flying()
    assert [c.kind for c in core.land("cf1", t)] == ["land"]
    end = t + core.fleet.flight.land_s + 0.1
    core.on_sample("cf1", 0.0, 0.0, 0.0, 0.0, 4.0, end - 0.05)
    core.tick(end)
    assert core.state_of("cf1", end).mode == "landed"
    assert core.on_goal("cf1", 1.0, 1.0, 0.0, 9, end) == "retired"
    return core, end


def test_that_a_drone_the_arbiter_landed_takes_off_again_on_its_order_and_takes_goals_again() -> None:
    core, t = _landed_by_the_arbiter()
    cmds = core.take_off_again("cf1", t)
    assert [c.kind for c in cmds] == ["arm", "takeoff"] and cmds[1].z_m == core.fleet.flight.height_m
    st = core.state_of("cf1", t)
    assert st.mode == "takeoff" and st.goal_id == -1 and not st.at_goal
    assert core.take_off_again("cf1", t + 0.1) == []  # only from landed
    up = t + core.fleet.flight.takeoff_s + 0.1
    core.on_sample("cf1", 0.0, 0.0, 0.5, 0.0, 4.0, up - 0.05)
    core.tick(up)
    assert core.state_of("cf1", up).mode == "flying"
    assert core.on_goal("cf1", 10.0, 5.0, 0.0, 10, up) == ""
    assert [c.kind for c in core.tick(up)["cf1"] if c.kind != "watchdog"] == ["go_to"]


def test_that_an_estopped_or_land_all_or_mission_complete_drone_never_takes_off_again() -> None:
    core, t = _landed_by_the_arbiter()
    core.emergency_stop(t)
    assert core.take_off_again("cf1", t + 1.0) == [] and core.state_of("cf1", t + 1.0).mode == "estop"
    core, t = _landed_by_the_arbiter()
    core.land_all(t)
    assert core.take_off_again("cf1", t + 1.0) == []
    core, t = _landed_by_the_arbiter()
    core.mission_complete(t)
    assert core.take_off_again("cf1", t + 1.0) == []
    assert "take-off again refused: mission complete" in [w for _, _, w in core.events]
    flying, t = _flying()
    assert flying.take_off_again("cf1", t) == []  # not landed: nothing


def test_that_a_restarted_bridge_resumes_a_drone_where_it_is_without_a_take_off() -> None:
    core = FleetCore(load_fleet(FLEET), ("cf1",))
    assert core.resume("cf1", "flying", 0.4, -0.2, 0.5, 0.0, 12.5, 0.0) == []  # no arming, no take-off
    st = core.state_of("cf1", 0.0)
    assert st.mode == "flying" and st.goal_id == -1 and st.path_m == 12.5
    assert st.x_m == pytest.approx(10.0) and st.y_m == pytest.approx(5.0)
    assert core.on_goal("cf1", 0.0, 0.0, 0.0, 4, 0.0) == ""  # takes goals at once
    assert [c.kind for c in core.tick(0.0)["cf1"] if c.kind != "watchdog"] == ["go_to"]
    down = FleetCore(load_fleet(FLEET), ("cf1",))
    assert down.resume("cf1", "landed", 0.0, 0.0, 0.0, 0.0, 3.0, 0.0) == []
    assert down.state_of("cf1", 0.0).mode == "landed" and down.airborne() == []
    stopped = FleetCore(load_fleet(FLEET), ("cf1",))
    stopped.resume("cf1", "estop", 0.0, 0.0, 0.0, 0.0, 3.0, 0.0)
    assert stopped.state_of("cf1", 0.0).mode == "estop" and stopped.take_off_again("cf1", 1.0) == []
    landing = FleetCore(load_fleet(FLEET), ("cf1",))
    assert [c.kind for c in landing.resume("cf1", "landing", 0.0, 0.0, 0.3, 0.0, 3.0, 0.0)] == ["land"]
    hovering = FleetCore(load_fleet(FLEET), ("cf1",))
    hovering.resume("cf1", "hovering", 0.0, 0.0, 0.5, 0.0, 3.0, 0.0)
    assert hovering.state_of("cf1", 0.0).mode == "hovering"
    fresh = FleetCore(load_fleet(FLEET), ("cf1",))
    assert [c.kind for c in fresh.resume("cf1", "idle", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)] == ["arm", "takeoff"]


def test_that_a_restarted_radio_bridge_takes_off_only_the_drones_its_estimates_put_on_the_ground() -> None:
    core = FleetCore(load_fleet(FLEET), ("cf1", "cf2"))
    core.on_sample("cf1", 0.3, 0.1, 0.48, 0.2, 4.0, 0.0)  # hovering at flight height (0.5 m)
    core.on_sample("cf2", 0.0, 0.0, 0.01, 0.0, 4.0, 0.0)  # on the ground
    assert core.in_the_air("cf1") and not core.in_the_air("cf2")
    assert core.start("cf1", 0.1) == []  # no arming, no take-off
    assert [c.kind for c in core.start("cf2", 0.1)] == ["arm", "takeoff"]
    st = core.state_of("cf1", 0.1)
    assert st.mode == "flying" and st.goal_id == -1 and st.z_m == pytest.approx(0.48 / core.fleet.transform.scale)
    assert core.on_goal("cf1", 1.0, 1.0, 0.0, 5, 0.2) == ""  # takes goals at once
    fresh = FleetCore(load_fleet(FLEET), ("cf1",))
    assert [c.kind for c in fresh.start("cf1", 0.0)] == ["arm", "takeoff"]  # no estimate: a fresh start


def test_that_a_drone_counts_as_landed_only_once_its_estimate_is_low_and_still_after_its_landing() -> None:
    core, t = _flying()
    core.land_all(t)
    end = t + core.fleet.flight.land_s
    assert core.not_down(t)["cf1"].startswith("landing, z 0.50 m")
    core.on_sample("cf1", 0.0, 0.0, 0.3, 0.0, 4.0, end - 0.2)
    core.tick(end + 0.01)  # the landing's time is up, but the drone is still 30 cm up
    assert core.state_of("cf1", end + 0.01).mode == "landed" and "cf1" in core.not_down(end + 0.01)
    core.on_sample("cf1", 0.0, 0.0, 0.08, 0.0, 4.0, end + 0.1)  # low, still moving down
    core.on_sample("cf1", 0.0, 0.0, 0.0, 0.0, 4.0, end + 0.2)
    assert not core.reports_landed("cf1", end + 0.3)
    core.on_sample("cf1", 0.0, 0.0, 0.001, 0.0, 4.0, end + 0.45)
    assert core.reports_landed("cf1", end + 0.55) and core.not_down(end + 0.55) == {}
    assert not core.reports_landed("cf1", end + 2.0)  # no recent sample: nothing is known
    stopped, t = _flying()
    stopped.emergency_stop(t)
    assert stopped.not_down(t) == {}  # e-stopped: its link may close


def test_that_the_core_keeps_its_last_events_and_counts_them_all() -> None:
    core = FleetCore(load_fleet(FLEET), ("cf1",))
    for i in range(EVENTS_KEPT + 5):
        core._event(float(i), "cf1", f"e{i}")
    assert core.n_events == EVENTS_KEPT + 5 and len(core.events) == EVENTS_KEPT
    assert core.events[0][2] == "e5" and [e[2] for e in core.events_since(EVENTS_KEPT + 3)] == ["e1003", "e1004"]
    assert core.events_since(core.n_events) == []
