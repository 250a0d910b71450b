"""Compact per-decision records for training and their collation into padded torch batches.

A padded observation is about 0.5 MB (a 360 x 360 edge mask, 360 x 36 float distributions), far too much for a
replay buffer on a laptop-sized machine. A record keeps the same information unpadded and small: node features,
a neighbour table instead of the edge mask, frontier counts as uint8, visited headings as bits, heading
candidates as bins. `collate` rebuilds the network inputs of a batch, padded to the largest graph in it, with
the neighbour tables the networks attend over (and, on request, the dense edge mask of the observation format).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from shared.world.actions import ActionSet
from shared.world.config import WorldConfig
from shared.world.graph import ViewpointGraph
from shared.world.headings import N_BINS, wedge_table

MAX_DEGREE = 25
"""Neighbour-table width: 24 lattice neighbours plus the node itself."""


@dataclass
class GraphRecord:
    """One agent's view of a graph at one decision (policy view or privileged view).

    Attributes:
        node_inputs: (n, F) float32 node features.
        neighbours: (n, 25) int16 neighbour table (self included), -1 padded.
        frontier_counts: (n, 36) uint8 raw frontier bearing counts (zeros where not applicable).
        visited_bits: (n, 5) uint8 packed 36-bin visited headings.
        current_index: The agent's node.
    """

    node_inputs: np.ndarray
    neighbours: np.ndarray
    frontier_counts: np.ndarray
    visited_bits: np.ndarray
    current_index: int

    @property
    def n(self) -> int:
        """Number of nodes."""
        return int(self.node_inputs.shape[0])


@dataclass
class ActionRecord:
    """The action set of one decision: slots (sorted neighbours incl. the own node), candidate bins, validity."""

    current_edge: np.ndarray
    bins: np.ndarray
    mask: np.ndarray


def neighbour_table(csr_indptr: np.ndarray, csr_indices: np.ndarray, n: int) -> np.ndarray:
    """(n, 25) int16 table of each node's neighbours with itself first, -1 padded."""
    table = np.full((n, MAX_DEGREE), -1, dtype=np.int16)
    table[:, 0] = np.arange(n)
    deg = np.diff(csr_indptr[: n + 1])
    rows = np.repeat(np.arange(n), deg)
    cols = np.arange(len(rows)) - np.repeat(csr_indptr[:n], deg) + 1
    keep = cols < MAX_DEGREE
    table[rows[keep], cols[keep]] = csr_indices[: len(rows)][keep]
    return table


def policy_record(graph: ViewpointGraph, node_inputs: np.ndarray, current_index: int) -> GraphRecord:
    """The compact policy view of the current graph (node features computed by the observation builder)."""
    n = graph.n_nodes
    return GraphRecord(
        node_inputs=node_inputs[:n].astype(np.float32),
        neighbours=neighbour_table(graph.csr.indptr, graph.csr.indices, n),
        frontier_counts=np.minimum(graph.distribution[:n], 255).astype(np.uint8),
        visited_bits=np.packbits(graph.heading_visited[:n], axis=1),
        current_index=int(current_index),
    )


def privileged_record(priv: dict[str, np.ndarray], frontier_counts: np.ndarray, visited: np.ndarray
                      ) -> GraphRecord:
    """The compact privileged view from a padded privileged observation (see `privileged_observation`)."""
    total = int((~priv["node_padding_mask"].astype(bool)).sum())
    em = ~priv["edge_mask"][:total, :total].astype(bool)
    np.fill_diagonal(em, False)
    rows, cols = np.nonzero(em)
    indptr = np.concatenate(([0], np.cumsum(np.bincount(rows, minlength=total))))
    counts = np.zeros((total, N_BINS), dtype=np.uint8)
    counts[: frontier_counts.shape[0]] = frontier_counts
    vis = np.zeros((total, N_BINS), dtype=bool)
    vis[: visited.shape[0]] = visited
    return GraphRecord(
        node_inputs=priv["node_inputs"][:total].astype(np.float32),
        neighbours=neighbour_table(indptr, cols, total),
        frontier_counts=counts,
        visited_bits=np.packbits(vis, axis=1),
        current_index=int(priv["current_index"][0]),
    )


