"""One drone's planning cycle: the team's states, goals and intents in, the phases of decide -> intent -> goal ->
flight -> arrival, the view the planner plans on, and the next intent out. Pure: no I/O, time passed in."""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from enum import StrEnum

import numpy as np

from services.planner.replica_sync import ReplicaSync
from services.planner.settings import PlannerSettings
from shared.errors import SwarmError
from shared.msgs.models import AgentState, Goal, Header, Intent, MapInfo
from shared.planning.gain import MoveGain
from shared.planning.protocol import Planner
from shared.world.cells import UNKNOWN
from shared.world.motion import allowable_heading
from shared.world.replica import MapFrame, PlanningMap
from shared.world.view import AgentView, Decision

log = logging.getLogger("marvel.planner")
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


class TeammateViews:
    """Unknown cells each teammate flying to an approved goal is expected to reveal on its way there, worked out
    once per goal (from where the teammate was when this process first planned with that goal) and shared by the
    drones of one planner process; each use keeps the cells that are still unknown. Working them out at every
    decision, from every teammate's current pose, cost one move-gain per teammate per decision: at 16 drones,
    the largest part of a decision."""

    def __init__(self) -> None:
        self._by_agent: dict[str, tuple[tuple[int, float, float, float], np.ndarray]] = {}

    def cells(self, agent: str, g: Goal, compute: Callable[[], np.ndarray]) -> np.ndarray:
        """The padded flat indices for `agent` flying to `g` (`compute` them the first time)."""
        key = (g.goal_id, g.x_m, g.y_m, g.yaw_rad)  # the id alone could repeat after an arbiter restart
        kept = self._by_agent.get(agent)
        if kept is None or kept[0] != key:
            kept = self._by_agent[agent] = (key, compute())
        return kept[1]


class DronePlanner:
    """One drone's decision cycle over its map replica (`sync`) and the team's states, goals and intents (no
    threads; messages and time passed in)."""

    def __init__(self, settings: PlannerSettings, info: MapInfo, planner: Planner,
                 sync: ReplicaSync | None = None, teammate_views: TeammateViews | None = None) -> None:
        """`sync` and `teammate_views`: the map replica and expected views of the process, shared by the drones it
        plans for (our own if None)."""
        self.s = settings
        self.cfg = settings.world_config()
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
        self.sync = sync or ReplicaSync(info, self.cfg, (settings.agent,), settings.delta_recovery)
        """The map replica and its synchronisation with the map server."""
        self.teammate_views = teammate_views or TeammateViews()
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
        self.scan_wait_over = False
        """Decide without waiting for a scan of ours in the map (a standby that took over, a drone that flies
        again after a landing: its surroundings are in the map already)."""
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
    @property
    def map(self) -> PlanningMap:
        """The map replica (`sync.map`)."""
        return self.sync.map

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
            self.trigger, self.arrived_at, self.hold_until, self.scan_wait_over = st, now, 0.0, True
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
        if not self.sync.synced or me is None or me.mode not in FLYING or self.phase in (Phase.WAIT_GOAL, Phase.FLYING):
            if self.phase == Phase.WAIT_GOAL and now - self.sent_at > self.s.goal_timeout_s:
                self.phase = Phase.RESEND
                return True
            return False
        if self.phase == Phase.DONE:
            return bool(self.map.frontiers.reps.shape[0])
        if now < self.hold_until:
            return False
        if self.phase == Phase.START:
            scan_in = self.scan_wait_over or self.s.agent in self.sync.scanned
            return scan_in or now - self.arrived_at > self.s.arrival_wait_s
        if self.phase == Phase.ARRIVED:
            gid = self.goal.goal_id if self.goal is not None else -1
            return gid in self.sync.arrivals[self.s.agent] or now - self.arrived_at > self.s.arrival_wait_s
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
        belief = self.map.belief
        for a in self.s.team:
            st, g = self.states.get(a), self._goal_of(a)
            if a == self.s.agent or st is None or g is None or g.hold or (st.at_goal and st.goal_id == g.goal_id):
                continue
            start, end = self.frame.to_cell(st.x_m, st.y_m), self.frame.to_cell(g.x_m, g.y_m)
            if start == end:
                continue

            def seen(st: AgentState = st, g: Goal = g, start: tuple[int, int] = start,
                     end: tuple[int, int] = end) -> np.ndarray:
                move = MoveGain(belief, self.cfg, start, end, math.degrees(st.yaw_rad) % 360.0)
                return move.seen_cells(math.degrees(g.yaw_rad) % 360.0)

            parts.append(self.teammate_views.cells(a, g, seen))
        if not parts:
            return np.zeros(0, dtype=np.int64)
        cells = np.unique(np.concatenate(parts))
        return cells[belief.belief_pad.ravel()[cells] == UNKNOWN]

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
