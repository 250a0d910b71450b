"""The PettingZoo environment: API checker, seed checker, determinism, invalid actions, rewards."""

from __future__ import annotations

import numpy as np
from pettingzoo.test import parallel_api_test
from pettingzoo.test.seed_test import parallel_seed_test

from shared.sim.env import ExplorationEnv
from shared.world.mapspec import resolve_maps

MAPS = resolve_maps("generated:3")


def test_that_the_env_passes_the_parallel_api_test() -> None:
    parallel_api_test(ExplorationEnv(MAPS, n_agents=3, privileged=True), num_cycles=40)


def test_that_the_env_passes_the_parallel_seed_test() -> None:
    parallel_seed_test(lambda: ExplorationEnv(MAPS, n_agents=2), num_cycles=25)


def test_that_the_same_seed_and_actions_give_identical_observations() -> None:
    def roll(seed: int) -> list[np.ndarray]:
        env = ExplorationEnv(MAPS, n_agents=2)
        obs, _ = env.reset(seed=seed)
        out = [obs["agent_0"]["node_inputs"].copy()]
        for _ in range(6):
            acts = {a: int(np.flatnonzero(obs[a]["action_mask"])[-1]) for a in env.agents}
            obs, *_ = env.step(acts)
            out.append(obs["agent_1"]["node_inputs"].copy())
        return out

    a, b, c = roll(3), roll(3), roll(4)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert not all(np.array_equal(x, y) for x, y in zip(a, c, strict=False))  # c is one step longer


def test_that_invalid_actions_are_replaced_and_counted_without_raising() -> None:
    env = ExplorationEnv(MAPS, n_agents=2)
    obs, _ = env.reset(seed=0)
    masked = int(np.flatnonzero(obs["agent_0"]["action_mask"] == 0)[0])
    _, rewards, _, _, infos = env.step({"agent_0": masked, "agent_1": 10_000})
    assert env.invalid_actions == 2
    assert infos["agent_0"]["invalid_action"] and infos["agent_1"]["invalid_action"]
    assert all(np.isfinite(r) for r in rewards.values())


def test_that_an_episode_ends_with_all_agents_done_and_a_success_bonus() -> None:
    env = ExplorationEnv(resolve_maps("generated:1"), n_agents=4)
    env.reset(seed=1)
    from shared.planning.registry import make_planner

    planner = make_planner("nearest")
    planner.reset(4, env.cfg, 0)
    last = {}
    steps = 0
    while env.agents:
        w = env.world
        claims = {}
        for i in range(4):
            claims[i] = planner.plan(w.view(i, claims))
        acts = {}
        for i, name in enumerate(env.possible_agents):
            d = claims[i]
            ae = env._actions[i]
            slot = int(np.flatnonzero(ae.current_edge[: ae.n_real] == d.target_node)[0])
            acts[name] = slot * ae.n_candidates
        _, last, terms, truncs, _ = env.step(acts)
        steps += 1
    assert env.world.metrics.success and all(terms.values()) and not any(truncs.values())
    assert min(last.values()) > 8.0  # the +10 success bonus lands on the final step


def test_that_observations_lie_in_the_declared_spaces() -> None:
    env = ExplorationEnv(MAPS, n_agents=2, privileged=True)
    obs, _ = env.reset(seed=5)
    for _ in range(3):
        for a in env.agents:
            assert env.observation_space(a).contains(obs[a])
        obs, *_ = env.step({a: int(np.flatnonzero(obs[a]["action_mask"])[0]) for a in env.agents})
