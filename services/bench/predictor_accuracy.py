"""How well a trained map predictor predicts unseen space, per coverage, and its model card.

    python -m services.bench.predictor_accuracy [--weights policy_weights/predictor/predictor.pt] \
        [--maps ../shared/maps/marvel_val] [--summary SUMMARY.json] \
        [--config deploy/train/predictor.toml] [--out deploy/results/predictor] [--card]

Beliefs: one `explorer` episode per map (4 agents, 120 deg / 10 m, the benchmark's start state of the map), taken
where the explored rate first reaches 25 / 50 / 75 %. Every unknown cell inside the map is scored, for the
predictor and for its prior mean (every unknown cell free with the training data's free fraction): BCE, Brier,
IoU of predicted free space (p > 0.5) and the calibration error (ECE, 10 equal-width bins), with the reliability
table (mean predicted p and observed free fraction per bin). Writes `predictor_accuracy.json` and `.md` to `--out`;
with `--card`, `MODEL_CARD.md` next to the weights, from these scores and the trainer's `summary.json`.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

COVERAGES = (0.25, 0.5, 0.75)
N_BINS = 10


def reliability(p: np.ndarray, y: np.ndarray, n_bins: int = N_BINS) -> list[dict[str, Any]]:
    """Per equal-width bin of predicted P(free): cells, mean prediction and observed free fraction."""
    bins = np.minimum((p * n_bins).astype(np.int64), n_bins - 1)
    n = np.bincount(bins, minlength=n_bins)
    sp = np.bincount(bins, weights=p, minlength=n_bins)
    sy = np.bincount(bins, weights=y, minlength=n_bins)
    return [{"bin": f"{b / n_bins:.1f}-{(b + 1) / n_bins:.1f}", "cells": float(n[b]),
             "mean_p": float(sp[b] / n[b]) if n[b] else float("nan"),
             "free_fraction": float(sy[b] / n[b]) if n[b] else float("nan")} for b in range(n_bins)]


def score_chunk(chunk: dict[str, Any], predictor: Any) -> dict[str, Any]:
    """Scores of `predictor` and of its prior mean on every belief of a chunk, per coverage level."""
    from services.trainer.predictor_data import chunk_beliefs
    from shared.policy.predictor import prediction_scores
    from shared.world.cells import UNKNOWN

    n = int(chunk["map_row"].numel())
    beliefs, gt_free = chunk_beliefs(chunk, np.arange(n))
    levels = chunk["target"].numpy()
    p_net = np.stack([predictor.predict_cells(b) for b in beliefs])
    p_prior = np.where(beliefs == UNKNOWN, np.float32(predictor.p_free_prior), p_net)
    unknown = beliefs == UNKNOWN
    out: dict[str, Any] = {"beliefs": n, "levels": {}}
    for li, cov in enumerate(COVERAGES):
        sel = levels == li
        if not sel.any():
            continue
        row: dict[str, Any] = {"beliefs": int(sel.sum())}
        for name, p in (("net", p_net), ("prior", p_prior)):
            row[name] = prediction_scores(p[sel], gt_free[sel], unknown[sel], N_BINS)
        u = unknown[sel]
        row["net_reliability"] = reliability(p_net[sel][u].astype(np.float64), gt_free[sel][u].astype(np.float64))
        out["levels"][f"{round(cov * 100)}%"] = row
    return out


def markdown(result: dict[str, Any]) -> str:
    """The accuracy tables as markdown."""
    lines = [(f"Maps: `{result['maps']}` ({result['n_maps']} maps, {result['beliefs']} beliefs); weights "
             f"`{result['weights']}`; beliefs from one `explorer` episode per map (4 agents, 120 deg / 10 m)."), "",
             ("| coverage | beliefs | BCE net | BCE prior | IoU net | IoU prior | ECE net | ECE prior | Brier net | "
             "Brier prior |"), "|---|---|---|---|---|---|---|---|---|---|"]
    for lvl, r in result["levels"].items():
        n, p = r["net"], r["prior"]
        lines.append(f"| {lvl} | {r['beliefs']} | {n['bce']:.3f} | {p['bce']:.3f} | {n['iou']:.3f} | {p['iou']:.3f} | "
                     f"{n['ece']:.3f} | {p['ece']:.3f} | {n['brier']:.3f} | {p['brier']:.3f} |")
    lines += ["", ("Reliability of the network (unknown cells per bin of predicted P(free); mean p / observed free "
              "fraction):"), "", "| bin | " + " | ".join(result["levels"]) + " |",
              "|---|" + "---|" * len(result["levels"])]
    for b in range(N_BINS):
        cells = []
        for r in result["levels"].values():
            x = r["net_reliability"][b]
            cells.append("-" if not x["cells"] else f"{x['mean_p']:.2f} / {x['free_fraction']:.2f} "
                         f"({x['cells'] / max(1.0, r['net']['cells']) * 100:.0f} %)")
        lines.append(f"| {r['net_reliability'][b]['bin']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def model_card(result: dict[str, Any], summary: dict[str, Any] | None, config_path: str | None,
               config_text: str | None) -> str:
    """MODEL_CARD.md of the predictor: what it is, its data, its training and its accuracy."""
    s = summary or {}
    d = s.get("data", {})
    sel = s.get("selection", {})
    lines = [
        "# Map predictor", "",
        ("Predicts, from a planner's belief (free / occupied / unknown cells), the probability that each unknown "
        "cell is free. Used by the `predictive` planner (`predictor=learned`, the default) to score what each "
        "view would reveal. Code: `shared/policy/predictor.py`; trainer: `services/trainer/predictor_train.py`."), "",
        "## Model", "",
        (f"- U-Net on 0.8 m coarse cells (2 x 2 cells pooled; inputs: fractions known free, known occupied, unknown, "
        f"inside the map), one logit per coarse cell; **{s.get('parameters', 'n/a')} parameters**."),
        (f"- Temperature {s.get('temperature', float('nan')):.3f}, fitted on the calibration maps after training; "
        f"prior mean (the ablation's P(free) of an unknown cell): {s.get('p_free_prior', float('nan')):.4f}."),
        ("- File: plain data (`torch.load(weights_only=True)`): configuration, float32 parameters, temperature, "
        "prior."), "",
        "## Data and training", "",
        f"- Config: `{config_path}` (`marvel train --config {config_path}`)." if config_path else "- Config: -",
        (f"- Beliefs: {int(d.get('samples_total', 0))} from rollouts on `marvel_train[:3600]` (explorer and "
        "nearest, 2 / 4 / 8 agents, FoV 90 / 120 / 180 deg, range 10 / 12 / 15 m, drawn per episode; 8 "
        "coverage levels per episode), labelled by the ground truth; self-supervised."),
        f"- Data generation: {d.get('prepare_wall_s', float('nan')) / 60:.1f} min wall on 2 worker processes.",
        (f"- Training: {s.get('steps', 'n/a')} AdamW steps of 8 whole maps ({s.get('samples_seen', 'n/a')} beliefs "
        f"seen), {s.get('train_time_s', float('nan')) / 60:.1f} min of step time on {s.get('torch_threads', 1)} "
        f"torch thread(s) (one CPU core); best selection point: step {s.get('best_step')}."),
        ("- Model selection on `marvel_train[3600:3625]`, temperature on `marvel_train[3700:3725]`; `marvel_val` "
        "was not read by training or selection."),
        (f"- Selection maps, all coverages: BCE {sel.get('net/bce', float('nan')):.4f} (prior mean "
        f"{sel.get('prior/bce', float('nan')):.4f}), IoU {sel.get('net/iou', float('nan')):.3f}, ECE "
        f"{sel.get('net/ece', float('nan')):.4f}."),
        (f"- Wall time of the whole run (data and training): {s['wall_total_s'] / 60:.0f} min on a 2-core machine."
         if "wall_total_s" in s else "- Wall time of the whole run: not recorded."),
        (f"- Provenance of these training figures: {s['note']}" if "note" in s
         else "- Training figures: the trainer's summary.json."),
        "",
        "## Accuracy on held-out maps", "", markdown(result),
        ("Produced by `python -m services.bench.predictor_accuracy --card` "
        f"(`{result['maps']}`)."), ""]
    if config_text:
        lines += ["## Training config", "", "```toml", config_text.strip(), "```", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Command line (see the module docstring)."""
    p = argparse.ArgumentParser(prog="python -m services.bench.predictor_accuracy", description=__doc__.split("\n")[0])
    p.add_argument("--weights", default="policy_weights/predictor/predictor.pt")
    p.add_argument("--maps", default="../shared/maps/marvel_val")
    p.add_argument("--limit", type=int, default=None, help="first N maps only")
    p.add_argument("--summary", default=None, help="the trainer's summary.json (default: the one next to the "
                   "weights, which the trainer's export writes, else runs/train/predictor/summary.json)")
    p.add_argument("--config", default="deploy/train/predictor.toml", help="the training config (for the card)")
    p.add_argument("--out", default="deploy/results/predictor")
    p.add_argument("--card", action="store_true", help="also write MODEL_CARD.md next to the weights")
    a = p.parse_args(argv)
    import torch

    from services.trainer.predictor_data import selection_chunk
    from shared.errors import SwarmError
    from shared.policy.predictor import load_predictor
    from shared.world.mapspec import resolve_maps

    torch.set_num_threads(1)
    try:
        predictor = load_predictor(a.weights)
        sources = resolve_maps(a.maps, a.limit)
    except SwarmError as e:
        print(f"predictor_accuracy: {e}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    chunk = selection_chunk(sources, "explorer", 4, 120.0, 10.0, COVERAGES)
    result = {"maps": a.maps + (f"[:{a.limit}]" if a.limit else ""), "n_maps": len(sources), "weights": a.weights,
              **score_chunk(chunk, predictor), "wall_s": time.perf_counter() - t0}
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "predictor_accuracy.json").write_text(json.dumps(result, indent=1))
    (out / "predictor_accuracy.md").write_text(markdown(result))
    print(markdown(result))
    if a.card:
        beside = Path(a.weights).with_name("summary.json")
        summary_path = Path(a.summary) if a.summary else (
            beside if beside.is_file() else Path("runs/train/predictor/summary.json"))
        summary = json.loads(summary_path.read_text()) if summary_path.is_file() else None
        cfg = Path(a.config)
        card = model_card(result, summary, a.config if cfg.is_file() else None,
                          cfg.read_text() if cfg.is_file() else None)
        dest = Path(a.weights).parent / "MODEL_CARD.md"
        dest.write_text(card)
        if summary is not None:
            (Path(a.weights).parent / "summary.json").write_text(json.dumps(summary, indent=1))
        print(f"wrote {dest}")
    return 0


if __name__ == "__main__":  # pragma: no cover - command line
    sys.exit(main())
