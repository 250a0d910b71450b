"""When an operator's e-stop or land-all ends a mission (a pure decision; the launcher feeds it).

An e-stop or a land-all, from `marvel estop`, the dashboard or any operator on the bus, ends the mission once every
drone has taken it: each drone's bridge reports `estop` (after an e-stop) or `landed` / `estop` (after a land-all).
The end reason is then `estop` or `land-all`, and the report says who sent it, when, why, and how long each drone
took. A drone that has not confirmed when the wait is over is named as unconfirmed and the mission ends anyway:
after an e-stop there is nothing left to fly.

An e-stop after a land-all wins (it is the stronger command); the arbiter's relay of a command (`relay: ...`) is the
same command, not a new one; the launcher's own land-all at the mission end is not an operator's.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

END_REASONS = {"estop": "estop", "land": "land-all"}
"""Command -> the mission's end reason."""
DONE_MODES = {"estop": frozenset({"estop"}), "land": frozenset({"landed", "estop"})}
"""Command -> the drone modes that mean a drone has carried it out."""
RELAY_PREFIX = "relay: "


@dataclass(frozen=True)
class OperatorCommand:
    """An e-stop or land-all seen on the bus.

    Attributes:
        command: `estop` or `land`.
        sender: The sending session (`operator-cli`, `dashboard-main`, ...).
        reason: The reason it carried.
        t_s: When the launcher saw it [s since the mission's start].
    """

    command: str
    sender: str
    reason: str
    t_s: float


@dataclass
class CommandEnd:
    """Decides whether an operator's command has ended the mission.

    Args:
        me: The launcher's own sender name (its land-all at the end is not an operator's).
        estop_wait_s: How long to wait for every drone to be e-stopped [s].
        land_wait_s: How long to wait for every drone to be landed [s].
    """

    me: str
    estop_wait_s: float = 5.0
    land_wait_s: float = 60.0
    linger_s: float = 1.0
    """Once every drone has carried the command out, the mission goes on this long before it ends [s], so that
    monitors, the dashboard and the recording show the drones' final states."""
    command: OperatorCommand | None = None
    done_at: dict[str, float] = field(default_factory=dict)
    """Drone -> when it was first seen carrying the command out [s since the mission's start]."""

    def on_command(self, command: str, sender: str, reason: str, t_s: float) -> None:
        """Take an e-stop (`estop`) or land-all (`land`) message seen at `t_s`."""
        if sender == self.me:
            return
        relay = reason.startswith(RELAY_PREFIX)
        if self.command is not None and (relay or self.command.command == "estop" or command == "land"):
            return  # the same command again, a relay of it, or a weaker one
        if self.command is not None:  # an e-stop after a land-all: the drones' progress so far no longer counts
            self.done_at.clear()
        self.command = OperatorCommand(command, f"{sender} (relay)" if relay else sender, reason, t_s)

    def decide(self, modes: Mapping[str, str], team: list[str], t_s: float) -> str | None:
        """The end reason once the command is carried out by every drone of `team` (their current `modes`) or its
        wait is over; None while the mission goes on."""
        if self.command is None:
            return None
        wanted = DONE_MODES[self.command.command]
        for agent in team:
            if modes.get(agent) in wanted:
                self.done_at.setdefault(agent, t_s)
        wait = self.estop_wait_s if self.command.command == "estop" else self.land_wait_s
        carried_out = all(a in self.done_at for a in team)
        if carried_out and t_s - max((self.done_at[a] for a in team), default=t_s) >= self.linger_s:
            return END_REASONS[self.command.command]
        if t_s - self.command.t_s >= wait + self.linger_s:
            return END_REASONS[self.command.command]
        return None

    def unconfirmed(self, team: list[str]) -> list[str]:
        """The drones of `team` not seen carrying the command out (all of them before any command)."""
        return [a for a in team if a not in self.done_at]

    def figures(self, team: list[str]) -> dict[str, Any] | None:
        """The report's record of the command: who, when, why, each drone's confirmation delay, the unconfirmed."""
        c = self.command
        if c is None:
            return None
        return {"command": END_REASONS[c.command], "sender": c.sender, "reason": c.reason, "t_s": round(c.t_s, 3),
                "confirmed_after_s": {a: round(self.done_at[a] - c.t_s, 3) for a in team if a in self.done_at},
                "unconfirmed": self.unconfirmed(team)}


