"""planner: one per drone. Follows the map deltas and the team's states, keeps its own viewpoint graph, and
publishes the drone's next viewpoint (an intent) each time the drone reaches its current one: asynchronous, each
drone on its own clock, never lockstep.

Cycle: decide -> intent -> the arbiter's goal (approved, or a hold at the drone's pose) -> the drone flies it ->
`at_goal` -> wait until the map holds the arrival scan (`MapDelta.arrival_goal_id`, at most `arrival_wait_s`)
-> decide again. After a hold, the planner waits `hold_backoff_s` before deciding, so a crossing teammate can
pass. A drone that flies again after a landing (the arbiter lands a drone whose planner is lost, and takes it off
again once the planner is back) starts the cycle afresh from where it is: whatever was pending is forgotten.
Any registered planner works (`nearest`, `explorer`, `marvel`, ...): they all see the same `AgentView`
contract as in the lockstep benchmark, with the teammates' approved targets as their nodes and claims.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from enum import StrEnum

import numpy as np

from services.runtime import TeamWatch, service_runtime
from shared.bus.recovery import RecoverySettings
from shared.bus.streams import Streams
from shared.bus.zenoh_bus import BusSettings
from shared.errors import ConfigError, SwarmError
from shared.msgs.cells import pack_cells, pack_values, unpack_cells, unpack_values
from shared.msgs.identity import mission_sensor
from shared.msgs.models import (
    AgentState,
    Goal,
    Header,
    Intent,
    MapDelta,
    MapDeltaNack,
    MapInfo,
    MapSnapshot,
    Mission,
    Observation,
)
from shared.options import add_options, from_options, option
from shared.planning.gain import MoveGain
from shared.planning.protocol import Planner
from shared.planning.registry import make_planner, needs_ground_truth
from shared.world.config import WorldConfig
from shared.world.motion import allowable_heading
from shared.world.replica import MapFrame, PlanningMap
from shared.world.view import AgentView, Decision

log = logging.getLogger("marvel.planner")
REORDER_WINDOW = 256
"""Most deltas held while they wait for a missing earlier one (asked for again from the map server); beyond
that, or once a gap stays open for `PlannerSettings.delta_recovery.give_up_s`, the replica re-syncs from a
snapshot."""
FLYING = ("flying",)
OUT_OF_MISSION = ("landing", "landed", "estop", "lost")
"""Modes of a drone that explores no more: it gets no share of the team's plan (`DronePlanner.active_team`)."""
GROUNDED = ("landed",)
"""Modes of a drone on the ground: its node is no obstacle to the others' targets (the arbiter, too, checks
separation only against drones in the air)."""


class Phase(StrEnum):
    """Where a drone's planning cycle stands."""

    START = "start"
    """Nothing sent yet: decide once the map is in sync and the drone flies."""
    WAIT_GOAL = "wait_goal"
    """An intent is out; waiting for the arbiter's goal."""
    RESEND = "resend"
    """No goal answered within `goal_timeout_s`: send the intent again."""
    FLYING = "flying"
    """The drone flies its approved goal."""
    ARRIVED = "arrived"
    """At the goal; deciding once the arrival scan is in the map (or after `arrival_wait_s`)."""
    DONE = "done"
    """Nothing left to explore that this drone can reach."""


