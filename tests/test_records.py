"""Compact training records rebuild exactly the observation the policy sees."""

from __future__ import annotations

import numpy as np

from shared.planning.registry import make_planner
from shared.policy.records import action_record, collate, policy_record, privileged_record
from shared.world.mapgen import generate_map
from shared.world.view import Decision
from shared.world.world import ExplorationWorld


def _world(steps: int) -> ExplorationWorld:
    w = ExplorationWorld(generate_map(3), 3, seed=1)
    p = make_planner("nearest")
    for _ in range(steps):
        claims: dict[int, Decision] = {}
        for i in range(3):
            claims[i] = p.plan(w.view(i, claims))
        w.step([claims[i] for i in range(3)])
    return w


def test_that_collated_records_equal_the_padded_observation() -> None:
    w = _world(12)
    graphs, acts, obs_list = [], [], []
    for i in range(3):
        obs, a = w.observe(i, pad=True)
        graphs.append(policy_record(w.graph, obs["node_inputs"], int(obs["current_index"][0])))
        acts.append(action_record(a))
        obs_list.append(obs)
    batch = collate(graphs, acts, w.cfg, k_size=25)
    n = w.graph.n_nodes
    for i, obs in enumerate(obs_list):
        assert np.array_equal(batch["node_inputs"][i, :n].numpy(), obs["node_inputs"][:n])
        assert np.array_equal(batch["edge_mask"][i, :n, :n].numpy(), obs["edge_mask"][:n, :n])
        assert np.allclose(batch["frontier_distribution"][i, :n].numpy(), obs["frontier_distribution"][:n])
        assert np.array_equal(batch["heading_visited"][i, :n].numpy(), obs["heading_visited"][:n])
        assert np.array_equal(batch["current_edge"][i].numpy(), obs["current_edge"])
        assert np.array_equal(batch["neighbor_best_headings"][i].numpy(), obs["neighbor_best_headings"])
        assert np.array_equal(batch["action_mask"][i].numpy(), obs["action_mask"].astype(bool))


def test_that_privileged_records_round_trip_the_ground_truth_view() -> None:
    w = _world(8)
    obs, _ = w.observe(1, pad=True)
    priv = w.observe_privileged(1, obs)
    g = w.graph
    rec = privileged_record(priv, np.minimum(g.distribution[: g.n_nodes], 255).astype(np.uint8),
                            g.heading_visited[: g.n_nodes])
    _, a = w.observe(1, pad=True)
    batch = collate([rec], [action_record(a)], w.cfg, k_size=25)
    total = rec.n
    assert np.array_equal(batch["edge_mask"][0, :total, :total].numpy(), priv["edge_mask"][:total, :total])
    assert np.allclose(batch["node_inputs"][0, :total].numpy(), priv["node_inputs"][:total])
    assert np.allclose(batch["frontier_distribution"][0, :total].numpy(), priv["frontier_distribution"][:total])
