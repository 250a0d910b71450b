"""The safety invariants of a recorded mission (`mission.mcap`): minimum separation between airborne drones and the
geofence, from every drone state the recorder heard (`shared.coord.invariants` computes them).

Times: the recorder's receive clock (`clock="received"`, one clock for every drone, on any number of hosts) or the
states' own send stamps (`clock="sent"`: exact when every drone's states come from one bridge process, as with
`bridge-sim`, meaningless across hosts whose monotonic clocks differ).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from services.monitor.recording import read_recording
from shared.bus.admission import Admission
from shared.coord.invariants import (
    Approach,
    Encounter,
    Fence,
    FenceViolation,
    TimedState,
    encounters,
    fence_violations,
    parse_fence,
    separation,
)
from shared.msgs.codec import Rejections, decode
from shared.msgs.models import AgentState


@dataclass(frozen=True)
class InvariantReport:
    """The invariants of one recording.

    Attributes:
        path: The recording.
        samples: Drone states checked.
        rejected: Payloads on state keys that did not decode as `AgentState` (not checked).
        drones: Drone ids seen.
        min_separation_m: The separation asked for [m].
        fence: The fence checked (None: not checked).
        min_distance_m: Smallest distance between two airborne drones [m] (inf: never two in the air).
        closest: When and between whom it was seen.
        separation_violations: Every sample closer than `min_separation_m` to an airborne teammate.
        fence_violations: Every airborne state outside the fence.
        comparisons: Drone-to-drone comparisons made; unknown: those skipped for a gap in the other's states.
    """

    path: str
    samples: int
    rejected: int
    drones: tuple[str, ...]
    min_separation_m: float
    fence: Fence | None
    min_distance_m: float
    closest: Approach | None
    separation_violations: tuple[Approach, ...]
    fence_violations: tuple[FenceViolation, ...]
    comparisons: int
    unknown: int

    @property
    def close_encounters(self) -> tuple[Encounter, ...]:
        """The separation violations grouped into close encounters (one pair, no gap over 0.5 s)."""
        return encounters(self.separation_violations)

    @property
    def ok(self) -> bool:
        """No separation or geofence violation."""
        return not self.separation_violations and not self.fence_violations

    def summary(self) -> str:
        """One line for logs and reports."""
        where = (f" ({self.closest.a}-{self.closest.b} at t={self.closest.t_s:.2f} s)"
                 if self.closest is not None else "")
        dist = f"{self.min_distance_m:.3f} m" if math.isfinite(self.min_distance_m) else "never two airborne"
        return (f"{self.samples} states of {len(self.drones)} drones: min separation {dist}{where}, "
                f"{len(self.separation_violations)} samples below {self.min_separation_m:g} m "
                f"({len(self.close_encounters)} encounters), "
                f"{len(self.fence_violations)} outside the fence" + ("" if self.ok else " - VIOLATED"))


def recorded_states(path: str | Path, clock: Literal["received", "sent"] = "received"
                    ) -> tuple[list[TimedState], int]:
    """Every drone state of a recording (keys ending in `/state`) with its time [s] on `clock`, and how many
    state payloads did not decode. States no service would have taken (on another drone's key, or older than one
    already heard from that sender: a replay) are left out, as the bus leaves them out (`shared.bus.admission`)."""
    rej = Rejections()
    admission = Admission()
    out: list[TimedState] = []
    for t_mono_ns, _t_wall_ns, key, payload in read_recording(path):
        if not key.endswith("/state"):
            continue
        st = decode(payload, AgentState, rej)
        if st is not None and admission.check(key, st) is None:
            t_ns = t_mono_ns if clock == "received" else st.hdr.t_mono_ns
            out.append(TimedState(t_ns / 1e9, st))
    return out, rej.total


def check_recording(path: str | Path, min_separation_m: float = 1.0, fence: Fence | str | None = None,
                    clock: Literal["received", "sent"] = "received", max_gap_s: float = 0.25) -> InvariantReport:
    """Check the separation and geofence invariants of a mission recording.

    Args:
        path: A `mission.mcap` (`services.monitor.recording`).
        min_separation_m: Separation between airborne drones [m] (the arbiter's `--min-separation`, 1.0 m).
        fence: (x_min, y_min, x_max, y_max) [m, map frame], or the arbiter's `--fence` string; None: not checked.
        clock: Which times to compare drones at (see the module docstring).
        max_gap_s: Longest gap in a drone's states that is interpolated across [s].

    Raises:
        ValueError: a fence string that is not four numbers.
    """
    box = parse_fence(fence) if isinstance(fence, str) else fence
    states, rejected = recorded_states(path, clock)
    sep = separation(states, min_separation_m, max_gap_s)
    return InvariantReport(
        path=str(path), samples=len(states), rejected=rejected,
        drones=tuple(sorted({s.state.agent for s in states})), min_separation_m=min_separation_m, fence=box,
        min_distance_m=sep.min_distance_m, closest=sep.closest, separation_violations=sep.violations,
        fence_violations=fence_violations(states, box) if box is not None else (), comparisons=sep.comparisons,
        unknown=sep.unknown)
