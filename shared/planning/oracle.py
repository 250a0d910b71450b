"""`oracle`: the clairvoyant planner, which knows the ground-truth map (docs/planners.md §6). It is the practical
limit per map: the same motion and sensing rules, with perfect knowledge of what every pose would see.

Plan (at the start, and again whenever an agent runs out of viewpoints or every `replan_every` steps):
1. Footprints: for every ground-truth lattice node the free cells its sensor would see in each of the 36
   headings (ground-truth ray casting, the benchmark's sensor).
2. Set cover: lazy greedy over (node x heading) of the free cells not yet known, until the known free cells would
   reach `target_explored` of all free cells.
3. Tours: min-max open tours from every agent over the chosen viewpoints on ground-truth graph distances
   (`allocation.minmax_tours`, counting the path already flown).
Execution: one belief-graph edge per step toward the next viewpoint of the agent's tour (the world only allows
moves along known edges; the neighbour with the shortest ground-truth route is taken); the final heading is the
reachable one whose six sensing sub-poses see the most still-unknown free cells (ground truth), the viewpoint's
heading on arrival. A viewpoint is done once visited or once `done_fraction` of its cells are known. Agents with
nothing left stand by on the shortest edges.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.sparse import csc_matrix, csr_matrix
from scipy.sparse.csgraph import dijkstra

from shared.planning.allocation import minmax_tours
from shared.planning.gain import MoveGain
from shared.planning.nearest import NearestPlanner
from shared.world.cells import FREE, UNKNOWN
from shared.world.config import WorldConfig
from shared.world.graph import ViewpointGraph
from shared.world.headings import BIN_CENTRES_DEG, N_BINS, in_wedge, wrap_deg
from shared.world.observation import GroundTruthGraph
from shared.world.view import AgentView, Decision


@dataclass(frozen=True)
class OracleSettings:
    """Tuning of the oracle."""

    target_explored: float = 0.991
    """The set cover aims at this explored rate (a margin above the 99 % success threshold)."""
    replan_every: int = 1000
    """Re-plan from scratch at least every this many steps (between re-plans the tours are re-optimised from
    the agents' positions; a re-plan also happens whenever an agent has nothing left)."""
    done_fraction: float = 0.9
    """A viewpoint counts as done once this share of its cells is known."""
    restarts: int = 16
    """Random-order restarts of the tour construction at a full re-plan."""
    arrival_bonus: float = 0.25
    """On arrival at a viewpoint its heading gets this share of the best gain as a bonus."""


@dataclass
class _View:
    slot: int
    bin: int
    cells: np.ndarray

    @property
    def heading_deg(self) -> float:
        return float(BIN_CENTRES_DEG[self.bin])


@dataclass
class _Plan:
    tours: list[list[_View]]
    made_at: int
    universe_left: int = 0
    claimed: dict[int, np.ndarray] = field(default_factory=dict)


class _Footprints:
    """Per ground-truth lattice slot: visible free cells and their bearings (built once per episode)."""

    def __init__(self, graph: ViewpointGraph, cfg: WorldConfig) -> None:
        b = graph.belief
        self.gt_graph = GroundTruthGraph(graph)
        self.slots = np.flatnonzero(self.gt_graph.slot_free)
        gt_flat = b.gt_pad.ravel()
        w, p = b.padded_width, b.pad
        rows, cols = [], []
        for s in self.slots:
            x, y = int(graph.slot_x[s]), int(graph.slot_y[s])
            cells = b.scan_cells((x, y), 0.0, 360.0, cfg.range_cells, cfg.ray_step_deg)
            cells = cells[gt_flat[cells] == FREE]
            cy, cx = np.divmod(cells, w)
            bearing = np.degrees(np.arctan2(cy - p - y, cx - p - x)) % 360.0
            inside = in_wedge(bearing[:, None], BIN_CENTRES_DEG[None, :], cfg.fov_deg)
            ci, bi = np.nonzero(inside)
            rows.append(int(s) * N_BINS + bi)
            cols.append(cells[ci])
        r = np.concatenate(rows) if rows else np.zeros(0, dtype=np.int64)
        c = np.concatenate(cols) if cols else np.zeros(0, dtype=np.int64)
        n_rows = graph.n_slots * N_BINS
        self.matrix = csr_matrix((np.ones(r.size, dtype=np.float32), (r, c)), shape=(n_rows, b.belief_pad.size))
        self.matrix_csc = csc_matrix(self.matrix)
        self.dist_slots = dijkstra(self.gt_graph.csr, directed=False, indices=self.slots)
        self.slot_row = np.full(graph.n_slots, -1, dtype=np.int64)
        self.slot_row[self.slots] = np.arange(self.slots.size)

    def dist(self, a_slot: int) -> np.ndarray:
        """Ground-truth graph distances from one slot to every slot [m]."""
        return self.dist_slots[self.slot_row[a_slot]]

    def cells_of(self, row: int) -> np.ndarray:
        """Flat cells of footprint row (slot * 36 + bin)."""
        m = self.matrix
        return m.indices[m.indptr[row] : m.indptr[row + 1]]


class OraclePlanner:
    """Clairvoyant set cover + min-max tours, executed under the benchmark's rules."""

    name = "oracle"
    needs_ground_truth = True

    def __init__(self, settings: OracleSettings | None = None) -> None:
        self.settings = settings or OracleSettings()
        self._fp: _Footprints | None = None
        self._plan: _Plan | None = None
        self._fallback = NearestPlanner()
        self._last_step = -1

    def reset(self, n_agents: int, cfg: WorldConfig, seed: int) -> None:
        """Forget the previous episode's footprints and plan."""
        self._fp = None
        self._plan = None
        self._last_step = -1

    # ------------------------------------------------------------------ planning
    def _unknown_free(self, view: AgentView) -> np.ndarray:
        b = view.belief
        return (b.belief_pad.ravel() == UNKNOWN) & (b.gt_pad.ravel() == FREE)

    def _cover(self, view: AgentView) -> list[_View]:
        fp, s = self._fp, self.settings
        assert fp is not None
        b = view.belief
        todo = self._unknown_free(view)
        known_free = int(np.count_nonzero(b.belief == FREE))
        need = int(np.ceil(s.target_explored * b.n_free_gt)) - known_free
        u = todo.astype(np.float32)
        scores = np.asarray(fp.matrix @ u).ravel()
        views: list[_View] = []
        covered = 0
        while covered < need:
            r = int(np.argmax(scores))
            if scores[r] <= 0:
                break
            cells = fp.cells_of(r)
            new = cells[todo[cells]]
            todo[new] = False
            covered += new.size
            scores -= np.asarray(fp.matrix_csc[:, new].sum(axis=1)).ravel()
            views.append(_View(slot=r // N_BINS, bin=r % N_BINS, cells=cells))
        return views

    def _costs(self, view: AgentView, views: list[_View]) -> tuple[np.ndarray, np.ndarray]:
        fp = self._fp
        assert fp is not None
        agent_slots = view.graph.node_slot[view.team_nodes]
        vslots = np.array([v.slot for v in views])
        revisit = 2.0 * view.cfg.node_resolution_m
        start = np.stack([fp.dist(int(s))[vslots] for s in agent_slots])
        for a, s in enumerate(agent_slots):
            start[a, vslots == s] = revisit
        between = np.stack([fp.dist(int(s))[vslots] for s in vslots])
        between[vslots[:, None] == vslots[None, :]] = revisit
        np.fill_diagonal(between, 0.0)
        start[~np.isfinite(start)] = 1e6
        between[~np.isfinite(between)] = 1e6
        return start, between

    def _make_plan(self, view: AgentView) -> _Plan:
        views = self._cover(view)
        if not views:
            return _Plan(tours=[[] for _ in range(view.n_agents)], made_at=view.step)
        start, between = self._costs(view, views)
        tours = minmax_tours(start, between, view.team_lengths_m, restarts=self.settings.restarts, seed=view.step)
        return _Plan(tours=[[views[i] for i in t] for t in tours], made_at=view.step)

    def _improve(self, view: AgentView) -> None:
        """Re-optimise the current tours from the agents' new positions (warm start, so plans stay stable)."""
        assert self._plan is not None
        views = [v for t in self._plan.tours for v in t]
        if not views:
            return
        start, between = self._costs(view, views)
        index = {id(v): i for i, v in enumerate(views)}
        initial = [[index[id(v)] for v in t] for t in self._plan.tours]
        tours = minmax_tours(start, between, view.team_lengths_m, initial=initial)
        self._plan.tours = [[views[i] for i in t] for t in tours]

    def _prune(self, view: AgentView) -> None:
        """Drop viewpoints that are visited or mostly seen already."""
        assert self._plan is not None
        known = view.belief.belief_pad.ravel() != UNKNOWN
        g = view.graph
        for a, tour in enumerate(self._plan.tours):
            here = int(g.node_slot[view.team_nodes[a]])
            self._plan.tours[a] = [v for v in tour if v.slot != here or v is not tour[0]]
            self._plan.tours[a] = [v for v in self._plan.tours[a]
                                   if v.cells.size == 0 or known[v.cells].mean() < self.settings.done_fraction]

    def _team(self, view: AgentView) -> _Plan:
        if self._fp is None:
            self._fp = _Footprints(view.graph, view.cfg)
        if view.step != self._last_step:
            self._last_step = view.step
            if self._plan is not None:
                self._prune(view)
                self._plan.claimed = {}
            plan = self._plan
            if (plan is None or view.step - plan.made_at >= self.settings.replan_every
                    or any(not t for t in plan.tours)):
                self._plan = self._make_plan(view)
            else:
                self._improve(view)
        assert self._plan is not None
        return self._plan

    # ------------------------------------------------------------------ one decision
    def plan(self, view: AgentView) -> Decision:
        """Next edge toward the agent's next viewpoint, with the heading that sees the most."""
        team = self._team(view)
        g = view.graph
        fp = self._fp
        assert fp is not None
        tour = team.tours[view.agent_id]
        nbrs = g.neighbours(view.node)
        if not nbrs.size:
            return Decision(view.node, view.heading_deg, None)
        edge = np.linalg.norm((g.xy[nbrs] - g.xy[view.node]).astype(np.float64), axis=1) * view.cfg.cell_size_m
        if tour:
            goal = tour[0]
            to_goal = fp.dist(goal.slot)[g.node_slot[nbrs]]
            via = edge + to_goal
            nxt = int(nbrs[np.lexsort((nbrs, via))[0]])
            arriving = goal if int(g.node_slot[nxt]) == goal.slot else None
        else:
            others = [t[0] for t in team.tours if t]
            if not others:
                return self._fallback.plan(view)
            short = edge <= edge.min() + 1e-6
            best = min(others, key=lambda v: fp.dist(v.slot)[g.node_slot[view.node]])
            cand = nbrs[short]
            nxt = int(cand[np.argmin(fp.dist(best.slot)[g.node_slot[cand]])])
            arriving = None
        heading, seen = self._heading(view, team, nxt, arriving)
        team.claimed[view.agent_id] = seen
        goal_node = int(g.slot_node[tour[0].slot]) if tour and g.slot_node[tour[0].slot] >= 0 else None
        return Decision(nxt, heading, goal_node)

    def _heading(self, view: AgentView, team: _Plan, nxt: int, arriving: _View | None) -> tuple[float, np.ndarray]:
        g, cfg, b = view.graph, view.cfg, view.belief
        unknown_free = self._unknown_free(view)

        def visible(c: tuple[int, int]) -> np.ndarray:
            cells = b.scan_cells(c, 0.0, 360.0, cfg.range_cells, cfg.ray_step_deg)
            return cells[unknown_free[cells]]

        start_xy, end_xy = g.cell_of(view.node), g.cell_of(nxt)
        move = MoveGain(b, cfg, start_xy, end_xy, view.heading_deg, visible)
        preferred = arriving.heading_deg if arriving is not None else view.heading_deg
        cands = move.feasible_headings([preferred])
        claimed = None
        others = [c for a, c in team.claimed.items() if a != view.agent_id]
        if others:
            claimed = np.zeros(b.belief_pad.size, dtype=bool)
            for c in others:
                claimed[c] = True
        gains = move.gains(cands, claimed)
        if arriving is not None:
            ok = np.abs(wrap_deg(cands - preferred)) < 1e-6
            if ok.any():
                # the viewpoint heading wins unless another heading sees clearly more on the way
                gains = gains + np.where(ok, self.settings.arrival_bonus * gains.max() + 1.0, 0.0)
        closeness = np.abs(wrap_deg(cands - preferred))
        score = gains - 1e-3 * closeness / 180.0
        best = float(cands[int(np.argmax(score))])
        return best, move.seen_cells(best)
