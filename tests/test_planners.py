"""The planner contract and the nearest-frontier planner."""

from __future__ import annotations

import pytest

from shared.errors import UnknownPlanner
from shared.eval.episode import run_episode
from shared.planning.protocol import Planner
from shared.planning.registry import make_planner, planner_names
from shared.world.config import WorldConfig
from shared.world.mapgen import generate_map
from shared.world.view import Decision
from shared.world.world import ExplorationWorld


def test_that_every_registered_planner_implements_the_protocol() -> None:
    from shared.errors import SwarmError
    from shared.policy.settings import WEIGHTS_DIR

    for name in planner_names():
        if name in ("marvel", "learnt-greedy") and not (WEIGHTS_DIR / name / "policy.pt").is_file():
            with pytest.raises(SwarmError, match="no policy weights"):
                make_planner(name)
            continue
        p = make_planner(name)
        assert isinstance(p, Planner) and p.name == name


def test_that_an_unknown_planner_name_lists_the_known_ones() -> None:
    with pytest.raises(UnknownPlanner, match="nearest"):
        make_planner("no-such-planner")


@pytest.mark.parametrize(("n_agents", "max_steps"), [(1, 400), (2, 128), (4, 128)])
def test_that_nearest_explores_a_generated_map(n_agents: int, max_steps: int) -> None:
    # one agent needs more than the protocol's 128 steps for a 100 m map
    m, _ = run_episode(generate_map(1), make_planner("nearest"), n_agents, WorldConfig(max_steps=max_steps), seed=3)
    assert m.success and m.end_reason == "explored" and m.steps < max_steps


def test_that_nearest_does_not_send_two_agents_to_the_same_goal() -> None:
    w = ExplorationWorld(generate_map(2), 4, seed=0)
    p = make_planner("nearest")
    claims: dict[int, Decision] = {}
    for i in range(4):
        claims[i] = p.plan(w.view(i, claims))
    goals = [d.goal_node for d in claims.values()]
    assert len(set(goals)) == len(goals)
    for i, d in claims.items():
        assert d.target_node in w.graph.neighbours(int(w.nodes[i]))
