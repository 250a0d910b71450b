"""Model cards: a markdown page and a curve plot next to shipped weights, written from a training run."""

from __future__ import annotations

import json
import os
import platform
from pathlib import Path
from typing import Any

import torch

from services.trainer.config import TrainConfig


def plot_curve(curve: list[dict[str, Any]], path: Path, title: str, reference: dict[str, float] | None = None
               ) -> Path:
    """Validation trajectory length against training time, imitation and SAC points marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for phase, style in (("start", "ko"), ("bc", "C0o-"), ("sac", "C1s-")):
        pts = [p for p in curve if p["phase"] == phase]
        if pts:
            ax.plot([p["train_time_s"] / 60 for p in pts], [p["val_length_m"] for p in pts], style,
                    label={"start": "untrained", "bc": "imitation (DAgger)", "sac": "SAC fine-tuning"}[phase])
    for name, value in (reference or {}).items():
        ax.axhline(value, ls="--", lw=0.8, color="grey")
        ax.text(0, value, f" {name} {value:.0f} m", fontsize=7, va="bottom", color="grey")
    ax.set_xlabel("training time (min, 2 CPU cores)")
    ax.set_ylabel("validation longest path (m)")
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_card(folder: Path, cfg: TrainConfig, curve: list[dict[str, Any]], train_time_s: float, episodes: int,
               extra_sections: str = "", reference: dict[str, float] | None = None) -> Path:
    """Write MODEL_CARD.md, curve.json and curve.png into a policy_weights folder."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "curve.json").write_text(json.dumps(curve, indent=1))
    plot_curve(curve, folder / "curve.png", f"{cfg.run.name}: validation on {cfg.validation.n_maps} maps",
               reference)
    weights = folder / "policy.pt"
    size = weights.stat().st_size / 1e6 if weights.is_file() else float("nan")
    bc = [p for p in curve if p["phase"] == "bc"]
    sac = [p for p in curve if p["phase"] == "sac"]
    rows = "\n".join(f"| {p['episode']} | {p['phase']} | {p['train_time_s'] / 60:.1f} | {p['val_length_m']:.1f} | "
                     f"{100 * p['val_success']:.0f} |" for p in curve)
    text = f"""# {cfg.run.name}

Graph-attention policy over the viewpoint graph (`shared/policy/gat.py`), trained by `marvel train` with
`deploy/train/{cfg.run.name}.toml`. Planner `{cfg.run.name}` loads `policy.pt` and acts greedily.

## Model
* width {cfg.net.dim}, {cfg.net.layers} encoder layers, {cfg.net.heads} heads, heading features:
  {cfg.net.use_headings}; {sum(p.numel() for p in cfg.net.policy().parameters()):,} parameters; `policy.pt`
  {size:.2f} MB.
* Decision recorded: the reference network is 128 wide with 6 layers; this one is smaller so that training fits
  two CPU cores (no GPU was available).

## Data and training
* Training maps: `{cfg.env.maps}` (fallback `{cfg.env.fallback_maps}`), {cfg.env.n_agents} agents, FoV
  {cfg.env.fov_deg:g} deg, range {cfg.env.range_m:g} m, random start headings.
* Imitation: {cfg.imitation.episodes} DAgger episodes from `{cfg.imitation.teacher}` (beta {cfg.imitation.beta_start}
  -> {cfg.imitation.beta_end}), batch {cfg.imitation.batch_size}, {cfg.imitation.updates_per_episode} steps per
  episode, lr {cfg.imitation.lr}.
* SAC: {cfg.sac.episodes} episodes, batch {cfg.sac.batch_size}, {cfg.sac.updates_per_episode} updates per episode,
  replay {cfg.sac.replay_size}, lr policy {cfg.sac.lr_policy} / critics {cfg.sac.lr_q}, gamma {cfg.sac.gamma},
  critic warm-up {cfg.sac.critic_warmup} iterations (policy and temperature frozen).
* Compute: {episodes} episodes in {train_time_s / 3600:.2f} h of training time on {os.cpu_count()} CPU cores
  ({platform.processor() or platform.machine()}), torch {torch.__version__}.
* Reproduce: `marvel train --config deploy/train/{cfg.run.name}.toml` (resumable; rerun the same command).

## Learning curve (validation: first {cfg.validation.n_maps} maps of `{cfg.validation.maps}`, 4 agents, greedy)

![curve](curve.png)

| episode | phase | training time (min) | validation longest path (m) | success (%) |
|---|---|---|---|---|
{rows}

Imitation ends at {bc[-1]['val_length_m'] if bc else float('nan'):.1f} m; SAC ends at
{sac[-1]['val_length_m'] if sac else float('nan'):.1f} m.
{extra_sections}
"""
    path = folder / "MODEL_CARD.md"
    path.write_text(text)
    return path
