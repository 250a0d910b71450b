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
    # the run's books count the samples through its gradient steps: a full batch per iteration of either phase
    c = summary["counters"]
    bc_batch, sac_batch = cfg.imitation.batch_size, cfg.sac.batch_size
    sac_updates = (c["samples"] - bc_batch * c["updates"]) // (sac_batch - bc_batch)
    assert 0 < sac_updates < c["updates"] and c["update_s"] > 0
    assert bc_batch * (c["updates"] - sac_updates) + sac_batch * sac_updates == c["samples"]
    assert summary["curve"][-1]["samples"] == c["samples"]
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


def test_that_a_sac_update_equals_the_reference_order_with_separate_critic_passes() -> None:
    import copy

    import torch
    import torch.nn.functional as F

    from services.trainer.config import SACConfig
    from services.trainer.learner import SACLearner, Transition, _critic_inputs
    from services.trainer.rollout import RolloutJob, play
    from shared.policy.checkpoint import NetConfig
    from shared.world.config import WorldConfig
    from shared.world.mapspec import resolve_maps

    # Fixture: transitions of a short privileged rollout, and two identical learners
    world = WorldConfig(max_steps=12, initial_heading="random")
    net = NetConfig(dim=32, layers=2)
    r = play(RolloutJob(episode=0, source=resolve_maps("generated:1", 1)[0], seed=0, world=world, n_agents=2,
                        net=net, weights=None, teacher="nearest", privileged=True))
    ds = r.decisions
    batch = [Transition(now=d, nxt=ds[j + 2] if j + 2 < len(ds) and not d.done else None) for j, d in enumerate(ds)]
    cfg = SACConfig(batch_size=len(batch), lr_q=1e-3, lr_policy=1e-3)
    torch.manual_seed(0)
    sut = SACLearner(net.policy(), net, cfg, world, 2)
    ref = copy.deepcopy(sut)
    # Test: the learner, and the reference's order (a no-grad critic pass for the policy loss, then the policy
    # step, the targets, and a fresh pass of each critic after the other critic's step)
    out = sut.update(batch)
    now = [t.now for t in batch]
    priv, pol, team, nn_, own = _critic_inputs(now, world, net, 2)
    mask, heads = pol["action_mask"], pol["neighbor_best_headings"]
    alpha = float(ref.log_alpha.detach().exp())
    with torch.no_grad():
        q_now = torch.min(ref.q1(priv, heads, mask, team, nn_, own), ref.q2(priv, heads, mask, team, nn_, own))
    logp = ref.policy(pol)
    loss_pi = (logp.exp() * (alpha * torch.where(mask, logp, torch.zeros_like(logp)) - q_now)).sum(dim=1).mean()
    ref.opt_pi.zero_grad()
    loss_pi.backward()
    torch.nn.utils.clip_grad_norm_(ref.policy.parameters(), cfg.grad_clip_policy)
    ref.opt_pi.step()
    live = [i for i, t in enumerate(batch) if t.nxt is not None and not t.now.done]
    p2, pol2, team2, nn2, own2 = _critic_inputs([batch[i].nxt for i in live], world, net, 2)
    with torch.no_grad():
        lp2, m2 = ref.policy(pol2), pol2["action_mask"]
        h2 = pol2["neighbor_best_headings"]
        q2t = torch.min(ref.q1_t(p2, h2, m2, team2, nn2, own2), ref.q2_t(p2, h2, m2, team2, nn2, own2))
        v_next = torch.zeros(len(batch))
        v_next[live] = (lp2.exp() * (q2t - alpha * torch.where(m2, lp2, torch.zeros_like(lp2)))).sum(dim=1)
    rewards = torch.tensor([t.now.reward for t in batch])
    dones = torch.tensor([float(t.nxt is None or t.now.done) for t in batch])
    y = rewards + cfg.gamma * (1.0 - dones) * v_next
    actions = torch.tensor([t.now.action for t in batch])[:, None]
    losses = []
    for q, opt in ((ref.q1, ref.opt_q1), (ref.q2, ref.opt_q2)):
        loss_q = F.mse_loss(q(priv, heads, mask, team, nn_, own).gather(1, actions).squeeze(1), y)
        opt.zero_grad()
        loss_q.backward()
        torch.nn.utils.clip_grad_norm_(q.parameters(), cfg.grad_clip_q)
        opt.step()
        losses.append(float(loss_q))
    # Assert: the same losses and the same networks afterwards
    assert live and len(live) < len(batch)
    assert out["losses/policy"] == pytest.approx(float(loss_pi), rel=1e-6, abs=1e-7)
    assert [out["losses/q1"], out["losses/q2"]] == pytest.approx(losses, rel=1e-6, abs=1e-7)
    for name in ("policy", "q1", "q2"):
        for a, b in zip(getattr(sut, name).parameters(), getattr(ref, name).parameters(), strict=True):
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


def test_that_validation_maps_that_are_also_training_maps_are_refused(tmp_path: Path) -> None:
    from dataclasses import replace

    from services.trainer.config import TrainConfig
    from services.trainer.train import Trainer
    from shared.errors import SwarmError

    default = TrainConfig()
    assert default.env.maps.endswith("marvel_train[:3600]") and default.validation.maps.endswith("[3600:]")
    cfg = load_config(_config(tmp_path, "overlap"))
    overlapping = replace(cfg, validation=replace(cfg.validation, maps="generated:19-20"))  # training: seeds 0-19
    with pytest.raises(SwarmError, match="also training maps"):
        Trainer(overlapping)


def test_that_the_learner_device_comes_from_the_config() -> None:
    import torch

    from services.trainer.config import RunConfig
    from services.trainer.train import learner_device
    from shared.errors import SwarmError

    assert RunConfig().device == "cpu" and learner_device("cpu") == torch.device("cpu")
    assert learner_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    if torch.cuda.is_available():
        assert learner_device("cuda").type == "cuda"
    else:
        with pytest.raises(SwarmError, match="no CUDA device"):
            learner_device("cuda")


def test_that_the_validation_references_start_where_the_validation_rollouts_start(
        monkeypatch: pytest.MonkeyPatch) -> None:
    from services.trainer import rollout
    from services.trainer.rollout import RolloutJob, episode_draws, play, validation_job_keys
    from shared.policy.checkpoint import NetConfig
    from shared.world.config import WorldConfig
    from shared.world.mapspec import resolve_maps
    from shared.world.world import ExplorationWorld

    seeds: list[int] = []

    class Recording(ExplorationWorld):
        def __init__(self, *args: object, seed: int = 0, **kwargs: object) -> None:
            seeds.append(seed)
            super().__init__(*args, seed=seed, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(rollout, "ExplorationWorld", Recording)
    seed, episode = validation_job_keys(3)
    play(RolloutJob(episode=episode, source=resolve_maps("generated:1", 1)[0], seed=seed,
                    world=WorldConfig(max_steps=2), n_agents=2, net=NetConfig(dim=32, layers=2), weights=None,
                    teacher="nearest"))
    # the references (`Trainer.references`) give run_episode this world seed: the same start state
    assert seeds == [episode_draws(seed, episode)[2]] and episode_draws(seed, episode)[2] != episode_draws(seed, 0)[2]
