"""Frontier cells, downsampling and sticky-frontier retirement against hand-built beliefs."""

from __future__ import annotations

import numpy as np

from shared.world.belief import Belief
from shared.world.cells import FREE, UNKNOWN
from shared.world.frontiers import FrontierTracker, downsample, frontier_mask, unknown_neighbour_counts


def _belief(known: np.ndarray) -> Belief:
    """A Belief over an all-free ground truth whose belief is FREE where `known`, UNKNOWN elsewhere."""
    b = Belief(np.full(known.shape, FREE, dtype=np.uint8), 4)
    b.belief[...] = np.where(known, FREE, UNKNOWN)
    return b


def _frontiers(b: Belief) -> set[tuple[int, int]]:
    counts = unknown_neighbour_counts(b.belief_pad, b.pad, b.height, b.width)
    ys, xs = np.nonzero(frontier_mask(b.belief, counts))
    return set(zip(xs.tolist(), ys.tolist(), strict=True))


def test_that_the_free_column_next_to_unknown_space_is_the_frontier() -> None:
    # Fixture: 10x10, known free for x < 5
    known = np.zeros((10, 10), dtype=bool)
    known[:, :5] = True
    # Test / Assert: column x = 4 has 3 unknown neighbours (2 at the map's top and bottom rows, where outside
    # cells do not count); column x = 3 has none
    assert _frontiers(_belief(known)) == {(4, y) for y in range(10)}


def test_that_one_unknown_neighbour_or_eight_are_not_a_frontier() -> None:
    known = np.ones((9, 9), dtype=bool)
    known[4, 4] = False  # every neighbour of (4, 4) has exactly 1 unknown neighbour
    assert _frontiers(_belief(known)) == set()
    island = np.zeros((9, 9), dtype=bool)
    island[4, 4] = True  # a free cell with 8 unknown neighbours
    assert _frontiers(_belief(island)) == set()


def test_that_downsampling_keeps_the_cell_nearest_the_voxel_corner() -> None:
    xs = np.array([1, 0, 1, 0, 4])
    ys = np.array([0, 1, 2, 3, 4])
    reps, keys = downsample(xs, ys, (0, 0), 2)
    got = {tuple(r) for r in reps.tolist()}
    # voxel (0,0): (1,0) and (0,1) tie at distance 1 -> smaller x: (0,1); voxel (0,1): (1,2) and (0,3) tie
    # -> (0,3); voxel (2,2): (4,4)
    assert got == {(0, 1), (0, 3), (4, 4)}
    assert len(set(keys.tolist())) == 3


def test_that_voxels_floor_on_both_sides_of_the_start() -> None:
    # cells -1 and 0 of the start row fall in different voxels (the reference's truncation merges them)
    reps, _ = downsample(np.array([4, 5]), np.array([5, 5]), (5, 5), 2)
    assert reps.shape[0] == 2


def test_that_a_frontier_passed_through_often_without_change_is_retired_and_comes_back_when_it_changes() -> None:
    # Fixture
    known = np.zeros((10, 10), dtype=bool)
    known[:, :5] = True
    b = _belief(known)
    sut = FrontierTracker(b, (0, 0), 2, sticky_passes=3)
    assert sut.update().mask[5, 4]
    p = b.pad
    # Test: three scans passed through (4, 5) without changing its neighbourhood
    b.passes_pad[p + 5, p + 4] += 3
    retired = sut.update()
    # Assert
    assert not retired.mask[5, 4] and retired.n_retired == 1
    assert retired.mask[6, 4]
    b.belief[5, 5] = FREE  # a neighbour becomes known: the cell's state changed
    back = sut.update()
    assert back.mask[4, 4] and back.mask[5, 5]
    assert b.passes_pad[p + 5, p + 4] == 0
