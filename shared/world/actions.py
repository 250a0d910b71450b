"""The pruned action space: neighbouring node x 3 heading candidates (docs/protocol.md §6).

A flat action `a` means slot `a // 3` of the current edge (the sorted neighbours of the agent's node, the node
itself included) and candidate `a % 3` of that slot. Decisions recorded here:

* A neighbour with utility offers its 3 best headings after non-maximum suppression (docs/protocol.md §14.6): the bins
  whose wedges cover most of its observable frontiers, at least `heading_min_separation_deg` apart.
* A neighbour without utility (docs/protocol.md §14.8, bugs fixed): if the agent has a guidepost path, the candidates
  face from the neighbour toward the second node of the path (toward the first one if the path has one node; along the
  move if the neighbour is that node), at -sep, 0, +sep; otherwise they face the neighbour's first three graph
  neighbours, missing ones filled along the move. Candidate vectors are wedges in bins (the reference used degrees as
  bins).
* The agent's own slot is masked (no "stay"), except for an agent with no neighbour, whose own slot with its first
  candidate is then the only valid action (docs/protocol.md §14.11).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.world.graph import ViewpointGraph
from shared.world.headings import N_BINS, bin_centre_deg, bin_of, wedge_table
from shared.world.view import Decision


@dataclass(frozen=True)
class ActionSet:
    """Heading candidates of every neighbour slot of one agent.

    Attributes:
        current_edge: (K,) node per slot, sorted, the agent's node included; padded slots hold 0.
        n_real: Real (unpadded) slots.
        own_slot: Slot of the agent's own node.
        bins: (K, C) heading bin per candidate.
        vectors: (K, C, 36) float32 multi-hot wedge of each candidate.
        mask: (K * C,) bool, True = valid action.
    """

    current_edge: np.ndarray
    n_real: int
    own_slot: int
    bins: np.ndarray
    vectors: np.ndarray
    mask: np.ndarray

    @property
    def n_candidates(self) -> int:
        """Heading candidates per slot."""
        return int(self.bins.shape[1])

    def heading_deg(self) -> np.ndarray:
        """(K, C) candidate headings [deg]."""
        return np.asarray(bin_centre_deg(self.bins), dtype=np.float64)

    def decode(self, action: int) -> Decision:
        """The decision of a flat action index (valid or not; check `mask` first)."""
        slot, cand = divmod(int(action), self.n_candidates)
        return Decision(int(self.current_edge[slot]), float(bin_centre_deg(int(self.bins[slot, cand]))), None)

    def first_valid(self) -> int:
        """Lowest valid flat action."""
        return int(np.flatnonzero(self.mask)[0])


def _bearing_bins(from_xy: np.ndarray, to_xy: np.ndarray) -> np.ndarray:
    d = to_xy.astype(np.float64) - from_xy.astype(np.float64)
    return bin_of(np.degrees(np.arctan2(d[..., 1], d[..., 0])))


def _spread(c: int) -> np.ndarray:
    """Offsets 0, -1, +1, -2, +2, ... of c candidates around a direction."""
    j = np.arange(c)
    return ((j + 1) // 2) * np.where(j % 2 == 1, -1, 1)


def build_action_set(graph: ViewpointGraph, node: int, guide_path: list[int], k_size: int | None = None
                     ) -> ActionSet:
    """Heading candidates for an agent at `node`.

    Args:
        graph: The shared graph.
        node: The agent's node.
        guide_path: Nodes after `node` up to the nearest utility node ([] if none).
        k_size: Pad to this many slots (None: no padding).

    Raises:
        ValueError: the node has more neighbours than `k_size - 1`.
    """
    cfg = graph.cfg
    c = cfg.n_heading_candidates
    sep = graph.min_separation_bins
    slots = np.sort(np.concatenate((graph.neighbours(node), [node]))).astype(np.int64)
    n_real = len(slots)
    k = n_real if k_size is None else int(k_size)
    if n_real > k:
        raise ValueError(f"node {node} has {n_real} slots, more than k_size={k}")
    bins = np.zeros((k, c), dtype=np.int64)
    util = graph.utility[slots] > 0
    bins[:n_real][util] = graph.best_bins[slots[util]]
    xy = graph.xy
    move_bins = _bearing_bins(xy[node], xy[slots])
    for s in np.flatnonzero(~util):
        nb = int(slots[s])
        if nb == node:
            base = np.full(c, 0)
        elif guide_path:
            aim = guide_path[1] if len(guide_path) > 1 else guide_path[0]
            b = int(move_bins[s]) if aim == nb else int(_bearing_bins(xy[nb], xy[aim]))
            base = (b + sep * _spread(c)) % N_BINS
        else:
            own = graph.neighbours(nb)
            own = own[own != node][:c]
            base = np.full(c, int(move_bins[s]))
            if own.size:
                base[: own.size] = _bearing_bins(xy[nb], xy[own])
        bins[s] = base
    vectors = np.zeros((k, c, N_BINS), dtype=np.float32)
    vectors[:n_real] = wedge_table(cfg.fov_deg)[bins[:n_real]]
    own_slot = int(np.flatnonzero(slots == node)[0])
    mask = np.zeros((k, c), dtype=bool)
    mask[:n_real] = True
    mask[own_slot] = False
    if n_real == 1:
        mask[own_slot, 0] = True
    edge = np.zeros(k, dtype=np.int64)
    edge[:n_real] = slots
    return ActionSet(current_edge=edge, n_real=n_real, own_slot=own_slot, bins=bins, vectors=vectors,
                     mask=mask.reshape(-1))