@dataclass
class LeadWatch:
    """On a host that does not lead: how long the lead's map server has been gone (from its liveliness tokens).

    The lead's launcher supervises the map server, and the map server dies with its launcher, so a map server gone
    for longer than a restart or a partition takes means the lead is gone: the host's own part of the mission ends
    (`UpSettings.lead_lost_s`)."""

    zids: set[str] = field(default_factory=set)
    gone_since_s: float | None = None

    def on_token(self, zid: str, alive: bool, now_s: float) -> None:
        """Take a map-server liveliness event (session `zid` appeared or went) at `now_s`."""
        (self.zids.add if alive else self.zids.discard)(zid)
        if self.zids:
            self.gone_since_s = None
        elif self.gone_since_s is None:
            self.gone_since_s = now_s

    def gone_for_s(self, now_s: float) -> float:
        """How long no map server has been alive [s] (0 while one is)."""
        return 0.0 if self.gone_since_s is None else now_s - self.gone_since_s


@dataclass(frozen=True)
class End:
    """Why a mission ends, and the line that tells the operator (None: the reason says it all)."""

    reason: str
    message: str | None = None


@dataclass
class MissionEnds:
    """Every end condition of a mission run but the launcher's own supervision of its children, decided from what
    the launcher has seen (pure; times in seconds of `time.monotonic()`, passed in).

    Args:
        leads: This host decides the mission's end (it runs the map server).
        done_coverage, stall_s, max_time_s, lead_lost_s: `UpSettings`' thresholds.
        t_start_s: When every service was up.
        operator: The e-stop / land-all decision (`CommandEnd`).
    """

    leads: bool
    done_coverage: float
    stall_s: float
    max_time_s: float
    lead_lost_s: float
    t_start_s: float
    operator: CommandEnd
    best_coverage: float = -1.0
    last_change_s: float | None = None

    def check(self, now_s: float, *, stopped: bool, lead_end: tuple[str, str] | None, lead_gone_s: float,
              coverage: float | None, modes: Mapping[str, str], team: list[str]) -> End | None:
        """The end, in order of precedence: Ctrl-C (`stopped`), the lead host's `MissionEnd` (`lead_end`: its sender
        and reason), the lead lost, coverage reached, an operator's command carried out, no progress for `stall_s`,
        the time limit; None while the mission goes on."""
        if self.last_change_s is None:
            self.last_change_s = self.t_start_s
        if stopped:
            return End("interrupted")
        if lead_end is not None:
            return End(lead_end[1], f"mission ended by {lead_end[0]}: {lead_end[1]}")
        if not self.leads and lead_gone_s > self.lead_lost_s:
            return End("lead lost", f"the map server (the lead host's) has been gone for {self.lead_lost_s:g} s: "
                       "ending this host's part of the mission")
        if self.leads and coverage is not None and coverage > self.done_coverage:
            return End("coverage")
        if self.leads:
            by_command = self.operator.decide(modes, team, now_s - self.t_start_s)
            if by_command is not None:
                cmd = self.operator.command
                assert cmd is not None
                u = self.operator.unconfirmed(team)
                return End(by_command, f"mission ended by {cmd.sender}'s {by_command} ({cmd.reason!r})"
                           + (f"; not confirmed by {', '.join(u)}" if u else ""))
        if coverage is not None and coverage > self.best_coverage:
            self.best_coverage, self.last_change_s = coverage, now_s
        elif self.leads and self.operator.command is None and now_s - self.last_change_s > self.stall_s:
            return End("stalled")
        if now_s - self.t_start_s > self.max_time_s:
            return End("time_limit")
        return None
