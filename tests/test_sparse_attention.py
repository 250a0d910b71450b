"""Graph attention over packed batches (`shared.policy.gat.PackedGraphs`): the same function as the dense masked
attention over the padded batch, for every real node, with padding reaching no real output."""

from __future__ import annotations

import pytest
import torch
from torch import Tensor

from shared.planning.registry import make_planner
from shared.policy import gat
from shared.policy.gat import GraphEncoder, MultiHeadAttention, PackedGraphs, attention_bias
from shared.policy.records import action_record, collate, policy_record
from shared.world.mapgen import generate_map
from shared.world.view import Decision
from shared.world.world import ExplorationWorld

SIZES = (7, 20, 3, 20, 13, 1)
PAD = 24


def _random_batch(seed: int = 0) -> tuple[Tensor, Tensor, Tensor]:
    """(neighbours (B, N, 25), node_padding_mask (B, N), dense edge_mask (B, N, N)) of random symmetric graphs of
    `SIZES` nodes padded to `PAD`; every node lists itself first, -1 after its neighbours."""
    g = torch.Generator().manual_seed(seed)
    b = len(SIZES)
    neighbours = torch.full((b, PAD, 25), -1, dtype=torch.long)
    edge_mask = torch.ones(b, PAD, PAD, dtype=torch.bool)
    for i, n in enumerate(SIZES):
        adj = torch.rand(n, n, generator=g) < 0.3
        adj = adj | adj.T | torch.eye(n, dtype=torch.bool)
        edge_mask[i, :n, :n] = ~adj
        for j in range(n):
            others = [k for k in torch.nonzero(adj[j]).squeeze(1).tolist() if k != j]
            row = [j, *others][:25]
            neighbours[i, j, : len(row)] = torch.tensor(row)
    padding = torch.arange(PAD)[None, :] >= torch.tensor(SIZES)[:, None]
    return neighbours, padding, edge_mask


