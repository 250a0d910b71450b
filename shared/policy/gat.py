"""The MARVEL networks (marvel-reference.md §6): a graph-attention policy over the viewpoint graph with a pointer
over (neighbour, heading) actions, and the privileged attentive critic.

Shapes use B batch, N nodes, K neighbour slots, C heading candidates per slot (3), F node features. Masks use True
(or 1) for "hidden". Decisions recorded here:

* §12.1: the frontier distribution is convolved circularly over its 36 bearing bins, node by node (the reference
  convolves along the node index, mixing unrelated nodes in quadtree order).
* The pointer and the critic's Q are masked with `action_mask` (valid = 1), which already hides padding and the
  agent's own slot; masked logits are -1e8 before log-softmax, so no probability falls on invalid actions.
* The critic's agent attention hides the agent's own entry only by position (the reference hides every agent on
  the same node), and an agent alone keeps a zero context instead of a uniform softmax over hidden keys.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

NEG = -1e8


class MultiHeadAttention(nn.Module):
    """Scaled dot-product attention with per-head projections, no biases (reference §6.1)."""

    def __init__(self, dim: int = 128, heads: int = 4) -> None:
        super().__init__()
        self.heads, self.head_dim = heads, dim // heads
        self.q = nn.Linear(dim, dim, bias=False)
        self.k = nn.Linear(dim, dim, bias=False)
        self.v = nn.Linear(dim, dim, bias=False)
        self.out = nn.Linear(dim, dim, bias=False)

    def forward(self, query: Tensor, memory: Tensor, mask: Tensor | None = None) -> Tensor:
        """Attend from query (B, Q, D) to memory (B, M, D).

        mask: (B, Q, M) or (B, 1, M), either boolean (True = hidden) or an additive float bias from `attention_bias`.
        Uses torch's fused scaled-dot-product attention (6x faster forward+backward on CPU than the explicit
        softmax for 360-node batches); a hidden key gets -1e8, so a row with every key hidden stays finite.
        """
        b, nq, d = query.shape
        nm = memory.shape[1]
        q = self.q(query).view(b, nq, self.heads, self.head_dim).transpose(1, 2)
        k = self.k(memory).view(b, nm, self.heads, self.head_dim).transpose(1, 2)
        v = self.v(memory).view(b, nm, self.heads, self.head_dim).transpose(1, 2)
        bias = None
        if mask is not None:
            bias = attention_bias(mask, q.dtype) if mask.dtype == torch.bool else mask
            bias = bias[:, None] if bias.dim() == 3 else bias
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=bias)
        return self.out(out.transpose(1, 2).reshape(b, nq, d))


def attention_bias(mask: Tensor, dtype: torch.dtype = torch.float32) -> Tensor:
    """Boolean mask (True = hidden) -> additive bias (0 visible, -1e8 hidden), same shape."""
    return torch.zeros(mask.shape, dtype=dtype).masked_fill(mask, NEG)


class EncoderLayer(nn.Module):
    """Pre-LN self-attention block: h = x + MHA(LN(x)); out = h + FFN(LN(h))."""

    def __init__(self, dim: int = 128, heads: int = 4, hidden: int = 512) -> None:
        super().__init__()
        self.ln1, self.ln2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.attn = MultiHeadAttention(dim, heads)
        self.ffn = nn.Sequential(nn.Linear(dim, hidden), nn.ReLU(), nn.Linear(hidden, dim))

    def forward(self, x: Tensor, mask: Tensor | None = None) -> Tensor:
        """x (B, N, D); mask (B, N, N), True = no edge."""
        h = self.ln1(x)
        h = x + self.attn(h, h, mask)
        return h + self.ffn(self.ln2(h))


class DecoderLayer(nn.Module):
    """Pre-LN cross-attention block; the same LayerNorm normalises query and memory (reference §6.1)."""

    def __init__(self, dim: int = 128, heads: int = 4, hidden: int = 512) -> None:
        super().__init__()
        self.ln1, self.ln2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.attn = MultiHeadAttention(dim, heads)
        self.ffn = nn.Sequential(nn.Linear(dim, hidden), nn.ReLU(), nn.Linear(hidden, dim))

    def forward(self, query: Tensor, memory: Tensor, mask: Tensor | None = None) -> Tensor:
        """query (B, Q, D), memory (B, M, D), mask (B, 1, M) True = hidden."""
        h = query + self.attn(self.ln1(query), self.ln1(memory), mask)
        return h + self.ffn(self.ln2(h))


class CircularBinConv(nn.Module):
    """Per-node circular convolution over the 36 bearing bins, then a linear map to the embedding size."""

    def __init__(self, bins: int = 36, channels: int = 8, dim: int = 128, kernel: int = 5) -> None:
        super().__init__()
        self.conv = nn.Conv1d(1, channels, kernel, padding=kernel // 2, padding_mode="circular")
        self.proj = nn.Linear(channels * bins, dim)

    def forward(self, dist: Tensor) -> Tensor:
        """dist (B, N, 36) -> (B, N, D)."""
        b, n, bins = dist.shape
        h = torch.relu(self.conv(dist.reshape(b * n, 1, bins)))
        return self.proj(h.reshape(b, n, -1))


class GraphEncoder(nn.Module):
    """Node embedding fused with the frontier convolution, then masked self-attention over graph edges."""

    def __init__(self, node_dim: int, dim: int = 128, layers: int = 6, heads: int = 4, bins: int = 36,
                 use_frontier_conv: bool = True) -> None:
        super().__init__()
        self.embed = nn.Linear(node_dim, dim)
        self.layers = nn.ModuleList(EncoderLayer(dim, heads) for _ in range(layers))
        self.use_frontier_conv = use_frontier_conv
        if use_frontier_conv:
            self.frontier = CircularBinConv(bins, dim=dim)
            self.fuse = nn.Linear(2 * dim, dim)

    def forward(self, node_inputs: Tensor, edge_mask: Tensor, node_padding_mask: Tensor,
                frontier_distribution: Tensor) -> Tensor:
        """Returns node features (B, N, D)."""
        x = self.embed(node_inputs)
        mask = attention_bias(edge_mask.bool() | node_padding_mask.bool()[:, None, :], x.dtype)
        for layer in self.layers:
            x = layer(x, mask)
        if self.use_frontier_conv:
            x = self.fuse(torch.cat((x, self.frontier(frontier_distribution)), dim=-1))
        return x


def _gather_nodes(x: Tensor, index: Tensor) -> Tensor:
    """x (B, N, D), index (B, K) -> (B, K, D)."""
    return torch.gather(x, 1, index.long()[..., None].expand(-1, -1, x.shape[-1]))


class ActionEncoder(nn.Module):
    """The agent state (current node attending to the whole graph) and one embedding per flat action."""

    def __init__(self, dim: int = 128, heads: int = 4, bins: int = 36, use_headings: bool = True) -> None:
        super().__init__()
        self.decoder = DecoderLayer(dim, heads)
        self.state = nn.Linear(2 * dim, dim)
        self.use_headings = use_headings
        self.visited = nn.Linear(bins, dim)
        self.headings = nn.Linear(bins, dim)
        self.action = nn.Linear(3 * dim if use_headings else 2 * dim, dim)

    def forward(self, g: Tensor, node_padding_mask: Tensor, current_index: Tensor, current_edge: Tensor,
                heading_visited: Tensor, neighbor_best_headings: Tensor) -> tuple[Tensor, Tensor]:
        """Returns state (B, 1, D) and action embeddings (B, K*C, D) in slot-major order."""
        cur = _gather_nodes(g, current_index.reshape(-1, 1))
        enh = self.decoder(cur, g, node_padding_mask.bool()[:, None, :])
        state = self.state(torch.cat((enh, cur), dim=-1))
        b, k, c, _ = neighbor_best_headings.shape
        nbr = _gather_nodes(g, current_edge)[:, :, None].expand(-1, -1, c, -1)
        vis = _gather_nodes(self.visited(heading_visited), current_edge)[:, :, None].expand(-1, -1, c, -1)
        parts = (nbr, vis, self.headings(neighbor_best_headings)) if self.use_headings else (nbr, vis)
        act = self.action(torch.cat(parts, dim=-1))
        return state, act.reshape(b, k * c, -1)


class PolicyNet(nn.Module):
    """Graph-attention policy: log-probabilities over the flat (slot x candidate) actions.

    Args:
        node_dim: Node features (6).
        dim: Embedding size (128).
        layers: Encoder layers (6).
        heads: Attention heads (4).
        use_headings: False for the Learnt-Greedy variant (no heading features; headings chosen greedily).
    """

    def __init__(self, node_dim: int = 6, dim: int = 128, layers: int = 6, heads: int = 4, bins: int = 36,
                 use_headings: bool = True) -> None:
        super().__init__()
        self.encoder = GraphEncoder(node_dim, dim, layers, heads, bins, use_frontier_conv=use_headings)
        self.actions = ActionEncoder(dim, heads, bins, use_headings)
        self.wq = nn.Linear(dim, dim, bias=False)
        self.wk = nn.Linear(dim, dim, bias=False)
        self.dim = dim

    def forward(self, obs: dict[str, Tensor]) -> Tensor:
        """Log-probabilities (B, K*C); exactly -inf-like (about -1e8 before normalisation) where masked."""
        g = self.encoder(obs["node_inputs"], obs["edge_mask"], obs["node_padding_mask"], obs["frontier_distribution"])
        state, act = self.actions(g, obs["node_padding_mask"], obs["current_index"], obs["current_edge"],
                                  obs["heading_visited"], obs["neighbor_best_headings"])
        scores = 10.0 * torch.tanh((self.wq(state) @ self.wk(act).transpose(1, 2)).squeeze(1) / math.sqrt(self.dim))
        scores = scores.masked_fill(~obs["action_mask"].bool(), NEG)
        return torch.log_softmax(scores, dim=-1)


class QNet(nn.Module):
    """Privileged attentive critic: Q for every flat action from the ground-truth graph view, with attention over
    the other agents' current and next nodes (reference §6.3, TRAIN_ALGO 3)."""

    def __init__(self, node_dim: int = 7, dim: int = 128, layers: int = 6, heads: int = 4, bins: int = 36,
                 use_headings: bool = True) -> None:
        super().__init__()
        self.encoder = GraphEncoder(node_dim, dim, layers, heads, bins, use_frontier_conv=use_headings)
        self.actions = ActionEncoder(dim, heads, bins, use_headings)
        self.agent_feat = nn.Linear(2 * dim, dim)
        self.agent_attn = DecoderLayer(dim, heads)
        self.q = nn.Linear(3 * dim, 1)

    def forward(self, obs: dict[str, Tensor], neighbor_best_headings: Tensor, action_mask: Tensor,
                agent_indices: Tensor, agent_next_indices: Tensor, self_index: Tensor) -> Tensor:
        """Q values (B, K*C).

        Args:
            obs: The privileged view (node_inputs with 7 features, masks, current_index, current_edge, ...).
            neighbor_best_headings: The policy's heading candidates (B, K, C, 36).
            action_mask: (B, K*C) valid actions.
            agent_indices, agent_next_indices: (B, A) every agent's current and chosen next node.
            self_index: (B,) position of the agent itself in the agent axis.
        """
        g = self.encoder(obs["node_inputs"], obs["edge_mask"], obs["node_padding_mask"], obs["frontier_distribution"])
        state, act = self.actions(g, obs["node_padding_mask"], obs["current_index"], obs["current_edge"],
                                  obs["heading_visited"], neighbor_best_headings)
        feats = self.agent_feat(torch.cat((_gather_nodes(g, agent_indices), _gather_nodes(g, agent_next_indices)),
                                          dim=-1))
        n_agents = agent_indices.shape[1]
        hide = torch.arange(n_agents, device=g.device)[None, :] == self_index.reshape(-1, 1)
        ctx = self.agent_attn(state, feats, hide[:, None, :]) if n_agents > 1 else torch.zeros_like(state)
        kc = act.shape[1]
        q = self.q(torch.cat((state.expand(-1, kc, -1), act, ctx.expand(-1, kc, -1)), dim=-1)).squeeze(-1)
        return q.masked_fill(~action_mask.bool(), 0.0)


def obs_to_tensors(obs: dict, keys: tuple[str, ...] | None = None) -> dict[str, Tensor]:
    """Numpy observation dict (one agent, unbatched) to a batch of one of tensors."""
    out = {}
    for k, v in obs.items():
        if keys is not None and k not in keys:
            continue
        if isinstance(v, dict):
            continue
        t = torch.as_tensor(v)
        out[k] = t.unsqueeze(0)
    return out
