"""The lockstep exploration world as a PettingZoo `ParallelEnv`, for RL code written against PettingZoo.

Our own trainer (`services/trainer/`) does not step through it: it drives the same step function directly, with
batched policy calls. The env is the public contract for other training code (it passes PettingZoo's own API and
seed tests) and gives the same transitions and rewards.

Each agent's action is a flat index into its pruned action space (neighbour slot x heading candidate, see
`shared.world.actions`); its observation is the padded policy view plus `action_mask`, and, with
`privileged=True`, the critic's ground-truth view under the key "privileged".

Reward: `shared.sim.rewards.step_rewards` (docs/protocol.md §11, bugs fixed and recorded there).
The env is driven from outside (reset/step), but each step goes through the shared `shared.sim.loop.apply_step`,
the same step the benchmark and the trainer use.
Termination: success (explored > 99 %) or no frontier left; truncation: the step limit.
An invalid action (masked, or out of range) is replaced by the agent's lowest valid action and counted in
`invalid_actions` and in the agent's info; it never raises.
"""

from __future__ import annotations

import functools
from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from shared.sim.loop import apply_step
from shared.world.actions import ActionSet
from shared.world.cells import FREE, OCCUPIED
from shared.world.config import WorldConfig
from shared.world.headings import N_BINS
from shared.world.maps import GridMap
from shared.world.mapspec import MapSource
from shared.world.observation import NODE_DIM, PRIVILEGED_NODE_DIM
from shared.world.world import ExplorationWorld

_MASK_KEYS = ("node_padding_mask", "edge_mask", "edge_padding_mask")


