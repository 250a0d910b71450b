"""The MARVEL networks (docs/planners.md §8): a graph-attention policy over the viewpoint graph with a pointer
over (neighbour, heading) actions, and the privileged attentive critic.

Shapes use B batch, N nodes, K neighbour slots, C heading candidates per slot (3), F node features. Masks use True
(or 1) for "hidden". Decisions recorded here:

* docs/protocol.md §14.15: the frontier distribution is convolved circularly over its 36 bearing bins, node by node (the
  reference convolves along the node index, mixing unrelated nodes in quadtree order).
* The pointer and the critic's Q are masked with `action_mask` (valid = 1), which already hides padding and the
  agent's own slot; masked logits are -1e8 before log-softmax, so no probability falls on invalid actions.
* The critic's agent attention hides the agent's own entry only by position (the reference hides every agent on
  the same node), and an agent alone keeps a zero context instead of a uniform softmax over hidden keys.

Implementation (the function is the reference's masked dense attention): the graph encoder packs the real
nodes of a batch into one (T, D) array, T the batch's total of real nodes, so the per-node layers (embedding,
projections, FFN, frontier convolution, fusion) cost nothing for padding; attention runs per chunk of graphs of
similar size (the batch sorted by size), each padded only to the largest graph of its chunk, under the mask of the
graph's edges (`PackedGraphs`). Measured on 2 CPU cores this beats a gather over each node's neighbour list, which
is fewer FLOPs but moves (T, 25, D) gathered keys and values through memory twice per layer and scatters their
gradients back (`services/bench/learner_bench.py`, docs/results.md). Masked keys get -1e8 as before, so a
hidden key's weight is exactly zero wherever a row sees any key, and every real node sees itself. Rows of padding
slots see no key (a uniform, finite softmax) and are never read back: only real nodes leave the chunk, the decoder
hides padded keys and the action gathers index real nodes, so padding reaches no real output. `tests/test_policy.py`
holds the dense forward as a reference and checks the shipped weights and the gradients against it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

NEG = -1e8

GRAPHS_PER_CHUNK = 16
"""Graphs of similar size (the batch sorted by size) that attend together, padded to the largest of them."""


@dataclass(frozen=True)
class PackedGraphs:
    """The real nodes of a padded batch packed into one axis, graph after graph in order of size, and the attention
    masks of chunks of similar-sized graphs.

    Attributes:
        rows: (T,) position of each packed node in the flattened (B * N) batch; None where that is the identity
            (no padding, graphs already in order).
        chunks: Per chunk, (first packed node, graphs, size): size is the largest of its graphs.
        slots: Per chunk, (graphs * size,) the packed node of each slot of its padded layout, T for padding; None
            where its graphs have equal sizes (the slots are then the packed nodes from the first on).
        bias: Per chunk, (graphs, 1, size, size): 0 where a node sees a key (its edges and itself), -1e8 elsewhere
            (padding included).
        back: (T,) slot of each packed node in the chunks' padded layouts, concatenated; None if no chunk pads.
        batch: B.
        nodes: N.
    """

    rows: Tensor | None
    chunks: tuple[tuple[int, int, int], ...]
    slots: tuple[Tensor | None, ...]
    bias: tuple[Tensor, ...]
    back: Tensor | None
    batch: int
    nodes: int

    @classmethod
    def of(cls, obs: dict[str, Tensor], dtype: torch.dtype = torch.float32) -> PackedGraphs:
        """Pack a batch from its neighbour tables (`neighbours`, as `collate` writes them) or else its dense
        `edge_mask` (the padded observation format of `shared.world.observation`)."""
        device = obs["node_padding_mask"].device
        pad = obs["node_padding_mask"].cpu()  # the layout is index work: built on the CPU, then moved
        if "neighbours" in obs:
            built = cls.build(pad, neighbours=obs["neighbours"].cpu(), dtype=dtype)
        else:
            built = cls.build(pad, edge_mask=obs["edge_mask"].cpu(), dtype=dtype)
        return built if device.type == "cpu" else built.to(device)

    def to(self, device: torch.device) -> PackedGraphs:
        """The same layout with its tensors on `device`."""
        def move(t: Tensor | None) -> Tensor | None:
            return None if t is None else t.to(device)

        return PackedGraphs(move(self.rows), self.chunks, tuple(move(x) for x in self.slots),
                            tuple(x.to(device) for x in self.bias), move(self.back), self.batch, self.nodes)

    @classmethod
    def build(cls, node_padding_mask: Tensor, neighbours: Tensor | None = None, edge_mask: Tensor | None = None,
              dtype: torch.dtype = torch.float32) -> PackedGraphs:
        """Pack a batch whose edges are given one way or the other.

        Args:
            node_padding_mask: (B, N) True for padding. A key that is padding is hidden, as in the dense mask.
            neighbours: (B, N, K) each node's neighbours (itself included), -1 for none.
            edge_mask: (B, N, N) True where node i does not see node j (used without `neighbours`).
            dtype: Of the bias.

        Raises:
            ValueError: a real node sees no key (every node sees itself), or no edges are given.
        """
        with torch.no_grad():
            real = ~node_padding_mask.bool()
            b, n = real.shape
            if neighbours is not None:
                nb = neighbours.long()
                k = nb.shape[-1]
                safe = nb.clamp(min=0)
                visible = (nb >= 0) & real[..., None] & torch.gather(real, 1, safe.reshape(b, n * k)).reshape(b, n, k)
            elif edge_mask is not None:
                visible = ~edge_mask.bool() & real[:, None, :]
            else:
                raise ValueError("PackedGraphs needs neighbours or an edge mask")
            if bool((real & ~visible.any(-1)).any()):
                raise ValueError("a real node sees no key (every node must see itself)")
            sizes = real.sum(1)
            order = torch.argsort(sizes, stable=True)
            sizes_sorted = sizes[order]
            first = torch.cumsum(sizes_sorted, 0) - sizes_sorted  # packed index of each sorted graph's first node
            rows = (order[:, None] * n + torch.arange(n))[real[order]]
            t = rows.numel()
            local = torch.cumsum(real.long(), 1) - 1  # node -> its rank among its graph's real nodes
            chunks, slots, biases = [], [], []
            for lo in range(0, b, GRAPHS_PER_CHUNK):
                graphs = order[lo:lo + GRAPHS_PER_CHUNK]
                n_c = sizes_sorted[lo:lo + len(graphs)]
                c, size = len(graphs), int(n_c.max())
                chunks.append((int(first[lo]), c, size))
                pos = torch.arange(size)
                slots.append(None if int(n_c.min()) == size else
                             torch.where(pos < n_c[:, None], first[lo:lo + c, None] + pos, t).reshape(-1))
                hidden = torch.ones(c, size, size, dtype=torch.bool)
                if neighbours is not None:
                    vis, loc = visible[graphs], local[graphs]
                    key = torch.gather(loc, 1, safe[graphs].reshape(c, n * k)).reshape(c, n, k)
                    hidden[torch.arange(c)[:, None, None].expand(-1, n, k)[vis], loc[..., None].expand(-1, -1, k)[vis],
                           key[vis]] = False
                else:
                    for j, g in enumerate(graphs.tolist()):
                        idx = torch.nonzero(real[g]).squeeze(1)
                        m = idx.numel()
                        hidden[j, :m, :m] = ~visible[g].index_select(0, idx).index_select(1, idx)
                biases.append(torch.zeros(c, 1, size, size, dtype=dtype).masked_fill(hidden[:, None], NEG))
            padded = [x for x in slots if x is not None]
            back = None
            if padded:
                every = torch.cat([x if x is not None else torch.arange(f, f + c * size)
                                   for x, (f, c, size) in zip(slots, chunks, strict=True)])
                back = torch.nonzero(every < t).squeeze(1)
            identity = t == b * n and bool(torch.equal(rows, torch.arange(t)))
        return cls(None if identity else rows, tuple(chunks), tuple(slots), tuple(biases), back, b, n)

    def pack(self, x: Tensor) -> Tensor:
        """(B, N, F) -> (T, F), the real nodes in packed order."""
        flat = x.reshape(self.batch * self.nodes, -1)
        return flat if self.rows is None else flat.index_select(0, self.rows)

    def unpack(self, x: Tensor) -> Tensor:
        """(T, F) -> (B, N, F), zeros at padding."""
        if self.rows is None:
            return x.view(self.batch, self.nodes, -1)
        out = x.new_zeros(self.batch * self.nodes, x.shape[-1]).index_copy(0, self.rows, x)
        return out.view(self.batch, self.nodes, -1)


class MultiHeadAttention(nn.Module):
    """Scaled dot-product attention with per-head projections, no biases (as in the reference)."""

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

    def attend_graphs(self, x: Tensor, graphs: PackedGraphs) -> Tensor:
        """Self-attention of packed nodes x (T, D) within their graphs, under the graphs' edge masks: for every real
        node the same function as `forward` on the padded batch with the dense mask edge_mask | padding."""
        d, h, hd = x.shape[1], self.heads, self.head_dim
        qkv = F.linear(x, torch.cat((self.q.weight, self.k.weight, self.v.weight)))
        if graphs.back is not None:
            qkv = torch.cat((qkv, qkv.new_zeros(1, 3 * d)))  # the row that padding slots read
        outs = []
        for (first, c, size), slots, bias in zip(graphs.chunks, graphs.slots, graphs.bias, strict=True):
            chunk = qkv[first:first + c * size] if slots is None else qkv.index_select(0, slots)
            q, k, v = chunk.view(c, size, 3, h, hd).permute(2, 0, 3, 1, 4)
            out = F.scaled_dot_product_attention(q, k, v, attn_mask=bias)  # padding rows: discarded below
            outs.append(out.transpose(1, 2).reshape(c * size, d))
        out = outs[0] if len(outs) == 1 else torch.cat(outs)
        return self.out(out if graphs.back is None else out.index_select(0, graphs.back))


def attention_bias(mask: Tensor, dtype: torch.dtype = torch.float32) -> Tensor:
    """Boolean mask (True = hidden) -> additive bias (0 visible, -1e8 hidden), same shape."""
    return torch.zeros(mask.shape, dtype=dtype).masked_fill(mask, NEG)


class EncoderLayer(nn.Module):
    """Pre-LN self-attention block over graph edges: h = x + MHA(LN(x)); out = h + FFN(LN(h))."""

    def __init__(self, dim: int = 128, heads: int = 4, hidden: int = 512) -> None:
        super().__init__()
        self.ln1, self.ln2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.attn = MultiHeadAttention(dim, heads)
        self.ffn = nn.Sequential(nn.Linear(dim, hidden), nn.ReLU(), nn.Linear(hidden, dim))

    def forward(self, x: Tensor, graphs: PackedGraphs) -> Tensor:
        """x (T, D) packed nodes of `graphs`."""
        h = x + self.attn.attend_graphs(self.ln1(x), graphs)
        return h + self.ffn(self.ln2(h))


class DecoderLayer(nn.Module):
    """Pre-LN cross-attention block; the same LayerNorm normalises query and memory (as in the reference)."""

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
        """dist (..., 36) -> (..., D), node by node."""
        lead, bins = dist.shape[:-1], dist.shape[-1]
        h = torch.relu(self.conv(dist.reshape(-1, 1, bins)))
        return self.proj(h.reshape(*lead, -1))


class GraphEncoder(nn.Module):
    """Node embedding fused with the frontier convolution, then self-attention over graph edges."""

    def __init__(self, node_dim: int, dim: int = 128, layers: int = 6, heads: int = 4, bins: int = 36,
                 use_frontier_conv: bool = True) -> None:
        super().__init__()
        self.embed = nn.Linear(node_dim, dim)
        self.layers = nn.ModuleList(EncoderLayer(dim, heads) for _ in range(layers))
        self.use_frontier_conv = use_frontier_conv
        if use_frontier_conv:
            self.frontier = CircularBinConv(bins, dim=dim)
            self.fuse = nn.Linear(2 * dim, dim)

    def forward(self, node_inputs: Tensor, graphs: PackedGraphs, frontier_distribution: Tensor) -> Tensor:
        """Node features (B, N, D), zero at padding, of the batch `graphs` packs."""
        x = self.embed(graphs.pack(node_inputs))
        for layer in self.layers:
            x = layer(x, graphs)
        if self.use_frontier_conv:
            x = self.fuse(torch.cat((x, self.frontier(graphs.pack(frontier_distribution))), dim=-1))
        return graphs.unpack(x)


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
        vis = self.visited(_gather_nodes(heading_visited, current_edge))[:, :, None].expand(-1, -1, c, -1)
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
        g = self.encoder(obs["node_inputs"], PackedGraphs.of(obs, obs["node_inputs"].dtype),
                         obs["frontier_distribution"])
        state, act = self.actions(g, obs["node_padding_mask"], obs["current_index"], obs["current_edge"],
                                  obs["heading_visited"], obs["neighbor_best_headings"])
        scores = 10.0 * torch.tanh((self.wq(state) @ self.wk(act).transpose(1, 2)).squeeze(1) / math.sqrt(self.dim))
        scores = scores.masked_fill(~obs["action_mask"].bool(), NEG)
        return torch.log_softmax(scores, dim=-1)


class QNet(nn.Module):
    """Privileged attentive critic: Q for every flat action from the ground-truth graph view, with attention over
    the other agents' current and next nodes (the reference's TRAIN_ALGO 3)."""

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
        g = self.encoder(obs["node_inputs"], PackedGraphs.of(obs, obs["node_inputs"].dtype),
                         obs["frontier_distribution"])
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
