"""Everything the arbiter service decides, without I/O: messages and the time go in, the messages to publish and the
lines to log come out. `services/arbiter/service.py` only moves messages between the bus and this core.

What it holds beside the rules (`shared.coord.arbiter.Arbiter`):

* the start-up gate (`StartupGate`): intents that come before the arbiter knows where every drone will be wait,
  the newest per drone, and are answered when it opens;
* the e-stop and land-all latch: once an operator's (not its own relay's) `EStop` or `LandAll` came, the rules
  refuse every goal, and the command is published again every `relay_every_s` (an e-stop is never replaced by a
  land-all);
* the orphan policy (`shared.coord.orphans.OrphanPolicy`): a drone whose planner is lost is landed, and taken off
  again once its planner is back, as goals with `land` / `takeoff` and the reason.

    >>> from shared.msgs.models import AgentState, Header, Intent
    >>> stamps = iter(range(1, 100))
    >>> def stamp() -> Header:
    ...     return Header(sender="arbiter-main", seq=next(stamps), t_mono_ns=0, t_wall_ns=0)
    >>> loop = ArbiterLoop(stamp, "arbiter-main", settle_s=0.0)
    >>> loop.on_state(AgentState(hdr=stamp(), agent="cf1", x_m=0.0, y_m=0.0, z_m=1.0, yaw_rad=0.0), 0.0, 0.0)
    >>> it = Intent(hdr=stamp(), agent="cf1", x_m=4.0, y_m=0.0, yaw_rad=0.0)
    >>> [(g.agent, g.hold) for g in loop.on_intent(it, now_s=0.0)]
    [('cf1', False)]
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

from shared.coord.arbiter import Arbiter, ArbiterSettings, StartupGate
from shared.coord.orphans import AIRBORNE_MODES, OrphanPolicy
from shared.msgs.models import AgentState, EStop, Goal, Header, Intent, LandAll

OBSTACLE_MODES = ("takeoff", "flying", "hovering")
"""Modes of a drone the arbiter treats as in the air at its position (one taking off, first or again, included:
nobody is sent over it; it takes goals once its planner sees it flying)."""


@dataclass
class Outputs:
    """What one call of the core asks the service to do: publish `goals` (each on its drone's key) and `commands`,
    log `warnings` and `infos`."""

    goals: list[Goal] = field(default_factory=list)
    commands: list[EStop | LandAll] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    infos: list[str] = field(default_factory=list)


class ArbiterLoop:
    """The arbiter's state between messages: the rules, the start-up gate, the latch and relay, the orphans.

    Args:
        stamp: Makes the header of each message the arbiter publishes.
        sender: The sender name in those headers (the arbiter's own relays are not operators' commands).
        rules: The approval rules.
        relay_every_s: Period of the latched command's relay [s].
        orphan_land_s: A drone whose planner has been lost this long is landed [s].
        orphan_steady_s: A landed orphan's planner must be heard this long before it takes off again [s].
        settle_s: The start-up gate's shortest listening time [s].
    """

    def __init__(self, stamp: Callable[[], Header], sender: str, rules: ArbiterSettings | None = None,
                 relay_every_s: float = 1.0, orphan_land_s: float = 2.0, orphan_steady_s: float = 1.5,
                 settle_s: float = 1.0) -> None:
        self.stamp = stamp
        self.sender = sender
        self.rules = rules or ArbiterSettings()
        self.core = Arbiter(self.rules)
        self.relay_every_s = relay_every_s
        self.orphan_land_s = orphan_land_s
        self.gate = StartupGate(settle_s=settle_s)
        self.gate_open = False
        self.waiting: dict[str, Intent] = {}
        self.orphans = OrphanPolicy(land_after_s=orphan_land_s, steady_s=orphan_steady_s,
                                    clear_m=self.rules.min_separation_m)
        self.modes: dict[str, str] = {}
        self.complete = False
        self.latched: EStop | LandAll | None = None
        self.next_relay_s = 0.0

    # ------------------------------------------------------------------ messages
    def on_state(self, st: AgentState, t_s: float, now_s: float) -> None:
        """A drone's state, received at `t_s` (monotonic [s])."""
        self.core.update_pose(st.agent, st.x_m, st.y_m, st.yaw_rad, st.mode in OBSTACLE_MODES,
                              st.goal_id if st.at_goal else None, lost=st.mode == "lost", goal_id=st.goal_id)
        self.core.seen_goal(st.agent, st.goal_id)
        if st.agent not in self.modes:
            self.orphans.on_first_state(st.agent, st.mode, now_s)
        self.modes[st.agent] = st.mode
        self.gate.on_state(st.agent, st.mode in AIRBORNE_MODES, st.at_goal, t_s, goal_id=st.goal_id)

    def on_mission_complete(self) -> None:
        """The map server declared the mission complete: no orphan takes off again."""
        self.complete = True

    def on_intent(self, it: Intent, now_s: float) -> list[Goal]:
        """A planner's intent: its goal (approved, or a hold with the reason), or nothing while the gate is closed
        (the intent waits, replacing the drone's older waiting one)."""
        if not self.gate.check(now_s):
            self.waiting[it.agent] = it
            return []
        return [self._answer(it)]

    def on_command(self, cmd: EStop | LandAll) -> None:
        """An operator's e-stop or land-all (the arbiter's own relays are ignored): latched for good."""
        if cmd.hdr.sender == self.sender:
            return
        self.core.latch("estop" if isinstance(cmd, EStop) else "landing")
        if isinstance(cmd, EStop) or not isinstance(self.latched, EStop):
            self.latched = cmd

    # ------------------------------------------------------------------ time
    def tick(self, now_s: float, lost: Mapping[str, str], any_planner: bool) -> Outputs:
        """Called after every message and at least every 0.2 s: `lost` maps each drone whose planner is lost to
        why, `any_planner` says whether any planner at all is heard."""
        out = Outputs()
        if not self.gate_open and self.gate.check(now_s):
            self.gate_open = True
            out.infos.append(f"knows where every drone will be ({now_s - (self.gate.started_s or now_s):.1f} s after "
                             f"the first state): deciding {len(self.waiting)} waiting intents")
        if self.waiting and self.gate_open:
            out.goals += [self._answer(it) for it in self.waiting.values()]
            self.waiting.clear()
        if lost and not any_planner and self.orphans.orphaned:
            out.warnings.append("no planner heard: every drone holds; none is landed while no planner is heard")
        for agent, why in lost.items():
            if any_planner and agent not in self.orphans.orphaned:
                out.warnings.append(f"{agent}: its planner is lost ({why}): it holds; landing in "
                                    f"{self.orphan_land_s:.0f} s unless a planner takes it over")
        positions = {a: (p.x_m, p.y_m) for a, p in self.core.poses.items()}
        for act in self.orphans.step(now_s, dict(lost), any_planner, self.modes, positions, dict(self.core.targets),
                                     self.core.latched, self.complete):
            p = self.core.poses.get(act.agent)
            x, y, yaw = (p.x_m, p.y_m, p.yaw_rad) if p else (0.0, 0.0, 0.0)
            out.goals.append(Goal(hdr=self.stamp(), agent=act.agent, goal_id=0, x_m=x, y_m=y,
                                  z_m=0.0 if act.kind == "land" else self.rules.flight_height_m, yaw_rad=yaw,
                                  intent_seq=0, hold=True, land=act.kind == "land", takeoff=act.kind == "takeoff",
                                  reason=act.reason))
            out.warnings.append(f"{act.agent}: {'landing it' if act.kind == 'land' else 'taking it off again'} "
                                f"({act.reason})")
        if self.latched is not None and now_s >= self.next_relay_s:
            self.next_relay_s = now_s + self.relay_every_s
            reason = f"relay: {self.latched.reason}"
            out.commands.append(EStop(hdr=self.stamp(), reason=reason) if isinstance(self.latched, EStop)
                                else LandAll(hdr=self.stamp(), reason=reason))
        return out

    # ------------------------------------------------------------------ internals
    def _answer(self, it: Intent) -> Goal:
        v = self.core.decide(it.agent, it.x_m, it.y_m, it.yaw_rad)
        return Goal(hdr=self.stamp(), agent=it.agent, goal_id=v.goal_id, x_m=v.x_m, y_m=v.y_m,
                    z_m=self.rules.flight_height_m, yaw_rad=v.yaw_rad, intent_seq=it.hdr.seq, hold=not v.approved,
                    reason=v.reason)
