"""The viewpoint graph: 4 m lattice nodes in known free space, collision-free edges, per-node frontier utility.

One graph is shared by all agents, as in the reference (one NodeManager for the team). What differs, on purpose
(docs/protocol.md §14.4):

* Nodes are the lattice points on known-free cells of the 8-connected free component that holds the start cell,
  over the whole map (the reference only looks inside a 56 m window around the updating robot).
* Every lattice pair within +-2 steps is a candidate edge. An edge opens once every cell of its walk is known free,
  and is dropped for good once one of them is known occupied; edges still blocked by unknown cells are re-checked
  at every update, whoever is near, so no edge goes missing (the reference stops checking edges of visited and
  zero-utility nodes).
* Utilities, frontier distributions and headings of every node are recomputed from the current frontier set at
  every update, so no node freezes at utility 0 and no far node keeps a stale value. Line of sight that is clear
  stays clear (known cells never change), so this equals the ideal incremental update.
* Node indices are assigned in insertion order (new nodes of one update in row-major lattice order) and never
  change, so an index means the same node across steps (the reference's quadtree re-indexes, docs/protocol.md §14.5).
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from shared.world.belief import Belief
from shared.world.cells import FREE, OCCUPIED, OUTSIDE
from shared.world.config import WorldConfig
from shared.world.frontiers import FrontierSet
from shared.world.headings import N_BINS, bin_of, coverage_scores, separated_top_k, wedge_bins

PENDING, OPEN, BLOCKED = 0, 1, 2
HOP_TIE_BREAK_M = 1e-3
"""Added to every edge weight so that among paths of equal length the one with fewer edges wins: on a lattice
a straight 8 m run is both one 8 m edge and two 4 m edges, and moving one edge per step, the shorter hop count
matters under the 128-step limit. Graph distances are therefore lengths plus 1 mm per edge."""
EIGHT = np.ones((3, 3), dtype=bool)


class ViewpointGraph:
    """Lattice graph over the shared belief.

    Node attributes are arrays indexed by node index, valid for `[:n_nodes]`:
        `xy` (cells), `utility`, `distribution` (36-bin frontier bearing counts), `scores` (36 candidate headings:
        frontiers a sensor facing the bin centre would cover), `best_bins` (k separated best headings),
        `informative_bin` (-1 without utility), `visited`, `heading_visited` (36 bins).
    Observable frontiers of node i are `pair_rep[pair_ptr[i]:pair_ptr[i+1]]` (indices into `frontier_reps`) with
    bearings `pair_angle_deg[...]`.
    """

    def __init__(self, cfg: WorldConfig, belief: Belief, start_cell: tuple[int, int]) -> None:
        self.cfg = cfg
        self.belief = belief
        self.start_cell = (int(start_cell[0]), int(start_cell[1]))
        s = cfg.node_cells
        sx, sy = self.start_cell
        xs = np.arange(sx % s, belief.width, s)
        ys = np.arange(sy % s, belief.height, s)
        self.lattice_shape = (len(ys), len(xs))
        self.slot_x = np.tile(xs, len(ys)).astype(np.int64)
        self.slot_y = np.repeat(ys, len(xs)).astype(np.int64)
        n_slots = len(self.slot_x)
        self.n_slots = n_slots
        self.slot_flat = belief.flat_index(self.slot_x, self.slot_y)
        self.slot_node = np.full(n_slots, -1, dtype=np.int64)
        self._build_candidate_edges()
        # node arrays (capacity n_slots)
        self.n_nodes = 0
        self.node_slot = np.zeros(n_slots, dtype=np.int64)
        self.xy = np.zeros((n_slots, 2), dtype=np.int64)
        self.utility = np.zeros(n_slots, dtype=np.int64)
        self.distribution = np.zeros((n_slots, N_BINS), dtype=np.int64)
        self.scores = np.zeros((n_slots, N_BINS), dtype=np.int64)
        self.best_bins = np.zeros((n_slots, cfg.n_heading_candidates), dtype=np.int64)
        self.informative_bin = np.full(n_slots, -1, dtype=np.int64)
        self.visited = np.zeros(n_slots, dtype=bool)
        self.heading_visited = np.zeros((n_slots, N_BINS), dtype=bool)
        self.pair_ptr = np.zeros(1, dtype=np.int64)
        self.pair_rep = np.zeros(0, dtype=np.int64)
        self.pair_angle_deg = np.zeros(0, dtype=np.float64)
        self.frontier_reps = np.zeros((0, 2), dtype=np.int64)
        self._edge_a: list[int] = []
        self._edge_b: list[int] = []
        self._edge_len: list[float] = []
        self.csr = csr_matrix((0, 0))
        self._neighbours: list[np.ndarray] = []
        self.version = 0

    # ------------------------------------------------------------------ construction
    def _build_candidate_edges(self) -> None:
        s, span = self.cfg.node_cells, self.cfg.neighbour_span
        ny, nx = self.lattice_shape
        iy, ix = np.divmod(np.arange(self.n_slots), nx)
        a_list, b_list, w_list, l_list = [], [], [], []
        table = self.belief.table
        for dj in range(span + 1):
            for di in range(-span, span + 1):
                if dj == 0 and di <= 0:
                    continue
                ok = (ix + di >= 0) & (ix + di < nx) & (iy + dj < ny)
                a = np.flatnonzero(ok)
                b = a + dj * nx + di
                a_list.append(a)
                b_list.append(b)
                w_list.append(np.full(len(a), int(table.walk_ids(np.array([di * s]), np.array([dj * s]))[0])))
                l_list.append(np.full(len(a), float(np.hypot(di, dj)) * self.cfg.node_resolution_m))
        self.cand_a = np.concatenate(a_list)
        self.cand_b = np.concatenate(b_list)
        self.cand_walk = np.concatenate(w_list)
        self.cand_len_m = np.concatenate(l_list)
        self.cand_status = np.zeros(len(self.cand_a), dtype=np.int8)

    # ------------------------------------------------------------------ update
    def update(self, frontiers: FrontierSet, free_labels: np.ndarray | None = None) -> None:
        """Bring nodes, edges and utilities up to date with the belief and a fresh frontier set.

        Args:
            frontiers: Output of `FrontierTracker.update()` for the current belief.
            free_labels: Optional 8-connected labels of the belief's free cells (computed here if needed).
        """
        added = self._add_nodes(free_labels)
        opened = self._check_edges()
        if added or opened:
            self._rebuild_adjacency()
        self._update_utilities(frontiers)
        self.version += 1

    def _add_nodes(self, free_labels: np.ndarray | None) -> bool:
        b = self.belief
        cand = (self.slot_node < 0) & (b.belief_pad.ravel()[self.slot_flat] == FREE)
        if not cand.any():
            return False
        if free_labels is None:
            free_labels, _ = ndimage.label(b.belief == FREE, structure=EIGHT)
        sx, sy = self.start_cell
        start_label = free_labels[sy, sx]
        slots = np.flatnonzero(cand)
        slots = slots[free_labels[self.slot_y[slots], self.slot_x[slots]] == start_label]
        if slots.size == 0:
            return False
        i0, i1 = self.n_nodes, self.n_nodes + slots.size
        self.node_slot[i0:i1] = slots
        self.slot_node[slots] = np.arange(i0, i1)
        self.xy[i0:i1, 0] = self.slot_x[slots]
        self.xy[i0:i1, 1] = self.slot_y[slots]
        self.n_nodes = i1
        return True

    def _check_edges(self) -> bool:
        na, nb = self.slot_node[self.cand_a], self.slot_node[self.cand_b]
        todo = np.flatnonzero((self.cand_status == PENDING) & (na >= 0) & (nb >= 0))
        if todo.size == 0:
            return False
        t = self.belief.table
        walks = self.cand_walk[todo]
        lengths = t.lengths[walks]
        n = int(lengths.max())
        idx = t.offsets[walks, :n] + self.slot_flat[self.cand_a[todo]][:, None]
        v = self.belief.belief_pad.ravel()[idx]
        inside = t.steps[:n] < lengths[:, None]
        blocked = np.any(((v == OCCUPIED) | (v == OUTSIDE)) & inside, axis=1)
        clear = np.all((v == FREE) | ~inside, axis=1)
        self.cand_status[todo[blocked]] = BLOCKED
        opened = todo[clear & ~blocked]
        self.cand_status[opened] = OPEN
        if opened.size == 0:
            return False
        self._edge_a.extend(self.slot_node[self.cand_a[opened]].tolist())
        self._edge_b.extend(self.slot_node[self.cand_b[opened]].tolist())
        self._edge_len.extend(self.cand_len_m[opened].tolist())
        return True

    def _rebuild_adjacency(self) -> None:
        n = self.n_nodes
        a = np.asarray(self._edge_a, dtype=np.int64)
        b = np.asarray(self._edge_b, dtype=np.int64)
        w = np.asarray(self._edge_len, dtype=np.float64) + HOP_TIE_BREAK_M
        self.csr = csr_matrix((np.concatenate((w, w)), (np.concatenate((a, b)), np.concatenate((b, a)))),
                              shape=(n, n))
        self.csr.sort_indices()
        ptr, ind = self.csr.indptr, self.csr.indices
        self._neighbours = [ind[ptr[i]:ptr[i + 1]] for i in range(n)]

    def _update_utilities(self, frontiers: FrontierSet) -> None:
        cfg, n = self.cfg, self.n_nodes
        reps = frontiers.reps
        self.frontier_reps = reps
        self.utility[:n] = 0
        self.distribution[:n] = 0
        self.scores[:n] = 0
        self.informative_bin[:n] = -1
        if n == 0 or reps.shape[0] == 0:
            self.pair_ptr = np.zeros(n + 1, dtype=np.int64)
            self.pair_rep = np.zeros(0, dtype=np.int64)
            self.pair_angle_deg = np.zeros(0, dtype=np.float64)
            return
        ddx = reps[None, :, 0] - self.xy[:n, 0:1]
        ddy = reps[None, :, 1] - self.xy[:n, 1:2]
        r = cfg.utility_range_cells
        near = (ddx * ddx + ddy * ddy) < r * r
        node_i, rep_j = np.nonzero(near)
        dx, dy = ddx[node_i, rep_j], ddy[node_i, rep_j]
        t = self.belief.table
        walks = t.walk_ids(dx, dy)
        lengths = t.lengths[walks]
        m = int(lengths.max()) if lengths.size else 0
        idx = t.offsets[walks, :m] + self.slot_flat[self.node_slot[node_i]][:, None]
        v = self.belief.belief_pad.ravel()[idx]
        visible = np.all((v == FREE) | (t.steps[:m] >= lengths[:, None]), axis=1)
        node_i, rep_j, dx, dy = node_i[visible], rep_j[visible], dx[visible], dy[visible]
        counts = np.bincount(node_i, minlength=n)
        keep = counts[node_i] > cfg.min_utility
        node_i, rep_j, dx, dy = node_i[keep], rep_j[keep], dx[keep], dy[keep]
        counts = np.bincount(node_i, minlength=n)
        angles = np.degrees(np.arctan2(dy, dx)) % 360.0
        self.utility[:n] = counts
        self.pair_ptr = np.concatenate(([0], np.cumsum(counts)))
        self.pair_rep = rep_j
        self.pair_angle_deg = angles
        np.add.at(self.distribution, (node_i, bin_of(angles)), 1)
        self.scores[:n] = coverage_scores(self.pair_ptr, angles, n, cfg.fov_deg)
        has = counts > 0
        self.best_bins[:n] = separated_top_k(self.scores[:n], cfg.n_heading_candidates, self.min_separation_bins)
        self.informative_bin[:n] = np.where(has, self.best_bins[:n, 0], -1)

    @property
    def min_separation_bins(self) -> int:
        """Non-maximum-suppression distance of heading candidates [bins]."""
        return round(self.cfg.heading_min_separation_deg / 10.0)

    # ------------------------------------------------------------------ queries
    def neighbours(self, node: int) -> np.ndarray:
        """Sorted graph neighbours of a node (the node itself excluded)."""
        return self._neighbours[node] if node < len(self._neighbours) else np.zeros(0, dtype=np.int64)

    def cell_of(self, node: int) -> tuple[int, int]:
        """Lattice cell (x, y) of a node."""
        return int(self.xy[node, 0]), int(self.xy[node, 1])

    def node_at(self, cell_xy: tuple[int, int]) -> int:
        """Node index at a lattice cell, or -1."""
        x, y = int(cell_xy[0]), int(cell_xy[1])
        s = self.cfg.node_cells
        ix, rx = divmod(x - self.slot_x[0], s)
        iy, ry = divmod(y - self.slot_y[0], s)
        if rx or ry or not (0 <= ix < self.lattice_shape[1] and 0 <= iy < self.lattice_shape[0]):
            return -1
        return int(self.slot_node[iy * self.lattice_shape[1] + ix])

    def distances(self, sources: np.ndarray | list[int]) -> tuple[np.ndarray, np.ndarray]:
        """Shortest graph distances and predecessors from source nodes.

        Returns:
            (dist_m, pred): (len(sources), n_nodes) arrays; unreachable nodes have dist inf and pred -9999.
        """
        src = np.asarray(sources, dtype=np.int64)
        if self.csr.shape[0] != self.n_nodes:
            self._rebuild_adjacency()
        d, p = dijkstra(self.csr, directed=False, indices=src, return_predecessors=True)
        return np.atleast_2d(d), np.atleast_2d(p)

    def observable_angles(self, node: int) -> np.ndarray:
        """Bearings [deg] from a node to each of its observable frontiers."""
        return self.pair_angle_deg[self.pair_ptr[node]:self.pair_ptr[node + 1]]

    def observable_reps(self, node: int) -> np.ndarray:
        """(k, 2) cells of the observable frontiers of a node."""
        return self.frontier_reps[self.pair_rep[self.pair_ptr[node]:self.pair_ptr[node + 1]]]

    def set_visited(self, node: int, heading_deg: float) -> None:
        """Mark a node visited and the bins of the wedge at `heading_deg` seen (circular, docs/protocol.md §14.7)."""
        self.visited[node] = True
        self.heading_visited[node] |= wedge_bins(heading_deg, self.cfg.fov_deg)


def nearest_utility_node(graph: ViewpointGraph, node: int, dist_m: np.ndarray) -> int:
    """The node with utility nearest to `node` by graph distance, itself excluded (lowest index on ties), or -1."""
    n = graph.n_nodes
    ok = (graph.utility[:n] > 0) & np.isfinite(dist_m[:n]) & (np.arange(n) != node)
    if not ok.any():
        return -1
    idx = np.flatnonzero(ok)
    return int(idx[np.argmin(dist_m[idx])])


def path_to(pred_row: np.ndarray, source: int, target: int) -> list[int]:
    """Nodes after `source` up to and including `target` along a predecessor row ([] if unreachable or equal)."""
    if source == target:
        return []
    out = [int(target)]
    cur = int(target)
    for _ in range(len(pred_row)):
        cur = int(pred_row[cur])
        if cur < 0:
            return []
        if cur == source:
            out.reverse()
            return out
        out.append(cur)
    return []
