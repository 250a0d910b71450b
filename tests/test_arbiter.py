"""The arbiter's pure decision core: each rule on a constructed case, reservations and latches."""

from __future__ import annotations

import math

import pytest

from shared.coord.arbiter import Arbiter, ArbiterSettings, segment_intersection


def arbiter(**kw) -> Arbiter:
    a = Arbiter(ArbiterSettings(**kw))
    a.update_pose("cf1", 0.0, 0.0, 0.0, True)
    a.update_pose("cf2", 10.0, 0.0, math.pi, True)
    return a


def test_that_a_free_viewpoint_is_approved_and_reserved() -> None:
    a = arbiter()
    v = a.decide("cf1", 4.0, 0.0, 0.5)
    assert v.approved and (v.x_m, v.y_m, v.yaw_rad, v.goal_id) == (4.0, 0.0, 0.5, 0)
    assert a.targets["cf1"] == (4.0, 0.0)


def test_that_the_same_viewpoint_is_refused_to_a_second_drone_with_a_hold_at_its_pose() -> None:
    a = arbiter()
    assert a.decide("cf1", 5.0, 4.0, 0.0).approved
    v = a.decide("cf2", 5.0, 4.0, 1.0)
    assert not v.approved and v.reason == "occupied"
    assert (v.x_m, v.y_m, v.yaw_rad) == (10.0, 0.0, math.pi)  # hold where cf2 is


def test_that_a_target_closer_than_the_separation_to_another_drone_is_refused() -> None:
    a = arbiter(min_separation_m=1.0)
    assert a.decide("cf1", 9.5, 0.0, 0.0).reason == "occupied"
    assert a.decide("cf1", 8.9, 0.0, 0.0).approved


def test_that_paths_crossing_at_the_same_time_are_refused_but_not_when_far_apart_in_time() -> None:
    a = Arbiter(ArbiterSettings(crossing_window_s=2.0))
    a.update_pose("cf1", 0.0, 0.0, 0.0, True)
    a.update_pose("cf2", 4.0, -4.0, 0.0, True)
    assert a.decide("cf2", 4.0, 4.0, 0.0).approved  # cf2 flies north through (4, 0) in 4 s
    assert a.decide("cf1", 8.0, 0.0, 0.0).reason == "crossing"  # cf1 reaches (4, 0) in 4 s too
    b = Arbiter(ArbiterSettings(crossing_window_s=2.0))
    b.update_pose("cf1", 0.0, 0.0, 0.0, True)
    b.update_pose("cf2", 4.0, -1.0, 0.0, True)
    assert b.decide("cf2", 4.0, 4.0, 0.0).approved  # cf2 is at (4, 0) after 1 s, cf1 after 4 s
    assert b.decide("cf1", 8.0, 0.0, 0.0).approved


def test_that_the_geofence_refuses_goals_outside() -> None:
    a = arbiter(fence_m=(-1.0, -1.0, 20.0, 5.0))
    assert a.decide("cf1", 4.0, 6.0, 0.0).reason == "geofence"
    assert a.decide("cf1", 4.0, 4.0, 0.0).approved


def test_that_an_unknown_or_landed_drone_gets_no_goal() -> None:
    a = arbiter()
    assert a.decide("cf9", 1.0, 1.0, 0.0).reason == "no_state"
    a.update_pose("cf1", 0.0, 0.0, 0.0, False)
    assert a.decide("cf1", 1.0, 1.0, 0.0).reason == "no_state"


def test_that_arrival_releases_the_reservation() -> None:
    a = arbiter()
    v = a.decide("cf1", 5.0, 4.0, 0.0)
    a.update_pose("cf1", 5.0, 4.0, 0.0, True, reached_goal_id=v.goal_id)
    assert "cf1" not in a.targets
    # the drone itself now stands there, so the spot stays taken by its position
    assert a.decide("cf2", 5.0, 4.0, 0.0).reason == "occupied"
    assert a.decide("cf2", 5.0, 8.0, 0.0).approved


def test_that_estop_and_landing_latch_and_estop_wins() -> None:
    a = arbiter()
    a.latch("landing")
    assert a.decide("cf1", 4.0, 0.0, 0.0).reason == "landing"
    a.latch("estop")
    a.latch("landing")
    assert a.latched == "estop" and a.decide("cf1", 4.0, 0.0, 0.0).reason == "estop"
    with pytest.raises(ValueError, match="unknown latch"):
        a.latch("party")