@dataclass(frozen=True, kw_only=True)
class PlannerSettings:
    """Settings of one drone's planner.

    Attributes:
        agent: The drone this planner serves.
        team: Every drone of the mission, in a fixed order (planners index teammates by it).
        planner: Planner spec (`explorer`, `nearest`, `marvel`, `explorer:restarts=8`, ...).
        fov_deg, range_m: Sensor of the mission (planners score headings with it); None: the mission's, from the
            map server's `MapInfo` (a value given must agree with it).
        seed: Seed of the planner's own randomness.
        arrival_wait_s: Longest wait for the arrival scan before deciding anyway [s].
        hold_backoff_s: Wait after a refused intent before deciding again [s].
        goal_timeout_s: Re-send the intent if no goal answers it within this time, or if the drone has not taken
            up its approved goal within it (the goal was lost on the way to the bridge) [s].
        standby: Wait, on any host, for a drone of the team whose planner is lost (its liveliness token gone, or
            its heartbeat stale, while the rest of the swarm is heard) and that still flies, then take it over:
            claim its planner id and plan for it from the shared map. `agent` is then empty.
        link_gap_s: Our drone's states missing for longer than this mean a link was down (a partition): a
            pending intent is re-sent as soon as states come back, instead of after `goal_timeout_s` [s].
        delta_recovery: When to ask the map server again for map revisions that did not arrive (a later delta,
            or the mission's revision, shows they exist), and when to give up and re-sync from a snapshot.
    """

    agent: str = option("", flag="--agent", help="drone id (required unless --standby)")
    team: tuple[str, ...] = option(flag="--team", help="all drone ids, comma-separated, same order for every planner")
    planner: str = option("explorer", flag="--planner", help="planner spec (see `marvel planners`)")
    fov_deg: float | None = option(None, flag="--fov", unit="deg", help="sensor field of view (default: the "
                                   "mission's, from the map server; a value given must agree with it)")
    range_m: float | None = option(None, flag="--range", help="sensor range (default: the mission's)", unit="m")
    seed: int = option(0, flag="--seed", help="planner seed")
    arrival_wait_s: float = option(1.0, flag="--arrival-wait", unit="s",
                                   help="longest wait for the arrival scan before deciding anyway")
    hold_backoff_s: float = option(0.3, flag="--hold-backoff", unit="s",
                                   help="wait after a refused intent before deciding again")
    goal_timeout_s: float = option(2.0, flag="--goal-timeout", unit="s",
                                   help="re-send an intent no goal answered (or not taken up) within this time")
    link_gap_s: float = option(1.0, flag="--link-gap", unit="s",
                               help="own states missing this long mean a link was down: re-send at once after")
    standby: bool = option(False, flag="--standby",
                           help="wait for a drone of --team whose planner is lost, then take it over")
    delta_recovery: RecoverySettings = field(
        default_factory=lambda: RecoverySettings(wait_s=0.05, retry_s=0.2, give_up_s=2.0))

    def __post_init__(self) -> None:
        if not self.agent and not self.standby:
            raise ConfigError("planner: --agent AGENT is required (or --standby)")
        if needs_ground_truth(self.planner):
            raise ConfigError(f"planner {self.planner!r} reads the ground truth, which a mission does not have: "
                              "it runs only in marvel bench")
        if self.standby and not self.agent:
            return
        if self.agent not in self.team:
            raise SwarmError(f"agent {self.agent!r} is not in the team {list(self.team)}")
        self.world_config()  # checks the sensor

    def world_config(self) -> WorldConfig:
        """World settings with this sensor (protocol defaults for values not given)."""
        given = {k: v for k, v in (("fov_deg", self.fov_deg), ("range_m", self.range_m)) if v is not None}
        return WorldConfig().with_(**given)

    def for_mission(self, info: MapInfo) -> PlannerSettings:
        """These settings with the mission's sensor from `info`, checked to agree with the ones given and with
        the mission's team.

        Raises:
            SwarmError: a FoV, range or team that differs from the map server's (both named).
        """
        who = f"planner {self.agent}"
        fov, rng = mission_sensor(info.identity, self.fov_deg, self.range_m, who)
        team = info.identity.team if info.identity is not None else []
        if team and list(self.team) != team:
            raise SwarmError(f"{who}: team {','.join(self.team)} differs from the mission's {','.join(team)}")
        return replace(self, fov_deg=fov, range_m=rng)


