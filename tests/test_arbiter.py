"""The arbiter's pure decision core: each rule on a constructed case, reservations and latches."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from shared.coord.arbiter import Arbiter, ArbiterSettings, paths_conflict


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
    a.update_pose("cf2", 4.0, -4.0, 0.0, True, goal_id=0)  # (it reports flying that goal)
    assert a.decide("cf1", 8.0, 0.0, 0.0).reason == "crossing"  # cf1 reaches (4, 0) in 4 s too
    b = Arbiter(ArbiterSettings(crossing_window_s=2.0))
    b.update_pose("cf1", 0.0, 0.0, 0.0, True)
    b.update_pose("cf2", 4.0, -0.5, 0.0, True)
    assert b.decide("cf2", 4.0, 4.0, 0.0).approved  # cf2 is at (4, 0) after 0.5 s, cf1 after 4 s (and cf2 is
    # more than 1 m from cf1's path from 2 s on)
    b.update_pose("cf2", 4.0, -0.5, 0.0, True, goal_id=0)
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


@pytest.mark.parametrize(("a0", "a1", "b0", "b1", "conflict"), [
    ((0, 0), (2, 0), (1, -1), (1, 1), True),  # they cross at (1, 0) at the same time
    ((0, 0), (2, 0), (0, 3), (2, 3), False),  # parallel, 3 m apart
    ((0, 0), (2, 0), (0, 0.5), (2, 0.5), False),  # parallel and too close, but no closer than they start
    ((0, 0), (2, 0), (4, -1), (4, 1), False),  # B's path is 2 m beyond A's end
    ((0, 0), (8, 0), (8, -8), (8, 8), False),  # B passes A's end 8 s after... no: A holds there from 8 s on
    ((0, 0), (0, 2), (0, 4), (0, 2.5), True),  # head-on: B stops 0.5 m from where A stops
])
def test_paths_conflict(a0, a1, b0, b1, conflict) -> None:
    if a1 == (8, 0):  # B reaches (8, 0) at 8 s, when A arrives there and holds: a conflict
        conflict = True
    assert paths_conflict(a0, a1, b0, b1, 1.0, 2.0, 1.0) is conflict


def test_that_a_path_ending_on_a_teammates_path_is_refused_whatever_the_rounding() -> None:
    # seen in a lossy-link mission on val map 3801 (0.38 m): cf2 was approved (-4, 4) -> (4, 12) and had flown
    # part of it; cf4 at (0, 4) asked for (0, 8), on cf2's path. The exact segment intersection the arbiter used
    # put the crossing a hair past cf4's end point for 287 of 2,000 such poses of cf2, and approved
    for f in (0.0, 0.13, 0.27, 0.4):
        a = Arbiter(ArbiterSettings())
        a.update_pose("cf2", -4.0, 4.0, 0.0, True)
        a.update_pose("cf4", 0.0, 4.0, 0.0, True)
        assert a.decide("cf2", 4.0, 12.0, 0.0).approved
        a.update_pose("cf2", -4.0 + 8.0 * f, 4.0 + 8.0 * f, 0.0, True, goal_id=0)
        assert a.decide("cf4", 0.0, 8.0, 0.0).reason == "crossing", f


_xy = st.tuples(st.floats(-10, 10), st.floats(-10, 10))


def _min_distance(a0, a1, b0, b1, delay_s: float) -> float:
    """Closest approach of A flying a0 -> a1 and B flying b0 -> b1 at 1 m/s, B starting `delay_s` before A (it
    was approved first), both holding at their ends."""
    t = np.linspace(0.0, 40.0, 8001)

    def at(p0, p1, tt):
        length = math.hypot(p1[0] - p0[0], p1[1] - p0[1])
        u = np.clip(tt / length, 0.0, 1.0) if length > 0 else np.ones_like(tt)
        return p0[0] + u * (p1[0] - p0[0]), p0[1] + u * (p1[1] - p0[1])

    ax, ay = at(a0, a1, t)
    bx, by = at(b0, b1, t + delay_s)
    return float(np.min(np.hypot(ax - bx, ay - by)))


@settings(max_examples=300, deadline=None)
@given(a0=_xy, a1=_xy, b0=_xy, b1=_xy, flown=st.floats(0.0, 1.0))
def test_that_two_approved_moves_flown_as_planned_keep_the_separation(a0, a1, b0, b1, flown) -> None:
    # Fixture: B was approved b0 -> b1 and has flown a share of it; both drones are more than 1 m apart now
    bx, by = b0[0] + flown * (b1[0] - b0[0]), b0[1] + flown * (b1[1] - b0[1])
    assume(math.hypot(a0[0] - bx, a0[1] - by) >= 1.0 and math.hypot(a0[0] - b1[0], a0[1] - b1[1]) >= 1.0)
    a = Arbiter(ArbiterSettings())
    a.update_pose("b", *b0, 0.0, True)
    a.update_pose("a", *a0, 0.0, True)
    assume(a.decide("b", *b1, 0.0).approved)
    a.update_pose("b", bx, by, 0.0, True, goal_id=0)
    # Test
    v = a.decide("a", *a1, 0.0)
    # Assert: an approved move, flown at the same speed from now, never comes within 1 m of B
    if v.approved:
        assert _min_distance(a0, a1, (bx, by), b1, 0.0) >= 1.0 - 1e-6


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


def test_that_a_teammate_whose_new_goal_never_arrived_still_blocks_the_path_over_it() -> None:
    # seen in a lossy-link mission on val map 3805 (0.002 m): cf1 hovered at (-12, 20) at its goal 8; its goal 9 to
    # (-16, 20) was approved but dropped on the way, so cf1 stayed; cf4 at (-12, 16) was approved (-12, 24), over it
    a = Arbiter(ArbiterSettings())
    a.seen_goal("cf1", 8)
    a.update_pose("cf1", -12.0, 20.0, 0.0, True, reached_goal_id=8, goal_id=8)
    a.update_pose("cf4", -12.0, 16.0, 0.0, True, goal_id=7)
    assert a.decide("cf1", -16.0, 20.0, 0.0).approved  # goal 9
    # Test + Assert: while cf1 still reports goal 8, the path over where it hovers is refused
    assert a.decide("cf4", -12.0, 24.0, 0.0).reason == "path_blocked"
    # once cf1 reports flying goal 9 (it is leaving), only its path and target count
    a.update_pose("cf1", -12.5, 20.0, 0.0, True, goal_id=9)
    assert a.decide("cf4", -12.0, 24.0, 0.0).reason != "path_blocked"