@pytest.fixture(params=[1, 2, 16])
def chunk(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> int:
    """Graphs per attention chunk: one graph each, a few, all of them in one."""
    monkeypatch.setattr(gat, "GRAPHS_PER_CHUNK", request.param)
    return int(request.param)


def test_that_graph_attention_equals_dense_masked_attention_for_every_real_node(chunk: int) -> None:
    # Fixture: one attention block, random graphs of different sizes with padding, and the dense mask of the same
    torch.manual_seed(0)
    sut = MultiHeadAttention(dim=32, heads=4)
    neighbours, padding, edge_mask = _random_batch()
    x = torch.randn(len(SIZES), PAD, 32)
    graphs = PackedGraphs.build(padding, neighbours=neighbours)
    real = ~padding
    # Test: packed graph attention, and the dense forward on the padded batch (keys hidden by edges and padding)
    new = graphs.unpack(sut.attend_graphs(graphs.pack(x), graphs))
    grads_new = torch.autograd.grad(new[real].pow(2).sum(), list(sut.parameters()))
    old = sut(x, x, attention_bias(edge_mask | padding[:, None, :]))
    grads_old = torch.autograd.grad(old[real].pow(2).sum(), list(sut.parameters()))
    # Assert: the same outputs at every real node and the same weight gradients; zeros at padding
    assert len(graphs.chunks) == -(-len(SIZES) // chunk)
    torch.testing.assert_close(new[real], old[real], rtol=0, atol=1e-5)
    assert torch.equal(new[padding], torch.zeros_like(new[padding]))
    for a, b in zip(grads_new, grads_old, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


def test_that_padding_reaches_no_real_output(chunk: int) -> None:
    # Fixture: an encoder, a clean batch, and the same batch with garbage everywhere padding is: features, frontier
    # counts, neighbour lists of padded rows, and real nodes listing padded nodes as neighbours
    torch.manual_seed(1)
    sut = GraphEncoder(node_dim=6, dim=32, layers=2)
    neighbours, padding, _ = _random_batch(seed=2)
    nodes, dist = torch.randn(len(SIZES), PAD, 6), torch.rand(len(SIZES), PAD, 36)
    noisy_nodes, noisy_dist, noisy_nbrs = nodes.clone(), dist.clone(), neighbours.clone()
    noisy_nodes[padding] = 1e6 * torch.randn(int(padding.sum()), 6)
    noisy_dist[padding] = 1e6
    noisy_nbrs[padding] = torch.randint(0, PAD, (int(padding.sum()), 25))
    noisy_nbrs[1, 0, -1] = PAD - 1  # graph 1 has 20 nodes: slot 23 is padding
    # Test
    with torch.no_grad():
        clean = sut(nodes, PackedGraphs.build(padding, neighbours=neighbours), dist)
        noisy = sut(noisy_nodes, PackedGraphs.build(padding, neighbours=noisy_nbrs), noisy_dist)
    # Assert: bit for bit the same real outputs, zeros at padding
    assert torch.equal(clean, noisy)
    assert torch.equal(clean[padding], torch.zeros_like(clean[padding])) and bool(torch.isfinite(clean).all())


def test_that_a_real_node_that_sees_no_key_is_refused() -> None:
    neighbours, padding, _ = _random_batch()
    neighbours[2, 1] = -1  # graph 2 has 3 nodes: node 1 loses even itself
    with pytest.raises(ValueError, match="sees no key"):
        PackedGraphs.build(padding, neighbours=neighbours)


def test_that_packing_round_trips_and_orders_graphs_by_size() -> None:
    neighbours, padding, _ = _random_batch()
    graphs = PackedGraphs.build(padding, neighbours=neighbours)
    assert graphs.rows is not None
    x = torch.randn(len(SIZES), PAD, 5).masked_fill(padding[..., None], 0.0)
    packed = graphs.pack(x)
    assert packed.shape == (sum(SIZES), 5)
    assert torch.equal(graphs.unpack(packed), x)
    batch_of_row = (graphs.rows // PAD).tolist()
    assert [SIZES[i] for i in batch_of_row] == sorted(SIZES[i] for i in batch_of_row)


def test_that_a_dense_edge_mask_packs_to_the_same_chunks_as_the_neighbour_tables(chunk: int) -> None:
    # Fixture: real records of a generated-map episode, collated with their dense masks
    w = ExplorationWorld(generate_map(4), 3, seed=2)
    p = make_planner("nearest")
    graphs, acts = [], []
    for _ in range(5):
        claims: dict[int, Decision] = {}
        for i in range(3):
            obs, a = w.observe(i, pad=False)
            graphs.append(policy_record(w.graph, obs["node_inputs"], int(obs["current_index"][0])))
            acts.append(action_record(a))
            claims[i] = p.plan(w.view(i, claims))
        w.step([claims[i] for i in range(3)])
    batch = collate(graphs, acts, w.cfg, edge_mask=True)
    # Test
    from_tables = PackedGraphs.of(batch)
    from_mask = PackedGraphs.of({k: v for k, v in batch.items() if k != "neighbours"})
    # Assert: the same packing and the same attention masks
    assert from_tables.chunks == from_mask.chunks and len(from_tables.chunks) == -(-len(graphs) // chunk)
    for x, y in ((from_tables.rows, from_mask.rows), (from_tables.back, from_mask.back),
                 *zip(from_tables.slots, from_mask.slots, strict=True)):
        assert (x is None and y is None) or (x is not None and y is not None and torch.equal(x, y))
    for x, y in zip(from_tables.bias, from_mask.bias, strict=True):
        assert torch.equal(x, y)


def test_that_a_batch_without_padding_packs_without_copies() -> None:
    # Fixture: one team decision, every agent on the same graph (no padding)
    neighbours, _, _ = _random_batch()
    same = neighbours[1:2].expand(4, -1, -1)[:, :20]
    # Test
    graphs = PackedGraphs.build(torch.zeros(4, 20, dtype=torch.bool), neighbours=same)
    # Assert: identity packing, one chunk with contiguous slots
    assert graphs.rows is None and graphs.back is None and graphs.slots == (None,)
    assert graphs.chunks == ((0, 4, 20),)
