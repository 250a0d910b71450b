"""Map frame <-> arena frame.

The map frame (shared.msgs.models) has x along image columns and y along image rows (down), yaw positive toward
+y, i.e. clockwise seen from above. The arena frame of a motion-capture or Lighthouse system is right-handed,
z up, yaw counter-clockwise. So a map position is mirrored in y, rotated by `yaw_offset_deg`, scaled by `scale`
(the paper flew 100 m maps in a 4 m arena: 0.04) and shifted so that the map origin lands on `origin_m`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class ArenaTransform:
    """Similarity transform between the map frame and the arena frame.

    Attributes:
        scale: Arena metres per map metre.
        origin_m: Arena position (x, y) of the map origin [m].
        yaw_offset_deg: Rotation of the mirrored map frame in the arena [deg, counter-clockwise].
    """

    scale: float = 0.04
    origin_m: tuple[float, float] = (0.0, 0.0)
    yaw_offset_deg: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.scale) and self.scale > 0):
            raise ValueError(f"scale must be a positive number, got {self.scale}")

    def to_arena(self, x_m: float, y_m: float, yaw_rad: float) -> tuple[float, float, float]:
        """Arena pose (x_m, y_m, yaw_rad in (-pi, pi]) of a map-frame pose."""
        c, s = math.cos(math.radians(self.yaw_offset_deg)), math.sin(math.radians(self.yaw_offset_deg))
        mx, my = x_m * self.scale, -y_m * self.scale
        ax = self.origin_m[0] + c * mx - s * my
        ay = self.origin_m[1] + s * mx + c * my
        return ax, ay, _wrap(-yaw_rad + math.radians(self.yaw_offset_deg))

    def to_map(self, x_m: float, y_m: float, yaw_rad: float) -> tuple[float, float, float]:
        """Map-frame pose (x_m, y_m, yaw_rad in [0, 2 pi)) of an arena pose."""
        c, s = math.cos(math.radians(self.yaw_offset_deg)), math.sin(math.radians(self.yaw_offset_deg))
        dx, dy = x_m - self.origin_m[0], y_m - self.origin_m[1]
        mx = (c * dx + s * dy) / self.scale
        my = (-s * dx + c * dy) / self.scale
        return mx, -my, (-(yaw_rad - math.radians(self.yaw_offset_deg))) % (2 * math.pi)


def _wrap(a: float) -> float:
    a = (a + math.pi) % (2 * math.pi) - math.pi
    return math.pi if a == -math.pi else a
