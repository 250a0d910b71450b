"""The map predictor (shared.policy.predictor), its self-supervised data (services.trainer.predictor_data) and its
training (services.trainer.predictor_train): pooling and labels by hand, the prior-mean baseline, the data's
labels on a generated map, a tiny training run beating the prior mean, exact resume, plain-data files."""

from __future__ import annotations

import itertools
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from services.bench.predictor_accuracy import main as accuracy_main
from services.trainer.predictor_config import PredictorConfig, load_predictor_config, predictor_config_from
from services.trainer.predictor_data import (
    RolloutSetting,
    chunk_beliefs,
    pack_chunk,
    prior_free_fraction,
    rollout_snapshots,
)
from services.trainer.predictor_train import PredictorTrainer
from shared.errors import ConfigError, SwarmError
from shared.policy.predictor import (
    LearnedPredictor,
    PredictorNet,
    PredictorNetConfig,
    PriorMeanPredictor,
    cells_from_coarse,
    coarse_inputs,
    coarse_targets,
    fit_temperature,
    load_predictor,
    n_parameters,
    prediction_scores,
)
from shared.world.cells import FREE as F_
from shared.world.cells import OCCUPIED as O_
from shared.world.cells import OUTSIDE as X_
from shared.world.cells import UNKNOWN as U_
from shared.world.mapgen import generate_map

ROOT = Path(__file__).resolve().parents[1]


def test_that_pooling_gives_the_fractions_of_each_coarse_cell() -> None:
    belief = torch.tensor([[F_, F_, O_, U_],
                           [F_, U_, O_, O_],
                           [U_, U_, U_, U_],
                           [O_, F_, U_, U_]], dtype=torch.uint8)
    x = coarse_inputs(belief, 2)
    assert x.shape == (1, 4, 2, 2)
    assert x[0, :, 0, 0].tolist() == [0.75, 0.0, 0.25, 1.0]  # free, occupied, unknown, inside
    assert x[0, :, 0, 1].tolist() == [0.0, 0.75, 0.25, 1.0]
    assert x[0, :, 1, 0].tolist() == [0.25, 0.25, 0.5, 1.0]
    assert x[0, :, 1, 1].tolist() == [0.0, 0.0, 1.0, 1.0]


def test_that_a_grid_with_odd_sides_is_padded_with_outside_cells() -> None:
    belief = torch.full((3, 3), U_, dtype=torch.uint8)
    belief[0, 0] = X_
    x = coarse_inputs(belief, 2)
    assert x.shape == (1, 4, 2, 2)
    assert x[0, 3].tolist() == [[0.75, 0.5], [0.5, 0.25]]
    assert x[0, 2].tolist() == [[0.75, 0.5], [0.5, 0.25]]


def test_that_the_targets_are_the_free_fraction_of_the_unknown_cells() -> None:
    belief = torch.tensor([[[U_, U_], [U_, F_]]], dtype=torch.uint8)
    gt_free = torch.tensor([[[True, False], [False, True]]])
    target, weight = coarse_targets(belief, gt_free, 2)
    assert weight.tolist() == [[[3.0]]]
    assert target[0, 0, 0].item() == pytest.approx(1 / 3)


def test_that_the_prior_mean_fills_only_the_unknown_cells() -> None:
    belief = np.array([[F_, O_], [U_, U_]], dtype=np.uint8)
    p = PriorMeanPredictor(0.3).predict_cells(belief)
    assert p.dtype == np.float32
    np.testing.assert_allclose(p, [[1.0, 0.0], [0.3, 0.3]], rtol=1e-6)


def test_that_cells_take_their_coarse_cell_value_where_unknown() -> None:
    belief = np.array([[U_, F_, U_], [O_, U_, U_], [U_, U_, U_]], dtype=np.uint8)
    p = cells_from_coarse(np.array([[0.2, 0.6], [0.9, 0.4]], dtype=np.float32), belief, 2)
    np.testing.assert_allclose(p, [[0.2, 1.0, 0.6], [0.0, 0.2, 0.6], [0.9, 0.9, 0.4]], rtol=1e-6)


