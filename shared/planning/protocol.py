"""The planner contract: one agent's view of the shared world in, one viewpoint (node + heading) out.

Every planner (classical, clairvoyant or learned) implements `Planner`. The same contract serves the lockstep
benchmark, where teammates decide one after the other on the same pre-step state and `claims` holds the decisions
already taken this round, and the asynchronous planner service, where `claims` holds the teammates' latest intents.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol, runtime_checkable

if TYPE_CHECKING:
    from shared.world.config import WorldConfig
    from shared.world.view import AgentView, Decision


@runtime_checkable
class Planner(Protocol):
    """A planner: `reset` once per episode, then `plan` for every decision of every agent.

    A planner may also offer `plan_team(views) -> list[Decision]` to decide for agents that decide together in one
    call (the learned policies batch their forward passes this way); the lockstep runner then uses it.
    """

    name: str
    needs_ground_truth: bool

    def reset(self, n_agents: int, cfg: WorldConfig, seed: int) -> None:
        """Start a new episode."""

    def plan(self, view: AgentView) -> Decision:
        """Choose the next viewpoint of `view.agent_id`."""
