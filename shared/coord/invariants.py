"""Safety invariants of a mission, computed from the drones' states: the separation between airborne drones over
time, and the geofence. Pure (no I/O); `services.monitor.invariants` reads them from a mission recording.

Frames and units: positions in the map frame [m] (as `AgentState` carries them), times in seconds on one clock for
every drone (a recorder's receive clock, or the senders' when they share one).

Airborne drones only: mode `takeoff`, `flying`, `hovering` or `landing`. Excluded: `idle` and `landed` (on the
ground), `estop` (motors off), and `lost` (the link is gone, so its last pose is stale: the arbiter keeps it as an
obstacle, but a distance computed from it would be invented, and the drone is not flying any goal).

Separation: each state sample of a drone A is compared with every other drone B at the same time: B's position is
interpolated linearly between its samples just before and just after (states of different drones come at
different times: at 20 Hz and 20 m/s a drone moves 1 m between two samples), or held from the sample just before
when none comes after (the end of the recording). B counts when its sample just before is airborne. B is not
compared (counted as `unknown`) when that sample is older than `max_gap_s`, or the next one is more than
`max_gap_s` after it: its position there is not known.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Literal

from shared.msgs.models import AgentState

AIRBORNE: frozenset[str] = frozenset({"takeoff", "flying", "hovering", "landing"})
"""Modes in which a drone is in the air and counts for separation and the geofence."""

Fence = tuple[float, float, float, float]
"""(x_min, y_min, x_max, y_max) [m, map frame], as the arbiter's `--fence`."""


@dataclass(frozen=True)
class TimedState:
    """A drone state and when it held [s]."""

    t_s: float
    state: AgentState


@dataclass(frozen=True)
class Approach:
    """Two drones at a distance at one time: drone `a`'s sample at `t_s`, and drone `b` interpolated to it."""

    t_s: float
    a: str
    b: str
    distance_m: float


@dataclass(frozen=True)
class FenceViolation:
    """An airborne drone outside the fence: its position [m, map frame] and how far out it was [m]."""

    t_s: float
    agent: str
    x_m: float
    y_m: float
    outside_m: float


@dataclass(frozen=True)
class Separation:
    """The separation of a mission.

    Attributes:
        min_distance_m: Smallest distance between two airborne drones [m] (inf: no two were ever compared).
        closest: Where and when it was seen (None: no comparison).
        violations: Every comparison closer than the separation asked for, in time order.
        comparisons: Sample-to-interpolated-drone comparisons made.
        unknown: Comparisons skipped because the other drone's position was not known (a gap in its states).
        series: (time [s], distance [m] from the sampled drone to its nearest airborne teammate) per sample with
            at least one comparison: the minimum separation over time.
    """

    min_distance_m: float
    closest: Approach | None
    violations: tuple[Approach, ...]
    comparisons: int
    unknown: int
    series: tuple[tuple[float, float], ...]


@dataclass(frozen=True)
class Encounter:
    """One close encounter of two drones: their violations with no gap longer than the grouping's [s, m]."""

    a: str
    b: str
    """The pair, in name order."""
    t_start_s: float
    t_end_s: float
    min_distance_m: float
    t_min_s: float
    samples: int


def is_airborne(state: AgentState) -> bool:
    """Whether a state counts for separation and the geofence (see the module docstring)."""
    return state.mode in AIRBORNE


def parse_fence(text: str) -> Fence:
    """A fence from `x_min,y_min,x_max,y_max` [m] (the arbiter's `--fence` string).

    Raises:
        ValueError: not four finite numbers, or an empty box.
    """
    parts = [float(v) for v in text.split(",")]
    if len(parts) != 4 or not all(math.isfinite(v) for v in parts):
        raise ValueError(f"a fence is x_min,y_min,x_max,y_max, got {text!r}")
    x0, y0, x1, y1 = parts
    if not (x0 < x1 and y0 < y1):
        raise ValueError(f"empty fence {text!r}")
    return x0, y0, x1, y1


