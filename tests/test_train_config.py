"""The `marvel train` configuration: shipped files load as written, bad files fail naming the file, field and value."""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path
from typing import Any

import pytest
from pydantic import ValidationError

from services.cli import main as cli_main
from services.trainer.config import TrainConfig, load_config
from shared.errors import SwarmError
from shared.policy.checkpoint import NetConfig

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = sorted(p for p in (ROOT / "deploy" / "train").glob("*.toml") if not p.name.startswith("predictor"))
"""The policies' configs (the map predictor's, `predictor*.toml`, are checked in tests/test_predictor.py)."""

# The defaults, written out: those of the hand-written dataclasses this configuration replaced, except the
# learner's device (added as "cpu", what it was) and the model-selection map split (training on marvel_train[:3600],
# model selection on 24 of its last 200 maps instead of the first 8 benchmark maps).
DEFAULTS: dict[str, Any] = {
    "run": {"out": "runs/train/marvel", "name": "marvel", "seed": 0, "torch_threads": 1, "checkpoint_every": 20,
            "export": False, "export_checkpoint": "final", "device": "cpu", "nice": 10},
    "net": {"dim": 64, "layers": 4, "heads": 4, "use_headings": True},
    "env": {"maps": "../shared/maps/marvel_train[:3600]", "fallback_maps": "generated:2000", "n_agents": 4,
            "fov_deg": 120.0, "range_m": 10.0, "max_steps": 128},
    "imitation": {"episodes": 60, "beta_start": 1.0, "beta_end": 0.0, "dataset_size": 40000, "batch_size": 64,
                  "updates_per_episode": 16, "lr": 1e-3, "teacher": "explorer"},
    "sac": {"episodes": 0, "lr_policy": 1e-5, "lr_q": 1e-5, "lr_alpha": 1e-4, "log_alpha_init": -2.0,
            "target_entropy_scale": 0.05, "gamma": 1.0, "batch_size": 64, "replay_size": 10000, "min_replay": 2000,
            "updates_per_episode": 4, "target_every": 64, "critic_warmup": 0, "grad_clip_policy": 100.0,
            "grad_clip_q": 20000.0},
    "validation": {"maps": "../shared/maps/marvel_train[3600:]", "fallback_maps": "generated:5000-5023",
                   "n_maps": 24, "every": 20},
    "workers": 1,
    "ray_address": None,
}


def _write(tmp: Path, text: str, name: str = "bad.toml") -> Path:
    path = tmp / name
    path.write_text(text)
    return path


def test_that_the_defaults_are_the_documented_ones(tmp_path: Path) -> None:
    # Test: no file, and an empty file
    cfgs = [load_config(None), load_config(_write(tmp_path, "", "empty.toml")), TrainConfig()]
    # Assert
    for cfg in cfgs:
        assert dataclasses.asdict(cfg) == DEFAULTS
        assert isinstance(cfg.net, NetConfig) and isinstance(cfg.env.fov_deg, float)


@pytest.mark.parametrize("path", SHIPPED, ids=[p.name for p in SHIPPED])
def test_that_each_shipped_config_loads_and_equals_what_it_says(path: Path) -> None:
    # Fixture
    written = tomllib.loads(path.read_text())
    # Test
    cfg = load_config(path)
    # Assert: every value written in the file, and the defaults elsewhere
    got = dataclasses.asdict(cfg)
    expected = {k: ({**v, **written[k]} if isinstance(v, dict) and k in written else written.get(k, v))
                for k, v in DEFAULTS.items()}
    assert got == expected
    assert set(written) <= set(got)


def test_that_the_shipped_set_is_the_three_known_runs() -> None:
    assert [p.name for p in SHIPPED] == ["learnt-greedy.toml", "marvel.toml", "smoke.toml"]


def test_that_a_partial_net_table_keeps_the_trainer_defaults_and_ints_become_floats(tmp_path: Path) -> None:
    # Test
    cfg = load_config(_write(tmp_path, "[net]\ndim = 32\n[env]\nfov_deg = 90\nrange_m = 8\n", "ok.toml"))
    # Assert
    assert cfg.net == NetConfig(dim=32, layers=4, heads=4, use_headings=True)
    assert cfg.env.fov_deg == 90.0 and isinstance(cfg.env.fov_deg, float) and isinstance(cfg.env.range_m, float)


