"""Typed configuration of `marvel train`, loaded from a TOML file; every field is documented here.

Defaults follow the reference (docs/protocol.md §12) where the machine allows; the recorded exceptions are the
network size (64 wide, 4 layers instead of 128 and 6, so that training fits two CPU cores) and the imitation phase
that the reference does not have.
"""

from __future__ import annotations

import dataclasses
import tomllib
import typing
from dataclasses import field
from pathlib import Path
from typing import Annotated, Any, Literal

import pydantic
from pydantic import ConfigDict, Field, Strict, TypeAdapter, ValidationError, field_validator

from shared.errors import ConfigError, SwarmError
from shared.policy.checkpoint import NetConfig
from shared.world.config import WorldConfig

# Every section is a frozen pydantic dataclass: validated on construction (also by `dataclasses.replace`), and
# still a dataclass, so `dataclasses.replace` and `dataclasses.asdict` keep working on the configuration.
_SECTION = ConfigDict(extra="forbid", allow_inf_nan=False)

# Strict-ish field types: ints must be ints (not floats or booleans), floats accept ints, strings must be strings.
Count = Annotated[int, Strict(), Field(ge=0)]
Positive = Annotated[int, Strict(), Field(ge=1)]
Float = Annotated[float, Strict()]
NonNegative = Annotated[float, Strict(), Field(ge=0)]
Rate = Annotated[float, Strict(), Field(gt=0)]
Probability = Annotated[float, Strict(), Field(ge=0, le=1)]
Degrees = Annotated[float, Strict(), Field(ge=1, le=360)]
Text = Annotated[str, Strict()]
Flag = Annotated[bool, Strict()]


@pydantic.dataclasses.dataclass(frozen=True, config=_SECTION)
class RunConfig:
    """Where and how the run is kept."""

    out: Text = "runs/train/marvel"
    """Folder of checkpoints, TensorBoard logs and the learning curve."""
    name: Text = "marvel"
    """Policy name: `marvel` or `learnt-greedy` (the weights are exported to policy_weights/<name>/)."""
    seed: Count = 0
    """Seeds episodes, sampling and network initialisation."""
    torch_threads: Positive = 1
    """Threads of the learner process (rollout workers always use one)."""
    checkpoint_every: Positive = 20
    """Episodes between checkpoints (also written at the end of each phase)."""
    export: Flag = False
    """Copy the policy to policy_weights/<name>/policy.pt at the end of the run."""
    export_checkpoint: Literal["final", "best"] = "final"
    """Which policy `export` ships: the final one, or the best validation point's (highest success rate, then the
    shortest validation trajectory). The validation maps are `validation.maps`' first `n_maps`."""
    device: Literal["auto", "cpu", "cuda"] = "cpu"
    """Where the learner's networks and batches live: `cuda` (refused where torch sees no CUDA device), `cpu`, or
    `auto` (CUDA where there is one). Rollout workers and validation always run on the CPU with a copy of the
    weights; exported weights are CPU tensors, and a checkpoint is read onto the CPU first, so a run written on
    a GPU machine resumes on a CPU-only one and back."""
    nice: Count = 10
    """Raise the process niceness by this much (rollout workers inherit it): training is a batch job and must
    not delay the swarm services that may share the machine. 0 keeps the priority."""


@pydantic.dataclasses.dataclass(frozen=True, config=_SECTION)
class EnvConfig:
    """The training world."""

    maps: Text = "../shared/maps/marvel_train[:3600]"
    """Training maps: a folder of reference PNGs (`DIR[A:B]` for a slice of it) or generated:N. The default
    leaves the last 200 training maps for validation."""
    fallback_maps: Text = "generated:2000"
    """Maps to use where `maps` does not exist (for example on a user's machine without ../shared)."""
    n_agents: Positive = 4
    """Team size."""
    fov_deg: Degrees = WorldConfig.fov_deg
    """Field of view [deg]."""
    range_m: Rate = WorldConfig.range_m
    """Sensor range [m]."""
    max_steps: Positive = 128
    """Decision steps per episode."""


@pydantic.dataclasses.dataclass(frozen=True, config=_SECTION)
class ImitationConfig:
    """DAgger-style behaviour cloning from the `explorer` teacher."""

    episodes: Count = 60
    """Episodes in this phase (0 skips it)."""
    beta_start: Probability = 1.0
    """Probability that the teacher's action is executed, at the start (1 = pure behaviour cloning)."""
    beta_end: Probability = 0.0
    """... at the end of the phase (linear decay; below 1 the student's own mistakes are visited and labelled)."""
    dataset_size: Positive = 40000
    """Labelled decisions kept (oldest dropped first)."""
    batch_size: Positive = 64
    """Decisions per gradient step."""
    updates_per_episode: Count = 16
    """Gradient steps after each episode."""
    lr: Rate = 1e-3
    """Adam learning rate."""
    teacher: Text = "explorer"
    """Teacher planner spec."""