class _Track:
    """One drone's samples in time order, for interpolation."""

    def __init__(self, samples: list[TimedState]) -> None:
        self.samples = sorted(samples, key=lambda s: s.t_s)
        self.times = [s.t_s for s in self.samples]

    def at(self, t_s: float, max_gap_s: float) -> tuple[Literal["airborne", "excluded", "unknown"], float, float]:
        """Whether the drone is airborne at `t_s` (`excluded`: on the ground, e-stopped or lost; `unknown`: no
        state close enough in time), and its position then [m] (0, 0 unless airborne)."""
        i = bisect.bisect_right(self.times, t_s) - 1
        if i < 0:
            return "unknown", 0.0, 0.0  # no state yet
        s0 = self.samples[i]
        if not is_airborne(s0.state):
            return "excluded", 0.0, 0.0
        if t_s - s0.t_s > max_gap_s:
            return "unknown", 0.0, 0.0
        if i + 1 == len(self.samples) or s0.t_s == t_s:
            return "airborne", s0.state.x_m, s0.state.y_m
        s1 = self.samples[i + 1]
        if s1.t_s - s0.t_s > max_gap_s:
            return "unknown", 0.0, 0.0
        f = (t_s - s0.t_s) / (s1.t_s - s0.t_s)
        return ("airborne", s0.state.x_m + f * (s1.state.x_m - s0.state.x_m),
                s0.state.y_m + f * (s1.state.y_m - s0.state.y_m))


def _tracks(samples: Iterable[TimedState]) -> dict[str, _Track]:
    by_agent: dict[str, list[TimedState]] = {}
    for s in samples:
        by_agent.setdefault(s.state.agent, []).append(s)
    return {a: _Track(v) for a, v in sorted(by_agent.items())}


def separation(samples: Iterable[TimedState], min_separation_m: float, max_gap_s: float = 0.25) -> Separation:
    """The minimum separation between airborne drones over time, and every time two were closer than
    `min_separation_m` [m] (interpolation and exclusions: see the module docstring).

    Args:
        samples: States of every drone, in any order.
        min_separation_m: Distance below which two airborne drones are a violation [m].
        max_gap_s: Longest gap in a drone's states across which its position is interpolated or held [s].
    """
    tracks = _tracks(samples)
    best: Approach | None = None
    violations: list[Approach] = []
    series: list[tuple[float, float]] = []
    comparisons = unknown = 0
    for a, track in tracks.items():
        for s in track.samples:
            if not is_airborne(s.state):
                continue
            nearest = math.inf
            for b, other in tracks.items():
                if b == a:
                    continue
                status, bx, by = other.at(s.t_s, max_gap_s)
                if status != "airborne":
                    unknown += status == "unknown"
                    continue
                d = math.hypot(s.state.x_m - bx, s.state.y_m - by)
                comparisons += 1
                nearest = min(nearest, d)
                if best is None or d < best.distance_m:
                    best = Approach(s.t_s, a, b, d)
                if d < min_separation_m:
                    violations.append(Approach(s.t_s, a, b, d))
            if math.isfinite(nearest):
                series.append((s.t_s, nearest))
    violations.sort(key=lambda v: (v.t_s, v.a, v.b))
    series.sort()
    return Separation(best.distance_m if best is not None else math.inf, best, tuple(violations), comparisons,
                      unknown, tuple(series))


def fence_violations(samples: Iterable[TimedState], fence: Fence, tolerance_m: float = 0.0
                     ) -> tuple[FenceViolation, ...]:
    """Every airborne state outside `fence` by more than `tolerance_m` [m], in time order."""
    x0, y0, x1, y1 = fence
    out: list[FenceViolation] = []
    for s in samples:
        st = s.state
        if not is_airborne(st):
            continue
        outside = max(x0 - st.x_m, st.x_m - x1, y0 - st.y_m, st.y_m - y1)
        if outside > tolerance_m:
            out.append(FenceViolation(s.t_s, st.agent, st.x_m, st.y_m, outside))
    return tuple(sorted(out, key=lambda v: (v.t_s, v.agent)))


def encounters(violations: Iterable[Approach], gap_s: float = 0.5) -> tuple[Encounter, ...]:
    """Separation violations grouped into close encounters: the violations of one pair of drones (either way
    round) with no gap longer than `gap_s` [s] between them, in time order."""
    open_: dict[tuple[str, str], list[Approach]] = {}
    done: list[list[Approach]] = []
    for v in sorted(violations, key=lambda v: v.t_s):
        pair = (min(v.a, v.b), max(v.a, v.b))
        cur = open_.get(pair)
        if cur is not None and v.t_s - cur[-1].t_s > gap_s:
            done.append(cur)
            cur = None
        if cur is None:
            cur = open_[pair] = []
        cur.append(v)
    done.extend(open_.values())
    out = []
    for group in done:
        closest = min(group, key=lambda v: v.distance_m)
        a, b = sorted((group[0].a, group[0].b))
        out.append(Encounter(a, b, group[0].t_s, group[-1].t_s, closest.distance_m, closest.t_s, len(group)))
    return tuple(sorted(out, key=lambda e: (e.t_start_s, e.a, e.b)))
