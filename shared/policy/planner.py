"""Planners backed by a trained policy: `marvel` (heading-aware) and `learnt-greedy` (neighbour only, heading
greedy). Both run the policy greedily (argmax) on the unpadded observation, on one CPU thread.
"""

from __future__ import annotations

import numpy as np
import torch

from shared.policy.checkpoint import load_policy
from shared.policy.records import action_record, collate, policy_record
from shared.policy.settings import LearnedSettings
from shared.world.config import WorldConfig
from shared.world.observation import policy_observation
from shared.world.view import AgentView, Decision


def greedy_mask(action_mask: torch.Tensor, n_candidates: int) -> torch.Tensor:
    """Keep only the first heading candidate (the best heading) of every slot: the Learnt-Greedy action space."""
    m = action_mask.clone().reshape(*action_mask.shape[:-1], -1, n_candidates)
    m[..., 1:] = False
    return m.reshape(action_mask.shape)


class LearnedPlanner:
    """Greedy execution of a trained graph-attention policy."""

    needs_ground_truth = False

    def __init__(self, name: str, settings: LearnedSettings | None = None) -> None:
        self.name = name
        self.settings = settings or LearnedSettings()
        self.net, self.net_cfg, self.meta = load_policy(self.settings.weights_path(name))
        self._rng = torch.Generator().manual_seed(0)

    def reset(self, n_agents: int, cfg: WorldConfig, seed: int) -> None:
        """Seed the sampler (used only with `sample=True`)."""
        self._rng = torch.Generator().manual_seed(int(seed))

    def plan(self, view: AgentView) -> Decision:
        """One forward pass on the agent's observation; argmax over the valid actions."""
        return self.plan_team([view])[0]

    def plan_team(self, views: list[AgentView]) -> list[Decision]:
        """Decisions of agents that decide together, from one batched forward pass."""
        graphs, sets = [], []
        for v in views:
            obs, acts = policy_observation(v.graph, v.agent_id, v.team_nodes, v.dist_m, v.pred, pad=False)
            graphs.append(policy_record(v.graph, obs["node_inputs"], int(obs["current_index"][0])))
            sets.append(acts)
        batch = collate(graphs, [action_record(a) for a in sets], views[0].cfg, edge_mask=False)
        if not self.net_cfg.use_headings:
            batch["action_mask"] = greedy_mask(batch["action_mask"], sets[0].n_candidates)
        with torch.inference_mode():
            logp = self.net(batch)
        if self.settings.sample:
            chosen = torch.multinomial(torch.exp(logp), 1, generator=self._rng).squeeze(1).tolist()
        else:
            chosen = torch.argmax(logp, dim=1).tolist()
        out = []
        for choice, acts in zip(chosen, sets, strict=True):
            a = int(choice)
            if a >= len(acts.mask) or not acts.mask[a]:  # cannot happen with a valid mask; keep the contract
                a = int(np.flatnonzero(acts.mask)[0])
            out.append(acts.decode(a))
        return out
