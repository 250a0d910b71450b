"""The arbiter's orphan policy: when a drone whose planner is lost is landed, and when it may take off again. Pure:
no I/O, time passed in.

A drone is an orphan while its planner is lost (`shared.coord.liveness`). It holds; after `land_after_s` (and
while some planner is still heard: a planning host that is cut off lands nobody) it is landed where it is: an
`OrphanAction("land")`. A landed orphan flies again once

* its planner is back (a resumed or restarted process, or a standby that took over its id) and has stayed heard,
  token and fresh heartbeats, for `steady_s` without a loss in between;
* the drone reports `landed` (not still landing; an e-stopped drone never takes off again: an e-stop is final);
* nothing latched the mission (`estop`, `landing`), and the mission is not complete;
* the spot above it is clear: no teammate in the air within `clear_m` of it, none flying to a target that close,
  and no teammate's remaining straight path (position to target) passing that close.

Then `OrphanAction("takeoff")` comes once; if the drone is still `landed` `retry_s` later (the command may have
been lost), again, at most `max_tries` times per landing. Each action carries the reason the arbiter publishes in
its goal (`Goal.reason`), so a monitor can list orphan landings and re-take-offs with times. A restarted arbiter
takes a drone it first hears `landed` as one it landed (`on_first_state`), so a restart between an orphan landing
and the re-take-off loses nothing.

    >>> p = OrphanPolicy(land_after_s=2.0, steady_s=1.0)
    >>> p.step(0.0, {"cf2": "no heartbeat"}, True, {"cf2": "flying"}, {}, {})
    []
    >>> [a.kind for a in p.step(2.0, {"cf2": "no heartbeat"}, True, {"cf2": "flying"}, {}, {})]
    ['land']
    >>> here = {"cf2": (3.0, 4.0)}
    >>> p.step(4.0, {}, True, {"cf2": "landed"}, here, {}), [a.kind for a in p.step(5.0, {}, True,
    ...                                                       {"cf2": "landed"}, here, {})]
    ([], ['takeoff'])
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Literal

AIRBORNE_MODES = ("takeoff", "flying", "hovering", "landing")
"""Modes of a drone in the air (or on its way up or down)."""
LAND_REASON = "orphan landing"
"""Prefix of `Goal.reason` on the arbiter's landing of a drone whose planner is lost."""
TAKEOFF_REASON = "re-take-off"
"""Prefix of `Goal.reason` on the arbiter's take-off of a landed orphan whose planner is back."""


@dataclass(frozen=True)
class OrphanAction:
    """What the arbiter is to do with one drone now: land it, or take it off again (`reason` for the goal)."""

    agent: str
    kind: Literal["land", "takeoff"]
    reason: str