@pytest.mark.parametrize(("text", "field", "value"), [
    ('[imitation]\nlr = "fast"\n', "imitation.lr", "'fast'"),
    ("[imitation]\nepisodes = 2.5\n", "imitation.episodes", "2.5"),
    ("[env]\nn_agents = 0\n", "env.n_agents", "0"),
    ("[env]\nn_agents = -3\n", "env.n_agents", "-3"),
    ("[sac]\nbatch_size = 16\ngama = 0.9\n", "sac.gama", "0.9"),
    ("[bogus]\nx = 1\n", "bogus", "{'x': 1}"),
    ("wrokers = 2\n", "wrokers", "2"),
    ('[run]\nexport_checkpoint = "worst"\n', "run.export_checkpoint", "'worst'"),
    ('[net]\ndim = "wide"\n', "net.dim", "'wide'"),
    ("[net]\nlayers = 2.0\n", "net.layers", "2.0"),
    ("[net]\nuse_headings = 1\n", "net.use_headings", "1"),
    ("[net]\nwidth = 32\n", "net.width", "32"),
    ("[net]\ndim = 30\n", "net", "'dim': 30"),
    ("[imitation]\nbeta_end = 1.5\n", "imitation.beta_end", "1.5"),
    ("[sac]\nlr_q = 0\n", "sac.lr_q", "0"),
    ("[env]\nfov_deg = 400\n", "env.fov_deg", "400"),
    ("[env]\nrange_m = -1.0\n", "env.range_m", "-1.0"),
    ("[run]\nname = 3\n", "run.name", "3"),
    ("[run]\nexport = 1\n", "run.export", "1"),
    ("imitation = 3\n", "imitation", "3"),
    ("ray_address = 6379\n", "ray_address", "6379"),
])
def test_that_a_bad_value_fails_naming_the_file_the_field_and_the_value(tmp_path: Path, text: str, field: str,
                                                                        value: str) -> None:
    # Fixture
    path = _write(tmp_path, text)
    # Test
    with pytest.raises(SwarmError) as info:
        load_config(path)
    # Assert: one line, `bad.toml: field.path: reason, got value`
    msg = str(info.value)
    assert "\n" not in msg
    assert msg.startswith(f"bad.toml: {field}: ") and value in msg


def test_that_an_unknown_field_lists_the_known_ones(tmp_path: Path) -> None:
    with pytest.raises(SwarmError, match=r"env\.bogus: unknown field \(known: maps, fallback_maps, n_agents"):
        load_config(_write(tmp_path, "[env]\nbogus = 1\n"))


def test_that_an_unreadable_file_is_a_swarm_error(tmp_path: Path) -> None:
    with pytest.raises(SwarmError, match="cannot read config"):
        load_config(tmp_path / "missing.toml")
    with pytest.raises(SwarmError, match="cannot read config"):
        load_config(_write(tmp_path, "[run\n"))


def test_that_replace_and_asdict_keep_working_and_replace_validates() -> None:
    # Fixture
    cfg = load_config(ROOT / "deploy" / "train" / "smoke.toml")
    # Test
    ray = dataclasses.replace(cfg, ray_address="10.0.0.1:6379")
    # Assert
    assert ray.ray_address == "10.0.0.1:6379" and ray.sac == cfg.sac
    assert dataclasses.asdict(ray)["ray_address"] == "10.0.0.1:6379"
    with pytest.raises(ValidationError):
        dataclasses.replace(cfg.sac, gamma=2.0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.sac.gamma = 0.5  # type: ignore[misc]  # the point of the test: a frozen section refuses assignment


def test_that_marvel_train_prints_one_error_line_for_a_bad_config(tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    # Fixture
    path = _write(tmp_path, '[imitation]\nlr = "fast"\n', "smoke.toml")
    # Test
    rc = cli_main(["train", "--config", str(path), "--quiet"])
    # Assert
    err = capsys.readouterr().err
    assert rc == 2
    assert err == "marvel: error: smoke.toml: imitation.lr: Input should be a valid number, got 'fast'\n"
