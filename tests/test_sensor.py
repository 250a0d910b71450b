"""The sector sensor: rays stopped by walls, range end, FoV wrap across 0/360 degrees."""

from __future__ import annotations

import numpy as np

from shared.world.belief import Belief
from shared.world.cells import FREE, OCCUPIED, UNKNOWN


def _open(n: int = 60) -> np.ndarray:
    return np.full((n, n), FREE, dtype=np.uint8)


def test_that_a_ray_writes_up_to_and_including_the_first_wall_cell_only() -> None:
    # Fixture: a wall two cells thick at x = 25, 26
    gt = _open()
    gt[:, 25:27] = OCCUPIED
    sut = Belief(gt, 30)
    # Test: a 1-degree sector facing +x from (20, 20), range 10 cells (all rays end at (30, 20))
    sut.scan((20, 20), 0.0, 1.0, 10.0)
    # Assert
    row = sut.belief[20]
    assert all(row[x] == FREE for x in range(20, 25))
    assert row[25] == OCCUPIED
    assert row[26] == UNKNOWN  # the second obstacle cell is never written
    assert row[19] == UNKNOWN  # nothing behind the sensor


def test_that_a_ray_at_full_range_leaves_its_end_cell_unknown() -> None:
    sut = Belief(_open(), 30)
    sut.scan((20, 20), 0.0, 1.0, 10.0)
    assert sut.belief[20, 29] == FREE
    assert sut.belief[20, 30] == UNKNOWN
    assert np.count_nonzero(sut.known_mask()) == 10


def test_that_a_sector_across_0_degrees_covers_both_sides_and_nothing_behind() -> None:
    # Fixture: heading 0 with 90 degrees FoV covers -45..45 (315..360 and 0..45)
    sut = Belief(_open(), 30)
    # Test
    sut.scan((30, 30), 0.0, 90.0, 10.0)
    # Assert (angles: (5, 4) is +38.7 deg, (5, -4) is -38.7 deg, (-5, 0) is 180, (0, 8) is 90)
    assert sut.belief[34, 35] == FREE
    assert sut.belief[26, 35] == FREE
    assert sut.belief[30, 25] == UNKNOWN
    assert sut.belief[38, 30] == UNKNOWN


def test_that_a_narrow_sector_just_below_360_wraps_to_small_angles() -> None:
    sut = Belief(_open(), 30)
    sut.scan((30, 30), 350.0, 40.0, 10.0)  # covers 330..10 degrees
    assert sut.belief[30 + round(8 * np.sin(np.radians(5))), 30 + 8] == FREE  # 5 degrees
    assert sut.belief[30 + 3, 30 + 8] == UNKNOWN  # about 20.6 degrees: outside


def test_that_a_full_scan_in_open_space_writes_the_reference_cell_count() -> None:
    # docs/protocol.md §3: a 360-degree scan of range 25 cells writes 1,925 cells in open space
    sut = Belief(_open(100), 30)
    sut.scan((50, 50), 0.0, 360.0, 25.0)
    assert np.count_nonzero(sut.known_mask()) == 1925


def test_that_rays_stop_at_the_map_edge_without_writing_outside() -> None:
    sut = Belief(_open(20), 30)
    sut.scan((2, 10), 180.0, 60.0, 25.0)
    assert sut.belief[10, 0] == FREE and sut.belief[10, 2] == FREE
    assert np.all(sut.belief_pad[:, : sut.pad] == 0)  # the padding stays OUTSIDE
