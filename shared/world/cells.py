"""Cell codes of ground-truth and belief grids (the reference's values, docs/protocol.md §1)."""

from __future__ import annotations

FREE = 255
"""Known free cell (ground truth and belief)."""
OCCUPIED = 1
"""Obstacle or outside of the building (ground truth and belief)."""
UNKNOWN = 127
"""Not yet observed (belief only)."""
OUTSIDE = 0
"""Padding around a grid: beyond the map edge. Rays stop there without writing."""
