"""`explorer`: the strongest non-learned planner (docs/planners.md §5).

Every step (receding horizon) the team plan is rebuilt from the shared belief:
1. Viewpoints: a greedy set cover of the observable frontier points by (node x heading) views, each view scored by
   the frontier points inside its exact wedge with line of sight (`viewpoints.py`).
2. Costs: graph distances from every agent and every viewpoint; looking again from the node an agent stands on,
   or from another heading at the same node, costs a round trip over the shortest edge (no turning in place).
3. Allocation: min-max open tours over the viewpoints (`allocation.py`, insertion + relocate + 2-opt with
   random restarts), including the path each agent has already flown, since the metric is the longest path. Costs
   respect the yaw limit: reaching a pose costs at least |turn| / (35 deg/m). Hysteresis: the previous plan,
   re-optimised from the new positions, is kept unless a fresh plan is better by more than 5 %.
4. Step: one edge along the shortest path to the first viewpoint of the agent's tour; the final heading is the
   reachable heading (yaw limit) whose six sensing sub-poses could reveal the most unknown cells that teammates
   are not already going to see this step (`gain.py`); ties prefer the viewpoint's heading on arrival.
With no viewpoint left (frontiers that no node sees within range) it heads for the node nearest to any frontier.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from shared.planning.allocation import minmax_tours, objective
from shared.planning.gain import MoveGain
from shared.planning.nearest import _nearest_to_frontier, bearing_deg, first_step
from shared.planning.viewpoints import Viewpoint, coverage_matrix, greedy_cover
from shared.world.config import WorldConfig
from shared.world.headings import wrap_deg
from shared.world.view import AgentView, Decision


@dataclass(frozen=True)
class ExplorerSettings:
    """Tuning of the explorer."""

    min_gain: int = 2
    """A viewpoint must newly cover at least this many frontier points."""
    hysteresis: float = 0.05
    """The previous plan (re-optimised from the new positions) is kept unless a fresh plan's objective is lower
    by more than this fraction."""
    tie_weight: float = 0.05
    """Weight of the total tour length beside the longest one."""
    max_views: int = 96
    """Cap on viewpoints per plan."""
    balance_flown: bool = True
    """Count the path each agent has already flown in the min-max objective."""
    restarts: int = 4
    """Random-order restarts of the min-max tour construction."""
    idle_short_steps: bool = True
    """Agents without a viewpoint of their own move along the shortest edges toward the nearest viewpoint."""
    path_slack_m: float = 0.5
    """Next-node choice: among neighbours whose route to the goal is at most this much longer than the shortest,
    take the one whose move could reveal the most."""


@dataclass
class _TeamPlan:
    key: tuple
    views: list[Viewpoint]
    goals: list[Viewpoint | None]
    goal_dist: dict[int, np.ndarray] = field(default_factory=dict)
    """Graph distances from each goal node to every node, by goal node."""
    idle: set[int] = field(default_factory=set)
    """Agents without a viewpoint of their own (more agents than viewpoints)."""
    claimed: dict[int, np.ndarray] = field(default_factory=dict)


class ExplorerPlanner:
    """Set-cover viewpoints, min-max allocation and gain-driven headings."""

    name = "explorer"
    needs_ground_truth = False

    def __init__(self, settings: ExplorerSettings | None = None) -> None:
        self.settings = settings or ExplorerSettings()
        self._plan: _TeamPlan | None = None
        self._prev_goal: dict[int, int] = {}
        self._looked: dict[int, np.ndarray] = {}
        """Per agent: frontier cells its last move was meant to look at (it arrived at its viewpoint)."""
        self._ghosts: set[tuple[int, int]] = set()
        """Frontier cells looked at from their viewpoint without resolving: no longer planned for."""
        self._prev_tours: list[list[tuple[int, int]]] | None = None
        """Last plan's tours as (node, heading bin) keys, for the plan hysteresis."""

    def reset(self, n_agents: int, cfg: WorldConfig, seed: int) -> None:
        """Forget plans and goals of a previous episode."""
        self._plan = None
        self._prev_goal = {}
        self._looked = {}
        self._ghosts = set()
        self._prev_tours = None

    # ------------------------------------------------------------------ team plan
    def _team_plan(self, view: AgentView) -> _TeamPlan:
        key = (view.graph.version, view.step, tuple(int(n) for n in view.team_nodes))
        if self._plan is not None and self._plan.key == key:
            return self._plan
        g, s = view.graph, self.settings
        dist_agents, _ = g.distances(view.team_nodes)
        reachable = np.isfinite(dist_agents).any(axis=0)
        self._update_ghosts(view)
        rows, cover = coverage_matrix(g, view.cfg.fov_deg, allowed=reachable)
        if self._ghosts and cover.shape[0]:
            reps = g.frontier_reps
            ghost = np.array([(int(x), int(y)) in self._ghosts for x, y in reps], dtype=bool)
            cover[:, ghost] = False
        views = self._select_views(view, rows, cover)
        goals: list[Viewpoint | None] = [None] * view.n_agents
        idle: set[int] = set()
        if views:
            vnodes = np.array([v.node for v in views], dtype=np.int64)
            dist_views, _ = g.distances(vnodes)
            revisit = self._revisit_cost(view)
            vhead = np.array([v.heading_deg for v in views])
            per_m = view.cfg.yaw_per_m_deg
            start = dist_agents[:, vnodes].copy()
            # a pose is only reached once the turn fits the yaw limit: cost >= |turn| / (35 deg/m)
            turn = np.abs(wrap_deg(vhead[None, :] - view.team_headings_deg[:, None])) / per_m
            start = np.maximum(start, turn)
            for a, node in enumerate(view.team_nodes):
                start[a, vnodes == node] = revisit
            between = np.maximum(dist_views[:, vnodes], np.abs(wrap_deg(vhead[None, :] - vhead[:, None])) / per_m)
            same = vnodes[:, None] == vnodes[None, :]
            between[same] = revisit
            np.fill_diagonal(between, 0.0)
            start[~np.isfinite(start)] = 1e6
            between[~np.isfinite(between)] = 1e6
            base = view.team_lengths_m if s.balance_flown else np.zeros(view.n_agents)
            tours = minmax_tours(start, between, base, s.tie_weight, restarts=s.restarts, seed=view.step)
            keyed = {(v.node, v.bin): i for i, v in enumerate(views)}
            # (a team that changed size, a teammate gone from a service mission, keeps no tours to compare)
            if self._prev_tours is not None and len(self._prev_tours) == view.n_agents and s.hysteresis > 0:
                initial = [[keyed[k] for k in t if k in keyed] for t in self._prev_tours]
                kept = minmax_tours(start, between, base, s.tie_weight, initial=initial)
                fresh_value = objective(start, between, base, tours, s.tie_weight)
                if fresh_value >= (1.0 - s.hysteresis) * objective(start, between, base, kept, s.tie_weight):
                    tours = kept
            self._prev_tours = [[(views[i].node, views[i].bin) for i in t] for t in tours]
            for a, t in enumerate(tours):
                if t:
                    goals[a] = views[t[0]]
                else:  # more agents than viewpoints: stand by near the nearest one
                    goals[a] = views[int(np.argmin(start[a]))]
                    idle.add(a)
        self._plan = _TeamPlan(key=key, views=views, goals=goals, idle=idle)
        if views:
            self._plan.goal_dist = {int(vnodes[i]): dist_views[i] for i in range(len(vnodes))}
        return self._plan

    def _select_views(self, view: AgentView, rows: np.ndarray, cover: np.ndarray) -> list[Viewpoint]:
        """The viewpoints to tour: a greedy set cover of the frontier points (subclasses score views otherwise)."""
        return greedy_cover(rows, cover, min_gain=self.settings.min_gain, max_views=self.settings.max_views)

    def _update_ghosts(self, view: AgentView) -> None:
        """Frontier cells that are still frontiers after an agent looked at them from their viewpoint."""
        if not self._looked:
            return
        current = {(int(x), int(y)) for x, y in view.graph.frontier_reps}
        for reps in self._looked.values():
            self._ghosts.update(c for c in ((int(x), int(y)) for x, y in reps) if c in current)
        self._looked = {}

    @staticmethod
    def _revisit_cost(view: AgentView) -> float:
        """Cost of looking again from a node one stands on: out and back over the shortest edge [m]."""
        return 2.0 * view.cfg.node_resolution_m

    # ------------------------------------------------------------------ one decision
    def plan(self, view: AgentView) -> Decision:
        """Choose the next node and heading for `view.agent_id`."""
        team = self._team_plan(view)
        g = view.graph
        goal = team.goals[view.agent_id]
        if goal is not None:
            goal_node = goal.node
            options = self._next_options(view, team, goal)
        else:
            reachable = np.isfinite(view.dist_m[: g.n_nodes]) & (np.arange(g.n_nodes) != view.node)
            goal_node = _nearest_to_frontier(view, reachable)
            nxt = first_step(view, goal_node) if goal_node >= 0 else -1
            options = [nxt] if nxt >= 0 else []
        if not options:
            nbrs = g.neighbours(view.node)
            options = [int(nbrs[0]) if nbrs.size else view.node]
            goal_node = options[0]
        self._prev_goal[view.agent_id] = int(goal_node)
        best: tuple[float, int, float, np.ndarray] | None = None
        for nxt in options:
            arriving = goal if goal is not None and goal.node == nxt else None
            heading, gain, seen = self._heading(view, team, nxt, arriving)
            if best is None or gain > best[0] + 1e-9:
                best = (gain, nxt, heading, seen)
        assert best is not None
        _, nxt, heading, seen = best
        team.claimed[view.agent_id] = seen
        if goal is not None and nxt == goal.node and abs(wrap_deg(heading - goal.heading_deg)) <= 15.0:
            reps = g.frontier_reps[goal.covered]
            self._looked[view.agent_id] = reps.copy()
        else:
            self._looked.pop(view.agent_id, None)
        return Decision(int(nxt), heading, int(goal_node))

    def _next_options(self, view: AgentView, team: _TeamPlan, goal: Viewpoint) -> list[int]:
        """Neighbours on a route to the goal at most `path_slack_m` longer than the shortest, best route first."""
        g = view.graph
        to_goal = team.goal_dist.get(goal.node)
        nbrs = g.neighbours(view.node)
        if to_goal is None or not nbrs.size:
            nxt = first_step(view, goal.node)
            return [nxt] if nxt >= 0 else []
        edge = np.linalg.norm((g.xy[nbrs] - g.xy[view.node]).astype(np.float64), axis=1) * view.cfg.cell_size_m
        if view.agent_id in team.idle and self.settings.idle_short_steps:
            # standing by: every step must move, so take the shortest edges and drift toward the goal
            short = edge <= edge.min() + 1e-6
            order = np.lexsort((nbrs[short], to_goal[nbrs[short]]))
            return [int(nbrs[short][order[0]])]
        if goal.node == view.node:
            return [self._step_off(view, goal)]
        via = edge + to_goal[nbrs]
        ok = np.isfinite(via) & (via <= via.min() + self.settings.path_slack_m)
        order = np.lexsort((nbrs[ok], via[ok]))
        return [int(n) for n in nbrs[ok][order]]

    def _step_off(self, view: AgentView, goal: Viewpoint) -> int:
        """Standing on the goal node: move to the neighbour from which the way back is shortest."""
        nbrs = view.graph.neighbours(view.node)
        if not nbrs.size:
            return view.node
        d = view.dist_m[nbrs]
        return int(nbrs[int(np.argmin(d))])

    def _heading(self, view: AgentView, team: _TeamPlan, nxt: int, arriving: Viewpoint | None
                 ) -> tuple[float, float, np.ndarray]:
        """Best reachable final heading of the move to `nxt`: (heading, its gain, the cells it could reveal)."""
        g = view.graph
        start_xy, end_xy = g.cell_of(view.node), g.cell_of(nxt)
        move = self._move_gain(view, start_xy, end_xy)
        preferred = arriving.heading_deg if arriving is not None else bearing_deg(g.xy[view.node], g.xy[nxt])
        cands = move.feasible_headings([preferred])
        gains = move.gains(cands, self._claimed_mask(view, team))
        # ties (and near-ties within 2 %) go to the heading closest to the preferred one
        closeness = np.abs(wrap_deg(cands - preferred))
        score = gains - (0.02 * gains.max() + 1e-3) * (closeness / 180.0)
        i = int(np.argmax(score))
        best = float(cands[i])
        return best, float(gains[i]), move.seen_cells(best)

    def _move_gain(self, view: AgentView, start_xy: tuple[int, int], end_xy: tuple[int, int]) -> MoveGain:
        """What the move could reveal, for its heading choice: optimistic visibility of the unknown."""
        return MoveGain(view.belief, view.cfg, start_xy, end_xy, view.heading_deg)

    def _claimed_mask(self, view: AgentView, team: _TeamPlan) -> np.ndarray | None:
        """Cells teammates who already decided this step are expected to see."""
        others = [c for a, c in team.claimed.items() if a != view.agent_id and a in view.claims]
        if view.claimed_cells is not None and view.claimed_cells.size:
            others.append(view.claimed_cells)
        if not others:
            return None
        mask = np.zeros(view.belief.belief_pad.size, dtype=bool)
        for c in others:
            mask[c] = True
        return mask
