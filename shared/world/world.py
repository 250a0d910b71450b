"""The lockstep exploration world: initialisation, one synchronous decision step, metrics.

Protocol (docs/protocol.md §9): a 360-degree scan from the start cell; agents on distinct random
nodes of the known start component, all facing 270 degrees; each step every agent moves along one graph edge, turns
at most 35 degrees per metre, and senses at 6 sub-poses; success once more than 99 % of the free cells are known.

Decisions recorded here:
* Conflicts (docs/protocol.md §14.10): agents are taken in order of their chosen move length (shortest first, stable);
  an agent whose target is already taken is redirected to the free node nearest its chosen target among its own graph
  neighbours and its current node, so every move stays one collision-free edge. With none free it stays.
* A planner may not "stay", except an agent with no graph neighbour at all, which stays in place (docs/protocol.md
  §14.11).
* The first agent's start node is marked visited too (the reference misses it, docs/protocol.md §14.12).
* Single-agent teams work (docs/protocol.md §14.11).
* The episode also ends early when no frontier is left (nothing more can be learnt); it is a success only if the
  explored rate passed the threshold.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from shared.errors import InvalidDecision, WorldError
from shared.world.actions import ActionSet
from shared.world.belief import Belief
from shared.world.cells import FREE
from shared.world.config import WorldConfig
from shared.world.frontiers import FrontierSet, FrontierTracker
from shared.world.graph import EIGHT, ViewpointGraph
from shared.world.headings import in_wedge
from shared.world.maps import GridMap
from shared.world.metrics import EpisodeMetrics, overlap_ratio, polygon_cells, sector_polygon
from shared.world.motion import allowable_heading, sub_poses
from shared.world.observation import GroundTruthGraph, policy_observation, privileged_observation
from shared.world.replica import reach_cells
from shared.world.view import AgentView, Decision


@dataclass(frozen=True)
class StepInfo:
    """What happened in one step (the inputs of rewards and monitors).

    Attributes:
        targets: (n,) node each agent ended on (after conflict resolution).
        redirected: (n,) bool, True where conflict resolution changed the target.
        moved_m: (n,) length of each agent's move [m].
        headings_deg: (n,) final headings [deg].
        move_bearing_deg: (n,) direction of each move [deg] (NaN for no move).
        facing_frontiers: (n,) observable frontiers of the target node inside the final wedge, counted on the
            graph as it was before this step's update (order-independent, docs/protocol.md §14.16).
        removed_frontier_voxels: frontier voxels that held a frontier before the step and hold none after it
            (voxel identity, not representative identity).
        explored_rate: After the step.
        done: The episode ended with this step.
    """

    targets: np.ndarray
    redirected: np.ndarray
    moved_m: np.ndarray
    headings_deg: np.ndarray
    move_bearing_deg: np.ndarray
    facing_frontiers: np.ndarray
    removed_frontier_voxels: int
    explored_rate: float
    done: bool


class ExplorationWorld:
    """One episode of team exploration on a ground-truth map.

    Args:
        grid: The ground-truth map.
        n_agents: Team size (>= 1).
        cfg: Protocol settings.
        seed: Seeds the start draw (and the start headings when they are random). Same seed, same episode.
        start_cells: Optional fixed start cells (x, y), one per agent, instead of the random draw; each must be a
            node of the initially known start component (for scenarios, tests and real take-off positions).
    """

    def __init__(self, grid: GridMap, n_agents: int, cfg: WorldConfig | None = None, seed: int = 0,
                 start_cells: list[tuple[int, int]] | None = None) -> None:
        if n_agents < 1:
            raise WorldError(f"need at least one agent, got {n_agents}")
        self.grid = grid
        self.cfg = cfg or WorldConfig()
        self.n_agents = int(n_agents)
        self.seed = int(seed)
        self.rng = np.random.default_rng(np.random.SeedSequence([self.seed, 0x776F726C64]))
        c = self.cfg
        self.belief = Belief(grid.gt, reach_cells(c))
        self.tracker = FrontierTracker(self.belief, grid.start_cell, c.frontier_voxel_cells, c.sticky_frontier_passes)
        self.graph = ViewpointGraph(c, self.belief, grid.start_cell)
        self.step_count = 0
        self.done = False
        self.metrics = EpisodeMetrics(map_name=grid.name, n_agents=self.n_agents, seed=self.seed,
                                      fov_deg=c.fov_deg, range_m=c.range_m)
        self._t0 = time.perf_counter()
        self._gt_graph: GroundTruthGraph | None = None
        self._started = False
        self._init_episode(start_cells)
        self._started = True

    # ------------------------------------------------------------------ setup
    def _init_episode(self, start_cells: list[tuple[int, int]] | None) -> None:
        c, g = self.cfg, self.graph
        sx, sy = self.grid.start_cell
        if self.grid.gt[sy, sx] != FREE:
            raise WorldError(f"{self.grid.name}: start cell {self.grid.start_cell} is not free")
        self.belief.scan((sx, sy), 0.0, c.initial_scan_fov_deg, c.range_cells, c.ray_step_deg)
        if c.takeoff_field_m is not None:
            self.belief.reveal(self.belief.disc_cells((sx, sy), c.takeoff_field_m / c.cell_size_m))
        self._refresh()
        if g.n_nodes < self.n_agents:
            raise WorldError(f"{self.grid.name}: {g.n_nodes} start nodes for {self.n_agents} agents (a take-off "
                             "field, WorldConfig.takeoff_field_m, makes more of the start area known)")
        if start_cells is None:
            self.nodes = self.rng.choice(g.n_nodes, size=self.n_agents, replace=False).astype(np.int64)
        else:
            if len(start_cells) != self.n_agents:
                raise WorldError(f"{len(start_cells)} start cells for {self.n_agents} agents")
            self.nodes = np.array([g.node_at(c) for c in start_cells], dtype=np.int64)
            if (self.nodes < 0).any():
                raise WorldError(f"start cells {start_cells} are not all nodes of the known start component")
        if c.initial_heading == "random":
            self.headings = self.rng.uniform(0.0, 360.0, size=self.n_agents)
        else:
            self.headings = np.full(self.n_agents, c.initial_heading_deg % 360.0)
        for i in range(self.n_agents):
            self.belief.scan(tuple(g.xy[self.nodes[i]]), float(self.headings[i]), c.fov_deg, c.range_cells,
                             c.ray_step_deg)
        self._refresh()
        for i in range(self.n_agents):
            g.set_visited(int(self.nodes[i]), float(self.headings[i]))
        self.lengths_m = np.zeros(self.n_agents)
        self.track: list[np.ndarray] = [self.nodes.copy()]
        """Node of every agent after init and after each step."""
        m = self.metrics
        m.explored_rate = self.belief.explored_rate()
        m.explored_history.append(m.explored_rate)
        m.max_length_history.append(0.0)
        m.overlap_history.append(self._overlap())
        self._check_done()

    def _refresh(self) -> None:
        """Frontiers, free-space labels and graph after sensing; caches per-agent distances lazily."""
        t0 = time.perf_counter()
        self.frontiers: FrontierSet = self.tracker.update()
        self.free_labels, _ = ndimage.label(self.belief.belief == FREE, structure=EIGHT)
        self.graph.update(self.frontiers, self.free_labels)
        self._dist: tuple[np.ndarray, np.ndarray] | None = None
        if self._started:
            self.metrics.world_update_ms.append((time.perf_counter() - t0) * 1e3)

    # ------------------------------------------------------------------ views
    def team_distances(self) -> tuple[np.ndarray, np.ndarray]:
        """(dist_m, pred), one row per agent, for the current graph (computed once per step)."""
        if self._dist is None:
            self._dist = self.graph.distances(self.nodes)
        return self._dist

    def view(self, agent_id: int, claims: dict[int, Decision] | None = None) -> AgentView:
        """The view agent `agent_id` plans from."""
        d, p = self.team_distances()
        return AgentView(
            agent_id=agent_id, node=int(self.nodes[agent_id]), heading_deg=float(self.headings[agent_id]),
            team_nodes=self.nodes, team_headings_deg=self.headings, claims=dict(claims or {}),
            dist_m=d[agent_id], pred=p[agent_id], graph=self.graph, belief=self.belief, frontiers=self.frontiers,
            cfg=self.cfg, step=self.step_count, team_lengths_m=self.lengths_m,
        )

    def observe(self, agent_id: int, pad: bool = True) -> tuple[dict[str, np.ndarray], ActionSet]:
        """Policy observation and action set of one agent (see `shared.world.observation`)."""
        d, p = self.team_distances()
        return policy_observation(self.graph, agent_id, self.nodes, d[agent_id], p[agent_id], pad,
                                  self.cfg.node_padding, self.cfg.k_size)

    def observe_privileged(self, agent_id: int, policy_obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """The critic's ground-truth view of one agent, aligned with its policy observation."""
        if self._gt_graph is None:
            self._gt_graph = GroundTruthGraph(self.graph)
        return privileged_observation(self._gt_graph, agent_id, self.nodes, policy_obs, self.cfg.node_padding)

    def allowed_targets(self, agent_id: int) -> np.ndarray:
        """Nodes agent `agent_id` may choose: its graph neighbours, or its own node if it has none."""
        node = int(self.nodes[agent_id])
        nbrs = self.graph.neighbours(node)
        return nbrs if nbrs.size else np.array([node], dtype=np.int64)

    # ------------------------------------------------------------------ step
    def validate(self, agent_id: int, d: Decision) -> None:
        """Raise InvalidDecision unless `d` is a legal move for the agent."""
        if not np.isfinite(d.heading_deg):
            raise InvalidDecision(f"agent {agent_id}: heading {d.heading_deg} is not finite")
        if not 0 <= int(d.target_node) < self.graph.n_nodes:
            raise InvalidDecision(f"agent {agent_id}: unknown node {d.target_node}")
        if int(d.target_node) not in set(self.allowed_targets(agent_id).tolist()):
            raise InvalidDecision(f"agent {agent_id}: node {d.target_node} is not a neighbour of node "
                                  f"{int(self.nodes[agent_id])}")

    def _resolve(self, chosen: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        g = self.graph
        pos = g.xy[: g.n_nodes].astype(np.float64)
        dist = np.linalg.norm(pos[chosen] - pos[self.nodes], axis=1)
        final = chosen.copy()
        redirected = np.zeros(self.n_agents, dtype=bool)
        fixed: set[int] = set()
        for i in np.argsort(dist, kind="stable"):
            t = int(chosen[i])
            if t in fixed:
                options = [int(n) for n in g.neighbours(int(self.nodes[i])) if int(n) not in fixed]
                if int(self.nodes[i]) not in fixed:
                    options.append(int(self.nodes[i]))
                if options:
                    opt = np.asarray(options)
                    dd = np.linalg.norm(pos[opt] - pos[t], axis=1)
                    order = np.lexsort((opt, dd))
                    t = int(opt[order[0]])
                else:
                    t = int(self.nodes[i])
                redirected[i] = t != int(chosen[i])
            final[i] = t
            fixed.add(t)
        return final, redirected

    def step(self, decisions: list[Decision]) -> StepInfo:
        """Advance all agents by one synchronous decision step.

        Args:
            decisions: One decision per agent, in agent order.

        Raises:
            InvalidDecision: a decision is not a legal move.
            WorldError: the episode is already over.
        """
        if self.done:
            raise WorldError("step() called on a finished episode")
        if len(decisions) != self.n_agents:
            raise InvalidDecision(f"expected {self.n_agents} decisions, got {len(decisions)}")
        for i, d in enumerate(decisions):
            self.validate(i, d)
        c, g = self.cfg, self.graph
        chosen = np.array([int(d.target_node) for d in decisions], dtype=np.int64)
        targets, redirected = self._resolve(chosen)
        start_xy = g.xy[self.nodes].copy()
        end_xy = g.xy[targets].copy()
        moved = np.linalg.norm((end_xy - start_xy).astype(np.float64), axis=1) * c.cell_size_m
        final_h = np.array([allowable_heading(float(self.headings[i]), float(decisions[i].heading_deg),
                                              float(moved[i]), c.yaw_per_m_deg) for i in range(self.n_agents)])
        bearing = np.where(moved > 0, np.degrees(np.arctan2(end_xy[:, 1] - start_xy[:, 1],
                                                            end_xy[:, 0] - start_xy[:, 0])) % 360.0, np.nan)
        facing = np.array([int(np.count_nonzero(in_wedge(g.observable_angles(int(t)), final_h[i], c.fov_deg)))
                           for i, t in enumerate(targets)])
        poses = [sub_poses(tuple(start_xy[i]), tuple(end_xy[i]), float(self.headings[i]), float(final_h[i]),
                           c.n_substeps) for i in range(self.n_agents)]
        for k in range(c.n_substeps):
            for i in range(self.n_agents):
                cells, hs = poses[i]
                self.belief.scan((int(cells[k, 0]), int(cells[k, 1])), float(hs[k]), c.fov_deg, c.range_cells,
                                 c.ray_step_deg)
        self.nodes = targets
        self.headings = final_h
        self.lengths_m = self.lengths_m + moved
        self.track.append(targets.copy())
        for i in range(self.n_agents):
            g.set_visited(int(targets[i]), float(final_h[i]))
        prev_keys = self.frontiers.voxel_keys
        self._refresh()
        removed = int(np.setdiff1d(prev_keys, self.frontiers.voxel_keys, assume_unique=True).size)
        self.step_count += 1
        m = self.metrics
        m.steps = self.step_count
        m.explored_rate = self.belief.explored_rate()
        m.explored_history.append(m.explored_rate)
        m.max_length_history.append(float(self.lengths_m.max()))
        m.overlap_history.append(self._overlap())
        if m.dist_to_90_m is None and m.explored_rate > c.coverage_mark:
            m.dist_to_90_m = float(self.lengths_m.max())
        self._check_done()
        return StepInfo(targets=targets.copy(), redirected=redirected, moved_m=moved, headings_deg=final_h.copy(),
                        move_bearing_deg=bearing, facing_frontiers=facing, removed_frontier_voxels=removed,
                        explored_rate=m.explored_rate, done=self.done)

    # ------------------------------------------------------------------ metrics
    def _overlap(self) -> float:
        c, g = self.cfg, self.graph
        comp = np.zeros(self.free_labels.shape, dtype=bool)
        for lab in {int(self.free_labels[g.xy[n, 1], g.xy[n, 0]]) for n in self.nodes}:
            if lab > 0:
                comp |= self.free_labels == lab
        sectors = [polygon_cells(sector_polygon(tuple(g.xy[self.nodes[i]]), float(self.headings[i]), c.fov_deg,
                                                c.range_cells), comp.shape) for i in range(self.n_agents)]
        return overlap_ratio(sectors, comp)

    def _check_done(self) -> None:
        m, c = self.metrics, self.cfg
        reason = ""
        if m.explored_rate > c.done_explored:
            reason = "explored"
        elif self.frontiers.reps.shape[0] == 0:
            reason = "no_frontiers"
        elif self.step_count >= c.max_steps:
            reason = "max_steps"
        if reason:
            self.done = True
            m.end_reason = reason
            m.success = m.explored_rate > c.done_explored
            m.agent_lengths_m = [float(v) for v in self.lengths_m]
            m.trajectory_length_m = float(self.lengths_m.max())
            m.sum_length_m = float(self.lengths_m.sum())
            m.n_retired_frontiers = self.frontiers.n_retired
            m.wall_time_s = time.perf_counter() - self._t0
