"""The safety invariants: separation and geofence from recorded states (the checker, on hand-computed flights and
a hand-written recording) and the arbiter rules that keep them; every mission test checks its own recording with
`tests/safety.py`."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from services.monitor.invariants import check_recording
from services.monitor.recording import Recorder
from shared.coord.arbiter import Arbiter, ArbiterSettings
from shared.coord.invariants import TimedState, encounters, fence_violations, parse_fence, separation
from shared.msgs.codec import encode
from shared.msgs.models import AgentState, Header, Mode

HZ = 20.0


def state(agent: str, t: float, x: float, y: float, mode: Mode = "flying", seq: int = 1) -> TimedState:
    hdr = Header(sender="bridge-sim", seq=seq, t_mono_ns=int(t * 1e9), t_wall_ns=0)
    return TimedState(t, AgentState(hdr=hdr, agent=agent, x_m=x, y_m=y, z_m=1.0, yaw_rad=0.0, mode=mode))


def fly(agent: str, start: tuple[float, float], end: tuple[float, float], t0: float, t1: float,
        phase_s: float = 0.0, mode: Mode = "flying") -> list[TimedState]:
    """States at 20 Hz (first at `t0 + phase_s`) of a straight flight from `start` at t0 to `end` at t1."""
    out = []
    k = 0
    while (t := t0 + phase_s + k / HZ) <= t1 + 1e-9:
        f = (t - t0) / (t1 - t0)
        out.append(state(agent, t, start[0] + f * (end[0] - start[0]), start[1] + f * (end[1] - start[1]), mode, k))
        k += 1
    return out


def test_that_two_drones_crossing_are_closest_when_they_meet_and_violate_only_near_it() -> None:
    # A flies west to east along y=0, B south to north along x=0, both at 1 m/s: they meet at (0, 0) at t=5 s.
    # B's states come half a period after A's, so every comparison needs the other drone interpolated.
    a = fly("cfa", (-5.0, 0.0), (5.0, 0.0), 0.0, 10.0)
    b = fly("cfb", (0.0, -5.0), (0.0, 5.0), 0.0, 10.0, phase_s=0.025)
    sep = separation(a + b, min_separation_m=1.0)
    # distance(t) = sqrt(2) |t - 5|: 0 at A's sample t = 5.0 (B interpolated exactly there)
    assert sep.min_distance_m == pytest.approx(0.0, abs=1e-9)
    assert sep.closest is not None and sep.closest.a == "cfa" and sep.closest.t_s == pytest.approx(5.0)
    # below 1 m while |t - 5| < 1/sqrt(2) = 0.7071 s: A's samples 4.30..5.70 (29), B's 4.325..5.675 (28)
    assert len(sep.violations) == 29 + 28
    assert sep.violations[0].t_s == pytest.approx(4.30) and sep.violations[-1].t_s == pytest.approx(5.70)
    for v in sep.violations:
        assert v.distance_m == pytest.approx(math.sqrt(2) * abs(v.t_s - 5.0), abs=1e-9)
    assert separation(a + b, min_separation_m=0.0).violations == ()
    (enc,) = encounters(sep.violations)  # one close encounter, both drones' samples in it
    assert (enc.a, enc.b, enc.samples) == ("cfa", "cfb", 57) and enc.min_distance_m == sep.min_distance_m
    assert (enc.t_start_s, enc.t_min_s, enc.t_end_s) == pytest.approx((4.30, 5.0, 5.70))
    again = a + b + fly("cfa", (5.0, 0.0), (-5.0, 0.0), 20.0, 30.0) + fly(
        "cfb", (0.0, 5.0), (0.0, -5.0), 20.0, 30.0, phase_s=0.025)  # both fly back 20 s later: a second encounter
    assert [(e.samples, e.t_min_s) for e in encounters(separation(again, 1.0).violations)] == [(57, 5.0), (57, 25.0)]
    # the series: each sample's distance to its nearest teammate, the minimum over time
    # (all but A's first sample, at t=0, before B's first state: B is unknown there; A's last, at t=10 after B's
    # last at 9.975, holds B's last position)
    assert min(d for _t, d in sep.series) == sep.min_distance_m and len(sep.series) == len(a) + len(b) - 1
    assert sep.unknown == 1 and sep.comparisons == len(a) + len(b) - 1


def test_that_the_other_drone_is_interpolated_between_its_samples_not_taken_from_the_nearest_one() -> None:
    # B moves 10 m between two states 1 s apart; A at t=0.5 s is 0.3 m beside B's interpolated position (5, 0):
    # the nearest B state is 5 m away
    b = [state("cfb", 0.0, 0.0, 0.0), state("cfb", 1.0, 10.0, 0.0)]
    a = [state("cfa", 0.5, 5.0, 0.3)]
    sep = separation(a + b, min_separation_m=1.0, max_gap_s=1.0)
    assert sep.closest is not None and (sep.closest.a, sep.closest.b) == ("cfa", "cfb")
    assert sep.min_distance_m == pytest.approx(0.3)
    # with a gap limit below B's 1 s gap, B's position at 0.5 s is unknown: not compared, counted
    short = separation(a + b, min_separation_m=1.0, max_gap_s=0.25)
    assert short.unknown >= 1 and all(v.a != "cfa" for v in short.violations)


def test_that_lost_landed_and_estopped_drones_are_not_counted() -> None:
    a = fly("cfa", (-5.0, 0.0), (5.0, 0.0), 0.0, 10.0)
    for mode in ("lost", "landed", "estop", "idle"):
        b = fly("cfb", (0.0, 0.1), (0.0, 0.1), 0.0, 10.0, mode=mode)  # parked 0.1 m from A's path
        sep = separation(a + b, min_separation_m=1.0)
        assert sep.violations == () and sep.comparisons == 0 and math.isinf(sep.min_distance_m), mode
    # B flies, then its link is lost at t=4 (before A passes at t=5): only the flying part counts
    b = fly("cfb", (0.0, 0.1), (0.0, 0.1), 0.0, 3.99) + fly("cfb", (0.0, 0.1), (0.0, 0.1), 4.0, 10.0, mode="lost")
    sep = separation(a + b, min_separation_m=1.0)
    assert sep.violations == () and sep.min_distance_m == pytest.approx(math.hypot(1.05, 0.1))  # A at t=3.95 s
    # taking off and landing count as airborne
    b = fly("cfb", (0.0, 0.1), (0.0, 0.1), 0.0, 10.0, mode="landing")
    assert len(separation(a + b, min_separation_m=1.0).violations) > 0


def test_that_a_drone_leaving_the_fence_is_reported_while_it_is_outside() -> None:
    fence = parse_fence("0,0,5,5")
    a = fly("cfa", (4.0, 2.0), (6.0, 2.0), 0.0, 2.0)  # crosses x = 5 at t = 1 s
    out = fence_violations(a + fly("cfb", (9.0, 9.0), (9.0, 9.0), 0.0, 2.0, mode="landed"), fence)
    assert [v.agent for v in out] == ["cfa"] * 20  # t = 1.05 .. 2.0; the landed drone outside is not reported
    assert out[0].t_s == pytest.approx(1.05) and out[-1].outside_m == pytest.approx(1.0)
    assert all(v.outside_m == pytest.approx(v.x_m - 5.0) for v in out)
    assert len(fence_violations(a, fence, tolerance_m=0.5)) == 10  # outside by more than 0.5 m: t > 1.5 s
    with pytest.raises(ValueError, match="fence"):
        parse_fence("0,0,5")


def test_that_a_recording_is_checked_like_the_states_it_holds(tmp_path: Path) -> None:
    a = fly("cfa", (-5.0, 0.0), (5.0, 0.0), 0.0, 10.0)
    b = fly("cfb", (0.0, -5.0), (0.0, 5.0), 0.0, 10.0, phase_s=0.025)
    rec = Recorder(tmp_path / "mission.mcap")
    for s in sorted(a + b, key=lambda s: s.t_s):
        rec.write(int(s.t_s * 1e9), 0, f"marvel/m/agent/{s.state.agent}/state", encode(s.state))
    rec.write(1, 0, "marvel/m/agent/cfa/state", b"\xc1 not msgpack")  # refused, counted, not checked
    rec.write(2, 0, "marvel/m/mission", b"\x80")  # not a state key: ignored
    rec.close()
    report = check_recording(tmp_path / "mission.mcap", 1.0, "-5,-4,5,4")
    assert report.samples == len(a) + len(b) and report.rejected == 1 and report.drones == ("cfa", "cfb")
    assert report.min_distance_m == pytest.approx(0.0, abs=1e-9) and len(report.separation_violations) == 57
    assert [v.agent for v in report.fence_violations] == ["cfb"] * 40  # |y| > 4: the first and last second of B
    assert not report.ok and "VIOLATED" in report.summary()
    sent = check_recording(tmp_path / "mission.mcap", 1.0, None, clock="sent")  # the states' own stamps
    assert sent.min_distance_m == pytest.approx(0.0, abs=1e-9) and sent.fence_violations == ()


def test_that_the_arbiter_never_approves_a_move_over_a_hovering_teammate() -> None:
    # seen in a real mission on generated:0 before the `path_blocked` rule: 0.005 m between two drones leapfrogging
    # along a corridor (the lattice's 2-node edges pass straight over the middle node)
    core = Arbiter(ArbiterSettings(min_separation_m=1.0))
    core.update_pose("cfa", 4.0, 0.0, 0.0, True)  # holds at the middle node, at its goal
    core.update_pose("cfb", 0.0, 0.0, 0.0, True)
    v = core.decide("cfb", 8.0, 0.0, 0.0)  # a 2-node edge through (4, 0)
    flight = fly("cfa", (4.0, 0.0), (4.0, 0.0), 0.0, 8.0) + fly("cfb", (0.0, 0.0), (8.0, 0.0), 0.0, 8.0, 0.01)
    assert separation(flight, 1.0).violations != ()  # the move asked for would fly through cfa
    assert not v.approved and v.reason == "path_blocked"
    assert core.decide("cfb", 4.0, 4.0, 0.0).approved  # beside it is fine


def test_that_the_arbiter_never_approves_a_move_through_a_target_where_a_teammate_will_hold() -> None:
    # the mission of tests/test_invariants.py that failed: cf1 is 1 m from its target (0, 8); cf3 at (-4, 8) asks
    # for (4, 8) through it. cf1 gets there 3 s before cf3 (more than the 2 s crossing window), then holds there
    core = Arbiter(ArbiterSettings(min_separation_m=1.0))
    core.update_pose("cf1", 0.0, 4.0, 0.0, True)
    core.update_pose("cf3", -4.0, 8.0, 0.0, True)
    assert core.decide("cf1", 0.0, 8.0, 0.0).approved
    core.update_pose("cf1", 0.0, 7.0, 0.0, True)
    v = core.decide("cf3", 4.0, 8.0, 0.0)
    flight = (fly("cf1", (0.0, 7.0), (0.0, 8.0), 0.0, 1.0) + fly("cf1", (0.0, 8.0), (0.0, 8.0), 1.05, 8.0)
              + fly("cf3", (-4.0, 8.0), (4.0, 8.0), 0.0, 8.0, 0.01))
    assert separation(flight, 1.0).violations != ()
    assert not v.approved and v.reason == "path_blocked"