def test_that_the_network_predicts_one_logit_per_coarse_cell_of_any_size() -> None:
    net = PredictorNet(PredictorNetConfig(width=4, levels=3))
    assert net(torch.zeros(2, 4, 13, 9)).shape == (2, 13, 9)
    assert n_parameters(PredictorNet()) == 121081  # the default size the latency bench times
    p = LearnedPredictor(net).predict_cells(np.full((25, 17), U_, dtype=np.uint8))
    assert p.shape == (25, 17) and ((p > 0) & (p < 1)).all()


def test_that_the_scores_are_right_on_a_hand_made_case() -> None:
    p = np.array([0.9, 0.8, 0.3, 0.1, 0.7])
    y = np.array([True, False, True, False, False])
    unknown = np.array([True, True, True, True, False])
    s = prediction_scores(p, y, unknown, n_bins=10)
    assert s["cells"] == 4 and s["free_fraction"] == 0.5
    assert s["iou"] == pytest.approx(1 / 3)  # predicted {0, 1}, true {0, 2}
    assert s["ece"] == pytest.approx((0.1 + 0.8 + 0.7 + 0.1) / 4)  # one cell per bin
    assert s["brier"] == pytest.approx((0.01 + 0.64 + 0.49 + 0.01) / 4)


def test_that_the_fitted_temperature_undoes_a_known_one() -> None:
    z = np.linspace(-6, 6, 200)
    t = 1 / (1 + np.exp(-z / 2.5))
    assert fit_temperature(z, t, np.ones_like(z)) == pytest.approx(2.5, rel=1e-3)


def test_that_the_data_are_the_ground_truth_where_known_and_unknown_elsewhere() -> None:
    grid = generate_map(3)
    setting = RolloutSetting("nearest", 2, 120.0, 10.0, seed=5)
    snaps = rollout_snapshots(grid, setting, [0.0, 0.2, 0.4, 0.6], max_steps=40)
    assert len(snaps) >= 3
    assert [s.step for s in snaps] == sorted(s.step for s in snaps)
    assert all((a.known <= b.known).all() for a, b in itertools.pairwise(snaps))  # known cells stay known
    chunk = pack_chunk([(grid, setting, snaps)], [0], ["nearest"], 0.0)
    beliefs, gt_free = chunk_beliefs(chunk, np.arange(len(snaps)))
    assert (gt_free == (grid.gt == F_)).all()
    for s, b in zip(snaps, beliefs, strict=True):
        assert (b[s.known] == grid.gt[s.known]).all() and (b[~s.known] == U_).all()
        assert np.count_nonzero(b == F_) / grid.n_free == pytest.approx(s.explored)
    assert chunk["explored"].tolist() == pytest.approx([s.explored for s in snaps])
    assert chunk["known_bits"].dtype == torch.uint8 and chunk["gts"].dtype == torch.uint8


def test_that_a_bad_config_field_is_named() -> None:
    with pytest.raises(ConfigError, match=r"optim\.lrr: unknown field"):
        predictor_config_from({"optim": {"lrr": 1.0}})
    with pytest.raises(ConfigError, match=r"not a multiple of net\.factor"):
        predictor_config_from({"optim": {"crop_cells": 63}})
    with pytest.raises(ConfigError, match=r"data\.planners"):
        predictor_config_from({"data": {"planners": ["oracle"]}})
    for name in ("train/predictor.toml", "train/predictor_smoke.toml", "results/predictor/short.toml",
                 "results/predictor/short_full.toml"):
        assert isinstance(load_predictor_config(ROOT / "deploy" / name), PredictorConfig)


def _config(out: Path, steps: int, data: Path | None = None) -> PredictorConfig:
    return predictor_config_from({
        "run": {"out": str(out), "nice": 0, "torch_threads": 1, "checkpoint_every": 1000},
        "data": {"maps": "generated:2", "episodes": 4, "episodes_per_chunk": 2, "workers": 1,
                 "planners": ["nearest"], "coverages_per_episode": 5, "max_steps": 40,
                 "folder": str(data) if data else ""},
        "net": {"width": 8, "levels": 3},
        "optim": {"steps": steps, "batch_size": 8, "lr": 4e-3, "crop_cells": 96, "batches_per_chunk": 4},
        "selection": {"maps": "generated:5000-5000", "calibration_maps": "generated:5100-5100",
                      "planner": "nearest", "n_agents": 4, "every": 50},
    })


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    out = tmp_path_factory.mktemp("predictor")
    return out, PredictorTrainer(_config(out, 100)).run(progress=False)


