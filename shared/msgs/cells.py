"""Compact cell lists for map messages: sorted distinct flat cell indices, delta-encoded and zlib-compressed.

A flat index is `row * width + col` of the map grid (interior cells only, never the world model's padding).
Sorted indices of a sensor wedge differ by 1 along a row and by about one row width between rows, so the deltas
compress to a few hundred bytes where raw int32 would take 4 bytes per cell.
"""

from __future__ import annotations

import zlib

import numpy as np

MAX_CELLS = 1 << 20
"""Most cells one message may carry (a 1024 x 1024 map)."""
_MAX_INDEX = int(np.iinfo(np.uint32).max)
"""Largest flat index a cell list can hold (deltas are uint32; a 4096 x 4096 map needs 2^24)."""


def pack_cells(flat: np.ndarray) -> bytes:
    """Bytes of a set of flat cell indices (duplicates are dropped, order is not kept).

    Raises:
        ValueError: a negative index, or one past the uint32 range the deltas are stored in (it used to wrap
            silently: [0, 2**32 + 5] came back as [0, 5]; found by tests/test_fuzz.py).
    """
    idx = np.unique(np.asarray(flat, dtype=np.int64))
    if idx.size and idx[0] < 0:
        raise ValueError("cell indices must be non-negative")
    if idx.size and idx[-1] > _MAX_INDEX:
        raise ValueError(f"cell index {int(idx[-1])} does not fit a uint32 cell list")
    d = np.diff(idx, prepend=0).astype(np.uint32)
    return zlib.compress(d.tobytes(), 6)


def unpack_cells(data: bytes, n_cells: int) -> np.ndarray:
    """Sorted flat indices from `pack_cells` bytes.

    Args:
        data: Packed bytes.
        n_cells: Cells of the map; every index must be below it.

    Raises:
        ValueError: the bytes are not a valid cell list for this map (bad zlib stream, too long, out of range).
    """
    if not data:
        return np.zeros(0, dtype=np.int64)
    raw, tail = _inflate(data, MAX_CELLS * 4 + 1)
    if tail or len(raw) > MAX_CELLS * 4:
        raise ValueError("cell list too long")
    if len(raw) % 4:
        raise ValueError("cell list is not a whole number of uint32")
    idx = np.cumsum(np.frombuffer(raw, dtype=np.uint32).astype(np.int64))
    if idx.size and (idx[-1] >= n_cells or (idx.size > 1 and np.any(np.diff(idx) <= 0))):
        raise ValueError("cell index out of range or not increasing")
    return idx


def pack_values(values: np.ndarray) -> bytes:
    """Bytes of cell values (uint8, one per cell of the matching cell list)."""
    return zlib.compress(np.asarray(values, dtype=np.uint8).tobytes(), 6)


def unpack_values(data: bytes, n: int) -> np.ndarray:
    """uint8 values of `n` cells.

    Raises:
        ValueError: the bytes do not hold exactly `n` values.
    """
    if n == 0 and not data:
        return np.zeros(0, dtype=np.uint8)
    raw, tail = _inflate(data, n + 1)
    if len(raw) != n or tail:
        raise ValueError(f"expected {n} cell values, got {len(raw)}+")
    return np.frombuffer(raw, dtype=np.uint8)



def unpack_change(cells: bytes, values: bytes, passed: bytes, n_cells: int
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The (cells, values, passed cells) of an observation's or a map delta's packed fields, for `MapReplica.apply`.

    Raises:
        ValueError: any of them does not fit a map of `n_cells` cells.
    """
    flat = unpack_cells(cells, n_cells)
    return flat, unpack_values(values, int(flat.size)), unpack_cells(passed, n_cells)

def _inflate(data: bytes, limit: int) -> tuple[bytes, bool]:
    """At most `limit` bytes of a zlib stream, and whether more was left (ValueError on a corrupt stream)."""
    d = zlib.decompressobj()
    try:
        raw = d.decompress(data, limit)
    except zlib.error as e:
        raise ValueError(f"corrupt compressed data: {e}") from e
    return raw, bool(d.unconsumed_tail)
