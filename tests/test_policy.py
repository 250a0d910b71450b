"""The policy and critic networks: masks, a learning step, save/load, the policy-backed planner, and the
neighbour-list implementation against the dense masked forward it replaced (shipped weights included)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import Tensor

from shared.eval.episode import run_episode
from shared.planning.registry import make_planner
from shared.policy.checkpoint import NetConfig, load_policy, save_policy
from shared.policy.gat import NEG, GraphEncoder, PolicyNet, QNet, _gather_nodes, attention_bias, obs_to_tensors
from shared.policy.planner import greedy_mask
from shared.policy.records import action_record, collate, policy_record, privileged_record
from shared.policy.settings import WEIGHTS_DIR
from shared.world.mapgen import generate_map
from shared.world.view import Decision
from shared.world.world import ExplorationWorld

SMALL = NetConfig(dim=32, layers=2, heads=4)


# ---------------------------------------------------------------- the dense forward, as reference


def _dense_encoder(enc: GraphEncoder, obs: dict[str, Tensor]) -> Tensor:
    """Every padded node attends to all N nodes of its graph under the additive mask edge_mask | padding."""
    x = enc.embed(obs["node_inputs"])
    mask = attention_bias(obs["edge_mask"].bool() | obs["node_padding_mask"].bool()[:, None, :], x.dtype)
    for layer in enc.layers:
        h = layer.ln1(x)
        h = x + layer.attn(h, h, mask)
        x = h + layer.ffn(layer.ln2(h))
    if enc.use_frontier_conv:
        x = enc.fuse(torch.cat((x, enc.frontier(obs["frontier_distribution"])), dim=-1))
    return x


def _dense_actions(net: PolicyNet | QNet, g: Tensor, obs: dict[str, Tensor], headings: Tensor) -> tuple[Tensor, Tensor]:
    a = net.actions
    cur = _gather_nodes(g, obs["current_index"].reshape(-1, 1))
    state = a.state(torch.cat((a.decoder(cur, g, obs["node_padding_mask"].bool()[:, None, :]), cur), dim=-1))
    b, k, c, _ = headings.shape
    nbr = _gather_nodes(g, obs["current_edge"])[:, :, None].expand(-1, -1, c, -1)
    vis = _gather_nodes(a.visited(obs["heading_visited"]), obs["current_edge"])[:, :, None].expand(-1, -1, c, -1)
    parts = (nbr, vis, a.headings(headings)) if a.use_headings else (nbr, vis)
    return state, a.action(torch.cat(parts, dim=-1)).reshape(b, k * c, -1)


def dense_policy(net: PolicyNet, obs: dict[str, Tensor]) -> Tensor:
    """PolicyNet.forward as it was: dense masked attention over the padded batch."""
    state, act = _dense_actions(net, _dense_encoder(net.encoder, obs), obs, obs["neighbor_best_headings"])
    scores = 10.0 * torch.tanh((net.wq(state) @ net.wk(act).transpose(1, 2)).squeeze(1) / math.sqrt(net.dim))
    return torch.log_softmax(scores.masked_fill(~obs["action_mask"].bool(), NEG), dim=-1)


def dense_q(net: QNet, obs: dict[str, Tensor], headings: Tensor, action_mask: Tensor, agents: Tensor,
            agents_next: Tensor, own: Tensor) -> Tensor:
    """QNet.forward as it was: dense masked attention over the padded batch."""
    g = _dense_encoder(net.encoder, obs)
    state, act = _dense_actions(net, g, obs, headings)
    feats = net.agent_feat(torch.cat((_gather_nodes(g, agents), _gather_nodes(g, agents_next)), dim=-1))
    hide = torch.arange(agents.shape[1])[None, :] == own.reshape(-1, 1)
    ctx = net.agent_attn(state, feats, hide[:, None, :])
    kc = act.shape[1]
    q = net.q(torch.cat((state.expand(-1, kc, -1), act, ctx.expand(-1, kc, -1)), dim=-1)).squeeze(-1)
    return q.masked_fill(~action_mask.bool(), 0.0)


def _episode_batches(n_agents: int = 4, steps: int = 14, every: int = 3
                     ) -> tuple[dict[str, Tensor], dict[str, Tensor], Tensor, Tensor, Tensor]:
    """Real observations of a generated-map episode driven by `explorer`: the policy batch and the privileged
    batch (dense edge masks included) of every agent at every `every`-th step, so graphs of different sizes and
    padding, with the team's nodes, their next nodes and each agent's own position."""
    w = ExplorationWorld(generate_map(6), n_agents, seed=3)
    p = make_planner("explorer")
    p.reset(n_agents, w.cfg, 0)
    pol, priv, acts, team, nxt, own = [], [], [], [], [], []
    for step in range(steps):
        claims: dict[int, Decision] = {}
        for i in range(n_agents):
            claims[i] = p.plan(w.view(i, claims))
        if step % every == 0:
            g = w.graph
            for i in range(n_agents):
                obs, a = w.observe(i, pad=True)
                view = w.observe_privileged(i, obs)
                pol.append(policy_record(g, obs["node_inputs"], int(obs["current_index"][0])))
                priv.append(privileged_record(view, np.minimum(g.distribution[: g.n_nodes], 255).astype(np.uint8),
                                              g.heading_visited[: g.n_nodes]))
                acts.append(action_record(a))
                team.append(view["all_agent_indices"])
                nxt.append(np.array([claims[j].target_node for j in range(n_agents)], dtype=np.int64))
                own.append(i)
        w.step([claims[i] for i in range(n_agents)])
    pb = collate(pol, acts, w.cfg, edge_mask=True)
    qb = collate(priv, acts, w.cfg, k_size=pb["current_edge"].shape[1], edge_mask=True)
    return pb, qb, torch.as_tensor(np.stack(team)), torch.as_tensor(np.stack(nxt)), torch.tensor(own)


@pytest.mark.parametrize("name", ["marvel", "learnt-greedy"])
def test_that_shipped_weights_give_the_dense_forward_s_log_probabilities_and_actions(name: str) -> None:
    # Fixture: a shipped checkpoint as the planner loads it, and real observations with padding
    net, cfg, _ = load_policy(WEIGHTS_DIR / name / "policy.pt")
    batch, _, _, _, _ = _episode_batches()
    if not cfg.use_headings:
        batch["action_mask"] = greedy_mask(batch["action_mask"], batch["neighbor_best_headings"].shape[2])
    sizes = (~batch["node_padding_mask"]).sum(1)
    assert int(sizes.min()) < int(sizes.max()) and batch["node_inputs"].shape[0] >= 12
    # Test
    with torch.inference_mode():
        new = net({k: v for k, v in batch.items() if k != "edge_mask"})
        old = dense_policy(net, batch)
        one = net(obs_to_tensors({k: v[0].numpy() for k, v in batch.items() if k != "neighbours"}))
    # Assert: the same log-probabilities of the valid actions, the same greedy actions
    valid = batch["action_mask"]
    assert torch.allclose(new[valid], old[valid], atol=1e-5, rtol=0)
    assert torch.equal(new.argmax(dim=1), old.argmax(dim=1))
    assert float(new[~valid].max()) < -1e7 and float(old[~valid].max()) < -1e7
    # and the padded observation format (a dense edge_mask, no neighbour lists) gives the same as well
    assert torch.allclose(one[0][valid[0]], old[0][valid[0]], atol=1e-5, rtol=0)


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


def test_that_the_critic_and_both_networks_gradients_equal_the_dense_forward_s() -> None:
    # Fixture: fresh networks of the shipped size, real policy and privileged batches
    torch.manual_seed(3)
    cfg = NetConfig(dim=64, layers=4)
    policy, critic = cfg.policy(), QNet(7, cfg.dim, cfg.layers, cfg.heads)
    pb, qb, team, nxt, own = _episode_batches()
    labels = torch.tensor([int(np.flatnonzero(m)[-1]) for m in pb["action_mask"].numpy()])
    heads, mask = pb["neighbor_best_headings"], pb["action_mask"]
    # Test: the loss of each network and its gradients, new and dense
    grads = []
    for run in (lambda: (policy(pb), critic(qb, heads, mask, team, nxt, own)),
                lambda: (dense_policy(policy, pb), dense_q(critic, qb, heads, mask, team, nxt, own))):
        policy.zero_grad()
        critic.zero_grad()
        logp, q = run()
        (torch.nn.functional.nll_loss(logp, labels) + (q**2).mean()).backward()
        grads.append((logp.detach(), q.detach(), [p.grad.clone() for p in (*policy.parameters(), *critic.parameters())
                                                  if p.grad is not None]))
    # Assert
    (lp_new, q_new, g_new), (lp_old, q_old, g_old) = grads
    assert torch.allclose(lp_new[mask], lp_old[mask], atol=1e-5, rtol=0)
    assert torch.allclose(q_new, q_old, atol=1e-5, rtol=0) and float(q_old.abs().max()) > 1e-2
    assert len(g_new) == len(g_old) == sum(1 for _ in (*policy.parameters(), *critic.parameters()))
    for a, b in zip(g_new, g_old, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)