class ExplorationEnv(ParallelEnv):
    """Multi-agent exploration on reference-format maps.

    Args:
        maps: Map sources to draw episodes from (uniformly, with the reset seed), or loaded `GridMap`s.
        n_agents: Team size.
        cfg: World settings; training normally uses `initial_heading="random"`.
        privileged: Add the critic's ground-truth view to every observation.
        render_mode: None or "rgb_array".
    """

    metadata: ClassVar[dict[str, Any]] = {"name": "marvel_explore_v0", "render_modes": ["rgb_array"],
                                          "is_parallelizable": True}

    def __init__(self, maps: list[MapSource] | list[GridMap], n_agents: int = 4, cfg: WorldConfig | None = None,
                 privileged: bool = False, render_mode: str | None = None) -> None:
        if not maps:
            raise ValueError("need at least one map")
        self.maps: list[MapSource | GridMap] = list(maps)
        self.n_agents = int(n_agents)
        self.cfg = cfg or WorldConfig(initial_heading="random")
        self.privileged = privileged
        self.render_mode = render_mode
        self.possible_agents = [f"agent_{i}" for i in range(self.n_agents)]
        self.agents: list[str] = []
        self.world: ExplorationWorld | None = None
        self.invalid_actions = 0
        self._actions: list[ActionSet] = []
        self._rng = np.random.default_rng()
        self._cache: dict[int, GridMap] = {}

    # ------------------------------------------------------------------ spaces
    @functools.cache  # noqa: B019 - one space object per agent, as the API test demands
    def observation_space(self, agent: str) -> spaces.Dict:
        """Padded policy observation (+ privileged view) of one agent."""
        c = self.cfg
        p, k, nc = c.node_padding, c.k_size, c.n_heading_candidates
        obs = _graph_spaces(p, k, NODE_DIM)
        obs["neighbor_best_headings"] = spaces.Box(0, 1, (k, nc, N_BINS), np.float32)
        obs["action_mask"] = spaces.Box(0, 1, (k * nc,), np.int8)
        obs["candidate_headings_deg"] = spaces.Box(0, 360, (k, nc), np.float32)
        if self.privileged:
            priv = _graph_spaces(p, k, PRIVILEGED_NODE_DIM)
            priv["all_agent_indices"] = spaces.Box(0, p - 1, (self.n_agents,), np.int64)
            obs["privileged"] = spaces.Dict(priv)
        return spaces.Dict(obs)

    @functools.cache  # noqa: B019 - one space object per agent, as the API test demands
    def action_space(self, agent: str) -> spaces.Discrete:
        """Flat pruned action: slot * candidates + candidate."""
        return spaces.Discrete(self.cfg.k_size * self.cfg.n_heading_candidates)

    # ------------------------------------------------------------------ episode
    def _map(self, index: int) -> GridMap:
        m = self.maps[index]
        if isinstance(m, GridMap):
            return m
        if index not in self._cache:
            if len(self._cache) > 64:
                self._cache.clear()
            self._cache[index] = m.load()
        return self._cache[index]

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[dict[str, Any], dict[str, dict[str, Any]]]:
        """Start an episode on a map drawn with the seed (or `options["map_index"]`)."""
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        options = options or {}
        index = int(options["map_index"]) if "map_index" in options else int(self._rng.integers(len(self.maps)))
        episode_seed = int(self._rng.integers(2**31 - 1))
        self.world = ExplorationWorld(self._map(index), self.n_agents, self.cfg, episode_seed)
        self.agents = list(self.possible_agents)
        self.invalid_actions = 0
        obs = self._observe()
        infos = {a: {"explored_rate": self.world.metrics.explored_rate, "map": self.world.grid.name}
                 for a in self.agents}
        return obs, infos

    def _observe(self) -> dict[str, Any]:
        w = self.world
        assert w is not None
        out: dict[str, Any] = {}
        self._actions = []
        for i, name in enumerate(self.possible_agents):
            obs, acts = w.observe(i, pad=True)
            self._actions.append(acts)
            entry: dict[str, Any] = dict(obs)  # arrays, and the privileged view as a nested dict
            if self.privileged:
                entry["privileged"] = _int8_masks(w.observe_privileged(i, obs))
            out[name] = _int8_masks(entry)
        return out

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        """Apply one action per live agent (missing agents take their lowest valid action)."""
        w = self.world
        if w is None or not self.agents:
            raise RuntimeError("step() before reset() or after the episode ended")
        decisions, invalid = [], []
        for i, name in enumerate(self.possible_agents):
            acts = self._actions[i]
            raw = actions.get(name)
            a = -1 if raw is None else int(raw)
            ok = 0 <= a < len(acts.mask) and bool(acts.mask[a])
            if not ok:
                self.invalid_actions += 1
                a = acts.first_valid()
            invalid.append(not ok)
            decisions.append(acts.decode(a))
        out = apply_step(w, decisions)
        info, terminated, truncated = out.info, out.terminated, out.truncated
        names = list(self.possible_agents)
        rewards = {n: float(out.rewards[i]) for i, n in enumerate(names)}
        infos = {n: {"explored_rate": info.explored_rate, "invalid_action": invalid[i],
                     "redirected": bool(info.redirected[i])} for i, n in enumerate(names)}
        obs = self._observe()
        terms = dict.fromkeys(names, terminated)
        truncs = dict.fromkeys(names, truncated)
        if info.done:
            self.agents = []
        return obs, rewards, terms, truncs, infos

    def render(self) -> np.ndarray | None:
        """RGB picture of the belief (grey unknown, white free, black occupied) with agents in red."""
        if self.render_mode != "rgb_array" or self.world is None:
            return None
        b = self.world.belief.belief
        img = np.full((*b.shape, 3), 160, dtype=np.uint8)
        img[b == FREE] = 255
        img[b == OCCUPIED] = 40
        for x, y in self.world.graph.xy[self.world.nodes]:
            img[max(y - 2, 0) : y + 3, max(x - 2, 0) : x + 3] = (220, 30, 30)
        return img

    def close(self) -> None:
        """Drop the world."""
        self.world = None


def _graph_spaces(p: int, k: int, node_dim: int) -> dict[str, spaces.Space]:
    """Spaces of the graph tensors both views share (P padded nodes, K neighbour slots)."""
    big = np.float32(1e6)
    return {
        "node_inputs": spaces.Box(-big, big, (p, node_dim), np.float32),
        "node_padding_mask": spaces.Box(0, 1, (p,), np.int8),
        "edge_mask": spaces.Box(0, 1, (p, p), np.int8),
        "current_index": spaces.Box(0, p - 1, (1,), np.int64),
        "current_edge": spaces.Box(0, p - 1, (k,), np.int64),
        "edge_padding_mask": spaces.Box(0, 1, (k,), np.int8),
        "frontier_distribution": spaces.Box(0, big, (p, N_BINS), np.float32),
        "heading_visited": spaces.Box(0, 1, (p, N_BINS), np.float32),
    }


def _int8_masks(obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    for key in _MASK_KEYS:
        if key in obs:
            obs[key] = obs[key].astype(np.int8)
    return obs