def test_that_goal_ids_count_up_per_drone_and_verdicts_are_counted() -> None:
    a = arbiter()
    ids = [a.decide("cf1", 4.0, float(i), 0.0).goal_id for i in range(3)]
    assert ids == [0, 1, 2] and a.decide("cf2", 9.0, 3.0, 0.0).goal_id == 0
    assert a.counts["approved"] == 4


@pytest.mark.parametrize(("a0", "a1", "b0", "b1", "hit"), [
    ((0, 0), (2, 0), (1, -1), (1, 1), (1.0, 0.0)),
    ((0, 0), (2, 0), (0, 1), (2, 1), None),  # parallel
    ((0, 0), (2, 0), (3, -1), (3, 1), None),  # beyond the end
    ((0, 0), (2, 0), (0, 0), (0, 2), None),  # touching only at both starts
])
def test_segment_intersection(a0, a1, b0, b1, hit) -> None:
    got = segment_intersection(a0, a1, b0, b1)
    assert got == hit if hit is None else got == pytest.approx(hit)


def test_that_a_lost_drone_frees_its_target_stays_an_obstacle_and_gets_no_goal() -> None:
    # Fixture: cf1 reserved a target, then its link was lost where it hovers (0, 0)
    a = arbiter()
    assert a.decide("cf1", 5.0, 4.0, 0.0).approved
    # Test
    a.update_pose("cf1", 0.0, 0.0, 0.0, False, lost=True)
    # Assert: its target is free for cf2, its last pose is not, and it is approved nothing
    assert a.decide("cf2", 5.0, 4.0, 0.0).approved
    assert a.decide("cf2", 0.5, 0.0, 0.0).reason == "occupied"
    assert a.decide("cf1", 2.0, 0.0, 0.0).reason == "lost"


def test_that_a_path_over_a_hovering_or_arriving_teammate_is_blocked_but_one_leaving_it_is_not() -> None:
    a = Arbiter(ArbiterSettings(min_separation_m=1.0))
    a.update_pose("cf1", 0.0, 0.0, 0.0, True)
    a.update_pose("cf2", 4.0, 0.5, 0.0, True)  # hovers with no reservation, 0.5 m off cf1's line
    assert a.decide("cf1", 8.0, 0.0, 0.0).reason == "path_blocked"
    assert a.decide("cf1", 8.0, -1.5, 0.0).approved  # passes it 1.3 m away
    b = Arbiter(ArbiterSettings(min_separation_m=1.0))
    b.update_pose("cf1", 0.0, 0.0, 0.0, True)
    b.update_pose("cf2", 4.0, -4.0, 0.0, True)
    assert b.decide("cf2", 4.0, 0.2, 0.0).approved  # cf2 will hold 0.2 m from cf1's line
    assert b.decide("cf1", 8.0, 0.0, 0.0).reason == "path_blocked"
    c = Arbiter(ArbiterSettings(min_separation_m=1.0))
    c.update_pose("cf1", 0.0, 0.0, 0.0, True)
    c.update_pose("cf2", 0.5, 0.5, 0.0, True)  # already too close: moving apart is allowed, closer is not
    assert c.decide("cf1", -4.0, -4.0, 0.0).approved
    c.targets.clear()
    assert c.decide("cf1", 4.0, 0.0, 0.0).reason == "path_blocked"


def test_closest_approach_of_a_path_to_a_point() -> None:
    from shared.coord.arbiter import passes_closer

    assert passes_closer((0.0, 0.0), (8.0, 0.0), (4.0, 0.9), 1.0)
    assert not passes_closer((0.0, 0.0), (8.0, 0.0), (4.0, 1.1), 1.0)
    assert not passes_closer((0.0, 0.0), (8.0, 0.0), (-0.5, 0.0), 1.0)  # behind the start
    assert passes_closer((0.0, 0.0), (8.0, 0.0), (8.5, 0.0), 1.0)  # ends 0.5 m from it
    assert not passes_closer((0.0, 0.0), (0.0, 0.0), (0.0, 0.0), 1.0)  # no move