class DronePlanner:
    """The planner's state machine and map replica (no threads; messages and time passed in)."""

    def __init__(self, settings: PlannerSettings, info: MapInfo, planner: Planner) -> None:
        self.s = settings
        self.cfg = settings.world_config()
        self.map = PlanningMap(info.height, info.width, (info.start_col, info.start_row), self.cfg)
        self.frame = MapFrame((info.start_col, info.start_row), info.cell_m)
        self.planner = planner
        planner.reset(len(settings.team), self.cfg, settings.seed)
        self.index = settings.team.index(settings.agent)
        self.states: dict[str, AgentState] = {}
        self.goals: dict[str, Goal] = {}
        self.intents: dict[str, Intent] = {}
        self.orphans: set[str] = set()
        """Teammates whose planner is lost: their drones hold where they are; their targets, claims and expected
        views are dropped so that this planner re-plans their area."""
        self.synced = False
        self.need_snapshot = True
        self.early: dict[int, MapDelta] = {}
        """Deltas that arrived before their base revision, by base revision."""
        self.epoch: int | None = None
        """The map server epoch our replica follows (None before the first snapshot)."""
        self.server_rev = 0
        """The newest map revision known to exist (from a delta or the mission's progress)."""
        self.gap: tuple[int, float, float] | None = None
        """While revisions are missing: (our revision, when it last advanced, when the gap was noticed)."""
        self.gap_asked = -math.inf
        self.revs_asked = 0
        """Revisions asked for again (`MapDeltaNack`), over the run."""
        self.resyncs = 0
        """Snapshot re-syncs after a gap (not the first load, not a map-server restart)."""
        self.phase = Phase.START
        """START -> (decide) -> WAIT_GOAL -> FLYING -> ARRIVED -> (decide) ...; DONE once nothing is left."""
        self.sent: Intent | None = None
        self.sent_node = -1
        self.sent_at = 0.0
        self.goal: Goal | None = None
        self.goal_at = 0.0
        self.own_state_at: float | None = None
        self.arrived_at = 0.0
        self.trigger: AgentState | None = None
        self.seen_arrival: set[int] = set()
        self.own_scan_seen = False
        self.hold_until = 0.0
        self.n_decisions = 0
        self.plan_ms: list[float] = []
        self.errors = 0
        self.refused: dict[int, int] = {}
        """Target node -> decision count until which it is avoided (the arbiter refused it)."""
        self.rng = np.random.default_rng(settings.seed)
        self.grounded = False
        """Our drone was seen landing or landed: when it flies again (the arbiter took it off again after an orphan
        landing), the cycle starts afresh from where it is."""
        self.flights = 0
        """Times our drone flew again after a landing."""

    # ------------------------------------------------------------------ inputs
    def load_snapshot(self, snap: MapSnapshot) -> tuple[np.ndarray, np.ndarray]:
        """Start from a snapshot, or re-sync after a gap or a map-server restart: the first load takes the snapshot
        as is; later ones merge it (our knowledge is kept). Returns cells (and values) we know that the server
        does not, to send back to it."""
        if self.epoch is None:
            self.map.load_snapshot(snap.data, snap.passes, snap.rev)
            lost = (np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.uint8))
        else:
            lost = self.map.merge_snapshot(snap.data, snap.rev)
        if snap.epoch != self.epoch:
            self.server_rev = 0
        self.epoch = snap.epoch
        while self.map.rev in self.early:  # deltas that came after the snapshot's revision
            self._apply(self.early.pop(self.map.rev))
        self.early.clear()
        self.map.track_frontiers()
        self.synced, self.need_snapshot = True, False
        self.server_rev, self.gap = max(self.server_rev, self.map.rev), None
        return lost

    def on_delta(self, d: MapDelta) -> None:
        """Apply a delta in revision order: one that arrives early (its base revision not reached yet) waits for
        the missing ones (`missing_revs` asks for them), up to `REORDER_WINDOW` deltas."""
        m = self.map
        if self.epoch is not None and d.epoch != self.epoch:
            log.warning("%s: the map server restarted (new epoch); re-syncing", self.s.agent)
            self.synced, self.need_snapshot = False, True
            self.early.clear()
            return
        if not self.synced or d.rev <= m.rev:
            return
        self.server_rev = max(self.server_rev, d.rev)
        if d.base_rev != m.rev:
            self.early[d.base_rev] = d
            if len(self.early) > REORDER_WINDOW:
                self._resync(f"{len(self.early)} deltas wait for revision {m.rev + 1}")
            return
        self._apply(d)
        while m.rev in self.early:
            self._apply(self.early.pop(m.rev))
        for stale in [r for r in self.early if r < m.rev]:
            del self.early[stale]

    def on_mission_rev(self, rev: int) -> None:
        """The map server's revision from its mission progress: shows a lost delta that no later one follows."""
        if self.synced:
            self.server_rev = max(self.server_rev, rev)

    def missing_revs(self, now: float) -> list[int]:
        """The revisions to ask the map server for now (`MapDeltaNack`): those after our replica's, up to the
        newest known, that have not arrived `wait_s` after the gap was noticed (a reordered delta may still come),
        asked again every `retry_s`; a gap open for `give_up_s` re-syncs from a snapshot instead."""
        m, r = self.map, self.s.delta_recovery
        if not self.synced or self.server_rev <= m.rev:
            self.gap = None
            return []
        if self.gap is None:
            self.gap = (m.rev, now, now)
        elif self.gap[0] != m.rev:  # partly filled: the give-up clock starts again, the rest was noticed already
            self.gap = (m.rev, now, self.gap[2])
        _, progress_at, noticed_at = self.gap
        if now - progress_at > r.give_up_s:
            self._resync(f"revision {m.rev + 1} missing for {now - progress_at:.1f} s")
            return []
        if now - noticed_at < r.wait_s or now - self.gap_asked < r.retry_s:
            return []
        self.gap_asked = now
        revs = [v for v in range(m.rev + 1, self.server_rev + 1) if v - 1 not in self.early][:r.max_ask]
        self.revs_asked += len(revs)
        return revs

    def _resync(self, why: str) -> None:
        log.warning("%s: map delta gap (%s); re-syncing from a snapshot", self.s.agent, why)
        self.synced, self.need_snapshot = False, True
        self.early.clear()
        self.gap = None
        self.resyncs += 1

    def _apply(self, d: MapDelta) -> None:
        m = self.map
        cells = unpack_cells(d.cells, m.n_cells)
        m.apply(cells, unpack_values(d.values, int(cells.size)), unpack_cells(d.passed, m.n_cells))
        m.rev = d.rev
        if d.source == self.s.agent:
            self.own_scan_seen = True
            if d.arrival_goal_id >= 0:
                self.seen_arrival.add(d.arrival_goal_id)

    def on_state(self, st: AgentState, now: float) -> bool:
        """Record a drone state; for our drone, notice arrivals. A state of a drone outside the team, or at a
        position off the map (a corrupt or hostile one: it would index the map out of range), is refused (False)."""
        if st.agent not in self.s.team or not self.on_map(st.x_m, st.y_m):
            return False
        self.states[st.agent] = st
        if st.agent != self.s.agent:
            return True
        gap = None if self.own_state_at is None else now - self.own_state_at
        self.own_state_at = now
        if st.mode in ("landing", "landed"):
            self.grounded = True
        elif st.mode in FLYING and self.grounded:
            self.grounded = False
            self.flights += 1
            log.warning("%s: the drone flies again after a landing: re-planning from where it is", self.s.agent)
            self.phase, self.sent, self.goal, self.sent_node = Phase.START, None, None, -1
            self.trigger, self.arrived_at, self.hold_until, self.own_scan_seen = st, now, 0.0, True
            return True
        if self.phase == Phase.WAIT_GOAL and gap is not None and gap > self.s.link_gap_s:
            log.info("%s: states back after %.1f s: re-sending the pending intent", self.s.agent, gap)
            self.sent_at = -math.inf
        if self.phase == Phase.FLYING and self.goal is not None and st.goal_id != self.goal.goal_id \
                and now - self.goal_at > self.s.goal_timeout_s and st.mode in FLYING:
            log.info("%s: the drone never took up goal %d: asking again", self.s.agent, self.goal.goal_id)
            self.phase, self.sent_at = Phase.WAIT_GOAL, -math.inf
            return True
        if self.phase == Phase.FLYING and self.goal is not None and st.at_goal and st.goal_id == self.goal.goal_id:
            self.phase, self.arrived_at, self.trigger = Phase.ARRIVED, now, st
            if self.goal.hold:  # randomised, so that drones refused against each other do not retry in step
                self.hold_until = now + self.s.hold_backoff_s * float(self.rng.uniform(0.5, 1.5))
        elif self.phase == Phase.START and self.trigger is None:
            self.trigger, self.arrived_at = st, now
        return True

    def on_map(self, x_m: float, y_m: float) -> bool:
        """Whether a map-frame position lies on this mission's map (compared in cells as floats: a huge finite
        position must not overflow the rounding to a cell)."""
        col = x_m / self.frame.cell_m + self.frame.start[0]
        row = y_m / self.frame.cell_m + self.frame.start[1]
        return -0.5 <= col < self.map.width - 0.5 and -0.5 <= row < self.map.height - 0.5

    def on_goal(self, g: Goal, now: float) -> bool:
        """Record an approved goal; ours moves the cycle on (a refused target is avoided for a while). A goal off
        the map or for a drone outside the team is refused (False)."""
        if g.agent not in self.s.team or not self.on_map(g.x_m, g.y_m):
            return False
        self.goals[g.agent] = g
        if g.agent == self.s.agent and self.phase == Phase.WAIT_GOAL and self.sent is not None \
                and g.intent_seq == self.sent.hdr.seq:
            self.goal, self.phase, self.goal_at = g, Phase.FLYING, now
            if g.hold and self.sent_node >= 0:
                self.refused[self.sent_node] = self.n_decisions + 3
        return True

    def on_intent(self, it: Intent) -> bool:
        """Record a teammate's intent (its long-term goal shows in the claims); one off the map, or of a drone
        outside the team, is refused (False)."""
        far = it.goal_x_m is not None and it.goal_y_m is not None and not self.on_map(it.goal_x_m, it.goal_y_m)
        if it.agent not in self.s.team or not self.on_map(it.x_m, it.y_m) or far:
            return False
        self.intents[it.agent] = it
        return True

    # ------------------------------------------------------------------ decisions
    def ready(self, now: float) -> bool:
        """True when it is time to decide."""
        me = self.states.get(self.s.agent)
        if not self.synced or me is None or me.mode not in FLYING or self.phase in (Phase.WAIT_GOAL, Phase.FLYING):
            if self.phase == Phase.WAIT_GOAL and now - self.sent_at > self.s.goal_timeout_s:
                self.phase = Phase.RESEND
                return True
            return False
        if self.phase == Phase.DONE:
            return bool(self.map.frontiers.reps.shape[0])
        if now < self.hold_until:
            return False
        if self.phase == Phase.START:
            return self.own_scan_seen or now - self.arrived_at > self.s.arrival_wait_s
        if self.phase == Phase.ARRIVED:
            gid = self.goal.goal_id if self.goal is not None else -1
            return gid in self.seen_arrival or now - self.arrived_at > self.s.arrival_wait_s
        return False

    def _goal_of(self, agent: str) -> Goal | None:
        """A drone's approved goal, None once its link is lost (state mode `lost`) or its planner is (`orphans`):
        such a teammate stays where it was last seen and its target and area are free for the others to re-plan."""
        st = self.states.get(agent)
        if (st is not None and st.mode == "lost") or agent in self.orphans:
            return None
        return self.goals.get(agent)

    def set_orphans(self, orphans: set[str]) -> set[str]:
        """The teammates whose planner is lost now; returns those newly lost."""
        new = orphans - self.orphans
        self.orphans = set(orphans)
        return new

    def _node_of(self, agent: str) -> int:
        """Where a drone will be: its approved target while it flies there, else where it is."""
        st = self.states.get(agent)
        g = self._goal_of(agent)
        if g is not None and st is not None and not (st.at_goal and st.goal_id == g.goal_id):
            return self.map.nearest_node(self.frame.to_cell(g.x_m, g.y_m))
        if st is not None:
            return self.map.nearest_node(self.frame.to_cell(st.x_m, st.y_m))
        return -1

    def active_team(self) -> list[str]:
        """This drone and the teammates that still explore: not orphaned (planner lost) and not out of the mission
        (`OUT_OF_MISSION` modes). The others get no share of the team's plan: a drone left in the allocation keeps
        the viewpoints nearest to it, which nobody then visits until the live drones have nothing else to do."""
        out = []
        for a in self.s.team:
            st = self.states.get(a)
            if a == self.s.agent or (a not in self.orphans and (st is None or st.mode not in OUT_OF_MISSION)):
                out.append(a)
        return out

    def view(self) -> AgentView:
        """The planner's view of the world now (its team: `active_team`)."""
        m = self.map
        m.refresh()
        me = self.states[self.s.agent]
        my_node = m.nearest_node(self.frame.to_cell(me.x_m, me.y_m))
        team = self.active_team()
        me_index = team.index(self.s.agent)
        n = len(team)
        nodes = np.full(n, my_node, dtype=np.int64)
        headings = np.zeros(n)
        lengths = np.zeros(n)
        claims: dict[int, Decision] = {}
        for i, a in enumerate(team):
            st = self.states.get(a)
            if a != self.s.agent:
                node = self._node_of(a)
                nodes[i] = node if node >= 0 else my_node
            g = self._goal_of(a)
            if st is not None:
                flying_to = a != self.s.agent and g is not None and not (st.at_goal and st.goal_id == g.goal_id)
                headings[i] = math.degrees(g.yaw_rad if flying_to and g is not None else st.yaw_rad) % 360.0
                lengths[i] = st.path_m + (math.hypot(g.x_m - st.x_m, g.y_m - st.y_m)
                                          if flying_to and g is not None else 0.0)
            if a != self.s.agent and g is not None and not g.hold:
                it = self.intents.get(a)
                goal_node = None
                if it is not None and it.goal_x_m is not None and it.goal_y_m is not None:
                    goal_node = m.nearest_node(self.frame.to_cell(it.goal_x_m, it.goal_y_m))
                claims[i] = Decision(int(nodes[i]), math.degrees(g.yaw_rad) % 360.0, goal_node)
        dist, pred = m.graph.distances([my_node])
        return AgentView(agent_id=me_index, node=my_node, heading_deg=float(headings[me_index]),
                         team_nodes=nodes, team_headings_deg=headings, claims=claims, dist_m=dist[0], pred=pred[0],
                         graph=m.graph, belief=m.belief, frontiers=m.frontiers, cfg=self.cfg,
                         step=self.n_decisions, team_lengths_m=lengths, claimed_cells=self._teammates_view())

    def _teammates_view(self) -> np.ndarray:
        """Unknown cells the teammates flying to approved goals are expected to reveal on the way (the async
        counterpart of lockstep's claims: this drone's heading choice does not count them)."""
        parts = []
        for a in self.s.team:
            st, g = self.states.get(a), self._goal_of(a)
            if a == self.s.agent or st is None or g is None or g.hold or (st.at_goal and st.goal_id == g.goal_id):
                continue
            start, end = self.frame.to_cell(st.x_m, st.y_m), self.frame.to_cell(g.x_m, g.y_m)
            if start == end:
                continue
            move = MoveGain(self.map.belief, self.cfg, start, end, math.degrees(st.yaw_rad) % 360.0)
            parts.append(move.seen_cells(math.degrees(g.yaw_rad) % 360.0))
        return np.unique(np.concatenate(parts)) if parts else np.zeros(0, dtype=np.int64)

    def decide(self, stamp: Callable[[], Header], now: float) -> Intent | None:
        """The next intent (None when no frontier is left: the drone holds); `stamp` makes its header."""
        t0 = time.perf_counter()
        if self.phase == Phase.RESEND and self.sent is not None:
            self.phase, self.sent_at = Phase.WAIT_GOAL, now
            self.sent = self.sent.model_copy(update={"hdr": stamp(), "trigger_t_mono_ns": 0})
            return self.sent
        self.map.refresh()
        if self.map.graph.n_nodes == 0:  # no map around the drone yet (a standby that took over early): wait
            return None
        v = self.view()
        if v.frontiers.reps.shape[0] == 0 or v.node < 0:
            self.phase = Phase.DONE
            return None
        g = v.graph
        try:
            d = self.planner.plan(v)
            allowed = g.neighbours(v.node)
            if int(d.target_node) not in set(allowed.tolist()) and not (allowed.size == 0
                                                                        and d.target_node == v.node):
                raise SwarmError(f"node {d.target_node} is not a neighbour of {v.node}")
        except Exception as e:  # noqa: BLE001 - a planner bug must not take the drone down: step to a neighbour
            self.errors += 1
            log.warning("%s: planner failed (%s); stepping to the nearest neighbour", self.s.agent, e)
            nb = g.neighbours(v.node)
            d = Decision(int(nb[0]) if nb.size else v.node, v.heading_deg, None)
        d = self._detour(v, d)
        move_m = float(np.linalg.norm((g.xy[d.target_node] - g.xy[v.node]).astype(float))) * self.cfg.cell_size_m
        heading = allowable_heading(v.heading_deg, float(d.heading_deg), move_m, self.cfg.yaw_per_m_deg)
        tx, ty = self.frame.to_m(g.xy[d.target_node])
        gx = gy = None
        if d.goal_node is not None and 0 <= d.goal_node < g.n_nodes:
            gx, gy = self.frame.to_m(g.xy[d.goal_node])
        self.n_decisions += 1
        ms = (time.perf_counter() - t0) * 1e3
        self.plan_ms.append(ms)
        # traced: decisions on arrival at an approved goal. Not traced: the first one (it waits for start-up)
        # and those after a hold (they wait `hold_backoff_s` on purpose)
        traced = self.trigger is not None and self.n_decisions > 1 and self.goal is not None and not self.goal.hold
        trig = self.trigger.hdr.t_mono_ns if traced and self.trigger is not None else 0
        it = Intent(hdr=stamp(), agent=self.s.agent, x_m=tx, y_m=ty, yaw_rad=math.radians(heading), goal_x_m=gx,
                    goal_y_m=gy, planner=self.planner.name, trigger_t_mono_ns=trig, plan_ms=ms)
        self.sent, self.sent_node, self.sent_at, self.phase = it, int(d.target_node), now, Phase.WAIT_GOAL
        return it

    def blocked_nodes(self, v: AgentView) -> set[int]:
        """Nodes this drone should not target now: where teammates stand or fly to, and targets the arbiter
        refused in the last few decisions."""
        out = {int(n) for i, n in enumerate(v.team_nodes) if i != v.agent_id}
        for a in self.s.team:
            st = self.states.get(a)
            if a != self.s.agent and st is not None and st.mode not in GROUNDED:
                out.add(self.map.nearest_node(self.frame.to_cell(st.x_m, st.y_m)))
        out.update(n for n, until in self.refused.items() if until > self.n_decisions)
        return out

    def _detour(self, v: AgentView, d: Decision) -> Decision:
        """The planner's move, or the best free neighbour when its target is blocked (deadlock breaking: the
        lockstep world lets drones swap places, real drones must not)."""
        blocked = self.blocked_nodes(v)
        if int(d.target_node) not in blocked:
            return d
        g = v.graph
        free = [int(n) for n in g.neighbours(v.node) if int(n) not in blocked]
        if not free:
            return d  # nothing better: the arbiter will hold it and we retry after the backoff
        aim = d.goal_node if d.goal_node is not None and 0 <= d.goal_node < g.n_nodes else int(d.target_node)
        to_aim, _ = g.distances([aim])
        opts = np.asarray(free)
        edge = np.linalg.norm((g.xy[opts] - g.xy[v.node]).astype(float), axis=1) * self.cfg.cell_size_m
        cost = edge + to_aim[0][opts]
        best = int(opts[int(np.lexsort((opts, cost))[0])])
        return Decision(best, d.heading_deg, d.goal_node)


