"""Typed configuration of `marvel train`, loaded from a TOML file; every field is documented here.

Defaults follow the reference (marvel-reference.md §10) where the machine allows; the recorded exceptions are the
network size (64 wide, 4 layers instead of 128 and 6, so that training fits two CPU cores) and the imitation phase
that the reference does not have.
"""

from __future__ import annotations

import dataclasses
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from shared.errors import SwarmError
from shared.policy.checkpoint import NetConfig


@dataclass(frozen=True)
class RunConfig:
    """Where and how the run is kept."""

    out: str = "runs/train/marvel"
    """Folder of checkpoints, TensorBoard logs and the learning curve."""
    name: str = "marvel"
    """Policy name: `marvel` or `learnt-greedy` (the weights are exported to policy_weights/<name>/)."""
    seed: int = 0
    """Seeds episodes, sampling and network initialisation."""
    torch_threads: int = 1
    """Threads of the learner process (rollout workers always use one)."""
    checkpoint_every: int = 20
    """Episodes between checkpoints (also written at the end of each phase)."""
    export: bool = False
    """Copy the policy to policy_weights/<name>/policy.pt at the end of the run."""
    export_checkpoint: Literal["final", "best"] = "final"
    """Which policy `export` ships: the final one, or the best validation point's (highest success rate, then the
    shortest validation trajectory). The validation maps are `validation.maps`' first `n_maps`."""
    nice: int = 10
    """Raise the process niceness by this much (rollout workers inherit it): training is a batch job and must
    not delay the swarm services that may share the machine. 0 keeps the priority."""


@dataclass(frozen=True)
class EnvConfig:
    """The training world."""

    maps: str = "../shared/maps/marvel_train"
    """Training maps: a folder of reference PNGs or generated:N (used when the folder is missing)."""
    fallback_maps: str = "generated:2000"
    """Maps to use where `maps` does not exist (for example on a user's machine without ../shared)."""
    n_agents: int = 4
    """Team size."""
    fov_deg: float = 120.0
    """Field of view [deg]."""
    range_m: float = 10.0
    """Sensor range [m]."""
    max_steps: int = 128
    """Decision steps per episode."""


@dataclass(frozen=True)
class ImitationConfig:
    """DAgger-style behaviour cloning from the `explorer` teacher."""

    episodes: int = 60
    """Episodes in this phase (0 skips it)."""
    beta_start: float = 1.0
    """Probability that the teacher's action is executed, at the start (1 = pure behaviour cloning)."""
    beta_end: float = 0.0
    """... at the end of the phase (linear decay; below 1 the student's own mistakes are visited and labelled)."""
    dataset_size: int = 40000
    """Labelled decisions kept (oldest dropped first)."""
    batch_size: int = 64
    """Decisions per gradient step."""
    updates_per_episode: int = 16
    """Gradient steps after each episode."""
    lr: float = 1e-3
    """Adam learning rate."""
    teacher: str = "explorer"
    """Teacher planner spec."""


@dataclass(frozen=True)
class SACConfig:
    """Discrete soft actor-critic with the privileged attentive critic (reference §10)."""

    episodes: int = 0
    """Episodes in this phase (0 skips it)."""
    lr_policy: float = 1e-5
    """Policy learning rate."""
    lr_q: float = 1e-5
    """Critic learning rate."""
    lr_alpha: float = 1e-4
    """Temperature learning rate."""
    log_alpha_init: float = -2.0
    """Initial log temperature."""
    target_entropy_scale: float = 0.05
    """Target entropy = scale * log(number of valid actions averaged over the batch) (§12.17: not K_SIZE)."""
    gamma: float = 1.0
    """Discount (the reference is undiscounted over 128-step episodes)."""
    batch_size: int = 64
    """Transitions per update."""
    replay_size: int = 10000
    """Replay buffer capacity (transitions)."""
    min_replay: int = 2000
    """Updates start once the buffer holds this many transitions."""
    updates_per_episode: int = 4
    """Gradient iterations after each episode."""
    target_every: int = 64
    """Hard copy of the target critics every this many iterations."""
    critic_warmup: int = 0
    """The first this many iterations train only the critics (policy and temperature frozen), so the policy's first
    SAC gradients come from a critic that has seen the imitation policy's returns rather than from random Q values."""
    grad_clip_policy: float = 100.0
    """Gradient-norm clip of the policy."""
    grad_clip_q: float = 20000.0
    """Gradient-norm clip of the critics."""


@dataclass(frozen=True)
class ValidationConfig:
    """Greedy evaluation points of the learning curve."""

    maps: str = "../shared/maps/marvel_val"
    """Validation maps (the first `n_maps` are used)."""
    fallback_maps: str = "generated:5000-5019"
    """Used where `maps` does not exist."""
    n_maps: int = 8
    """Maps per evaluation."""
    every: int = 20
    """Episodes between evaluations."""


@dataclass(frozen=True)
class TrainConfig:
    """A whole training run: imitation, then SAC fine-tuning, from one command."""

    run: RunConfig = field(default_factory=RunConfig)
    net: NetConfig = field(default_factory=lambda: NetConfig(dim=64, layers=4, heads=4))
    env: EnvConfig = field(default_factory=EnvConfig)
    imitation: ImitationConfig = field(default_factory=ImitationConfig)
    sac: SACConfig = field(default_factory=SACConfig)
    validation: ValidationConfig = field(default_factory=ValidationConfig)
    workers: int = 1
    """Rollout worker processes (one torch thread each)."""
    ray_address: str | None = None
    """Run rollout workers on an existing Ray cluster instead of local processes."""


def _build(cls: type, data: dict[str, Any], where: str) -> Any:
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - names
    if unknown:
        raise SwarmError(f"{where}: unknown field(s) {sorted(unknown)}; known: {sorted(names)}")
    values = {}
    for key, value in data.items():
        kind = hints[key]
        if dataclasses.is_dataclass(kind):
            if not isinstance(value, dict):
                raise SwarmError(f"{where}.{key}: expected a table")
            values[key] = _build(kind, value, f"{where}.{key}")
        elif typing.get_origin(kind) is Literal and value not in typing.get_args(kind):
            raise SwarmError(f"{where}.{key}: {value!r} is not one of {list(typing.get_args(kind))}")
        else:
            values[key] = value
    return cls(**values)


def load_config(path: str | Path | None) -> TrainConfig:
    """A TrainConfig from a TOML file (missing fields keep their defaults); None gives the defaults.

    Raises:
        SwarmError: unreadable file or unknown fields.
    """
    if path is None:
        return TrainConfig()
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise SwarmError(f"{p}: cannot read config ({exc})") from exc
    defaults = dataclasses.asdict(TrainConfig())
    for key, value in data.items():
        if isinstance(value, dict) and isinstance(defaults.get(key), dict):
            unknown = set(value) - set(defaults[key])
            if unknown:
                raise SwarmError(f"{p.name}.{key}: unknown field(s) {sorted(unknown)}; known: {sorted(defaults[key])}")
            defaults[key] = {**defaults[key], **value}
        else:
            defaults[key] = value
    return _build(TrainConfig, defaults, p.name)
