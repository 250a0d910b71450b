"""Yaw limit and sensing sub-poses (docs/protocol.md §8)."""

from __future__ import annotations

import numpy as np
import pytest

from shared.world.motion import allowable_heading, sub_poses


@pytest.mark.parametrize(
    ("current", "desired", "dist", "expected"),
    [
        (0.0, 100.0, 4.0, 100.0),  # 100 <= 140: reachable
        (0.0, 170.0, 4.0, 140.0),  # clipped to 35 deg/m x 4 m
        (0.0, 200.0, 4.0, 220.0),  # wraps to -160, clipped to -140
        (90.0, 270.0, 8.0, 270.0),  # exactly 180 is kept as +180, reachable on 8 m
        (270.0, 90.0, 4.0, 130.0),  # -180 kept, clipped to -140
        (10.0, 350.0, 0.0, 10.0),  # no move, no turn
        (0.0, 200.0, 5.657, 200.0),  # 5.66 m allows 198 deg; the turn is 160
    ],
)
def test_that_the_yaw_limit_is_35_degrees_per_metre(current: float, desired: float, dist: float,
                                                     expected: float) -> None:
    assert allowable_heading(current, desired, dist, 35.0) == pytest.approx(expected)


def test_that_sub_poses_are_six_rounded_cells_with_interpolated_headings() -> None:
    cells, heads = sub_poses((0, 0), (10, 0), 0.0, 60.0, 6)
    assert cells[:, 0].tolist() == [2, 3, 5, 7, 8, 10]  # round(10 k / 6), half to even
    assert cells[:, 1].tolist() == [0] * 6
    assert np.allclose(heads, [10, 20, 30, 40, 50, 60])


def test_that_sub_pose_headings_turn_the_short_way_through_zero() -> None:
    _, heads = sub_poses((0, 0), (0, 10), 350.0, 10.0, 4)
    assert np.allclose(heads, [355.0, 0.0, 5.0, 10.0])