NO_PLANNER_GRACE_S = 2.0
"""A standby takes over a flying team drone that has flown approved goals and of whose planner it has heard
nothing after watching this long [s]: a standby that starts after a planner died never sees that planner's token
go, so "lost" alone would never name it (a drone that has had no goal yet is left alone: its planner may still be
starting). With the arbiter's default `--orphan-land` of 2 s, a standby started by hand after a planner was lost
finds the drone landed; raise `--orphan-land` to leave time for that."""
FLYING_RECENT_S = 1.0
"""A drone counts as flying if a state in a flying mode came in this recently [s] (a landed one is left alone)."""


def orphans(lost: dict[str, str], flying_s: dict[str, float], known: set[str], team: tuple[str, ...], now: float,
            watching_since: float, planned: set[str] | frozenset[str] = frozenset()) -> dict[str, str]:
    """Drones a standby may take over, with why: wanting a planner (`flying_s`: a state for which `wants_a_planner`
    holds, flying or orphan-landed, within `FLYING_RECENT_S`), of the
    team (any drone with an empty team), and either `lost` (their planner was seen and went) or, once the standby
    has watched for `NO_PLANNER_GRACE_S`, without a planner the watch ever heard of (`known`: drone ids) although
    one planned for them before (`planned`: drones whose state names an approved goal). The last condition keeps a
    standby started with the mission off the drones whose planners are still starting."""
    out = {}
    for agent, t in flying_s.items():
        if now - t >= FLYING_RECENT_S or (team and agent not in team):
            continue
        if agent in lost:
            out[agent] = lost[agent]
        elif agent not in known and agent in planned and now - watching_since >= NO_PLANNER_GRACE_S:
            out[agent] = f"none heard of in {now - watching_since:.1f} s of watching"
    return out


