"""Observation shapes, masks and the alignment of the privileged view."""

from __future__ import annotations

import numpy as np

from shared.planning.registry import make_planner
from shared.world.mapgen import generate_map
from shared.world.view import Decision
from shared.world.world import ExplorationWorld


def _advance(world: ExplorationWorld, steps: int) -> None:
    p = make_planner("nearest")
    for _ in range(steps):
        claims: dict[int, Decision] = {}
        for i in range(world.n_agents):
            claims[i] = p.plan(world.view(i, claims))
        world.step([claims[i] for i in range(world.n_agents)])


def test_that_padded_and_unpadded_observations_have_the_documented_shapes() -> None:
    w = ExplorationWorld(generate_map(2), 3, seed=0)
    _advance(w, 5)
    n = w.graph.n_nodes
    obs, acts = w.observe(0, pad=True)
    assert obs["node_inputs"].shape == (360, 6) and obs["edge_mask"].shape == (360, 360)
    assert obs["current_edge"].shape == (25,) and obs["neighbor_best_headings"].shape == (25, 3, 36)
    assert obs["action_mask"].shape == (75,)
    assert obs["node_padding_mask"][:n].sum() == 0 and obs["node_padding_mask"][n:].all()
    raw, _ = w.observe(0, pad=False)
    k = acts.n_real
    assert raw["node_inputs"].shape == (n, 6) and raw["current_edge"].shape == (k,)
    assert raw["action_mask"].shape == (3 * k,)


def test_that_no_probability_mass_can_fall_on_padding_or_staying() -> None:
    w = ExplorationWorld(generate_map(4), 4, seed=1)
    _advance(w, 8)
    for i in range(4):
        obs, acts = w.observe(i)
        mask = obs["action_mask"].reshape(25, 3).astype(bool)
        assert not mask[acts.n_real :].any()  # padded slots
        assert not mask[acts.own_slot].any()  # no "stay"
        assert obs["current_edge"][acts.own_slot] == w.nodes[i]
        assert (obs["edge_padding_mask"] == ~mask.any(axis=1)).all()
        for a in np.flatnonzero(mask.reshape(-1)):
            d = acts.decode(int(a))
            assert d.target_node in w.graph.neighbours(int(w.nodes[i]))


def test_that_node_features_are_normalised_as_documented() -> None:
    w = ExplorationWorld(generate_map(4), 2, seed=1)
    _advance(w, 4)
    obs, _ = w.observe(0)
    f = obs["node_inputs"]
    n = w.graph.n_nodes
    me = int(w.nodes[0])
    assert f[me, 0] == 0 and f[me, 1] == 0 and f[me, 4] == -1
    assert f[int(w.nodes[1]), 4] == 1
    assert np.allclose(f[:n, 2], w.graph.utility[:n] / 78.0)
    no_util = w.graph.utility[:n] == 0
    assert np.all(f[:n][no_util, 5] == -1)
    assert f[:n, 3].sum() >= 1


def test_that_the_privileged_view_extends_the_policy_view_in_the_same_order() -> None:
    w = ExplorationWorld(generate_map(6), 3, seed=2)
    _advance(w, 6)
    obs, _ = w.observe(1)
    priv = w.observe_privileged(1, obs)
    n = w.graph.n_nodes
    assert priv["node_inputs"].shape == (360, 7)
    assert np.allclose(priv["node_inputs"][:n, [0, 1, 2, 4, 5]], obs["node_inputs"][:n, [0, 1, 2, 4, 5]])
    assert np.all(priv["node_inputs"][:n, 6] == 1)
    total = int((~priv["node_padding_mask"].astype(bool)).sum())
    assert total > n and np.all(priv["node_inputs"][n:total, 6] == 0)
    assert np.allclose(priv["node_inputs"][n:total, 2], -39 / 78)
    # every belief edge is a ground-truth edge; the critic's slots are the policy's
    pol_edges = ~obs["edge_mask"][:n, :n]
    gt_edges = ~priv["edge_mask"][:n, :n]
    assert np.all(gt_edges[pol_edges])
    assert np.array_equal(priv["current_edge"], obs["current_edge"])
