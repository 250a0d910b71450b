"""Overlap ratio on constructed cases, and the sector polygon."""

from __future__ import annotations

import numpy as np
import pytest

from shared.world.metrics import overlap_ratio, polygon_cells, sector_polygon


def _block(y0: int, x0: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    ys, xs = np.mgrid[y0 : y0 + n, x0 : x0 + n]
    return ys.ravel(), xs.ravel()


def test_that_overlap_is_shared_cells_over_covered_cells() -> None:
    comp = np.ones((10, 10), dtype=bool)
    a, b = _block(0, 0, 3), _block(1, 1, 3)
    # 9 + 9 cells, 4 shared -> 4 / 14
    assert overlap_ratio([a, b], comp) == pytest.approx(4 / 14)
    comp[1, 1] = False  # one shared cell outside the free component
    assert overlap_ratio([a, b], comp) == pytest.approx(3 / 13)
    assert overlap_ratio([a, _block(5, 5, 3)], np.ones((10, 10), dtype=bool)) == 0.0
    assert overlap_ratio([], comp) == 0.0


def test_that_a_square_polygon_covers_the_cells_whose_centres_are_inside() -> None:
    square = np.array([[0.5, 0.5], [4.5, 0.5], [4.5, 4.5], [0.5, 4.5], [0.5, 0.5]])
    ys, xs = polygon_cells(square, (10, 10))
    assert set(zip(xs.tolist(), ys.tolist(), strict=True)) == {(x, y) for x in range(1, 5) for y in range(1, 5)}


def test_that_sector_areas_match_their_angle() -> None:
    full = polygon_cells(sector_polygon((50, 50), 0.0, 360.0, 25.0), (100, 100))
    third = polygon_cells(sector_polygon((50, 50), 270.0, 120.0, 25.0), (100, 100))
    area = np.pi * 25 ** 2
    assert len(full[0]) == pytest.approx(area, rel=0.05)
    assert len(third[0]) == pytest.approx(area / 3, rel=0.08)
    assert np.all(third[0] <= 51)  # facing 270 = image up: rows at or above the robot


def test_that_agents_on_top_of_each_other_overlap_fully_and_apart_not_at_all() -> None:
    comp = np.ones((100, 100), dtype=bool)
    s = polygon_cells(sector_polygon((50, 50), 0.0, 120.0, 25.0), comp.shape)
    assert overlap_ratio([s, s], comp) == 1.0
    t = polygon_cells(sector_polygon((50, 50), 180.0, 120.0, 25.0), comp.shape)
    assert overlap_ratio([s, t], comp) < 0.05