@pydantic.dataclasses.dataclass(frozen=True, config=_SECTION)
class SACConfig:
    """Discrete soft actor-critic with the privileged attentive critic (docs/protocol.md §12)."""

    episodes: Count = 0
    """Episodes in this phase (0 skips it)."""
    lr_policy: Rate = 1e-5
    """Policy learning rate."""
    lr_q: Rate = 1e-5
    """Critic learning rate."""
    lr_alpha: Rate = 1e-4
    """Temperature learning rate."""
    log_alpha_init: Float = -2.0
    """Initial log temperature."""
    target_entropy_scale: NonNegative = 0.05
    """Target entropy = scale * log(number of valid actions averaged over the batch), not of K_SIZE
    (docs/protocol.md §14.18)."""
    gamma: Probability = 1.0
    """Discount (the reference is undiscounted over 128-step episodes)."""
    batch_size: Positive = 64
    """Transitions per update."""
    replay_size: Positive = 10000
    """Replay buffer capacity (transitions)."""
    min_replay: Count = 2000
    """Updates start once the buffer holds this many transitions."""
    updates_per_episode: Count = 4
    """Gradient iterations after each episode."""
    target_every: Positive = 64
    """Hard copy of the target critics every this many iterations."""
    critic_warmup: Count = 0
    """The first this many iterations train only the critics (policy and temperature frozen), so the policy's first
    SAC gradients come from a critic that has seen the imitation policy's returns rather than from random Q values."""
    grad_clip_policy: Rate = 100.0
    """Gradient-norm clip of the policy."""
    grad_clip_q: Rate = 20000.0
    """Gradient-norm clip of the critics."""


@pydantic.dataclasses.dataclass(frozen=True, config=_SECTION)
class ValidationConfig:
    """Greedy evaluation points of the learning curve."""

    maps: Text = "../shared/maps/marvel_train[3600:]"
    """Validation maps for model selection (the first `n_maps` are used): by default the last 200 training-set
    maps, which the default training maps leave out, so that neither training nor model selection sees the
    benchmark maps (`marvel_val`). The trainer refuses validation maps that are also training maps."""
    fallback_maps: Text = "generated:5000-5023"
    """Used where `maps` does not exist (disjoint from the training fallback's seeds 0-1999)."""
    n_maps: Positive = 24
    """Maps per evaluation."""
    every: Positive = 20
    """Episodes between evaluations."""


@pydantic.dataclasses.dataclass(frozen=True, config=_SECTION)
class TrainConfig:
    """A whole training run: imitation, then SAC fine-tuning, from one command."""

    run: RunConfig = field(default_factory=RunConfig)
    net: NetConfig = field(default_factory=lambda: NetConfig(dim=64, layers=4, heads=4))
    env: EnvConfig = field(default_factory=EnvConfig)
    imitation: ImitationConfig = field(default_factory=ImitationConfig)
    sac: SACConfig = field(default_factory=SACConfig)
    validation: ValidationConfig = field(default_factory=ValidationConfig)
    workers: Positive = 1
    """Rollout worker processes (one torch thread each)."""
    ray_address: Text | None = None
    """Run rollout workers on an existing Ray cluster instead of local processes."""

    @field_validator("net")
    @classmethod
    def _heads_divide_width(cls, net: NetConfig) -> NetConfig:
        """The attention heads split the width evenly."""
        if net.dim % net.heads:
            raise ValueError(f"dim {net.dim} is not a multiple of heads {net.heads}")
        return net


_TRAIN_CONFIG = TypeAdapter(TrainConfig)


def _describe(error: Any, where: str, root: type) -> str:
    """One pydantic error as `where: field.path: message, got value` (`root`: the config class validated)."""
    loc = ".".join(str(part) for part in error["loc"]) or "(top level)"
    msg = error["msg"]
    if error["type"] == "value_error":
        msg = str(error["ctx"]["error"])
    elif error["type"] == "unexpected_keyword_argument":
        known = _known_fields(root, error["loc"][:-1])
        msg = f"unknown field (known: {', '.join(known)})"
    value = repr(error.get("input"))
    if len(value) > 80:
        value = value[:77] + "..."
    return f"{where}: {loc}: {msg}, got {value}"


def _known_fields(root: type, section: tuple[Any, ...]) -> list[str]:
    """The field names of the section at `section` (a path of field names from the config class `root`)."""
    cls: Any = root
    for name in section:
        cls = typing.get_type_hints(cls).get(name)
        if not dataclasses.is_dataclass(cls):
            return []
    return [f.name for f in dataclasses.fields(cls)]


C = typing.TypeVar("C")


def validate_sections(adapter: TypeAdapter[C], defaults: C, data: dict[str, Any], where: str) -> C:
    """A config from parsed TOML `data` over `defaults` (a section table given in part keeps the other fields of
    the default's section), checked by `adapter` (every configuration file of the trainers goes through here).

    Raises:
        ConfigError: naming `where`, the field and the value, for an unknown section or field, a wrong type or a
            value out of its range.
    """
    merged = dataclasses.asdict(defaults)  # type: ignore[call-overload]
    for key, value in data.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = {**merged[key], **value}
        else:
            merged[key] = value
    try:
        return adapter.validate_python(merged)
    except ValidationError as exc:
        raise ConfigError("; ".join(_describe(e, where, type(defaults)) for e in exc.errors())) from None


def load_config(path: str | Path | None) -> TrainConfig:
    """A TrainConfig from a TOML file (missing fields keep their defaults); None gives the defaults.

    Raises:
        SwarmError: unreadable file; ConfigError (a SwarmError) naming the file, the field and the value for an
            unknown section or field, a wrong type or a value out of its range.
    """
    if path is None:
        return TrainConfig()
    # for `net`, a table given in part keeps the trainer's 64-wide default rather than NetConfig's own
    return validate_sections(_TRAIN_CONFIG, TrainConfig(), read_toml(path), Path(path).name)


def read_toml(path: str | Path) -> dict[str, Any]:
    """A configuration file's tables.

    Raises:
        SwarmError: the file cannot be read or is not TOML (named, with why).
    """
    p = Path(path)
    try:
        return tomllib.loads(p.read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise SwarmError(f"{p}: cannot read config ({exc})") from exc
