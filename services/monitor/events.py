"""The mission's event log: what happened, when and to whom, from the messages the monitor sees and the facts
only the launcher knows (its children's restarts and exits, the end).

Pure: `EventLog.feed(msg, t_ns)` takes a decoded message with its receive time, `EventLog.note(...)` a launcher
fact, and `EventLog.events(t0_ns)` gives the time-ordered list. Each happening is one event:

* a drone's mode (its bridge's `AgentState.mode`): one event per change into `lost`, out of `lost`, into `estop`
  and into `landed`, and one per take-off (from the ground; `took_off_again` once it had flown before);
* an orphan landing (a `Goal` with `land=True`): once per drone until it gets a goal that is not a landing; the
  same for an order to take a landed drone off again (`Goal.takeoff`, `takeoff_order`);
* `EStop`, `LandAll` and `MissionEnd`: once per sender and reason (repeats and relays are counted, not listed);
* a service's heartbeats: `service_silent` once they stop for `silent_s`, `service_back` when they come again or
  a new process of the same sender starts (its sequence numbers begin anew); a planner that comes back while a
  standby planner was waiting and that standby then goes quiet is a `standby_takeover`;
* a service's `Heartbeat.errors` rising: at most one event per `error_every_s` with the new count (the last
  count is always listed);
* the mission's state (`Mission.state`) changing, and a radio link closing or reopening (`LinkStats.up`);
* what a bridge decided about a drone on its own (`DroneNote`, kind `bridge`): each note once per drone and text.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from pydantic import BaseModel

from shared.coord.liveness import HEARTBEAT_TIMEOUT_S
from shared.msgs.models import AgentState, DroneNote, EStop, Goal, Heartbeat, LandAll, LinkStats, Mission, MissionEnd

EVENT_CAP = 10_000
"""Events kept by one log (a flapping link cannot fill the memory); later ones are only counted."""
ERROR_EVERY_S = 5.0
"""A service's rising error count makes at most one event this often [s]."""
STANDBY_PREFIX = "planner-standby-"
"""Heartbeat senders of standby planners that wait for a drone to take over."""
STANDBY_WINDOW_S = (3.0, 1.0)
"""A planner that comes back is a standby's takeover when a standby was last heard within this long before
(first) or after (second) the return [s]."""
AIRBORNE = ("takeoff", "flying", "hovering")
"""Modes of a drone that has taken off."""


@dataclass(frozen=True)
class Event:
    """One thing that happened in a mission.

    Attributes:
        t_s: When, in seconds since the mission's start (the monitor's first message).
        kind: What (`landed`, `orphan_landing`, `estop`, `restart`, ...).
        who: The drone or service it happened to, or the sender of a command.
        detail: Free text (a reason, an exit code, a count).
    """

    t_s: float
    kind: str
    who: str
    detail: str = ""

    def as_dict(self) -> dict[str, Any]:
        """The event as a JSON-ready dict."""
        return {"t_s": round(self.t_s, 3), "kind": self.kind, "who": self.who, "detail": self.detail}


@dataclass
class _Entry:
    t_ns: int
    kind: str
    who: str
    detail: str
    repeats: int = 0


@dataclass
class _Service:
    last_ns: int
    seq: int
    errors: int = 0
    reported: int = 0
    reported_ns: int | None = None
    raised_ns: int = 0
    decisions: int = 0


