"""Shared fixtures: small hand-built maps and worlds."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from shared.world.cells import FREE, OCCUPIED
from shared.world.maps import GridMap

SHARED_VAL = Path(__file__).resolve().parents[1].parent / "shared" / "maps" / "marvel_val"


def room(width: int = 80, height: int = 80, wall: int = 2) -> np.ndarray:
    """A ground truth: one free rectangular room with walls `wall` cells thick at the border."""
    gt = np.full((height, width), OCCUPIED, dtype=np.uint8)
    gt[wall:-wall, wall:-wall] = FREE
    return gt


@pytest.fixture
def open_room() -> GridMap:
    """An 80x80-cell free room (32 m), start at (40, 40)."""
    return GridMap(name="room", gt=room(), start_cell=(40, 40))


@pytest.fixture
def val_dir() -> Path:
    """The shared validation maps; tests using it are skipped where ../shared is absent."""
    if not SHARED_VAL.is_dir():
        pytest.skip("../shared/maps/marvel_val not present")
    return SHARED_VAL
