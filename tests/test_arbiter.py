"""The arbiter's pure decision core: each rule on a constructed case, reservations and latches."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from shared.coord.arbiter import Arbiter, ArbiterSettings, paths_conflict
from shared.coord.orphans import OrphanPolicy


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


# ---------------------------------------------------------------- orphan policy and start-up gate (injected clock)
def _orphan_landed(p: OrphanPolicy, t: float = 0.0) -> None:
    lost = {"cf2": "no heartbeat for 2.6 s"}
    assert p.step(t, lost, True, {"cf2": "flying"}, {"cf2": (5.0, 5.0)}, {}) == []
    acts = p.step(t + 2.0, lost, True, {"cf2": "flying"}, {"cf2": (5.0, 5.0)}, {})
    assert [(a.agent, a.kind) for a in acts] == [("cf2", "land")] and acts[0].reason.startswith("orphan landing")


def test_that_a_landed_orphan_takes_off_again_once_its_planner_is_back_and_steady() -> None:
    p = OrphanPolicy(land_after_s=2.0, steady_s=1.5, retry_s=2.0)
    _orphan_landed(p)
    pos = {"cf2": (5.0, 5.0)}
    lost = {"cf2": "no heartbeat"}
    assert p.step(3.0, lost, True, {"cf2": "landing"}, pos, {}) == []  # still lost: nothing
    assert p.step(5.0, {}, True, {"cf2": "landed"}, pos, {}) == []  # back: the steady clock starts
    assert p.step(5.2, lost, True, {"cf2": "landed"}, pos, {}) == []  # lost again: the clock starts over
    assert p.step(6.0, {}, True, {"cf2": "landed"}, pos, {}) == []
    assert p.step(7.4, {}, True, {"cf2": "landed"}, pos, {}) == []  # 1.4 s < steady_s
    acts = p.step(7.5, {}, True, {"cf2": "landed"}, pos, {})
    assert [(a.agent, a.kind) for a in acts] == [("cf2", "takeoff")] and acts[0].reason.startswith("re-take-off")
    assert p.step(8.0, {}, True, {"cf2": "landed"}, pos, {}) == []  # once
    assert [a.kind for a in p.step(9.5, {}, True, {"cf2": "landed"}, pos, {})] == ["takeoff"]  # not taken up: again
    assert p.step(10.0, {}, True, {"cf2": "takeoff"}, pos, {}) == []
    assert p.step(20.0, {}, True, {"cf2": "flying"}, pos, {}) == [] and not p.landed  # flying again, forgotten
    _orphan_landed(p, 30.0)  # a second loss lands it again


def test_that_a_landed_orphan_waits_while_it_lands_or_a_teammate_is_over_its_spot_and_never_after_an_estop() -> None:
    p = OrphanPolicy(land_after_s=2.0, steady_s=1.0, clear_m=1.0)
    _orphan_landed(p)
    modes = {"cf2": "landing", "cf1": "flying"}
    pos = {"cf2": (5.0, 5.0), "cf1": (5.5, 5.0)}
    assert p.step(3.0, {}, True, modes, pos, {}) == []
    assert p.step(5.0, {}, True, modes, pos, {}) == []  # still landing
    modes["cf2"] = "landed"
    assert p.step(5.1, {}, True, modes, pos, {}) == []  # cf1 hovers 0.5 m from its spot
    pos["cf1"] = (0.0, 5.0)
    assert p.step(5.2, {}, True, modes, pos, {"cf1": (10.0, 5.0)}) == []  # cf1's path passes over it
    assert p.step(5.3, {}, True, modes, pos, {"cf1": (4.5, 5.0)}) == []  # cf1 flies to 0.5 m from it
    assert p.step(5.4, {}, True, modes, pos, {"cf1": (0.0, 0.0)}) != []  # clear: up it goes
    q = OrphanPolicy(land_after_s=2.0, steady_s=1.0)
    _orphan_landed(q)
    assert q.step(5.0, {}, True, {"cf2": "landed"}, {"cf2": (5.0, 5.0)}, {}, latched="landing") == []
    assert q.step(6.0, {}, True, {"cf2": "landed"}, {"cf2": (5.0, 5.0)}, {}, complete=True) == []
    assert q.step(7.0, {}, True, {"cf2": "estop"}, {"cf2": (5.0, 5.0)}, {}) == []
    assert q.step(9.0, {}, True, {"cf2": "landed"}, {"cf2": (5.0, 5.0)}, {}) == [] and not q.landed  # e-stop: final


def test_that_nobody_is_landed_while_no_planner_at_all_is_heard() -> None:
    p = OrphanPolicy(land_after_s=2.0)
    lost = {"cf1": "token gone", "cf2": "token gone"}
    modes = {"cf1": "flying", "cf2": "flying"}
    for t in (0.0, 1.0, 3.0, 10.0):
        assert p.step(t, lost, False, modes, {}, {}) == []
    assert p.step(11.0, lost, True, modes, {}, {}) == []  # heard again: the orphan clocks start now
    assert {a.agent for a in p.step(13.0, lost, True, modes, {}, {})} == {"cf1", "cf2"}


def test_that_the_start_up_gate_opens_after_settling_on_a_fresh_mission_but_waits_for_a_drone_flying_a_goal() -> None:
    from shared.coord.arbiter import StartupGate

    fresh = StartupGate(settle_s=1.0, max_wait_s=10.0)
    for t in (0.0, 0.5, 0.9):  # every drone taking off, or hovering after take-off, with no goal yet
        fresh.on_state("cf1", True, False, t, goal_id=-1)
        fresh.on_state("cf2", False, False, t, goal_id=-1)
        assert not fresh.check(t)
    assert fresh.check(1.0)  # after settle_s, not max_wait_s
    restarted = StartupGate(settle_s=1.0, max_wait_s=10.0)
    restarted.on_state("cf1", True, False, 0.0, goal_id=7)  # flying a goal this arbiter never saw
    restarted.on_state("cf2", True, True, 0.0, goal_id=3)
    assert not restarted.check(1.0) and not restarted.check(5.0)
    restarted.on_state("cf1", True, True, 5.5, goal_id=7)  # arrived
    assert restarted.check(5.5)
    late = StartupGate(settle_s=1.0, max_wait_s=10.0)
    late.on_state("cf1", True, False, 0.0, goal_id=7)
    assert not late.check(9.9) and late.check(10.0)


def test_that_a_restarted_arbiter_takes_a_drone_it_first_hears_landed_as_its_orphan_landing() -> None:
    p = OrphanPolicy(steady_s=1.0)
    p.on_first_state("cf1", "flying", 0.0)
    p.on_first_state("cf2", "landed", 0.0)
    modes = {"cf1": "flying", "cf2": "landed"}
    pos = {"cf1": (0.0, 0.0), "cf2": (5.0, 5.0)}
    assert p.step(0.5, {}, True, modes, pos, {}) == []
    assert [(a.agent, a.kind) for a in p.step(1.5, {}, True, modes, pos, {})] == [("cf2", "takeoff")]


def test_that_the_take_off_order_is_backward_compatible_and_never_comes_with_a_landing() -> None:
    import msgpack
    from pydantic import ValidationError

    from shared.msgs.codec import decode
    from shared.msgs.models import Goal, Header

    hdr = Header(sender="arbiter-main", seq=1, t_mono_ns=1, t_wall_ns=1)
    old = Goal(hdr=hdr, agent="cf2", goal_id=0, x_m=1.0, y_m=2.0, z_m=0.0, yaw_rad=0.0, intent_seq=0, land=True)
    fields = old.model_dump(mode="python")
    del fields["takeoff"]  # what an older arbiter sends
    back = decode(msgpack.packb(fields, use_bin_type=True), Goal)
    assert back is not None and back.land and not back.takeoff
    with pytest.raises(ValidationError, match="both land and take off"):
        Goal(hdr=hdr, agent="cf2", goal_id=0, x_m=1.0, y_m=2.0, z_m=0.0, yaw_rad=0.0, intent_seq=0, land=True,
             takeoff=True)


def test_that_a_take_off_the_bridge_never_takes_up_is_asked_at_most_max_tries_times() -> None:
    p = OrphanPolicy(steady_s=1.0, retry_s=2.0, max_tries=3)
    _orphan_landed(p)
    here = {"cf2": (5.0, 5.0)}
    asked = [t for t in range(3, 30) if p.step(float(t), {}, True, {"cf2": "landed"}, here, {})]
    assert asked == [4, 6, 8]  # back (heard) from 3 s, steady from 4 s, then every retry_s, three times


def test_that_the_bounding_box_test_skips_only_pairs_the_full_check_finds_clear(monkeypatch) -> None:
    from shared.coord import arbiter

    rng = np.random.default_rng(21)
    cases = [tuple(tuple(p) for p in rng.uniform(0, 12, (4, 2)) * rng.choice([0.3, 1.0, 3.0])) for _ in range(3000)]
    fast = [paths_conflict(*c, 1.0, 2.0, 1.0) for c in cases]
    monkeypatch.setattr(arbiter, "_box_gap", lambda *_: 0.0)  # never skip: every pair priced point by point
    full = [paths_conflict(*c, 1.0, 2.0, 1.0) for c in cases]
    assert fast == full
    assert 100 < sum(full) < 2900  # both outcomes are exercised
