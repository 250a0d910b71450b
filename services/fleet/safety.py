"""Safety rules of the radio bridge, pure: the arena geofence and the battery watch."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal


@dataclass(frozen=True)
class Geofence:
    """The arena box drones may fly in [m, arena frame].

    Attributes:
        x_min, x_max, y_min, y_max: Horizontal bounds.
        z_max: Ceiling.
        margin_m: Goals are kept this far inside the walls.
        tolerance_m: Goals outside the box by at most this much are clamped inside; further out they are refused.
    """

    x_min: float = -2.0
    x_max: float = 2.0
    y_min: float = -2.0
    y_max: float = 2.0
    z_max: float = 2.0
    margin_m: float = 0.2
    tolerance_m: float = 0.3

    def __post_init__(self) -> None:
        if not (self.x_max - self.x_min > 2 * self.margin_m and self.y_max - self.y_min > 2 * self.margin_m):
            raise ValueError("the geofence is smaller than its margins")

    def check(self, x: float, y: float, z: float) -> tuple[float, float, float] | str:
        """The goal clamped inside the fence, or the reason it is refused."""
        if not all(math.isfinite(v) for v in (x, y, z)):
            return "not finite"
        lo_x, hi_x = self.x_min + self.margin_m, self.x_max - self.margin_m
        lo_y, hi_y = self.y_min + self.margin_m, self.y_max - self.margin_m
        out = max(lo_x - x, x - hi_x, lo_y - y, y - hi_y, 0.0)
        if out > self.tolerance_m:
            return f"outside the geofence by {out:.2f} m"
        if z <= 0.0 or z > self.z_max:
            return f"height {z:.2f} m outside (0, {self.z_max}]"
        return min(max(x, lo_x), hi_x), min(max(y, lo_y), hi_y), z


@dataclass
class BatteryWatch:
    """Battery voltage levels with hysteresis: `ok` -> `warn` -> `land` (never back from `land`).

    Attributes:
        warn_v: Below this the drone warns.
        land_v: Below this (for `hold_s`) it must land.
        hysteresis_v: A warning clears only above `warn_v + hysteresis_v`.
        hold_s: How long the voltage must stay under `land_v` (motor load makes it dip) [s].
    """

    warn_v: float = 3.5
    land_v: float = 3.3
    hysteresis_v: float = 0.05
    hold_s: float = 2.0
    level: Literal["ok", "warn", "land"] = "ok"
    _low_since: float | None = None

    def update(self, volts: float, now_s: float) -> Literal["ok", "warn", "land"]:
        """New level after a voltage reading at time `now_s` [s]."""
        if self.level == "land" or not math.isfinite(volts):
            return self.level
        if volts < self.land_v:
            self._low_since = now_s if self._low_since is None else self._low_since
            if now_s - self._low_since >= self.hold_s:
                self.level = "land"
                return self.level
        else:
            self._low_since = None
        if volts < self.warn_v:
            self.level = "warn"
        elif self.level == "warn" and volts > self.warn_v + self.hysteresis_v:
            self.level = "ok"
        return self.level
