"""The policy and critic networks: masks, a learning step, save/load, and the policy-backed planner."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from shared.eval.episode import run_episode
from shared.planning.registry import make_planner
from shared.policy.checkpoint import NetConfig, load_policy, save_policy
from shared.policy.gat import QNet, obs_to_tensors
from shared.policy.records import action_record, collate, policy_record
from shared.world.mapgen import generate_map
from shared.world.view import Decision
from shared.world.world import ExplorationWorld

SMALL = NetConfig(dim=32, layers=2, heads=4)


def _states(n_steps: int = 6) -> tuple[ExplorationWorld, list]:
    w = ExplorationWorld(generate_map(4), 3, seed=2)
    p = make_planner("nearest")
    out = []
    for _ in range(n_steps):
        claims: dict[int, Decision] = {}
        for i in range(3):
            obs, acts = w.observe(i)
            out.append((policy_record(w.graph, obs["node_inputs"], int(obs["current_index"][0])), action_record(acts)))
            claims[i] = p.plan(w.view(i, claims))
        w.step([claims[i] for i in range(3)])
    return w, out


def test_that_no_probability_falls_on_invalid_actions_and_q_has_one_value_per_action() -> None:
    torch.manual_seed(0)
    w, recs = _states()
    batch = collate([r[0] for r in recs], [r[1] for r in recs], w.cfg)
    with torch.no_grad():
        p = torch.exp(SMALL.policy()(batch))
    assert torch.allclose(p.sum(dim=1), torch.ones(len(recs)), atol=1e-5)
    assert float(p[~batch["action_mask"]].max()) < 1e-20
    obs, _ = w.observe(0)
    priv = w.observe_privileged(0, obs)
    t = obs_to_tensors(obs)
    agents = torch.as_tensor(priv["all_agent_indices"])[None]
    q = QNet(dim=32, layers=2)(obs_to_tensors(priv), t["neighbor_best_headings"], t["action_mask"], agents, agents,
                               torch.tensor([0]))
    assert q.shape == (1, 75) and torch.all(q[~t["action_mask"].bool()] == 0)


def test_that_a_gradient_step_lowers_the_imitation_loss_on_a_fixed_batch() -> None:
    torch.manual_seed(0)
    w, recs = _states()
    batch = collate([r[0] for r in recs], [r[1] for r in recs], w.cfg)
    target = torch.tensor([int(np.flatnonzero(r[1].mask)[-1]) for r in recs])
    net = SMALL.policy()
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    losses = []
    for _ in range(5):
        loss = torch.nn.functional.nll_loss(net(batch), target)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss))
    assert losses[-1] < losses[0]


def test_that_saved_weights_load_back_to_identical_actions(tmp_path: Path) -> None:
    torch.manual_seed(1)
    net = SMALL.policy()
    path = save_policy(tmp_path / "marvel" / "policy.pt", net, SMALL, {"note": "test"})
    loaded, cfg, meta = load_policy(path)
    assert cfg == SMALL and meta == {"note": "test"}
    w, recs = _states(3)
    batch = collate([r[0] for r in recs], [r[1] for r in recs], w.cfg)
    net.eval()
    with torch.no_grad():
        assert torch.equal(net(batch).argmax(dim=1), loaded(batch).argmax(dim=1))
    grid = generate_map(1)
    a, _ = run_episode(grid, make_planner(f"marvel:weights={path}"), 2, seed=5)
    b, _ = run_episode(grid, make_planner(f"marvel:weights={path}"), 2, seed=5)
    assert a.max_length_history == b.max_length_history and a.steps > 0
