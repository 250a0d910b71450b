"""Viewpoints with a heading that together see every observable frontier: a greedy set cover over
(node x 36 headings), scored by the frontier points inside the exact sensor wedge with line of sight.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.world.graph import ViewpointGraph
from shared.world.headings import BIN_CENTRES_DEG, N_BINS, in_wedge


@dataclass(frozen=True)
class Viewpoint:
    """A pose to look from.

    Attributes:
        node: Graph node.
        bin: Heading bin; the heading is the bin centre.
        covered: Indices (into the graph's `frontier_reps`) of the frontier points newly covered by this view.
    """

    node: int
    bin: int
    covered: np.ndarray

    @property
    def heading_deg(self) -> float:
        """Heading to look at [deg]."""
        return float(BIN_CENTRES_DEG[self.bin])

    @property
    def gain(self) -> int:
        """Frontier points this viewpoint covers that no earlier one of the cover does."""
        return int(self.covered.size)


def coverage_matrix(graph: ViewpointGraph, fov_deg: float, allowed: np.ndarray | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Which frontier points each (node, heading bin) sees.

    Args:
        graph: The graph with up-to-date utilities (its observable-frontier pairs).
        fov_deg: Sensor field of view [deg].
        allowed: Optional (n_nodes,) bool of nodes that may serve as viewpoints.

    Returns:
        (rows, cover): rows is (R, 2) int (node, bin); cover is (R, F) bool.
    """
    n = graph.n_nodes
    counts = np.diff(graph.pair_ptr)
    nodes = np.flatnonzero(counts > 0)
    if allowed is not None:
        nodes = nodes[allowed[nodes]]
    n_reps = graph.frontier_reps.shape[0]
    if nodes.size == 0 or n_reps == 0:
        return np.zeros((0, 2), dtype=np.int64), np.zeros((0, n_reps), dtype=bool)
    local = np.full(n, -1, dtype=np.int64)
    local[nodes] = np.arange(nodes.size)
    pair_node = np.repeat(np.arange(n), counts)
    keep = local[pair_node] >= 0
    pn, rep, ang = local[pair_node[keep]], graph.pair_rep[keep], graph.pair_angle_deg[keep]
    inside = in_wedge(ang[:, None], BIN_CENTRES_DEG[None, :], fov_deg)
    p_idx, b_idx = np.nonzero(inside)
    cover = np.zeros((nodes.size * N_BINS, n_reps), dtype=bool)
    cover[pn[p_idx] * N_BINS + b_idx, rep[p_idx]] = True
    rows = np.stack((np.repeat(nodes, N_BINS), np.tile(np.arange(N_BINS), nodes.size)), axis=1)
    return rows, cover


def greedy_cover(rows: np.ndarray, cover: np.ndarray, min_gain: int = 2, max_views: int = 128,
                 weights: np.ndarray | None = None) -> list[Viewpoint]:
    """Greedy set cover: repeatedly take the (node, bin) that sees the most still-uncovered points.

    Args:
        rows: (R, 2) (node, bin) of the candidate views.
        cover: (R, F) bool coverage.
        min_gain: Stop when the best view adds fewer points.
        max_views: Stop after this many views.
        weights: Optional (F,) point weights (default 1).

    Returns:
        Viewpoints in the order chosen (each with the points it newly covers); ties go to the lowest row.
    """
    if cover.shape[0] == 0:
        return []
    w = np.ones(cover.shape[1]) if weights is None else np.asarray(weights, dtype=np.float64)
    uncovered = np.ones(cover.shape[1], dtype=bool)
    score = cover.astype(np.float64) @ w
    out: list[Viewpoint] = []
    while len(out) < max_views:
        r = int(np.argmax(score))
        newly = cover[r] & uncovered
        if newly.sum() < min_gain:
            break
        out.append(Viewpoint(node=int(rows[r, 0]), bin=int(rows[r, 1]), covered=np.flatnonzero(newly)))
        uncovered &= ~newly
        score -= cover[:, newly].astype(np.float64) @ w[newly]
    return out
