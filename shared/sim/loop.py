"""The one lockstep episode loop over `ExplorationWorld`, shared by the benchmark, the trainer and the env.

* `apply_step` turns a team's decisions into one world step and its outcome (rewards, termination); every
  caller steps the world through it.
* `run_loop` drives an episode to its end: `while not world.done: step(decide(world))`, with an optional per-step
  hook. A `TeamDecider` chooses the decisions of the whole team from the world's pre-step state.
* `PlannerDecider` is the decider of any `Planner`: agents decide in id order with `claims` (`plan_in_order`), or
  the whole team in one batched `plan_team(views)` call; planner time is recorded in `metrics.decision_ms`.

The PettingZoo env (`shared.sim.env`) stays driven from outside and uses `apply_step` alone.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from shared.planning.protocol import Planner
from shared.sim.rewards import step_rewards
from shared.world.maps import GridMap
from shared.world.metrics import EpisodeMetrics
from shared.world.view import AgentView, Decision
from shared.world.world import ExplorationWorld, StepInfo


@dataclass(frozen=True)
class StepOutcome:
    """One step of the world and what it means for learning.

    Attributes:
        info: What the world returned for the step.
        rewards: (n_agents,) rewards of the step (`shared.sim.rewards.step_rewards`).
        team_nodes: (n_agents,) node of every agent before the step.
        terminated: The episode ended with this step by success or with no frontier left.
        truncated: The episode ended with this step at the step limit.
    """

    info: StepInfo
    rewards: np.ndarray
    team_nodes: np.ndarray
    terminated: bool
    truncated: bool


class TeamDecider(Protocol):
    """Chooses one decision per agent, in agent order, from the world's pre-step state."""

    def __call__(self, world: ExplorationWorld) -> list[Decision]:
        """The team's decisions for the next step."""
        ...


StepHook = Callable[[ExplorationWorld, StepOutcome], None]
"""Called after every step with the world (already stepped) and the step's outcome."""


def apply_step(world: ExplorationWorld, decisions: list[Decision]) -> StepOutcome:
    """Advance `world` by one step with the team's decisions and return the outcome (rewards with `world.cfg`)."""
    team = world.nodes.copy()
    info = world.step(decisions)
    rewards = step_rewards(info, world.cfg, world.metrics.success)
    terminated = info.done and world.metrics.end_reason != "max_steps"
    truncated = info.done and not terminated
    return StepOutcome(info=info, rewards=rewards, team_nodes=team, terminated=terminated, truncated=truncated)


def run_loop(world: ExplorationWorld, decide: TeamDecider, on_step: StepHook | None = None) -> EpisodeMetrics:
    """Play `world` to its end: each step the team decides, the world steps (`apply_step`), then `on_step` runs."""
    while not world.done:
        outcome = apply_step(world, decide(world))
        if on_step is not None:
            on_step(world, outcome)
    return world.metrics


def plan_in_order(world: ExplorationWorld, planner: Planner, oracle_map: GridMap | None = None,
                  decision_ms: list[float] | None = None) -> list[Decision]:
    """Agents decide in id order on the same pre-step state, each seeing the decisions before it in `claims`.

    Args:
        world: The world before the step.
        planner: Plans every agent (`planner.plan`).
        oracle_map: Given to every view as `oracle_map` (None for planners without `needs_ground_truth`).
        decision_ms: If given, the planner time of every decision is appended to it [ms].
    """
    claims: dict[int, Decision] = {}
    for i in range(world.n_agents):
        view = world.view(i, claims)
        view.oracle_map = oracle_map
        t0 = time.perf_counter()
        claims[i] = planner.plan(view)
        if decision_ms is not None:
            decision_ms.append((time.perf_counter() - t0) * 1e3)
    return [claims[i] for i in range(world.n_agents)]


class PlannerDecider:
    """The `TeamDecider` of a planner, recording planner time per decision in `world.metrics.decision_ms`.

    A planner with a `plan_team(views)` method decides for the whole team in one call (its time is shared equally
    among the agents); any other decides agent by agent with `plan_in_order`.

    Args:
        planner: Any `Planner`, already reset for the episode.
        oracle_map: The ground truth, for planners that declare `needs_ground_truth` (sequential planning only).
    """

    def __init__(self, planner: Planner, oracle_map: GridMap | None = None) -> None:
        self.planner = planner
        self.oracle_map = oracle_map
        self._team: Callable[[list[AgentView]], list[Decision]] | None = getattr(planner, "plan_team", None)

    def __call__(self, world: ExplorationWorld) -> list[Decision]:
        """The team's decisions for the next step."""
        decision_ms = world.metrics.decision_ms
        if self._team is None:
            return plan_in_order(world, self.planner, self.oracle_map, decision_ms)
        n = world.n_agents
        views = [world.view(i) for i in range(n)]
        t0 = time.perf_counter()
        decisions = self._team(views)
        per_agent = (time.perf_counter() - t0) * 1e3 / n
        decision_ms.extend([per_agent] * n)
        return decisions
