"""Seeded procedural maps in the style of the reference maps, written in the reference PNG format.

A map is a 20x20 grid of 5 m tiles (25 px each, 500x500 px). The outer ring of tiles is wall, which keeps free
space 13 cells from the border as in the reference sets. Rooms (rectangles of 2-5 tiles per side, allowed to merge)
are joined to the existing layout by one-tile-wide L-shaped corridors, so the free space is one 4-connected region.
Rooms are added until the free fraction reaches a target drawn in [0.36, 0.47]; layouts outside 33-50 % are
redrawn. The start marker fills one free tile near the centre, like the reference maps (start cells 135-173).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image

from shared.errors import MapError
from shared.world.maps import PIXEL_FREE, PIXEL_OBSTACLE, PIXEL_START, GridMap, grid_from_pixels

TILES = 20
TILE_PX = 25
FREE_FRACTION_RANGE = (0.33, 0.50)
"""Accepted free fraction of the whole map (tiles; equal to the cell fraction up to pooling at tile edges)."""


def _tile_layout(rng: np.random.Generator) -> np.ndarray:
    """One candidate tile layout: True = free tile."""
    free = np.zeros((TILES, TILES), dtype=bool)
    target = rng.uniform(0.36, 0.47) * TILES * TILES
    lo, hi = 1, TILES - 2  # inclusive interior tile range
    first = True
    misses = 0
    while free.sum() < target and misses < 400:
        w, h = int(rng.integers(1, 6)), int(rng.integers(1, 6))
        if w * h < 2:
            continue
        x0 = int(rng.integers(lo, hi - w + 2))
        y0 = int(rng.integers(lo, hi - h + 2))
        room = np.zeros_like(free)
        room[y0 : y0 + h, x0 : x0 + w] = True
        # Rooms keep a wall of one tile to the existing layout, except for occasional merges.
        halo = free[max(y0 - 1, 0) : y0 + h + 1, max(x0 - 1, 0) : x0 + w + 1]
        if not first and halo.any() and rng.random() > 0.15:
            misses += 1
            continue
        if not first:
            _join(free, room, rng)
        free |= room
        first = False
    return free


def _join(free: np.ndarray, room: np.ndarray, rng: np.random.Generator) -> None:
    """Carve an L-shaped one-tile corridor from a random room tile to the nearest free tile."""
    ry, rx = np.nonzero(room)
    k = int(rng.integers(len(ry)))
    sy, sx = int(ry[k]), int(rx[k])
    fy, fx = np.nonzero(free)
    d = np.abs(fy - sy) + np.abs(fx - sx)
    j = int(np.argmin(d + rng.random(len(d)) * 0.5))  # random tie-break among the nearest
    ty, tx = int(fy[j]), int(fx[j])
    if rng.random() < 0.5:
        free[sy, min(sx, tx) : max(sx, tx) + 1] = True
        free[min(sy, ty) : max(sy, ty) + 1, tx] = True
    else:
        free[min(sy, ty) : max(sy, ty) + 1, sx] = True
        free[ty, min(sx, tx) : max(sx, tx) + 1] = True


def _start_tile(free: np.ndarray, rng: np.random.Generator) -> tuple[int, int]:
    """A free tile near the map centre (tile rows/cols 8..13 if any is free there)."""
    ys, xs = np.nonzero(free)
    central = (ys >= 8) & (ys <= 13) & (xs >= 8) & (xs <= 13)
    if central.any():
        idx = np.flatnonzero(central)
    else:
        d = np.abs(ys - 10.5) + np.abs(xs - 10.5)
        idx = np.flatnonzero(d == d.min())
    k = int(idx[int(rng.integers(len(idx)))])
    return int(ys[k]), int(xs[k])


def generate_pixels(seed: int) -> np.ndarray:
    """The 500x500 uint8 reference-format pixel array of generated map `seed`."""
    if seed < 0:
        raise MapError(f"generator seed must be non-negative, got {seed}")
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x6D617073]))
    for _ in range(100):
        free = _tile_layout(rng)
        frac = free.mean()
        if FREE_FRACTION_RANGE[0] <= frac <= FREE_FRACTION_RANGE[1]:
            break
    else:  # pragma: no cover - the target range makes this practically unreachable
        raise MapError(f"generator seed {seed}: no layout within the free-fraction range")
    ty, tx = _start_tile(free, rng)
    tiles = np.where(free, PIXEL_FREE, PIXEL_OBSTACLE).astype(np.uint8)
    tiles[ty, tx] = PIXEL_START
    return np.kron(tiles, np.ones((TILE_PX, TILE_PX), dtype=np.uint8))


def generate_map(seed: int) -> GridMap:
    """Generated map `seed` as a validated `GridMap` named `gen-<seed>`."""
    return grid_from_pixels(generate_pixels(seed), name=f"gen-{seed}")


def write_map_png(pixels: np.ndarray, path: str | Path) -> Path:
    """Write a pixel array as an 8-bit greyscale PNG (the reference format)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.asarray(pixels, dtype=np.uint8), mode="L").save(p)
    return p


def write_generated_maps(seeds: range | list[int], folder: str | Path) -> list[Path]:
    """Write generated maps as `<seed>.png` into a folder; returns the paths."""
    return [write_map_png(generate_pixels(s), Path(folder) / f"{s}.png") for s in seeds]