def action_record(acts: ActionSet) -> ActionRecord:
    """The compact action set (unpadded slots)."""
    k = acts.n_real
    c = acts.n_candidates
    return ActionRecord(current_edge=acts.current_edge[:k].astype(np.int16), bins=acts.bins[:k].astype(np.int8),
                        mask=acts.mask[: k * c].copy())


def collate(graphs: list[GraphRecord], actions: list[ActionRecord], cfg: WorldConfig,
            k_size: int | None = None, edge_mask: bool = True) -> dict[str, torch.Tensor]:
    """Network inputs of a batch, padded to its largest graph and largest action set.

    Args:
        graphs, actions: One record of each per decision.
        cfg: The world (fov for the heading wedges, utility normalisation).
        k_size: Pad the action slots to this many (default: the batch's largest action set).
        edge_mask: Also build the dense (B, N, N) `edge_mask` of the padded observation format. The networks read
            `neighbours` only; the learner, the rollouts and the planners pass False.

    Returns:
        node_inputs (B, N, F), node_padding_mask (B, N), neighbours (B, N, 25) (each node's neighbour table, itself
        first, -1 padded), edge_mask (B, N, N) (only with `edge_mask`), current_index (B, 1), current_edge (B, K),
        frontier_distribution (B, N, 36), heading_visited (B, N, 36), neighbor_best_headings (B, K, C, 36),
        action_mask (B, K*C); masks are bool with True = hidden, except action_mask (True = valid).
    """
    b = len(graphs)
    n_max = max(g.n for g in graphs)
    k_max = k_size or max(len(a.current_edge) for a in actions)
    c = actions[0].bins.shape[1]
    f = graphs[0].node_inputs.shape[1]
    node_inputs = np.zeros((b, n_max, f), dtype=np.float32)
    padding = np.ones((b, n_max), dtype=bool)
    neighbours = np.full((b, n_max, MAX_DEGREE), -1, dtype=np.int64)
    dense = np.ones((b, n_max, n_max), dtype=bool) if edge_mask else None
    dist = np.zeros((b, n_max, N_BINS), dtype=np.float32)
    visited = np.zeros((b, n_max, N_BINS), dtype=np.float32)
    cur = np.zeros((b, 1), dtype=np.int64)
    edge = np.zeros((b, k_max), dtype=np.int64)
    heads = np.zeros((b, k_max, c, N_BINS), dtype=np.float32)
    amask = np.zeros((b, k_max * c), dtype=bool)
    wedges = wedge_table(cfg.fov_deg).astype(np.float32)
    norm = cfg.utility_norm / N_BINS
    for i, (g, a) in enumerate(zip(graphs, actions, strict=True)):
        n = g.n
        node_inputs[i, :n] = g.node_inputs
        padding[i, :n] = False
        neighbours[i, :n] = g.neighbours
        if dense is not None:
            rows = np.repeat(np.arange(n), MAX_DEGREE)
            cols = g.neighbours.reshape(-1).astype(np.int64)
            ok = cols >= 0
            dense[i, rows[ok], cols[ok]] = False
        dist[i, :n] = g.frontier_counts / norm
        visited[i, :n] = np.unpackbits(g.visited_bits, axis=1, count=N_BINS)
        cur[i, 0] = g.current_index
        k = len(a.current_edge)
        edge[i, :k] = a.current_edge
        heads[i, :k] = wedges[a.bins.astype(np.int64)]
        amask[i, : k * c] = a.mask
    out = {
        "node_inputs": torch.from_numpy(node_inputs), "node_padding_mask": torch.from_numpy(padding),
        "neighbours": torch.from_numpy(neighbours), "current_index": torch.from_numpy(cur),
        "current_edge": torch.from_numpy(edge), "frontier_distribution": torch.from_numpy(dist),
        "heading_visited": torch.from_numpy(visited), "neighbor_best_headings": torch.from_numpy(heads),
        "action_mask": torch.from_numpy(amask),
    }
    if dense is not None:
        out["edge_mask"] = torch.from_numpy(dense)
    return out
