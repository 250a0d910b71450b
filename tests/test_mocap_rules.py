"""The pure rules of motion capture (`services.fleet.mocap`): the mocap frame in the arena, jumps refused."""

from __future__ import annotations

import math

import pytest

from services.fleet.mocap import BodyTrack, MocapFrame


def _yaw(q: tuple[float, float, float, float]) -> float:
    x, y, z, w = q
    return math.degrees(math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def test_that_the_mocap_frame_turns_and_shifts_positions_and_headings_into_the_arena() -> None:
    frame = MocapFrame(yaw_deg=90.0, offset_m=(1.0, -2.0, 0.1))
    h = math.radians(30.0)
    pos, quat = frame.to_arena((1.0, 0.0, 0.5), (0.0, 0.0, math.sin(h / 2), math.cos(h / 2)))
    assert pos == pytest.approx((1.0, -1.0, 0.6))  # x turned onto y, then shifted
    assert _yaw(quat) == pytest.approx(120.0) and math.hypot(*quat) == pytest.approx(1.0)
    tilt = (math.sin(0.1), 0.0, 0.0, math.cos(0.1))  # a roll stays a roll about the turned axis
    _, q2 = frame.to_arena((0.0, 0.0, 0.0), tilt)
    assert q2 == pytest.approx((math.sin(0.1) * math.cos(math.pi / 4), math.sin(0.1) * math.sin(math.pi / 4),
                                math.cos(0.1) * math.sin(math.pi / 4), math.cos(0.1) * math.cos(math.pi / 4)))
    assert MocapFrame().to_arena((1.0, 2.0, 3.0), (0.0, 0.0, 0.0, 1.0)) == ((1.0, 2.0, 3.0), (0.0, 0.0, 0.0, 1.0))


def test_that_a_jump_faster_than_possible_is_refused_and_counted_and_a_long_gap_allows_more() -> None:
    t = BodyTrack()
    assert t.unseen_s(0.0) == math.inf
    assert t.offer((0.0, 0.0, 0.5), 0.00, max_speed_m_s=2.0) == "ok"
    assert t.offer((0.01, 0.0, 0.5), 0.01, max_speed_m_s=2.0) == "ok"  # 1 m/s
    assert t.offer((1.0, 0.0, 0.5), 0.02, max_speed_m_s=2.0) == "jump"  # 99 m/s: a ghost or a swapped body
    assert (t.accepted, t.jumps, t.last_xyz_m) == (2, 1, (0.01, 0.0, 0.5))
    assert t.unseen_s(0.52) == pytest.approx(0.51)
    assert t.offer((1.0, 0.0, 0.5), 1.01, max_speed_m_s=2.0) == "ok"  # 1 m in 1 s after a gap: possible
