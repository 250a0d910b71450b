"""Motion rules of one decision step: the yaw limit and the sensing sub-poses (docs/protocol.md §8)."""

from __future__ import annotations

import math

import numpy as np


def allowable_heading(current_deg: float, desired_deg: float, distance_m: float, yaw_per_m_deg: float) -> float:
    """Final heading after a move: the desired heading if reachable, else as far toward it as the limit allows.

    The turn is `wrap(desired - current)` in [-180, 180] (exactly +-180 kept as is); an agent turns at most
    `yaw_per_m_deg` degrees per metre travelled (35 deg/m: 140 deg on a 4 m edge). A zero-length move turns
    nothing.

    Returns:
        Heading in [0, 360) [deg].
    """
    delta = (desired_deg % 360.0) - (current_deg % 360.0)
    if delta > 180.0:
        delta -= 360.0
    elif delta < -180.0:
        delta += 360.0
    if abs(delta) <= yaw_per_m_deg * distance_m:
        return float(desired_deg % 360.0)
    return float((current_deg + math.copysign(distance_m * yaw_per_m_deg, delta)) % 360.0)


def sub_poses(start_xy: tuple[int, int], end_xy: tuple[int, int], start_deg: float, end_deg: float,
              n: int) -> tuple[np.ndarray, np.ndarray]:
    """The n sensing poses of a move (the start pose excluded, the end pose last).

    Positions are `linspace(start, end, n + 1)[1:]` rounded (half to even) to cells; headings turn by the shortest
    signed difference (exactly 180 stays +180) in n equal parts, the last one exactly `end_deg`.

    Returns:
        (cells, headings_deg): (n, 2) int64 cells (x, y) and (n,) headings [deg].
    """
    cells = np.round(np.linspace(np.asarray(start_xy, float), np.asarray(end_xy, float), n + 1)[1:]).astype(np.int64)
    d = end_deg - start_deg
    if d > 180.0:
        d -= 360.0
    elif d < -180.0:
        d += 360.0
    headings = (start_deg + d * np.arange(1, n + 1) / n) % 360.0
    headings[-1] = end_deg % 360.0
    return cells, headings
