"""Reference-format map files: loading, validation and numeric ordering (map specifications: `mapspec`).

Format (docs/protocol.md §2): a 500x500 8-bit greyscale PNG with the values 127 (obstacle), 195 (free) and
208 (start marker). One pixel is 0.2 m; a 2x2 min-pool gives 0.4 m cells. The start cell is the 11th marker cell
(index 10) of the pooled grid in row-major order.
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from PIL import Image
from scipy import ndimage

from shared.errors import MapError
from shared.world.cells import FREE, OCCUPIED

PIXEL_OBSTACLE = 127
PIXEL_FREE = 195
PIXEL_START = 208
REFERENCE_SHAPE_PX = (500, 500)
START_INDEX = 10
"""The reference takes marker cell number 10 (0-based, row-major) as the start."""


@dataclass(frozen=True)
class GridMap:
    """A ground-truth map on the belief grid.

    Attributes:
        name: Short identifier (the file stem, or `gen-<seed>`).
        gt: (H, W) uint8 array of `FREE` / `OCCUPIED` cells, indexed [row=y, col=x].
        start_cell: (x=col, y=row) of the start cell.
    """

    name: str
    gt: np.ndarray
    start_cell: tuple[int, int]

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, cols) of the cell grid."""
        return (int(self.gt.shape[0]), int(self.gt.shape[1]))

    @property
    def n_free(self) -> int:
        """Number of free ground-truth cells."""
        return int(np.count_nonzero(self.gt == FREE))

    def sha256(self) -> str:
        """Hex SHA-256 of the map's content (shape, start cell, cells), independent of its file name."""
        h = hashlib.sha256()
        h.update(np.asarray([*self.shape, *self.start_cell], dtype="<i8").tobytes())
        h.update(np.ascontiguousarray(self.gt, dtype=np.uint8).tobytes())
        return h.hexdigest()


def pool_pixels(img: np.ndarray) -> np.ndarray:
    """2x2 min-pool of a pixel array (odd trailing rows/cols are dropped)."""
    h, w = img.shape[0] // 2 * 2, img.shape[1] // 2 * 2
    a = img[:h, :w]
    return np.minimum(np.minimum(a[0::2, 0::2], a[0::2, 1::2]), np.minimum(a[1::2, 0::2], a[1::2, 1::2]))


def grid_from_pixels(img: np.ndarray, name: str,
                     expected_shape: tuple[int, int] | None = REFERENCE_SHAPE_PX) -> GridMap:
    """Validate a reference-format pixel array and turn it into a `GridMap`.

    Args:
        img: (H, W) uint8 pixel array.
        name: Used in error messages and as the map name.
        expected_shape: Required pixel shape, or None to accept any even shape.

    Raises:
        MapError: wrong shape or values, no usable start marker, or a start outside free space.
    """
    if img.ndim != 2:
        raise MapError(f"{name}: expected a single-channel image, got shape {img.shape}")
    if expected_shape is not None and tuple(img.shape) != tuple(expected_shape):
        raise MapError(f"{name}: expected {expected_shape[0]}x{expected_shape[1]} pixels, "
                       f"got {img.shape[0]}x{img.shape[1]}")
    if img.shape[0] % 2 or img.shape[1] % 2 or min(img.shape) < 4:
        raise MapError(f"{name}: pixel dimensions must be even and at least 4, got {img.shape}")
    values = np.unique(img)
    bad = sorted(set(values.tolist()) - {PIXEL_OBSTACLE, PIXEL_FREE, PIXEL_START})
    if bad:
        raise MapError(f"{name}: unexpected pixel values {bad[:8]} (allowed: 127 obstacle, 195 free, 208 start)")
    pooled = pool_pixels(img.astype(np.uint8))
    ys, xs = np.nonzero(pooled == PIXEL_START)
    if ys.size == 0:
        raise MapError(f"{name}: no start marker (no 2x2 block of value 208)")
    if ys.size <= START_INDEX:
        raise MapError(f"{name}: start marker too small ({ys.size} cells after pooling, need {START_INDEX + 1})")
    start = (int(xs[START_INDEX]), int(ys[START_INDEX]))
    free = pooled > 150
    labels, _ = ndimage.label(free, structure=np.ones((3, 3), dtype=bool))
    component = labels == labels[start[1], start[0]]
    if not np.any(component & (pooled == PIXEL_FREE)):
        raise MapError(f"{name}: start marker at cell {start} is not inside free space")
    gt = np.where(free, FREE, OCCUPIED).astype(np.uint8)
    return GridMap(name=name, gt=gt, start_cell=start)


def load_map(path: str | Path, expected_shape: tuple[int, int] | None = REFERENCE_SHAPE_PX) -> GridMap:
    """Load one reference-format PNG map.

    Raises:
        MapError: the file is missing, unreadable or not a valid map; the message names the file.
    """
    p = Path(path)
    try:
        with Image.open(p) as im:
            if im.mode not in ("L", "P"):
                raise MapError(f"{p}: expected an 8-bit greyscale PNG, got mode {im.mode}")
            img = np.asarray(im.convert("L") if im.mode == "P" else im, dtype=np.uint8)
    except MapError:
        raise
    except (OSError, ValueError) as exc:
        raise MapError(f"{p}: cannot read image ({exc})") from exc
    return replace(grid_from_pixels(img, name=str(p), expected_shape=expected_shape), name=p.stem)


def numeric_key(path: Path) -> tuple[int, float, str]:
    """Sort key: numeric stems in numeric order first, then the others by name."""
    m = re.fullmatch(r"\d+", path.stem)
    return (0, float(path.stem), path.name) if m else (1, 0.0, path.name)


def list_map_files(folder: str | Path) -> list[Path]:
    """All `*.png` files of a folder in numeric order (`2.png` before `10.png`, docs/protocol.md §14.1).

    Raises:
        MapError: the folder does not exist or holds no PNG file.
    """
    d = Path(folder)
    if not d.is_dir():
        raise MapError(f"{d}: not a folder")
    files = sorted((f for f in d.iterdir() if f.suffix.lower() == ".png" and f.is_file()), key=numeric_key)
    if not files:
        raise MapError(f"{d}: no .png map files")
    return files