def wants_a_planner(st: AgentState, complete: bool) -> bool:
    """Whether a drone in this state is one a standby may plan for: flying, or `landed` while the mission is not
    complete (mid-mission only the arbiter lands a drone, as an orphan, and it takes the drone off again once a
    planner plans for it; a battery landing is refused that take-off by its bridge)."""
    return st.mode in FLYING or (st.mode == "landed" and not complete)


def wait_for_orphan(settings: PlannerSettings, bus_settings: BusSettings, stop: threading.Event | None) -> str | None:
    """A standby planner: wait until a drone of the team flies without a planner (`orphans`), or stands where the
    arbiter landed it as an orphan (the arbiter takes it off again once the standby plans for it), confirm with a
    liveliness query that none is there, and return its id (None if stopped first)."""
    with service_runtime(bus_settings, "planner", f"standby-{os.getpid() % 1_000_000}", stop) as rt:
        watch = TeamWatch(settings.team, me=f"planner/{rt.bus.instance}")
        watch.attach(rt)
        rt.subscribe(Streams.STATE)
        rt.subscribe(Streams.MISSION)
        rt.announce()
        flying: dict[str, float] = {}
        planned: set[str] = set()
        complete = False
        since = time.monotonic()
        while not rt.stop.is_set():
            for item in rt.drain(0.1):
                msg = item.msg
                if watch.on_item(msg, item.t_s):
                    continue
                if isinstance(msg, Mission):
                    complete = complete or msg.state == "complete"
                elif isinstance(msg, AgentState) and wants_a_planner(msg, complete):
                    flying[msg.agent] = item.t_s
                    if msg.goal_id >= 0:
                        planned.add(msg.agent)
            now = time.monotonic()
            for agent, why in orphans(watch.lost(now), flying, watch.known(), settings.team, now, since,
                                      planned).items():
                if not rt.bus.live_instances("planner", agent, 0.3):
                    log.warning("standby: taking over %s (its planner: %s)", agent, why)
                    return agent
    return None


