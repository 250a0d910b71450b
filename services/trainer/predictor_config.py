"""Typed configuration of the map-predictor training (`python -m services.trainer.predictor_train --config FILE`),
loaded from a TOML file and checked like `marvel train`'s (`services.trainer.config`): unknown sections or fields,
wrong types and out-of-range values are refused with the file, the field and the value; every field is
documented here.

Splits: training data come from `data.maps` (by default `marvel_train[:3600]`); model selection uses
`selection.maps` and the temperature is fitted on `selection.calibration_maps`, two disjoint parts of
`marvel_train[3600:]`. `marvel_val` is for the final tables only, and the trainer refuses a selection or calibration
map that is also a training map.
"""

from __future__ import annotations

from dataclasses import field
from pathlib import Path
from typing import Annotated, Any, Literal

import pydantic
from pydantic import Field, Strict, TypeAdapter, field_validator, model_validator

from services.trainer.config import (
    _SECTION,
    Count,
    Degrees,
    Flag,
    NonNegative,
    Positive,
    Probability,
    Rate,
    Text,
    read_toml,
    validate_sections,
)
from shared.policy.predictor import PredictorNetConfig

Planner = Literal["explorer", "nearest"]
TeamSize = Annotated[int, Strict(), Field(ge=1, le=16)]


@pydantic.dataclasses.dataclass(frozen=True, config=_SECTION)
class PredictorRunConfig:
    """Where and how the run is kept."""

    out: Text = "runs/train/predictor"
    """Folder of the checkpoint, the TensorBoard logs (`tb/`), the selection sets, the curve and the weights."""
    seed: Count = 0
    """Seeds the data episodes, the batches and the network initialisation."""
    torch_threads: Positive = 1
    """Threads of the training process (data workers use one each). On the 2-core machine, sharing it with a
    mission, a step (16 crops of 128 cells, the default network) took 119 ms with 1 thread and 630 ms with 2."""
    checkpoint_every: Positive = 200
    """Gradient steps between checkpoints (also written at the end)."""
    nice: Count = 10
    """Raise the process niceness by this much: training is a batch job. 0 keeps the priority."""
    export: Flag = False
    """Copy the weights (best selection point, calibrated) to `export_path` at the end of the run."""
    export_path: Text = "policy_weights/predictor/predictor.pt"
    """Where `export` writes the weights."""


@pydantic.dataclasses.dataclass(frozen=True, config=_SECTION)
class PredictorDataConfig:
    """The self-supervised data: beliefs from lockstep rollouts, labelled by the ground truth."""

    maps: Text = "../shared/maps/marvel_train[:3600]"
    """Training maps (a map specification, `shared.world.mapspec`)."""
    fallback_maps: Text = "generated:2000"
    """Used where `maps` does not exist."""
    folder: Text = ""
    """Dataset folder (chunks); empty: `<run.out>/data`. A folder of another run with the same settings may be
    shared; existing chunks are kept, so an interrupted generation resumes."""
    episodes: Positive = 400
    """Rollout episodes of the dataset."""
    episodes_per_chunk: Positive = 20
    """Episodes per chunk file (a chunk is the unit of resuming and of streaming)."""
    workers: Positive = 2
    """Processes generating chunks (one core each)."""
    planners: tuple[Planner, ...] = ("explorer", "nearest")
    """Planners of the rollouts (drawn uniformly per episode)."""
    agents: tuple[TeamSize, ...] = (2, 4, 8)
    """Team sizes (drawn uniformly per episode)."""
    fov_deg: tuple[Degrees, ...] = (90.0, 120.0, 180.0)
    """Fields of view [deg] (drawn uniformly per episode)."""
    range_m: tuple[Rate, ...] = (10.0, 12.0, 15.0)
    """Sensor ranges [m] (drawn uniformly per episode)."""
    coverages_per_episode: Positive = 8
    """Beliefs kept per episode, at explored-rate targets drawn uniformly in [coverage_min, coverage_max]."""
    coverage_min: Probability = 0.05
    """Lowest explored-rate target."""
    coverage_max: Probability = 0.97
    """Highest explored-rate target."""
    max_steps: Positive = 128
    """Decision steps before a data episode is cut."""

    @model_validator(mode="after")
    def _check(self) -> PredictorDataConfig:
        if not self.planners or not self.agents or not self.fov_deg or not self.range_m:
            raise ValueError("planners, agents, fov_deg and range_m must each name at least one value")
        if self.coverage_min > self.coverage_max:
            raise ValueError(f"coverage_min {self.coverage_min} is above coverage_max {self.coverage_max}")
        return self


