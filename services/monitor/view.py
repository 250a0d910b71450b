"""What a mission looks like from its messages: the monitor's model, fed by subscriptions or a recording.

Pure: `feed(key, payload, t_mono_ns)` in, figures out. The launcher, the live monitor, `marvel replay` and the
service benchmark all read missions through it.
"""

from __future__ import annotations

import time
from collections import defaultdict, deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from services.monitor.events import Event, EventLog
from shared.bus.admission import Admission
from shared.coord.liveness import HEARTBEAT_TIMEOUT_S
from shared.msgs.codec import Rejections, decode
from shared.msgs.models import AgentState, Goal, Heartbeat, Intent, LinkStats, MapDelta, Mission, Observation

CLOCK_SKEW_S = 5.0
"""A goal stamped further than this from the viewer's receipt time was not stamped on the viewer's clock [s]."""

REPLAY_ROLE = "replay"
"""Liveliness role of a replay (`marvel replay`): its messages carry the recorded mission's stamps."""

LINK_RATES = ("telemetry_hz", "rx_hz", "tx_hz", "link_quality_pct", "uplink_rate_hz", "downlink_rate_hz")
"""The rate fields of `LinkStats` the view keeps per drone (one value per message; the radio ones only where set)."""


def stream_of(key: str) -> str:
    """Stream name of a mission key (`state`, `map/delta`, `heartbeat`, ...)."""
    parts = key.split("/")[2:]
    if not parts:
        return "?"
    if parts[0] == "agent" and len(parts) >= 3:
        return parts[2]
    if parts[0] == "map" and len(parts) >= 2:
        return f"map/{parts[1]}"
    return parts[0]


@dataclass
class AgentRow:
    """The monitor's line for one drone."""

    state: AgentState | None = None
    goal: Goal | None = None
    intents: int = 0
    holds: int = 0
    track: list[tuple[float, float]] = field(default_factory=list)
    link: LinkStats | None = None
    """The newest link statistics of its bridge (radio bridge only)."""


