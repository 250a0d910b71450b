"""Checkpoints of a training run hold plain data only: they load with `weights_only=True`, keep every field of the
trainer's decisions, and a checkpoint that holds a pickled object is refused without running it."""

from __future__ import annotations

import io
from dataclasses import fields, replace
from pathlib import Path

import numpy as np
import pytest
import torch

from services.trainer.config import load_config
from services.trainer.learner import Transition
from services.trainer.rollout import Decision_, RolloutJob, play
from services.trainer.store import (
    decisions_from_tensors,
    decisions_to_tensors,
    transitions_from_tensors,
    transitions_to_tensors,
)
from shared.errors import SwarmError
from shared.policy.checkpoint import NetConfig
from shared.world.config import WorldConfig
from shared.world.mapspec import resolve_maps

ROOT = Path(__file__).resolve().parents[1]


def _decisions(privileged: bool) -> list[Decision_]:
    world = WorldConfig(max_steps=8, initial_heading="random")
    job = RolloutJob(episode=0, source=resolve_maps("generated:1", 1)[0], seed=0, world=world, n_agents=2,
                     net=NetConfig(dim=32, layers=2), weights=None, teacher="nearest", privileged=privileged)
    return play(job).decisions


def _same(a: object, b: object) -> bool:
    if a is None or b is None:
        return a is b
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape and bool((a == b).all())
    if hasattr(a, "__dataclass_fields__"):
        return type(a) is type(b) and all(_same(getattr(a, f.name), getattr(b, f.name)) for f in fields(a))
    return type(a) is type(b) and a == b


def _through_a_file(blob: object) -> object:
    buf = io.BytesIO()
    torch.save(blob, buf)
    buf.seek(0)
    return torch.load(buf, weights_only=True)


@pytest.mark.parametrize("privileged", [False, True])
def test_that_decisions_come_back_from_plain_tensors_field_by_field(privileged: bool) -> None:
    ds = _decisions(privileged)
    back = decisions_from_tensors(_through_a_file(decisions_to_tensors(ds)))
    assert len(back) == len(ds) > 4
    assert all(_same(a, b) for a, b in zip(ds, back, strict=True))
    assert (back[0].priv is not None) == privileged
    assert decisions_from_tensors(_through_a_file(decisions_to_tensors([]))) == []


def test_that_replay_transitions_keep_their_shared_decisions() -> None:
    ds = _decisions(True)
    replay = [Transition(now=d, nxt=ds[j + 2] if j + 2 < len(ds) else None) for j, d in enumerate(ds)]
    back = transitions_from_tensors(_through_a_file(transitions_to_tensors(replay)))
    assert len(back) == len(replay)
    assert all(_same(a.now, b.now) and _same(a.nxt, b.nxt) for a, b in zip(replay, back, strict=True))
    assert back[0].nxt is back[2].now  # one decision object, as in the live replay
    assert back[-1].nxt is None


def test_that_a_decision_table_with_wrong_lengths_is_refused() -> None:
    blob = decisions_to_tensors(_decisions(False))
    blob["obs"]["node_inputs"]["len"][0] += 1
    with pytest.raises(SwarmError, match="lengths"):
        decisions_from_tensors(blob)
    with pytest.raises(SwarmError, match="format"):
        decisions_from_tensors({**blob, "format": 99})


def _trainer(tmp_path: Path) -> object:
    from services.trainer.train import Trainer

    text = (ROOT / "deploy" / "train" / "smoke.toml").read_text().replace('"runs/train/smoke"', f'"{tmp_path / "run"}"')
    (tmp_path / "smoke.toml").write_text(text)
    cfg = load_config(tmp_path / "smoke.toml")
    return Trainer(replace(cfg, run=replace(cfg.run, out=str(tmp_path / "run"))))


def test_that_a_trainer_checkpoint_resumes_from_plain_data(tmp_path: Path) -> None:
    # Fixture: a trainer holding a dataset and a replay, saved
    ds = _decisions(True)
    first = _trainer(tmp_path)
    first.dataset.extend(ds)
    first.replay.extend(Transition(now=d, nxt=None) for d in ds[:3])
    first.episode = 7
    first.save()
    # Test: the checkpoint alone loads as plain data, and a fresh trainer resumes from it
    torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)
    again = _trainer(tmp_path)
    # Assert
    assert again.load() and again.episode == 7
    assert all(_same(a, b) for a, b in zip(ds, again.dataset, strict=True))
    assert len(again.replay) == 3
    assert again.rng.getstate() == first.rng.getstate()


class _Payload:
    """Unpickling this would write a file: what a hostile run folder could do with `weights_only=False`."""

    def __init__(self, target: Path) -> None:
        self.target = target

    def __reduce__(self) -> tuple[object, tuple[str, str]]:
        return (Path.write_text, (str(self.target), "ran"))


def test_that_a_checkpoint_holding_a_pickled_object_is_refused_without_running_it(tmp_path: Path) -> None:
    trainer = _trainer(tmp_path)
    target = tmp_path / "pwned"
    torch.save({"episode": 1, "dataset": _Payload(target)}, tmp_path / "run" / "checkpoint.pt")
    with pytest.raises(SwarmError, match="not a plain-data checkpoint"):
        trainer.load()
    assert not target.exists()