@pydantic.dataclasses.dataclass(frozen=True, config=_SECTION)
class PredictorOptimConfig:
    """The gradient steps: BCE on the unknown cells, AdamW."""

    steps: Count = 3000
    """Gradient steps."""
    batch_size: Positive = 8
    """Beliefs per step."""
    lr: Rate = 2e-3
    """AdamW learning rate (cosine decay to 10 % of it over `steps`)."""
    weight_decay: NonNegative = 1e-4
    """AdamW weight decay."""
    grad_clip: Rate = 5.0
    """Gradient-norm clip."""
    crop_cells: Count = 0
    """Train on random square crops of this many cells per side (a multiple of `net.factor`; 0 = whole maps).
    The network is fully convolutional, so it predicts whole maps all the same, but crops teach it a wrong prior
    for unknown space far from anything known: with 128-cell crops (16 a batch, 2000 steps) the selection BCE was
    0.447 and the calibration error 0.114 (mid-range probabilities 10-30 points too high), with whole maps (8 a
    batch, 2000 steps, the same data) 0.331 and 0.020 (deploy/results/predictor/README.md)."""
    augment: Flag = True
    """Random rotations by 90 degrees and mirror images (the world has no preferred direction)."""
    batches_per_chunk: Positive = 8
    """Consecutive steps drawn from one chunk before the stream moves to the next (chunks in a new random order
    every pass)."""


@pydantic.dataclasses.dataclass(frozen=True, config=_SECTION)
class PredictorSelectionConfig:
    """Model selection and calibration maps, and the episodes that make their beliefs."""

    maps: Text = "../shared/maps/marvel_train[3600:3625]"
    """Model-selection maps (the best point by mean BCE is kept; the scores are in the curve and TensorBoard)."""
    fallback_maps: Text = "generated:5000-5024"
    """Used where `maps` does not exist."""
    calibration_maps: Text = "../shared/maps/marvel_train[3700:3725]"
    """Maps the temperature is fitted on (disjoint from `maps`)."""
    calibration_fallback_maps: Text = "generated:5100-5124"
    """Used where `calibration_maps` does not exist."""
    coverages: tuple[Probability, ...] = (0.25, 0.5, 0.75)
    """Explored rates at which each map's belief is scored."""
    planner: Planner = "explorer"
    """Planner of the selection episodes."""
    n_agents: TeamSize = 4
    """Team size of the selection episodes."""
    fov_deg: Degrees = 120.0
    """Field of view of the selection episodes [deg]."""
    range_m: Rate = 10.0
    """Sensor range of the selection episodes [m]."""
    every: Positive = 250
    """Gradient steps between selection evaluations (also at the start and the end)."""

    @field_validator("coverages")
    @classmethod
    def _sorted(cls, v: tuple[float, ...]) -> tuple[float, ...]:
        if not v or list(v) != sorted(v):
            raise ValueError("coverages must be a non-empty ascending list")
        return v


@pydantic.dataclasses.dataclass(frozen=True, config=_SECTION)
class PredictorConfig:
    """A whole predictor run: data, then training with selection, then calibration and export."""

    run: PredictorRunConfig = field(default_factory=PredictorRunConfig)
    data: PredictorDataConfig = field(default_factory=PredictorDataConfig)
    net: PredictorNetConfig = field(default_factory=PredictorNetConfig)
    optim: PredictorOptimConfig = field(default_factory=PredictorOptimConfig)
    selection: PredictorSelectionConfig = field(default_factory=PredictorSelectionConfig)

    @model_validator(mode="after")
    def _crop_fits_factor(self) -> PredictorConfig:
        if self.optim.crop_cells % self.net.factor:
            raise ValueError(f"optim.crop_cells {self.optim.crop_cells} is not a multiple of net.factor "
                             f"{self.net.factor}")
        return self


_ADAPTER = TypeAdapter(PredictorConfig)


def predictor_config_from(data: dict[str, Any], where: str = "config") -> PredictorConfig:
    """A PredictorConfig from parsed TOML (sections given in part keep their other defaults).

    Raises:
        ConfigError: naming `where`, the field and the value, for an unknown section or field, a wrong type or
            a value out of range.
    """
    return validate_sections(_ADAPTER, PredictorConfig(), data, where)


def load_predictor_config(path: str | Path | None) -> PredictorConfig:
    """A PredictorConfig from a TOML file; None gives the defaults.

    Raises:
        SwarmError: unreadable file; ConfigError (a SwarmError) for a bad field (see `predictor_config_from`).
    """
    if path is None:
        return PredictorConfig()
    return predictor_config_from(read_toml(path), Path(path).name)