def test_that_a_tiny_run_learns_more_than_the_prior_mean(trained: tuple[Path, dict[str, Any]]) -> None:
    _out, res = trained
    assert res["finished"] and res["steps"] == 100
    # on its two training maps (the last 50 steps' batches); two maps are too few to generalise to a third
    assert res["train_loss_last"] < 0.95 * res["train_loss_prior_mean_last"], res
    assert 0.1 < res["temperature"] < 10 and 0 < res["p_free_prior"] < 1


def test_that_checkpoints_and_weights_are_plain_data(trained: tuple[Path, dict[str, Any]], tmp_path: Path) -> None:
    out, res = trained
    for f in ("checkpoint.pt", "predictor.pt", "selection.pt", "data/chunk-00000.pt"):
        assert isinstance(torch.load(out / f, weights_only=True), dict)
    predictor = load_predictor(out / "predictor.pt")
    assert predictor.temperature == pytest.approx(res["temperature"])
    assert predictor.prior().p_free == pytest.approx(res["p_free_prior"])
    bad = tmp_path / "checkpoint.pt"
    torch.save({"format": 1, "step": Path("x")}, bad)  # a pickled object: refused, never run
    with pytest.raises(SwarmError, match="not a plain-data checkpoint"):
        PredictorTrainer(_config(tmp_path, 1)).load()


def test_that_the_prior_mean_is_the_free_fraction_of_the_unknown_cells(trained: tuple[Path, dict[str, Any]]
                                                                        ) -> None:
    out, res = trained
    chunks = sorted((out / "data").glob("chunk-*.pt"))
    assert prior_free_fraction(chunks) == pytest.approx(res["p_free_prior"])


def test_that_a_resumed_run_gives_the_same_next_loss(trained: tuple[Path, dict[str, Any]], tmp_path: Path) -> None:
    data, _res = trained
    cfg = _config(tmp_path / "run", 20, data=data / "data")
    first = PredictorTrainer(cfg)
    first.run(progress=False, until_step=7)
    expected = first.train_step()["loss"]
    again = PredictorTrainer(cfg)
    assert again.load() and again.step == 7
    again.prepare()
    assert again.train_step()["loss"] == expected


def test_that_marvel_train_sends_the_predictor_configs_to_the_predictor_trainer() -> None:
    from services.cli import _is_predictor_config

    train = Path(__file__).resolve().parents[1] / "deploy" / "train"
    assert _is_predictor_config(str(train / "predictor.toml"))
    assert _is_predictor_config(str(train / "predictor_smoke.toml"))
    assert not any(_is_predictor_config(str(train / f)) for f in ("marvel.toml", "smoke.toml", "learnt-greedy.toml"))
    assert not _is_predictor_config(str(train / "missing.toml")) and not _is_predictor_config(None)


def test_that_the_accuracy_bench_scores_the_trained_weights_and_writes_their_model_card(
        trained: tuple[Path, dict[str, Any]], tmp_path: Path) -> None:
    out, res = trained
    weights = tmp_path / "w" / "predictor.pt"
    weights.parent.mkdir()
    weights.write_bytes((out / "predictor.pt").read_bytes())
    (out / "summary.json").write_text(json.dumps({k: v for k, v in res.items() if k != "finished"}))
    assert accuracy_main(["--weights", str(weights), "--maps", "generated:5200-5201", "--summary",
                          str(out / "summary.json"), "--out", str(tmp_path / "res"), "--card"]) == 0
    acc = json.loads((tmp_path / "res" / "predictor_accuracy.json").read_text())
    assert acc["n_maps"] == 2 and set(acc["levels"]) <= {"25%", "50%", "75%"} and acc["levels"]
    for row in acc["levels"].values():
        # the prior mean predicts no cell free (p < 0.5): its IoU is 0; the bins hold every scored cell once
        assert row["prior"]["iou"] == 0.0 and 0.0 <= row["net"]["iou"] <= 1.0
        assert sum(b["cells"] for b in row["net_reliability"]) == row["net"]["cells"]
    card = (weights.parent / "MODEL_CARD.md").read_text()
    assert f"**{res['parameters']} parameters**" in card
    assert any(f"| {lvl} | {row['beliefs']} |" in card for lvl, row in acc["levels"].items())


def test_that_a_benchmark_worker_gives_torch_one_thread() -> None:
    import torch

    from shared.policy.threads import one_torch_thread

    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        one_torch_thread()
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)
