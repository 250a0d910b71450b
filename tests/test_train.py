"""The training pipeline: a smoke run of both phases, and resume after kill -9 with the same curve."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from services.trainer.config import load_config

ROOT = Path(__file__).resolve().parents[1]


def _config(tmp: Path, name: str) -> Path:
    text = (ROOT / "deploy" / "train" / "smoke.toml").read_text().replace('"runs/train/smoke"', f'"{tmp / name}"')
    path = tmp / f"{name}.toml"
    path.write_text(text)
    return path


def _train(cfg: Path) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "services.cli", "train", "--config", str(cfg), "--quiet"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)


def test_that_the_config_file_documents_a_complete_smoke_run(tmp_path: Path) -> None:
    cfg = load_config(_config(tmp_path, "x"))
    assert cfg.net.dim == 32 and cfg.imitation.episodes == 3 and cfg.sac.episodes == 2
    assert cfg.net.heads == 4 and cfg.run.name == "marvel"


def test_that_training_resumes_after_kill_9_with_the_same_curve(tmp_path: Path) -> None:
    # Fixture: one uninterrupted run, and beside it (the curve does not depend on timing) a second run that is
    # killed hard once its first checkpoint exists
    full = _train(_config(tmp_path, "full"))
    cfg = _config(tmp_path, "cut")
    first = _train(cfg)
    ckpt = tmp_path / "cut" / "checkpoint.pt"
    deadline = time.monotonic() + 300
    while not ckpt.exists() and time.monotonic() < deadline and first.poll() is None:
        time.sleep(0.1)
    assert ckpt.exists() and first.poll() is None
    os.killpg(first.pid, signal.SIGKILL)
    first.communicate()
    # Test: the killed run started again
    again = _train(cfg)
    out, err = full.communicate(timeout=600)
    assert full.returncode == 0, err
    assert "trained 5 episodes" in out
    curve_full = json.loads((tmp_path / "full" / "curve.json").read_text())
    assert curve_full[0]["phase"] == "start" and curve_full[-1]["phase"] == "sac"
    assert (tmp_path / "full" / "tb").is_dir()
    out, err = again.communicate(timeout=600)
    assert again.returncode == 0, err
    curve_cut = json.loads((tmp_path / "cut" / "curve.json").read_text())
    # Assert: the same points at the same episodes
    assert [p["episode"] for p in curve_cut] == [p["episode"] for p in curve_full]
    assert [round(p["val_length_m"], 6) for p in curve_cut] == [round(p["val_length_m"], 6) for p in curve_full]


def test_that_critic_warmup_leaves_the_policy_as_imitation_left_it(tmp_path: Path) -> None:
    from dataclasses import replace

    from services.trainer.train import Trainer

    # Fixture: the smoke run with every SAC iteration inside the critic warm-up
    cfg = load_config(_config(tmp_path, "warm"))
    cfg = replace(cfg, sac=replace(cfg.sac, critic_warmup=10_000), run=replace(cfg.run, export_checkpoint="best"))
    trainer = Trainer(cfg)
    # Test
    summary = trainer.run(progress=False)
    # Assert: SAC iterations ran, yet greedy validation after SAC equals the end of imitation
    bc_updates = cfg.imitation.episodes * cfg.imitation.updates_per_episode
    assert summary["counters"]["updates"] > bc_updates
    bc_end = [p for p in summary["curve"] if p["phase"] == "bc"][-1]
    assert summary["curve"][-1]["phase"] == "sac"
    assert summary["curve"][-1]["val_length_m"] == bc_end["val_length_m"]
    # and the exported policy is the best validation point's (success first, then length)
    from shared.policy.checkpoint import load_policy

    _net, _cfg, meta = load_policy(trainer.export(tmp_path / "best.pt"))
    best = max(summary["curve"], key=lambda p: (p["val_success"], -p["val_length_m"]))
    assert meta["exported"] == "best" and meta["curve"]["val_length_m"] == best["val_length_m"]


@pytest.mark.timeout(300)
def test_that_rollouts_on_a_ray_cluster_come_back_in_order_and_equal_to_local_ones(tmp_path: Path) -> None:
    from services.trainer.rollout import play
    from services.trainer.train import RayRollouts, Trainer

    # Fixture: two imitation rollout jobs of the smoke run, and a local Ray cluster
    trainer = Trainer(load_config(_config(tmp_path, "ray")))
    jobs = [trainer._job(e, 1.0, False, False, trainer.cfg.imitation.teacher) for e in (0, 1)]
    cluster = RayRollouts("local")
    try:
        # Test
        remote = cluster.map(play, jobs)
    finally:
        cluster.shutdown()
    # Assert: the same episodes as played here, in job order
    local = [play(j) for j in jobs]
    assert [r.trajectory_length_m for r in remote] == [r.trajectory_length_m for r in local]
    assert [r.steps for r in remote] == [r.steps for r in local] and remote[0].steps > 0
