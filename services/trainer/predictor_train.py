"""`python -m services.trainer.predictor_train --config FILE`: train the map predictor (`shared.policy.predictor`).

One command runs the whole pipeline, resumably: (1) the self-supervised dataset (`predictor_data`: chunks that
exist are kept), the prior-mean baseline's free fraction and the selection and calibration beliefs (cached in the
run folder); (2) gradient steps (weighted BCE on the unknown cells of whole maps, or of random crops with
`optim.crop_cells`; AdamW with cosine decay) with
selection scores every `selection.every` steps (BCE, IoU of predicted free space and calibration error at each
coverage, for the network and the prior mean) and plain-data checkpoints every `run.checkpoint_every` steps;
(3) the best selection point (lowest mean BCE), its temperature fitted on the calibration maps, its final scores,
and the weights file (`<out>/predictor.pt`, and `run.export_path` with `run.export`).

Batches are a pure function of (seed, step) and of the dataset, so after an interruption the same command resumes
from the last checkpoint and gives the same next losses. The checkpoint is read with `torch.load(weights_only=True)`.
Logs: TensorBoard under `<out>/tb`, the curve in `<out>/curve.json`, the final figures in `<out>/summary.json`.

`marvel train --config FILE` runs the same pipeline for a predictor config (one with `[data]` or `[selection]`).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pickle
import sys
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from services.trainer.predictor_config import PredictorConfig, load_predictor_config
from services.trainer.predictor_data import (
    DataSpec,
    chunk_beliefs,
    dataset_chunks,
    load_chunk,
    prior_free_fraction,
    selection_chunk,
    write_dataset,
)
from shared.errors import SwarmError
from shared.eval.bench import Progress
from shared.policy.predictor import (
    PredictorNet,
    cells_from_coarse,
    coarse_inputs,
    coarse_targets,
    fit_temperature,
    n_parameters,
    prediction_scores,
    save_predictor,
)
from shared.world.cells import UNKNOWN
from shared.world.mapspec import MapSource, maps_exist, resolve_maps

CHECKPOINT_FORMAT = 1


def _maps(spec: str, fallback: str) -> list[MapSource]:
    return resolve_maps(spec if maps_exist(spec) else fallback)


def _identity(m: MapSource) -> str:
    return str(Path(m.path).resolve()) if m.path is not None else f"generated:{m.seed}"


def level_name(coverage: float) -> str:
    """`0.25` -> `"25"`: the key of a coverage level in scores and TensorBoard tags."""
    return f"{round(100 * coverage):d}"


def augment(belief: np.ndarray, gt_free: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The same random rotation by a multiple of 90 degrees (180 only, for non-square grids) and random mirror of
    a belief and its ground truth."""
    square = belief.shape[0] == belief.shape[1]
    k = int(rng.integers(4)) if square else 2 * int(rng.integers(2))
    b, g = np.rot90(belief, k), np.rot90(gt_free, k)
    if rng.integers(2):
        b, g = b[:, ::-1], g[:, ::-1]
    return b, g


