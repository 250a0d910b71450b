"""Invariants of the procedural map generator."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage

from shared.world.cells import FREE
from shared.world.mapgen import generate_map, generate_pixels, write_generated_maps
from shared.world.maps import load_map


@pytest.mark.parametrize("seed", range(0, 40, 3))
def test_that_generated_maps_keep_the_reference_invariants(seed: int) -> None:
    px = generate_pixels(seed)
    assert px.shape == (500, 500) and px.dtype == np.uint8
    assert set(np.unique(px).tolist()) == {127, 195, 208}
    assert np.count_nonzero(px == 208) == 625  # one 25x25 marker tile
    m = generate_map(seed)
    free = m.gt == FREE
    assert 0.33 <= free.mean() <= 0.50
    _, n = ndimage.label(free, structure=np.ones((3, 3)))
    assert n == 1  # one connected free region
    ys, xs = np.nonzero(free)
    assert min(ys.min(), xs.min(), 249 - ys.max(), 249 - xs.max()) >= 13  # 13 cells from the border
    sx, sy = m.start_cell
    assert 100 <= sx <= 175 and 100 <= sy <= 175  # near the centre, like the reference starts


def test_that_the_generator_is_deterministic_and_seeds_differ() -> None:
    assert np.array_equal(generate_pixels(7), generate_pixels(7))
    assert not np.array_equal(generate_pixels(7), generate_pixels(8))


def test_that_written_maps_load_back_identically(tmp_path: Path) -> None:
    (path,) = write_generated_maps([3], tmp_path)
    assert path.name == "3.png"
    a, b = load_map(path), generate_map(3)
    assert np.array_equal(a.gt, b.gt) and a.start_cell == b.start_cell