def main(settings: PlannerSettings, bus_settings: BusSettings, stop: threading.Event | None = None) -> int:
    """Plan for one drone until stopped (a standby first waits for a drone whose planner is lost)."""
    planner = make_planner(settings.planner)
    took_over = settings.standby
    if settings.standby:
        agent = wait_for_orphan(settings, bus_settings, stop)
        if agent is None:
            return 0
        settings = replace(settings, agent=agent, standby=False)
    with service_runtime(bus_settings, "planner", settings.agent, stop) as rt:
        bus = rt.bus
        rt.announce()
        info = None
        while info is None and not rt.stop.is_set():
            info = bus.query(Streams.MAP_INFO, timeout_s=1.0)
            rt.heartbeat()
        if info is None:
            return 0
        settings = settings.for_mission(info)
        core = DronePlanner(settings, info, planner)
        core.own_scan_seen = took_over  # the drone's surroundings are in the map already: decide at once
        team = TeamWatch(settings.team, me=f"planner/{settings.agent}")
        team.attach(rt)
        for stream in (Streams.MAP_DELTA, Streams.STATE, Streams.GOAL, Streams.INTENT, Streams.MISSION):
            rt.subscribe(stream)
        while not rt.stop.is_set():
            if core.need_snapshot:
                snap = bus.query(Streams.MAP_SNAPSHOT, timeout_s=1.0)
                if snap is not None:
                    cells, values = core.load_snapshot(snap)
                    if cells.size:  # the server lost these (restart): give them back
                        bus.publish(Streams.OBSERVATION, Observation(
                            hdr=bus.stamp(), agent=settings.agent, cells=pack_cells(cells),
                            values=pack_values(values)), agent=settings.agent)
                        log.info("%s: sent %d cells the map server had lost", settings.agent, cells.size)
            for item in rt.drain(0.02):
                if team.on_item(item.msg, item.t_s):
                    continue
                match item.msg:
                    case MapDelta() as delta:
                        try:
                            core.on_delta(delta)
                        except ValueError as e:
                            bus.rejections.add("content")
                            log.warning("%s: bad map delta refused: %s", settings.agent, e)
                    case AgentState() as st if not core.on_state(st, item.t_s):
                        bus.rejections.add("content")
                    case Goal() as g if not core.on_goal(g, item.t_s):
                        bus.rejections.add("content")
                    case Intent() as it if it.agent != settings.agent and not core.on_intent(it):
                        bus.rejections.add("content")
                    case Mission() as ms:
                        core.on_mission_rev(ms.rev)
            core.map.track_frontiers()  # once per batch of deltas
            now = time.monotonic()
            revs = core.missing_revs(now)
            if revs and core.epoch is not None:
                bus.publish(Streams.MAP_DELTA_NACK, MapDeltaNack(hdr=bus.stamp(), agent=settings.agent,
                                                                 epoch=core.epoch, revs=revs), agent=settings.agent)
            before = set(core.orphans)
            gone = team.lost(now)
            for agent in core.set_orphans(set(gone) - {settings.agent}):
                log.warning("%s: the planner of %s is lost (%s): its area is free to re-plan", settings.agent, agent,
                            gone[agent])
            for agent in before - core.orphans:
                log.info("%s: the planner of %s is back", settings.agent, agent)
            if core.ready(now):
                intent = core.decide(bus.stamp, now)
                if intent is not None:
                    bus.publish(Streams.INTENT, intent, agent=settings.agent)
                rt.errors, rt.decisions = core.errors, core.n_decisions  # in the next heartbeat
        log.info("%s: map deltas: %d revisions asked for again, %d snapshot re-syncs after a gap", settings.agent,
                 core.revs_asked, core.resyncs)
    return 0


def add_arguments(p: argparse.ArgumentParser) -> None:
    """CLI options of a drone's planner (from `PlannerSettings`)."""
    add_options(p, PlannerSettings)


def settings_from(args: argparse.Namespace) -> PlannerSettings:
    """Settings from parsed CLI options."""
    return from_options(PlannerSettings, args)
