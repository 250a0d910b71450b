"""Ray walks and sector angles against hand-computed expectations."""

from __future__ import annotations

import numpy as np

from shared.world.raycast import RayTable, sector_angles


def test_that_a_45_degree_walk_steps_y_first_and_never_diagonally() -> None:
    # Fixture
    sut = RayTable(max_delta=5, width=20)
    # Test
    cells = sut.walk_cells(2, 2)
    # Assert: the reference's tie rule steps in y; the end cell is excluded
    assert cells == [(0, 0), (0, 1), (1, 1), (1, 2)]


def test_that_axis_and_steep_walks_match_hand_computed_cells() -> None:
    sut = RayTable(max_delta=5, width=20)
    assert sut.walk_cells(3, 0) == [(0, 0), (1, 0), (2, 0)]
    # dx=-2, dy=1: err=1 -> x step (err -1) -> y step (err 3) -> x step reaches the end
    assert sut.walk_cells(-2, 1) == [(0, 0), (-1, 0), (-1, 1)]
    assert sut.walk_cells(0, -2) == [(0, 0), (0, -1)]


def test_that_every_walk_is_4_connected_and_ends_next_to_its_end_cell() -> None:
    sut = RayTable(max_delta=8, width=40)
    for dx in range(-8, 9):
        for dy in range(-8, 9):
            cells = sut.walk_cells(dx, dy)
            assert len(cells) == abs(dx) + abs(dy)
            path = [*cells, (dx, dy)]
            steps = np.abs(np.diff(np.asarray(path), axis=0)).sum(axis=1) if len(path) > 1 else np.zeros(0)
            assert np.all(steps == 1)


def test_that_sector_angles_follow_the_reference_arange_rules() -> None:
    a = sector_angles(270.0, 120.0)
    assert len(a) == 241 and a[0] == 210.0 and a[-1] == 330.0
    wrapped = sector_angles(0.0, 120.0)
    assert len(wrapped) == 120 + 121
    assert wrapped[0] == 300.0 and 0.0 in wrapped and 359.5 in wrapped and wrapped[-1] == 60.0
    assert len(sector_angles(90.0, 360.0)) == 721