def crop(belief: np.ndarray, gt_free: np.ndarray, size_cells: int, factor: int, rng: np.random.Generator
         ) -> tuple[np.ndarray, np.ndarray]:
    """A random square crop of `size_cells` (whole grid if 0 or larger), its corner on the coarse lattice."""
    h, w = belief.shape
    if size_cells <= 0 or (size_cells >= h and size_cells >= w):
        return belief, gt_free
    sh, sw = min(size_cells, h), min(size_cells, w)
    y0 = int(rng.integers((h - sh) // factor + 1)) * factor
    x0 = int(rng.integers((w - sw) // factor + 1)) * factor
    return belief[y0:y0 + sh, x0:x0 + sw], gt_free[y0:y0 + sh, x0:x0 + sw]


def weighted_bce(logits: torch.Tensor, target: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Mean per-unknown-cell BCE of coarse logits against coarse targets weighted by unknown-cell counts."""
    total = F.binary_cross_entropy_with_logits(logits, target, weight=weight, reduction="sum")
    return total / weight.sum().clamp(min=1.0)


def constant_bce(p: float, target: torch.Tensor, weight: torch.Tensor) -> float:
    """The same loss for the constant prediction `p` (the prior mean)."""
    lp, lq = math.log(max(p, 1e-6)), math.log(max(1 - p, 1e-6))
    total = (weight * -(target * lp + (1 - target) * lq)).sum()
    return float(total / weight.sum().clamp(min=1.0))


class PredictorTrainer:
    """State of one predictor run (everything but the data and the selection sets is checkpointed).

    Args:
        cfg: The run's configuration.
        clock: Seconds, monotonic (injected for the wall-time figures).
    """

    def __init__(self, cfg: PredictorConfig, clock: Callable[[], float] = time.perf_counter) -> None:
        self.cfg = cfg
        self.clock = clock
        self.out = Path(cfg.run.out)
        self.out.mkdir(parents=True, exist_ok=True)
        torch.manual_seed(cfg.run.seed)
        self.net = PredictorNet(cfg.net)
        self.opt = torch.optim.AdamW(self.net.parameters(), lr=cfg.optim.lr, weight_decay=cfg.optim.weight_decay)
        self.step = 0
        self.curve: list[dict[str, Any]] = []
        self.train_time_s = 0.0
        self.samples = 0
        self.best: dict[str, Any] | None = None
        self.best_state: dict[str, torch.Tensor] | None = None
        self.prior: float | None = None
        self.data_stats: dict[str, float] = {}
        self.segment = {"loss": 0.0, "loss_prior": 0.0, "steps": 0.0}
        """Sums of the training losses since the last selection point (its `train/...` entries are their means)."""
        self.train_maps = _maps(cfg.data.maps, cfg.data.fallback_maps)
        s = cfg.selection
        self.sel_maps = _maps(s.maps, s.fallback_maps)
        self.cal_maps = _maps(s.calibration_maps, s.calibration_fallback_maps)
        train_ids = {_identity(m) for m in self.train_maps}
        sel_ids, cal_ids = {_identity(m) for m in self.sel_maps}, {_identity(m) for m in self.cal_maps}
        for what, ids in (("selection", sel_ids), ("calibration", cal_ids)):
            if ids & train_ids:
                raise SwarmError(f"{len(ids & train_ids)} {what} map(s) are also training maps (e.g. "
                                 f"{min(ids & train_ids)}): selection must use maps the run does not train on")
        if sel_ids & cal_ids:
            raise SwarmError(f"{len(sel_ids & cal_ids)} map(s) are both selection and calibration maps")
        self.chunks: list[Path] = []
        self.sel: dict[str, Any] | None = None
        self.cal: dict[str, Any] | None = None
        self._cached: tuple[int, dict[str, Any]] | None = None

    # ------------------------------------------------------------------ data
    @property
    def data_folder(self) -> Path:
        """Where the dataset's chunks live."""
        return Path(self.cfg.data.folder) if self.cfg.data.folder else self.out / "data"

    def data_spec(self) -> DataSpec:
        """The dataset's settings."""
        d = self.cfg.data
        return DataSpec(planners=tuple(d.planners), agents=tuple(d.agents), fov_deg=tuple(d.fov_deg),
                        range_m=tuple(d.range_m), coverages_per_episode=d.coverages_per_episode,
                        coverage_range=(d.coverage_min, d.coverage_max), max_steps=d.max_steps, seed=self.cfg.run.seed)

    def prepare(self) -> None:
        """Make what is missing: dataset chunks, the prior mean, the selection and calibration beliefs."""
        d = self.cfg.data
        t0 = self.clock()
        stats = write_dataset(self.data_folder, self.train_maps, self.data_spec(), d.episodes, d.episodes_per_chunk,
                              d.workers)
        n_chunks = (d.episodes + d.episodes_per_chunk - 1) // d.episodes_per_chunk
        self.chunks = dataset_chunks(self.data_folder)[:n_chunks]
        if stats["chunks"] > 0:
            self.data_stats = {**stats, "prepare_wall_s": self.clock() - t0}
        if self.prior is None:
            self.prior = prior_free_fraction(self.chunks)
        self.data_stats["samples_total"] = float(sum(int(load_chunk(p)["map_row"].numel()) for p in self.chunks))
        self.sel = self._beliefs("selection", self.sel_maps)
        self.cal = self._beliefs("calibration", self.cal_maps)

    def _beliefs(self, name: str, sources: list[MapSource]) -> dict[str, Any]:
        path = self.out / f"{name}.pt"
        if path.is_file():
            return load_chunk(path)
        s = self.cfg.selection
        chunk = selection_chunk(sources, s.planner, s.n_agents, s.fov_deg, s.range_m, s.coverages,
                                self.cfg.data.max_steps)
        tmp = path.with_suffix(".tmp")
        torch.save(chunk, tmp)
        os.replace(tmp, path)
        return chunk

    def _chunk(self, index: int) -> dict[str, Any]:
        if self._cached is None or self._cached[0] != index:
            self._cached = (index, load_chunk(self.chunks[index]))
        return self._cached[1]

    def batch(self, step: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Inputs, targets and weights of gradient step `step` (a pure function of the seed, the step and the
        dataset)."""
        c, o = self.cfg, self.cfg.optim
        if not self.chunks:
            raise SwarmError("no data chunks: call prepare() first")
        k = step // o.batches_per_chunk
        epoch, j = divmod(k, len(self.chunks))
        order = np.random.default_rng(np.random.SeedSequence([c.run.seed, epoch, 0x65706F63])).permutation(
            len(self.chunks))
        chunk = self._chunk(int(order[j]))
        rng = np.random.default_rng(np.random.SeedSequence([c.run.seed, step, 0x62617463]))
        rows = rng.integers(int(chunk["map_row"].numel()), size=o.batch_size)
        beliefs, gt_free = chunk_beliefs(chunk, rows)
        bs, gs = [], []
        for belief, free in zip(beliefs, gt_free, strict=True):
            b, g = augment(belief, free, rng) if o.augment else (belief, free)
            b, g = crop(b, g, o.crop_cells, c.net.factor, rng)
            bs.append(np.ascontiguousarray(b))
            gs.append(np.ascontiguousarray(g))
        belief_t = torch.from_numpy(np.stack(bs))
        gt_t = torch.from_numpy(np.stack(gs))
        target, weight = coarse_targets(belief_t, gt_t, c.net.factor)
        return coarse_inputs(belief_t, c.net.factor), target, weight

    # ------------------------------------------------------------------ learning
    def lr_at(self, step: int) -> float:
        """Cosine decay from `optim.lr` to a tenth of it over `optim.steps`."""
        o = self.cfg.optim
        frac = min(step / max(o.steps, 1), 1.0)
        return o.lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * frac)))

    def train_step(self) -> dict[str, float]:
        """One gradient step; returns its loss and the prior mean's loss on the same batch."""
        x, target, weight = self.batch(self.step)
        for group in self.opt.param_groups:
            group["lr"] = self.lr_at(self.step)
        self.net.train()
        loss = weighted_bce(self.net(x), target, weight)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.net.parameters(), self.cfg.optim.grad_clip)
        self.opt.step()
        self.step += 1
        self.samples += int(x.shape[0])
        return {"loss": loss.item(), "loss_prior": constant_bce(self.prior if self.prior is not None else 0.5,
                                                                target, weight)}

    # ------------------------------------------------------------------ scores
    def logits(self, chunk: dict[str, Any], net: PredictorNet | None = None, batch: int = 8
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Coarse logits, targets and weights of every belief of a chunk (whole maps, eval mode)."""
        model = (net or self.net).eval()
        factor = model.cfg.factor
        n = int(chunk["map_row"].numel())
        zs, ts, ws = [], [], []
        with torch.inference_mode():
            for lo in range(0, n, batch):
                beliefs, gt_free = chunk_beliefs(chunk, np.arange(lo, min(lo + batch, n)))
                b, g = torch.from_numpy(beliefs), torch.from_numpy(gt_free)
                t, w = coarse_targets(b, g, factor)
                zs.append(model(coarse_inputs(b, factor)).numpy())
                ts.append(t.numpy())
                ws.append(w.numpy())
        return np.concatenate(zs), np.concatenate(ts), np.concatenate(ws)

    def scores(self, chunk: dict[str, Any], net: PredictorNet | None = None, temperature: float = 1.0
               ) -> dict[str, float]:
        """Cell-level scores (`prediction_scores`) of the network and of the prior mean, per coverage level
        (`<model>/<metric>_<level>`) and over all levels (`<model>/<metric>`)."""
        model = net or self.net
        factor = model.cfg.factor
        z, _t, _w = self.logits(chunk, model)
        p_coarse = 1.0 / (1.0 + np.exp(-z / temperature))
        n = int(chunk["map_row"].numel())
        beliefs, gt_free = chunk_beliefs(chunk, np.arange(n))
        p_net = np.stack([cells_from_coarse(p_coarse[i], beliefs[i], factor) for i in range(n)])
        prior = self.prior if self.prior is not None else 0.5
        p_prior = np.where(beliefs == UNKNOWN, np.float32(prior), p_net)
        unknown = beliefs == UNKNOWN
        levels = chunk["target"].numpy()
        out: dict[str, float] = {}
        coverages = self.cfg.selection.coverages
        for model_name, p in (("net", p_net), ("prior", p_prior)):
            for key, value in prediction_scores(p, gt_free, unknown).items():
                out[f"{model_name}/{key}"] = value
            for li, cov in enumerate(coverages):
                sel = levels == li
                if not sel.any():
                    continue
                for key, value in prediction_scores(p[sel], gt_free[sel], unknown[sel]).items():
                    if key in ("bce", "iou", "ece", "brier"):
                        out[f"{model_name}/{key}_{level_name(cov)}"] = value
        out["beliefs"] = float(n)
        return out

    # ------------------------------------------------------------------ checkpoints
    @property
    def ckpt_path(self) -> Path:
        """The run's checkpoint file."""
        return self.out / "checkpoint.pt"

    def save(self) -> None:
        """Write the checkpoint atomically (plain data)."""
        state = {"format": CHECKPOINT_FORMAT, "step": self.step, "net": self.net.state_dict(),
                 "opt": self.opt.state_dict(), "curve": self.curve, "train_time_s": self.train_time_s,
                 "samples": self.samples, "best": self.best, "best_state": self.best_state, "prior": self.prior,
                 "data_stats": self.data_stats, "segment": self.segment,
                 "config": asdict(self.cfg)}
        tmp = self.ckpt_path.with_suffix(".tmp")
        torch.save(state, tmp)
        os.replace(tmp, self.ckpt_path)
        (self.out / "curve.json").write_text(json.dumps(self.curve, indent=1))

    def load(self) -> bool:
        """Resume from the checkpoint if there is one.

        Raises:
            SwarmError: the checkpoint holds pickled objects, or another network configuration.
        """
        if not self.ckpt_path.is_file():
            return False
        try:
            state = torch.load(self.ckpt_path, map_location="cpu", weights_only=True)
        except pickle.UnpicklingError as e:
            raise SwarmError(f"{self.ckpt_path}: not a plain-data checkpoint: {str(e).splitlines()[0]}") from e
        if state.get("format") != CHECKPOINT_FORMAT:
            raise SwarmError(f"{self.ckpt_path}: checkpoint format {state.get('format')!r}, expected "
                             f"{CHECKPOINT_FORMAT}")
        if state["config"]["net"] != asdict(self.cfg.net):
            raise SwarmError(f"{self.ckpt_path}: written for net {state['config']['net']}, the config says "
                             f"{asdict(self.cfg.net)}; use another run.out")
        self.net.load_state_dict(state["net"])
        self.opt.load_state_dict(state["opt"])
        self.step = int(state["step"])
        self.curve = list(state["curve"])
        self.train_time_s = float(state["train_time_s"])
        self.samples = int(state["samples"])
        self.best, self.best_state = state["best"], state["best_state"]
        self.prior = None if state["prior"] is None else float(state["prior"])
        self.data_stats = dict(state["data_stats"])
        self.segment = {k: float(v) for k, v in state["segment"].items()}
        return True

    # ------------------------------------------------------------------ the loop
    def _select(self, writer: Any) -> dict[str, Any]:
        assert self.sel is not None
        v = self.scores(self.sel)
        point: dict[str, Any] = {"step": self.step, "train_time_s": self.train_time_s, "samples": self.samples, **v}
        if self.segment["steps"] > 0:
            point["train/loss"] = self.segment["loss"] / self.segment["steps"]
            point["train/loss_prior_mean"] = self.segment["loss_prior"] / self.segment["steps"]
        self.segment = {"loss": 0.0, "loss_prior": 0.0, "steps": 0.0}
        self.curve.append(point)
        if self.best is None or v["net/bce"] < self.best["net/bce"]:
            self.best = point
            self.best_state = {k: t.detach().clone() for k, t in self.net.state_dict().items()}
        for k, val in v.items():
            if "/" in k:
                writer.add_scalar(f"selection/{k}", val, self.step)
        (self.out / "curve.json").write_text(json.dumps(self.curve, indent=1))
        return point

    def run(self, progress: bool = True, until_step: int | None = None) -> dict[str, Any]:
        """Prepare, train to `optim.steps` (or `until_step`), then finish (calibrate, score, write the weights)
        once the last step is done. Resumes from the checkpoint if there is one."""
        from torch.utils.tensorboard import SummaryWriter

        cfg = self.cfg
        torch.set_num_threads(cfg.run.torch_threads)
        if cfg.run.nice > 0:
            os.nice(cfg.run.nice)
        self.load()
        self.prepare()
        writer = SummaryWriter(str(self.out / "tb"))
        end = cfg.optim.steps if until_step is None else min(until_step, cfg.optim.steps)
        bar = Progress(cfg.optim.steps) if progress else None
        if bar:
            bar.done = self.step
        try:
            if not self.curve:
                self._select(writer)
            while self.step < end:
                t0 = self.clock()
                stats = self.train_step()
                self.train_time_s += self.clock() - t0
                self.segment = {"loss": self.segment["loss"] + stats["loss"],
                                "loss_prior": self.segment["loss_prior"] + stats["loss_prior"],
                                "steps": self.segment["steps"] + 1}
                writer.add_scalar("train/loss", stats["loss"], self.step)
                writer.add_scalar("train/loss_prior_mean", stats["loss_prior"], self.step)
                writer.add_scalar("train/lr", self.lr_at(self.step), self.step)
                if self.step % cfg.selection.every == 0 or self.step == cfg.optim.steps:
                    point = self._select(writer)
                    if bar:
                        bar.stream.write(f"\nstep {self.step}: selection BCE {point['net/bce']:.4f} (prior "
                                         f"{point['prior/bce']:.4f}), IoU {point['net/iou']:.3f}\n")
                if self.step % cfg.run.checkpoint_every == 0:
                    self.save()
                if bar:
                    bar.advance(f"loss {stats['loss']:.4f} / prior {stats['loss_prior']:.4f}")
        finally:
            writer.close()
        self.save()
        if self.step < cfg.optim.steps:
            return {"step": self.step, "finished": False}
        return self.finish()

    def finish(self) -> dict[str, Any]:
        """Calibrate the best selection point, score it, write `<out>/predictor.pt` and `<out>/summary.json`."""
        assert self.sel is not None and self.cal is not None
        cfg = self.cfg
        net = PredictorNet(cfg.net)
        net.load_state_dict(self.best_state if self.best_state is not None else self.net.state_dict())
        z, t, w = self.logits(self.cal, net)
        temperature = fit_temperature(z, t, w)
        prior = self.prior if self.prior is not None else 0.5
        raw = self.scores(self.sel, net, 1.0)
        calibrated = self.scores(self.sel, net, temperature)
        summary = {
            "parameters": n_parameters(net), "steps": self.step, "samples_seen": self.samples,
            "train_time_s": self.train_time_s, "torch_threads": cfg.run.torch_threads,
            "best_step": None if self.best is None else self.best["step"], "temperature": temperature,
            "p_free_prior": prior, "data": self.data_stats,
            "selection_maps": len(self.sel_maps), "calibration_maps": len(self.cal_maps),
            "train_loss_last": self.curve[-1].get("train/loss") if self.curve else None,
            "train_loss_prior_mean_last": self.curve[-1].get("train/loss_prior_mean") if self.curve else None,
            "selection_uncalibrated": raw, "selection": calibrated,
        }
        meta = {k: summary[k] for k in ("parameters", "steps", "samples_seen", "train_time_s", "best_step")}
        save_predictor(self.out / "predictor.pt", net, temperature, prior, meta)
        if cfg.run.export:
            save_predictor(cfg.run.export_path, net, temperature, prior, meta)
        (self.out / "summary.json").write_text(json.dumps(summary, indent=1))
        if cfg.run.export:
            Path(cfg.run.export_path).with_name("summary.json").write_text(json.dumps(summary, indent=1))
        return {"finished": True, **summary}


def main(argv: list[str] | None = None) -> int:
    """Command line: `--config FILE` [--quiet]."""
    ap = argparse.ArgumentParser(prog="python -m services.trainer.predictor_train", description=__doc__.split("\n")[0])
    ap.add_argument("--config", default=None, help="TOML file (fields: services/trainer/predictor_config.py)")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    try:
        cfg = load_predictor_config(args.config)
        res = PredictorTrainer(cfg).run(progress=not args.quiet)
    except SwarmError as e:
        print(f"predictor_train: {e}", file=sys.stderr)
        return 2
    if res.get("finished"):
        s = res["selection"]
        print(f"trained {res['steps']} steps ({res['samples_seen']} beliefs, {res['parameters']} parameters) in "
              f"{res['train_time_s']:.0f} s; selection BCE {s['net/bce']:.4f} vs prior mean {s['prior/bce']:.4f}, "
              f"IoU {s['net/iou']:.3f}, ECE {s['net/ece']:.4f} (T = {res['temperature']:.3f})")
    return 0


if __name__ == "__main__":  # pragma: no cover - command line
    raise SystemExit(main())