@dataclass
class MissionView:
    """Everything the monitor shows, built from messages only."""

    t0_ns: int | None = None
    agents: dict[str, AgentRow] = field(default_factory=lambda: defaultdict(AgentRow))
    coverage: list[tuple[float, float]] = field(default_factory=list)
    mission: Mission | None = None
    rejections: Rejections = field(default_factory=Rejections)
    admission: Admission = field(default_factory=Admission)
    counts: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    recent: dict[str, deque] = field(default_factory=lambda: defaultdict(lambda: deque(maxlen=2000)))
    heartbeats: dict[str, tuple[Heartbeat, int]] = field(default_factory=dict)
    alive: dict[str, bool] = field(default_factory=dict)
    delta_bytes: list[int] = field(default_factory=list)
    observation_bytes: list[int] = field(default_factory=list)
    plan_ms: list[float] = field(default_factory=list)
    loop_ms: list[float] = field(default_factory=list)
    """state (arrival) -> approved goal received here (its stamp where `foreign_stamps`), minus planner compute [ms]."""
    loop_total_ms: list[float] = field(default_factory=list)
    arbiter_ms: list[float] = field(default_factory=list)
    """intent sent -> goal sent, on the arbiter [ms]."""
    hops_ms: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))
    """Stage times of traced decisions [ms, senders' stamps]: arrival state -> arrival scan (sensor), -> map
    delta (map server), -> intent minus planning (planner wait), planning, intent -> goal (arbiter), goal ->
    received here."""
    link_rtt_ms: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))
    """Every ping round trip of each drone's link over the mission [ms] (`LinkStats.rtt_ms`)."""
    link_rates: dict[str, dict[str, list[float]]] = field(
        default_factory=lambda: defaultdict(lambda: defaultdict(list)))
    """Per drone, each of `LINK_RATES` as reported (one value per `LinkStats`)."""
    events: EventLog = field(default_factory=EventLog)
    """What happened, when (`services.monitor.events`): landings, lost links, e-stops, restarts, errors, ..."""
    foreign_stamps: str | None = None
    """Why the messages' stamps are not on this view's clock (a replay, another host's clock), None while they
    are: then the loop ends at the goal's stamp instead of its receipt here, and the last hop is not measured."""
    last_ns: int | None = None
    """Receive time of the newest message [ns]."""
    _intents: dict[tuple[str, int], tuple[Intent, int]] = field(default_factory=dict)
    _arrivals: dict[int, tuple[str, int]] = field(default_factory=dict)
    _scan_t: dict[tuple[str, int], int] = field(default_factory=dict)
    _delta_t: dict[tuple[str, int], int] = field(default_factory=dict)

    def feed(self, key: str, payload: bytes, t_mono_ns: int | None = None) -> None:
        """Take one sample (any key of the mission)."""
        t = time.monotonic_ns() if t_mono_ns is None else int(t_mono_ns)
        if self.t0_ns is None:
            self.t0_ns = t
        self.last_ns = t
        stream = stream_of(key)
        self.counts[stream] += 1
        self.recent[stream].append(t)
        msg = decode(payload, None, self.rejections)
        if msg is None:
            return
        why = self.admission.check(key, msg)
        if why is not None:  # what no service would have taken (a replay, a message on another key)
            self.rejections.add(why)
            return
        self.events.feed(msg, t)
        if isinstance(msg, AgentState):
            row = self.agents[msg.agent]
            prev = row.state
            if msg.at_goal and msg.goal_id >= 0 and not (prev and prev.at_goal and prev.goal_id == msg.goal_id):
                self._arrivals[msg.hdr.t_mono_ns] = (msg.agent, msg.goal_id)
                if len(self._arrivals) > 5000:
                    self._arrivals.pop(next(iter(self._arrivals)))
            row.state = msg
            if not row.track or np.hypot(row.track[-1][0] - msg.x_m, row.track[-1][1] - msg.y_m) > 0.2:
                row.track.append((msg.x_m, msg.y_m))
        elif isinstance(msg, LinkStats):
            self.agents[msg.agent].link = msg
            self.link_rtt_ms[msg.agent].extend(msg.rtt_ms)
            rates = self.link_rates[msg.agent]
            for name in LINK_RATES:
                value = getattr(msg, name)
                if value is not None:
                    rates[name].append(float(value))
        elif isinstance(msg, Intent):
            self.agents[msg.agent].intents += 1
            self.plan_ms.append(msg.plan_ms)
            self._intents[(msg.hdr.sender, msg.hdr.seq)] = (msg, t)
            if len(self._intents) > 10_000:
                self._intents.pop(next(iter(self._intents)))
        elif isinstance(msg, Goal):
            row = self.agents[msg.agent]
            row.goal = msg
            row.holds += int(msg.hold)
            if self.foreign_stamps is None and abs(t - msg.hdr.t_mono_ns) > CLOCK_SKEW_S * 1e9:
                self.foreign_stamps = f"stamps {(t - msg.hdr.t_mono_ns) / 1e9:+.0f} s off this clock"
            match = self._intents.pop((f"planner-{msg.agent}"[:32], msg.intent_seq), None)
            if match is not None:
                it, _ = match
                self.arbiter_ms.append((msg.hdr.t_mono_ns - it.hdr.t_mono_ns) / 1e6)
                if it.trigger_t_mono_ns > 0:
                    end = t if self.foreign_stamps is None else msg.hdr.t_mono_ns
                    total = (end - it.trigger_t_mono_ns) / 1e6
                    self.loop_total_ms.append(total)
                    self.loop_ms.append(max(0.0, total - it.plan_ms))
                    self._trace(it, msg, t)
        elif isinstance(msg, MapDelta):
            self.delta_bytes.append(len(payload))
            if msg.arrival_goal_id >= 0:
                self._delta_t[(msg.source, msg.arrival_goal_id)] = msg.hdr.t_mono_ns
        elif isinstance(msg, Observation):
            self.observation_bytes.append(len(payload))
            if msg.arrival_goal_id >= 0:
                self._scan_t[(msg.agent, msg.arrival_goal_id)] = msg.hdr.t_mono_ns
        elif isinstance(msg, Mission):
            self.mission = msg
            self.coverage.append(((t - self.t0_ns) / 1e9, msg.coverage))
        elif isinstance(msg, Heartbeat):
            self.heartbeats[msg.hdr.sender] = (msg, t)

    def _trace(self, it: Intent, goal: Goal, t_recv: int) -> None:
        key = self._arrivals.get(it.trigger_t_mono_ns)
        scan = self._scan_t.get(key) if key else None
        delta = self._delta_t.get(key) if key else None
        if scan is None or delta is None:
            return
        h = self.hops_ms
        h["sensor"].append((scan - it.trigger_t_mono_ns) / 1e6)
        h["map_server"].append((delta - scan) / 1e6)
        h["planner_wait"].append((it.hdr.t_mono_ns - delta) / 1e6 - it.plan_ms)
        h["planning"].append(it.plan_ms)
        h["arbiter"].append((goal.hdr.t_mono_ns - it.hdr.t_mono_ns) / 1e6)
        if self.foreign_stamps is None:
            h["to_monitor"].append((t_recv - goal.hdr.t_mono_ns) / 1e6)

    def set_alive(self, token_key: str, alive: bool) -> None:
        """Record a liveliness change (`.../alive/<role>/<instance>/<zid>`)."""
        parts = token_key.split("/")
        self.alive["/".join(parts[3:5])] = alive
        if alive and parts[3:4] == [REPLAY_ROLE] and self.foreign_stamps is None:
            self.foreign_stamps = "a replay"

    def rate_hz(self, stream: str, now_ns: int, window_s: float = 5.0) -> float:
        """Messages per second of a stream over the last `window_s`."""
        q = self.recent.get(stream)
        if not q:
            return 0.0
        n = sum(1 for t in q if now_ns - t <= window_s * 1e9)
        return n / window_s

    def event_list(self) -> list[Event]:
        """Every event of the mission so far, in time order, times since the first message."""
        return self.events.events(self.t0_ns or 0)

    def final_modes(self) -> dict[str, str]:
        """The newest mode of each drone (`flying`, `landed`, `estop`, `lost`, ...)."""
        return {a: r.state.mode for a, r in sorted(self.agents.items()) if r.state is not None}

    def path_lengths_m(self) -> dict[str, float]:
        """Distance flown by each drone (the bridges' odometers) [m]."""
        return {a: (r.state.path_m if r.state else 0.0) for a, r in sorted(self.agents.items())}

    def link_summary(self) -> dict[str, dict[str, Any]]:
        """Per drone with link statistics: ping round trip p50 / p95 / max over the mission [ms] and the number of
        pings answered, the median of each reported rate, and its bridge's reconnect count."""
        out: dict[str, dict[str, Any]] = {}
        for a, row in sorted(self.agents.items()):
            if row.link is None:
                continue
            rtt = self.link_rtt_ms.get(a, [])
            figures: dict[str, Any] = {
                "latency_ms_p50": float(np.percentile(rtt, 50)) if rtt else None,
                "latency_ms_p95": float(np.percentile(rtt, 95)) if rtt else None,
                "latency_ms_max": float(max(rtt)) if rtt else None, "pings": len(rtt),
                "reconnects": row.link.reconnects}
            for name, values in self.link_rates.get(a, {}).items():
                figures[f"{name}_median"] = float(np.median(values)) if values else None
            out[a] = figures
        return out

    def summary(self) -> dict[str, Any]:
        """Figures of the mission so far (the report's numbers, JSON-ready)."""
        def pct(v: Sequence[float], q: float) -> float | None:
            return float(np.percentile(v, q)) if v else None

        lengths = self.path_lengths_m()
        return {
            "coverage": self.mission.coverage if self.mission else 0.0,
            "state": self.mission.state if self.mission else "unknown",
            "duration_s": self.coverage[-1][0] if self.coverage else 0.0,
            "path_lengths_m": lengths,
            "final_modes": self.final_modes(),
            "max_path_m": max(lengths.values()) if lengths else 0.0,
            "sum_path_m": float(sum(lengths.values())),
            "intents": int(sum(r.intents for r in self.agents.values())),
            "holds": int(sum(r.holds for r in self.agents.values())),
            "plan_ms_p50": pct(self.plan_ms, 50), "plan_ms_p95": pct(self.plan_ms, 95),
            "loop_ms_p50": pct(self.loop_ms, 50), "loop_ms_p99": pct(self.loop_ms, 99),
            "loop_total_ms_p50": pct(self.loop_total_ms, 50), "loop_total_ms_p99": pct(self.loop_total_ms, 99),
            "loop_ends_at": "goal received" if self.foreign_stamps is None else "goal stamped",
            "arbiter_ms_p99": pct(self.arbiter_ms, 99),
            "delta_bytes_median": pct(self.delta_bytes, 50), "delta_bytes_p95": pct(self.delta_bytes, 95),
            "n_deltas": len(self.delta_bytes), "n_observations": len(self.observation_bytes),
            "hops_ms": {k: {"p50": pct(v, 50), "p99": pct(v, 99)} for k, v in self.hops_ms.items()},
            "messages": dict(self.counts),
            "rejected": self.rejections.snapshot(),
            "service_rejections": {s: hb.rejected for s, (hb, _) in self.heartbeats.items()},
            "planner_errors": {s: {"errors": hb.errors, "decisions": hb.decisions}
                               for s, (hb, _) in self.heartbeats.items() if hb.role == "planner"},
            "link": self.link_summary(),
        }

    def render(self, now_ns: int | None = None) -> str:
        """The terminal view."""
        now = time.monotonic_ns() if now_ns is None else now_ns
        m = self.mission
        lines = [(f"mission  coverage {100 * (m.coverage if m else 0):5.1f} %  state {m.state if m else '-'}  "
                  f"rev {m.rev if m else 0}  t {((now - (self.t0_ns or now)) / 1e9):6.1f} s")]
        lines.append(f"{'drone':8} {'mode':9} {'x_m':>7} {'y_m':>7} {'yaw':>5} {'goal':>5} {'at':>3} {'path_m':>7} "
                     f"{'intents':>7} {'holds':>5} {'bat_V':>5} {'link_ms':>9} {'tlm/s':>5}")
        for a, r in sorted(self.agents.items()):
            s = r.state
            if s is None:
                continue
            link, rate = link_cells(r.link)
            lines.append(f"{a:8} {s.mode:9} {s.x_m:7.1f} {s.y_m:7.1f} {np.degrees(s.yaw_rad) % 360:5.0f} "
                         f"{s.goal_id:5d} {'y' if s.at_goal else '-':>3} {s.path_m:7.1f} {r.intents:7d} {r.holds:5d} "
                         f"{'-' if s.battery_v is None else f'{s.battery_v:.2f}':>5} {link:>9} {rate:>5}")
        rates = "  ".join(f"{k} {self.rate_hz(k, now):.0f}/s" for k in sorted(self.recent))
        lines.append(f"rates    {rates}")
        sm = self.summary()
        def f(v: object) -> str:
            return "-" if v is None else f"{v:.1f}"
        clock = "" if self.foreign_stamps is None else f" (to the goal's stamp: {self.foreign_stamps})"
        lines.append(f"latency  state->goal (minus planning) p50 {f(sm['loop_ms_p50'])} p99 {f(sm['loop_ms_p99'])} ms"
                     f"{clock}   planning p95 {f(sm['plan_ms_p95'])} ms   delta median {f(sm['delta_bytes_median'])} B")
        health = []
        for sender, (hb, t) in sorted(self.heartbeats.items()):
            age = (now - t) / 1e9
            stale = "" if age < HEARTBEAT_TIMEOUT_S else " STALE"
            health.append(f"{sender}{stale}{'' if hb.rejected == 0 else f' rej={hb.rejected}'}"
                          f"{'' if hb.errors == 0 else f' ERR={hb.errors}/{hb.decisions}'}")
        lines.append("services " + ", ".join(health))
        latest = self.event_list()[-3:]
        if latest:
            lines.append("events   " + "; ".join(f"{e.t_s:.1f} s {e.kind} {e.who}" for e in latest))
        gone = sorted(k for k, up in self.alive.items() if not up)
        lines.append(f"alive    {sum(self.alive.values())} tokens" + (f"; GONE: {', '.join(gone)}" if gone else ""))
        return "\n".join(lines)


def link_cells(link: LinkStats | None) -> tuple[str, str]:
    """The monitor's link cells of a drone: ping round trip p50/p95 over the last 10 s [ms] (`down` while its
    link is closed, `-` without statistics or answers) and telemetry packets per second."""
    if link is None:
        return "-", "-"
    if not link.up:
        return "down", f"{link.telemetry_hz:.0f}"
    if link.latency_p50_ms is None or link.latency_p95_ms is None:
        return "-", f"{link.telemetry_hz:.0f}"
    return f"{link.latency_p50_ms:.0f}/{link.latency_p95_ms:.0f}", f"{link.telemetry_hz:.0f}"
