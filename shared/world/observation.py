"""Per-agent observations: the policy's view of the belief graph (docs/protocol.md §7.1) and the critic's
privileged view of the ground-truth graph (§7.2 there), as numpy arrays, padded or not.

Node features (policy, 6): dx, dy relative to the agent's node divided by 2 x 56 m; utility / 78; guidepost (nodes
of the shortest path to the nearest node with utility; only the own node if there is none); occupancy (+1 where a
teammate is, -1 at the own node); informative heading / 360 (-1 without utility). Masks use 1 (True) for "hidden":
`edge_mask` is 0 on edges and self-loops, `node_padding_mask` marks padding, `edge_padding_mask` marks padding and
the own slot. `action_mask` (1 = valid) is the flat mask over slot x candidate.

Decisions recorded here (docs/protocol.md §14.14): the privileged view lists the belief nodes first, in the policy's
order, so every index of the policy view means the same node in both, and its `current_edge` is the policy's, so the
critic's Q slots line up with the policy's actions; the ground-truth connectivity enters through its `edge_mask`.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from shared.world.actions import ActionSet, build_action_set
from shared.world.cells import FREE
from shared.world.graph import ViewpointGraph, nearest_utility_node, path_to
from shared.world.headings import N_BINS, bin_centre_deg

NODE_DIM = 6
PRIVILEGED_NODE_DIM = 7


def guide_path(graph: ViewpointGraph, node: int, dist_m: np.ndarray, pred: np.ndarray) -> list[int]:
    """Nodes after `node` up to the nearest node with utility ([] if there is none)."""
    goal = nearest_utility_node(graph, node, dist_m)
    return path_to(pred, node, goal) if goal >= 0 else []


def _node_features(graph: ViewpointGraph, node: int, team_nodes: np.ndarray, path: list[int], n: int
                   ) -> np.ndarray:
    cfg = graph.cfg
    f = np.zeros((n, NODE_DIM), dtype=np.float32)
    rel = (graph.xy[:n] - graph.xy[node]) * cfg.cell_size_m / (2.0 * cfg.feature_window_m)
    f[:, 0:2] = rel
    f[:, 2] = graph.utility[:n] / cfg.utility_norm
    f[path or [node], 3] = 1.0
    f[team_nodes, 4] = 1.0
    f[node, 4] = -1.0
    ib = graph.informative_bin[:n]
    f[:, 5] = np.where(ib >= 0, bin_centre_deg(ib) / 360.0, -1.0)
    return f


def policy_observation(graph: ViewpointGraph, agent_id: int, team_nodes: np.ndarray, dist_m: np.ndarray,
                       pred: np.ndarray, pad: bool = True, node_padding: int = 360, k_size: int = 25
                       ) -> tuple[dict[str, np.ndarray], ActionSet]:
    """The policy observation of one agent and its action set.

    Args:
        graph: The shared graph.
        agent_id: The observing agent.
        team_nodes: (n_agents,) current nodes.
        dist_m, pred: The agent's shortest-path row (see `ViewpointGraph.distances`).
        pad: Pad nodes to `node_padding` and slots to `k_size` (training); else exact sizes.

    Returns:
        (obs, actions): obs maps names to arrays (shapes for N nodes, K slots, C candidates):
        node_inputs (N, 6), node_padding_mask (N,), edge_mask (N, N), current_index (1,), current_edge (K,),
        edge_padding_mask (K,), frontier_distribution (N, 36), heading_visited (N, 36),
        neighbor_best_headings (K, C, 36), action_mask (K*C,), candidate_headings_deg (K, C).

    Raises:
        ValueError: the graph has more nodes than `node_padding`.
    """
    cfg = graph.cfg
    n = graph.n_nodes
    node = int(team_nodes[agent_id])
    if pad and n > node_padding:
        raise ValueError(f"graph has {n} nodes, more than node_padding={node_padding}")
    size = node_padding if pad else n
    path = guide_path(graph, node, dist_m, pred)
    acts = build_action_set(graph, node, path, k_size if pad else None)
    node_inputs = np.zeros((size, NODE_DIM), dtype=np.float32)
    node_inputs[:n] = _node_features(graph, node, team_nodes, path, n)
    edge_mask = np.ones((size, size), dtype=bool)
    csr = graph.csr
    rows = np.repeat(np.arange(n), np.diff(csr.indptr))
    edge_mask[rows, csr.indices] = False
    edge_mask[np.arange(n), np.arange(n)] = False
    padding = np.ones(size, dtype=bool)
    padding[:n] = False
    dist = np.zeros((size, N_BINS), dtype=np.float32)
    dist[:n] = graph.distribution[:n] / (cfg.utility_norm / N_BINS)
    visited = np.zeros((size, N_BINS), dtype=np.float32)
    visited[:n] = graph.heading_visited[:n]
    k = len(acts.current_edge)
    edge_pad = np.ones(k, dtype=bool)
    edge_pad[: acts.n_real] = False
    edge_pad[acts.own_slot] = acts.n_real > 1
    obs = {
        "node_inputs": node_inputs,
        "node_padding_mask": padding,
        "edge_mask": edge_mask,
        "current_index": np.array([node], dtype=np.int64),
        "current_edge": acts.current_edge,
        "edge_padding_mask": edge_pad,
        "frontier_distribution": dist,
        "heading_visited": visited,
        "neighbor_best_headings": acts.vectors,
        "action_mask": acts.mask.astype(np.int8),
        "candidate_headings_deg": acts.heading_deg().astype(np.float32),
    }
    return obs, acts


class GroundTruthGraph:
    """The lattice graph of the whole ground truth (built once per episode), for the privileged critic view.

    Nodes are all lattice slots on free ground-truth cells (no connectivity filter, as in the reference); edges are
    the candidate edges whose walk crosses only free ground-truth cells.
    """

    def __init__(self, graph: ViewpointGraph) -> None:
        self.graph = graph
        b = graph.belief
        gt_flat = b.gt_pad.ravel()
        self.slot_free = gt_flat[graph.slot_flat] == FREE
        t = b.table
        walks = graph.cand_walk
        lengths = t.lengths[walks]
        m = int(lengths.max())
        idx = t.offsets[walks, :m] + graph.slot_flat[graph.cand_a][:, None]
        clear = np.all((gt_flat[idx] == FREE) | (t.steps[:m] >= lengths[:, None]), axis=1)
        ok = clear & self.slot_free[graph.cand_a] & self.slot_free[graph.cand_b]
        a, bb, w = graph.cand_a[ok], graph.cand_b[ok], graph.cand_len_m[ok]
        s = graph.n_slots
        self.csr = csr_matrix((np.concatenate((w, w)), (np.concatenate((a, bb)), np.concatenate((bb, a)))),
                              shape=(s, s))

    def order(self) -> np.ndarray:
        """Slots in privileged-view order: belief nodes by node index, then the other free slots by slot."""
        g = self.graph
        known = g.node_slot[: g.n_nodes]
        rest = np.flatnonzero(self.slot_free & (g.slot_node < 0))
        return np.concatenate((known, rest))


def privileged_observation(gt_graph: GroundTruthGraph, agent_id: int, team_nodes: np.ndarray,
                           policy_obs: dict[str, np.ndarray], node_padding: int = 360) -> dict[str, np.ndarray]:
    """The critic's ground-truth view of one agent (always padded).

    Features are the policy's 6 plus `explored` (1 for belief nodes); unexplored nodes carry utility
    `-team_reward_norm / utility_norm` (-0.5), heading -1 and zero distributions, as in the reference. The guidepost
    follows the shortest ground-truth path to the nearest belief node with utility.

    Returns:
        node_inputs (P, 7), node_padding_mask (P,), edge_mask (P, P), current_index (1,), current_edge (K,),
        edge_padding_mask (K,), frontier_distribution (P, 36), heading_visited (P, 36), all_agent_indices (n,).

    Raises:
        ValueError: more ground-truth nodes than `node_padding`.
    """
    g = gt_graph.graph
    cfg = g.cfg
    order = gt_graph.order()
    total = len(order)
    if total > node_padding:
        raise ValueError(f"ground truth has {total} nodes, more than node_padding={node_padding}")
    n = g.n_nodes
    node = int(team_nodes[agent_id])
    pos = np.full(g.n_slots, -1, dtype=np.int64)
    pos[order] = np.arange(total)
    f = np.zeros((node_padding, PRIVILEGED_NODE_DIM), dtype=np.float32)
    f[:n, :NODE_DIM] = policy_obs["node_inputs"][:n]
    f[:n, 3] = 0.0
    f[:n, 6] = 1.0
    rest = order[n:]
    rel = (np.stack((g.slot_x[rest], g.slot_y[rest]), axis=1) - g.xy[node]) * cfg.cell_size_m
    f[n:total, 0:2] = rel / (2.0 * cfg.feature_window_m)
    f[n:total, 2] = -cfg.team_reward_norm / cfg.utility_norm
    f[n:total, 5] = -1.0
    d, p = dijkstra(gt_graph.csr, directed=False, indices=int(g.node_slot[node]), return_predecessors=True)
    util_slots = g.node_slot[:n][(g.utility[:n] > 0) & (np.arange(n) != node)]
    if util_slots.size and np.isfinite(d[util_slots]).any():
        goal = int(util_slots[np.argmin(d[util_slots])])
        slots_on_path = path_to(p, int(g.node_slot[node]), goal)
        f[pos[slots_on_path], 3] = 1.0
    else:
        f[node, 3] = 1.0
    adj = gt_graph.csr
    sub = adj[order][:, order].tocoo()
    edge_mask = np.ones((node_padding, node_padding), dtype=bool)
    edge_mask[sub.row, sub.col] = False
    edge_mask[np.arange(total), np.arange(total)] = False
    padding = np.ones(node_padding, dtype=bool)
    padding[:total] = False
    dist = np.zeros((node_padding, N_BINS), dtype=np.float32)
    dist[:n] = policy_obs["frontier_distribution"][:n]
    visited = np.zeros((node_padding, N_BINS), dtype=np.float32)
    visited[:n] = policy_obs["heading_visited"][:n]
    return {
        "node_inputs": f,
        "node_padding_mask": padding,
        "edge_mask": edge_mask,
        "current_index": np.array([node], dtype=np.int64),
        "current_edge": policy_obs["current_edge"].copy(),
        "edge_padding_mask": policy_obs["edge_padding_mask"].copy(),
        "frontier_distribution": dist,
        "heading_visited": visited,
        "all_agent_indices": np.asarray(team_nodes, dtype=np.int64).copy(),
    }