class EventLog:
    """The events of one mission, deduplicated (see the module's description); time injected."""

    def __init__(self, silent_s: float = HEARTBEAT_TIMEOUT_S, error_every_s: float = ERROR_EVERY_S,
                 cap: int = EVENT_CAP) -> None:
        self.silent_ns = int(silent_s * 1e9)
        self.error_every_ns = int(error_every_s * 1e9)
        self.cap = cap
        self.dropped = 0
        """Events not kept (over `cap`)."""
        self._entries: list[_Entry] = []
        self._modes: dict[str, str] = {}
        self._flown: set[str] = set()
        self._landing: set[str] = set()
        self._relaunching: set[str] = set()
        self._commands: dict[tuple[str, str, str], _Entry] = {}
        self._services: dict[str, _Service] = {}
        self._silent: set[str] = set()
        self._standby_last: dict[str, int] = {}
        self._returns: list[tuple[int, str]] = []
        """Planners that came back: the index of their `service_back` entry and the sender."""
        self._links: dict[str, bool] = {}
        self._mission_state: str | None = None
        self._notes: set[tuple[str, str]] = set()
        self._ended = False
        self._checked_ns = 0

    def _add(self, t_ns: int, kind: str, who: str, detail: str = "") -> _Entry | None:
        if len(self._entries) >= self.cap:
            self.dropped += 1
            return None
        entry = _Entry(int(t_ns), kind, who, detail)
        self._entries.append(entry)
        return entry

    def note(self, t_ns: int, kind: str, who: str, detail: str = "") -> None:
        """Add a fact from outside the messages (a launcher's restart of a child, a child's exit, the end), at
        `t_ns` on the clock of the receive times."""
        self._add(t_ns, kind, who, detail)

    def feed(self, msg: BaseModel, t_ns: int) -> None:
        """Take one admitted message, received at `t_ns` (monotonic [ns])."""
        t = int(t_ns)
        if isinstance(msg, AgentState):
            self._on_state(msg, t)
        elif isinstance(msg, Goal):
            self._on_goal(msg, t)
        elif isinstance(msg, Heartbeat):
            self._on_heartbeat(msg, t)
        elif isinstance(msg, (EStop, LandAll, MissionEnd)):
            kind = {EStop: "estop", LandAll: "land_all", MissionEnd: "mission_end"}[type(msg)]
            key = (kind, msg.hdr.sender, msg.reason)
            seen = self._commands.get(key)
            if seen is not None:
                seen.repeats += 1
            else:
                entry = self._add(t, kind, msg.hdr.sender, msg.reason)
                if entry is not None:
                    self._commands[key] = entry
            if isinstance(msg, MissionEnd):
                self._ended = True  # the services stop now: their silence is no news
        elif isinstance(msg, Mission):
            if msg.state != self._mission_state:
                if self._mission_state is not None or msg.state != "starting":
                    self._add(t, "mission", msg.hdr.sender, f"{msg.state} (coverage {100 * msg.coverage:.1f} %)")
                self._mission_state = msg.state
        elif isinstance(msg, LinkStats):
            was = self._links.get(msg.agent, True)
            if msg.up != was:
                self._add(t, "radio_up" if msg.up else "radio_down", msg.agent, f"reconnects {msg.reconnects}")
            self._links[msg.agent] = msg.up
        elif isinstance(msg, DroneNote) and (msg.agent, msg.what) not in self._notes:
            self._notes.add((msg.agent, msg.what))
            self._add(t, "bridge", msg.agent, msg.what)
        self._check_silence(t)

    def _on_state(self, st: AgentState, t: int) -> None:
        prev = self._modes.get(st.agent)
        mode = st.mode
        self._modes[st.agent] = mode
        if mode == prev:
            return
        if mode == "lost":
            self._add(t, "link_lost", st.agent, f"mode lost (was {prev or 'unknown'})")
        elif prev == "lost":
            self._add(t, "link_back", st.agent, f"mode {mode}")
        if mode == "estop":
            self._add(t, "estopped", st.agent, f"was {prev or 'unknown'}")
        elif mode == "landed" and prev is not None:
            self._add(t, "landed", st.agent, f"was {prev}")
        elif mode in AIRBORNE and (prev in ("idle", "landed", "estop") or (prev is None and mode == "takeoff")):
            again = st.agent in self._flown
            self._add(t, "took_off_again" if again else "took_off", st.agent,
                      f"was {prev}" if prev else "its first state")
        if mode in AIRBORNE:
            self._flown.add(st.agent)

    def _on_goal(self, g: Goal, t: int) -> None:
        if not g.land:
            self._landing.discard(g.agent)
        elif g.agent not in self._landing:
            self._landing.add(g.agent)
            self._add(t, "orphan_landing", g.agent, f"{g.reason or 'land'} (by {g.hdr.sender})")
        if not g.takeoff:  # the arbiter's order to fly a landed orphan again once its planner is back
            self._relaunching.discard(g.agent)
        elif g.agent not in self._relaunching:
            self._relaunching.add(g.agent)
            self._add(t, "takeoff_order", g.agent, f"{g.reason or 'take off'} (by {g.hdr.sender})")

    def _on_heartbeat(self, hb: Heartbeat, t: int) -> None:
        sender = hb.hdr.sender
        if sender.startswith(STANDBY_PREFIX):
            if sender not in self._standby_last:
                self._add(t, "standby_joined", sender, "a standby planner waits for a drone to take over")
            self._standby_last[sender] = t
            return
        s = self._services.get(sender)
        if s is None:
            s = self._services[sender] = _Service(last_ns=t, seq=hb.hdr.seq)
        else:
            new_process = hb.hdr.seq < s.seq
            if sender in self._silent or new_process:
                gap = (t - s.last_ns) / 1e9
                what = "a new process" if new_process else "heard again"
                entry = self._add(t, "service_back", sender, f"{what} after {gap:.1f} s")
                if entry is not None and hb.role == "planner":
                    self._returns.append((len(self._entries) - 1, sender))
                self._silent.discard(sender)
            if new_process:  # its counts begin anew
                s.errors = s.reported = 0
                s.reported_ns = None
            s.last_ns, s.seq = t, hb.hdr.seq
        if hb.errors > s.errors:
            s.raised_ns = t
        s.errors, s.decisions = hb.errors, hb.decisions
        if s.errors > s.reported and (s.reported_ns is None or t - s.reported_ns >= self.error_every_ns):
            self._add(t, "errors", sender, _errors_detail(sender, s))
            s.reported, s.reported_ns = s.errors, t

    def _check_silence(self, t: int) -> None:
        if self._ended or t - self._checked_ns < 100_000_000:
            return
        self._checked_ns = t
        for sender, s in self._services.items():
            if sender not in self._silent and t - s.last_ns > self.silent_ns:
                self._silent.add(sender)
                self._add(s.last_ns + self.silent_ns, "service_silent", sender,
                          f"no heartbeat for {self.silent_ns / 1e9:.1f} s")

    def events(self, t0_ns: int) -> list[Event]:
        """Every event so far in time order, times in seconds since `t0_ns` (repeats counted in the detail, a
        service's latest error count listed even when its rise came within `error_every_s` of the last)."""
        rows = [(e.t_ns, i, e.kind, e.who, e.detail + (f" (and {e.repeats} repeats)" if e.repeats else ""))
                for i, e in enumerate(self._entries)]
        for i, sender in self._returns:
            entry = self._entries[i]
            standby = [sb for sb, last in sorted(self._standby_last.items())
                       if entry.t_ns - STANDBY_WINDOW_S[0] * 1e9 <= last <= entry.t_ns + STANDBY_WINDOW_S[1] * 1e9]
            if standby:
                rows[i] = (entry.t_ns, i, "standby_takeover", sender,
                           f"{standby[0]} took its drone over ({entry.detail})")
        n = len(rows)
        for sender, s in self._services.items():
            if s.errors > s.reported:
                rows.append((s.raised_ns, n, "errors", sender, _errors_detail(sender, s)))
                n += 1
        rows.sort(key=lambda r: (r[0], r[1]))
        return [Event((t - t0_ns) / 1e9, kind, who, detail) for t, _, kind, who, detail in rows]

    def modes(self) -> dict[str, str]:
        """The last mode of every drone seen (`flying`, `landed`, `estop`, `lost`, ...)."""
        return dict(sorted(self._modes.items()))


def counted_errors(role: str, errors: int, decisions: int) -> str:
    """What a service's heartbeat counts say (`Heartbeat.errors` / `decisions`): a map server counts its snapshot
    writes, a planner its decisions (the one place that reads them for the report and its events)."""
    if role == "map-server":
        return f"{errors} of {errors + decisions} snapshot writes failed"
    return f"{errors} errors in {decisions} decisions" if decisions else f"{errors} errors"


def _errors_detail(sender: str, s: _Service) -> str:
    return counted_errors(sender.rsplit("-", 1)[0], s.errors, s.decisions)