@dataclass
class OrphanPolicy:
    """Orphan landings and re-take-offs of one mission.

    Attributes:
        land_after_s: An orphan is landed after its planner has been lost this long [s].
        steady_s: A returned planner must be heard this long without a loss before its drone takes off [s].
        clear_m: No teammate (position, target or remaining path) closer than this to the spot above the drone [m].
        retry_s: A take-off not taken up (the drone still `landed`) is asked again after this long [s].
        max_tries: Take-offs asked at most this many times per landing (a bridge that refuses them, for a low
            battery say, is not asked for ever).
    """

    land_after_s: float = 2.0
    steady_s: float = 1.5
    clear_m: float = 1.0
    retry_s: float = 2.0
    max_tries: int = 3
    orphaned: dict[str, float] = field(default_factory=dict)
    """Drone -> since when its planner is lost."""
    landed: dict[str, float] = field(default_factory=dict)
    """Drones this policy landed (and has not taken off again) -> when."""
    back_since: dict[str, float] = field(default_factory=dict)
    """Landed orphans whose planner is heard again -> since when, without a loss."""
    takeoff_at: dict[str, float] = field(default_factory=dict)
    """Drones told to take off -> when (until they are seen airborne)."""
    tries: dict[str, int] = field(default_factory=dict)
    """Take-offs asked since each drone's landing."""

    def on_first_state(self, agent: str, mode: str, now: float) -> None:
        """The first state this (perhaps restarted) arbiter hears of a drone: one already `landed` mid-mission was
        landed by an arbiter before it (only landings leave a drone `landed`), so it is taken as this policy's own
        orphan landing and may take off again once its planner is steady. (A drone landed for another reason, a
        low battery, a land-all, the mission's end, is refused by its bridge.)"""
        if mode == "landed":
            self.landed.setdefault(agent, now)

    def step(self, now: float, lost: Mapping[str, str], any_planner: bool, modes: Mapping[str, str],
             positions: Mapping[str, tuple[float, float]], targets: Mapping[str, tuple[float, float]],
             latched: str = "", complete: bool = False) -> list[OrphanAction]:
        """The actions due now.

        Args:
            now: Time [s].
            lost: Drones whose planner is lost now, with why.
            any_planner: Some planner is heard (False: nobody is landed and nobody is orphaned).
            modes: Each drone's last reported mode.
            positions: Each drone's last position [m, map frame].
            targets: Reserved targets of drones flying to them [m, map frame].
            latched: The arbiter's latch ("estop", "landing" or "").
            complete: The mission is complete (nobody takes off again).
        """
        out: list[OrphanAction] = []
        if not any_planner:
            self.orphaned.clear()
            lost = {}
        for agent in list(self.orphaned):
            if agent not in lost:
                del self.orphaned[agent]
        for agent, why in lost.items():
            self.orphaned.setdefault(agent, now)
            self.back_since.pop(agent, None)
            self.takeoff_at.pop(agent, None)
            if (agent not in self.landed and now - self.orphaned[agent] >= self.land_after_s
                    and modes.get(agent) in AIRBORNE_MODES and not latched):
                self.landed[agent] = now
                self.tries.pop(agent, None)
                out.append(OrphanAction(agent, "land", f"{LAND_REASON}: planner lost ({why}) for "
                                                       f"{now - self.orphaned[agent]:.1f} s"))
        for agent in list(self.landed):
            mode = modes.get(agent)
            if mode == "estop" or latched == "estop":
                del self.landed[agent]  # final: never flies again
                self.back_since.pop(agent, None)
                continue
            if agent in lost:
                continue
            if agent in self.takeoff_at and mode in AIRBORNE_MODES and mode != "landing":
                del self.landed[agent], self.takeoff_at[agent]
                self.back_since.pop(agent, None)
                self.tries.pop(agent, None)
                continue
            if self.tries.get(agent, 0) >= self.max_tries:
                continue
            since = self.back_since.setdefault(agent, now)
            if (now - since < self.steady_s or mode != "landed" or latched or complete
                    or now - self.takeoff_at.get(agent, -math.inf) < self.retry_s
                    or not self.spot_clear(agent, modes, positions, targets)):
                continue
            self.takeoff_at[agent] = now
            self.tries[agent] = self.tries.get(agent, 0) + 1
            out.append(OrphanAction(agent, "takeoff", f"{TAKEOFF_REASON}: planner back for {now - since:.1f} s"))
        return out

    def spot_clear(self, agent: str, modes: Mapping[str, str], positions: Mapping[str, tuple[float, float]],
                   targets: Mapping[str, tuple[float, float]]) -> bool:
        """Whether no teammate in the air is, flies to, or passes within `clear_m` of the spot above `agent`."""
        me = positions.get(agent)
        if me is None:
            return False
        for other, p in positions.items():
            if other == agent or modes.get(other) not in AIRBORNE_MODES:
                continue
            t = targets.get(other, p)
            if segment_distance(p, t, me) < self.clear_m:
                return False
        return True


def segment_distance(a: tuple[float, float], b: tuple[float, float], q: tuple[float, float]) -> float:
    """Distance from point q to the segment a-b [m]."""
    dx, dy = b[0] - a[0], b[1] - a[1]
    len2 = dx * dx + dy * dy
    u = 0.0 if len2 < 1e-18 else min(1.0, max(0.0, ((q[0] - a[0]) * dx + (q[1] - a[1]) * dy) / len2))
    return math.hypot(a[0] + u * dx - q[0], a[1] + u * dy - q[1])
