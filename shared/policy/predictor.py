"""Map prediction: the probability that each unknown cell of a belief grid is free.

A belief grid (FREE / OCCUPIED / UNKNOWN at 0.4 m cells, `shared.world.cells`) is pooled to a coarse grid
(`factor` x `factor` cells, 0.8 m by default). A coarse cell has four input channels: the fractions of its cells
that are known free, known occupied, unknown and inside the map (the last one marks the map's edges and padding).
A small U-Net outputs one logit per coarse cell: the log-odds that an unknown cell of it is free. Probabilities
are `sigmoid(logit / temperature)`, with the temperature fitted on held-out maps (temperature scaling: one scalar,
no extra forward passes, the ranking of the cells unchanged, which an ensemble or MC dropout would not give within
the latency budget). Cells take their coarse cell's probability (nearest upsampling); known cells keep 1 (free)
or 0 (occupied).

The prior-mean predictor (`PriorMeanPredictor`) has the same interface and predicts one constant for every
unknown cell, the training data's free fraction of unknown cells: the ablation "no learning".

This module lives beside the policies (`shared.policy`) because it holds a torch network and its weights file;
the planners (`shared.planning`, one layer up) can use it, the world (`shared.world`, below) needs no torch.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Annotated, Any, Protocol

import numpy as np
import torch
import torch.nn.functional as F
from pydantic import ConfigDict, Field, Strict
from torch import nn

from shared.policy.checkpoint import read_weights
from shared.world.cells import FREE, OCCUPIED, OUTSIDE, UNKNOWN

N_INPUTS = 4
"""Input channels of a coarse cell: fraction known free, known occupied, unknown, inside the map."""
WEIGHTS_FORMAT = "marvel-predictor-v1"


@dataclass(frozen=True)
class PredictorNetConfig:
    """Size of the predictor network. A plain dataclass; the annotations let pydantic check a `[net]` table."""

    __pydantic_config__ = ConfigDict(extra="forbid")

    factor: Annotated[int, Strict(), Field(ge=1, le=8)] = 2
    """Cells per coarse cell along each axis (2 = 0.8 m coarse cells at 0.4 m cells)."""
    width: Annotated[int, Strict(), Field(ge=1, le=256)] = 8
    """Channels of the finest level; each coarser level doubles them (capped at 4x). 8 with 4 levels is 121k
    parameters and ~13 ms per 250x250-cell map on one core; 12 or 16 wide takes 20-35 ms (measured)."""
    levels: Annotated[int, Strict(), Field(ge=1, le=5)] = 4
    """Resolution levels of the encoder (each halves the grid); a dilated bottleneck sits below the last."""


def coarse_inputs(belief: torch.Tensor, factor: int) -> torch.Tensor:
    """Pool belief codes to the predictor's input channels.

    Args:
        belief: (H, W) or (B, H, W) uint8 cell codes (FREE, OCCUPIED, UNKNOWN; OUTSIDE for padding).
        factor: Cells per coarse cell along each axis. A grid whose sides are not multiples of it is padded
            with OUTSIDE cells at the bottom and right.

    Returns:
        (B, 4, ceil(H / factor), ceil(W / factor)) float32: per coarse cell the fraction of its cells that are
        known free, known occupied, unknown and inside the map.
    """
    b = belief if belief.dim() == 3 else belief[None]
    h, w = int(b.shape[-2]), int(b.shape[-1])
    ph, pw = (-h) % factor, (-w) % factor
    if ph or pw:
        b = F.pad(b, (0, pw, 0, ph), value=OUTSIDE)
    chans = torch.stack([b == FREE, b == OCCUPIED, b == UNKNOWN, b != OUTSIDE], dim=1).to(torch.float32)
    return F.avg_pool2d(chans, factor) if factor > 1 else chans


def coarse_targets(belief: torch.Tensor, gt_free: torch.Tensor, factor: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Labels of the coarse cells: the free fraction of their unknown cells, and how many unknown cells they hold.

    Args:
        belief: (B, H, W) uint8 cell codes.
        gt_free: (B, H, W) bool, True where the ground truth is free.
        factor: As in `coarse_inputs`.

    Returns:
        (target, weight), both (B, Hc, Wc) float32: target in [0, 1] (0 where there is no unknown cell), weight =
        number of unknown cells. BCE with these is the per-cell BCE of nearest-upsampled predictions.
    """
    unknown = (belief == UNKNOWN).to(torch.float32)
    free_unknown = unknown * gt_free.to(torch.float32)
    h, w = int(belief.shape[-2]), int(belief.shape[-1])
    ph, pw = (-h) % factor, (-w) % factor
    if ph or pw:
        unknown, free_unknown = F.pad(unknown, (0, pw, 0, ph)), F.pad(free_unknown, (0, pw, 0, ph))
    n = factor * factor
    weight = F.avg_pool2d(unknown[:, None], factor)[:, 0] * n if factor > 1 else unknown
    hits = F.avg_pool2d(free_unknown[:, None], factor)[:, 0] * n if factor > 1 else free_unknown
    return hits / weight.clamp(min=1.0), weight


def _conv(c_in: int, c_out: int, dilation: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, padding=dilation, dilation=dilation), nn.ReLU(inplace=True))


class PredictorNet(nn.Module):
    """A small U-Net on the coarse grid: 4 input channels in, one free-space logit per coarse cell out.

    Each encoder level is two 3x3 convolutions (one at the finest level, where a convolution costs most), then a
    2x2 max-pool (ceil mode, so odd sides work); the bottleneck is two 3x3 convolutions with dilation 2 and 4
    (receptive field of several tens of metres); each decoder level upsamples (nearest) to its skip's size,
    concatenates and applies two 3x3 convolutions (one at the finest level).
    """

    def __init__(self, cfg: PredictorNetConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg or PredictorNetConfig()
        c = self.cfg
        widths = [c.width * min(2 ** i, 4) for i in range(c.levels)]
        self.enc = nn.ModuleList()
        c_in = N_INPUTS
        for i, w in enumerate(widths):  # the finest level, the costliest, has one convolution each way
            self.enc.append(_conv(c_in, w) if i == 0 else nn.Sequential(_conv(c_in, w), _conv(w, w)))
            c_in = w
        self.mid = nn.Sequential(_conv(c_in, c_in, 2), _conv(c_in, c_in, 4))
        self.dec = nn.ModuleList()
        for i, w in reversed(list(enumerate(widths))):
            self.dec.append(_conv(c_in + w, w) if i == 0 else nn.Sequential(_conv(c_in + w, w), _conv(w, w)))
            c_in = w
        self.head = nn.Conv2d(c_in, 1, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 4, Hc, Wc) inputs -> (B, Hc, Wc) logits."""
        skips = []
        for block in self.enc:
            x = block(x)
            skips.append(x)
            x = F.max_pool2d(x, 2, ceil_mode=True)
        x = self.mid(x)
        for block, skip in zip(self.dec, reversed(skips), strict=True):
            x = F.interpolate(x, size=skip.shape[-2:], mode="nearest")
            x = block(torch.cat([x, skip], dim=1))
        return self.head(x)[:, 0]


def n_parameters(net: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in net.parameters() if p.requires_grad)


def cells_from_coarse(p_coarse: np.ndarray, belief: np.ndarray, factor: int) -> np.ndarray:
    """Per-cell P(free): known cells 1 (free) or 0 (occupied or outside), unknown cells their coarse cell's value.

    Args:
        p_coarse: (Hc, Wc) probabilities of the unknown part of each coarse cell.
        belief: (H, W) uint8 cell codes.
        factor: Cells per coarse cell.

    Returns:
        (H, W) float32.
    """
    h, w = belief.shape
    up = np.repeat(np.repeat(p_coarse, factor, axis=0), factor, axis=1)[:h, :w]
    out = (belief == FREE).astype(np.float32)
    unknown = belief == UNKNOWN
    out[unknown] = up[unknown]
    return out


class MapPredictor(Protocol):
    """Anything that predicts P(free) of a belief's cells."""

    name: str

    def predict_cells(self, belief: np.ndarray) -> np.ndarray:
        """(H, W) uint8 cell codes -> (H, W) float32 P(free) (known cells 1 or 0)."""
        ...


@dataclass
class PriorMeanPredictor:
    """The ablation: every unknown cell is free with the training data's mean probability `p_free`."""

    p_free: float
    name: str = "prior-mean"

    def predict_cells(self, belief: np.ndarray) -> np.ndarray:
        """(H, W) uint8 cell codes -> (H, W) float32 P(free): known cells 1 or 0, unknown cells `p_free`."""
        out = (belief == FREE).astype(np.float32)
        out[belief == UNKNOWN] = np.float32(self.p_free)
        return out


class LearnedPredictor:
    """The network behind the `MapPredictor` interface, on the CPU, in eval mode.

    Args:
        net: A trained network.
        temperature: Logits are divided by it before the sigmoid (1 = as trained).
        p_free_prior: The training data's free fraction of unknown cells (kept for the ablation and the card).
    """

    name = "learned"

    def __init__(self, net: PredictorNet, temperature: float = 1.0, p_free_prior: float = 0.5) -> None:
        self.net = net.eval()
        self.factor = net.cfg.factor
        self.temperature = float(temperature)
        self.p_free_prior = float(p_free_prior)

    def logits_coarse(self, belief: np.ndarray) -> np.ndarray:
        """(H, W) uint8 cell codes -> (Hc, Wc) float32 logits (before the temperature)."""
        with torch.inference_mode():
            x = coarse_inputs(torch.from_numpy(np.ascontiguousarray(belief, dtype=np.uint8)), self.factor)
            return self.net(x)[0].numpy()

    def predict_coarse(self, belief: np.ndarray) -> np.ndarray:
        """(H, W) uint8 cell codes -> (Hc, Wc) float32 P(free) of each coarse cell's unknown part (calibrated)."""
        z = self.logits_coarse(belief) / self.temperature
        with np.errstate(over="ignore"):  # exp(-z) overflows to inf for very closed cells: P(free) is then 0
            return (1.0 / (1.0 + np.exp(-z))).astype(np.float32)

    def predict_cells(self, belief: np.ndarray) -> np.ndarray:
        """(H, W) uint8 cell codes -> (H, W) float32 P(free) (known cells 1 or 0)."""
        return cells_from_coarse(self.predict_coarse(belief), belief, self.factor)

    def prior(self) -> PriorMeanPredictor:
        """The prior-mean predictor of the same training data."""
        return PriorMeanPredictor(self.p_free_prior)


def save_predictor(path: str | Path, net: PredictorNet, temperature: float, p_free_prior: float,
                   meta: dict[str, Any] | None = None) -> Path:
    """Write a predictor (configuration, float32 parameters, temperature, prior) as plain data to `path`."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu() for k, v in net.state_dict().items()}
    tmp = p.with_suffix(p.suffix + ".tmp")
    torch.save({"format": WEIGHTS_FORMAT, "net": asdict(net.cfg), "state_dict": state,
                "temperature": float(temperature), "p_free_prior": float(p_free_prior), "meta": meta or {}}, tmp)
    tmp.replace(p)
    return p


def load_predictor(path: str | Path) -> LearnedPredictor:
    """Read a predictor written by `save_predictor` (plain data only: `torch.load(weights_only=True)`).

    Raises:
        SwarmError: the file is missing or is not a predictor file.
    """
    blob = read_weights(path, WEIGHTS_FORMAT, "map-predictor", "marvel train --config deploy/train/predictor.toml")
    net = PredictorNet(PredictorNetConfig(**blob["net"]))
    net.load_state_dict(blob["state_dict"])
    return LearnedPredictor(net, float(blob["temperature"]), float(blob["p_free_prior"]))


# ---------------------------------------------------------------------------------------------- scores
def prediction_scores(p_free: np.ndarray, gt_free: np.ndarray, unknown: np.ndarray, n_bins: int = 10
                      ) -> dict[str, float]:
    """How well P(free) predicts the unknown cells (pure; the inputs may be stacks of several grids).

    Args:
        p_free: Predicted probabilities, any shape.
        gt_free: Bool, same shape: the ground truth is free.
        unknown: Bool, same shape: the cells to score (unknown and inside the map).
        n_bins: Equal-width probability bins of the calibration error.

    Returns:
        `bce` (mean per-cell binary cross-entropy [nats]), `brier`, `iou` (of predicted free space, p > 0.5,
        against the free unknown cells), `ece` (expected calibration error: the cell-weighted mean |mean p -
        free fraction| over the bins), `free_fraction` and `cells` (how many were scored).
    """
    p = p_free[unknown].astype(np.float64)
    y = gt_free[unknown].astype(np.float64)
    n = p.size
    if n == 0:
        return {"bce": 0.0, "brier": 0.0, "iou": 1.0, "ece": 0.0, "free_fraction": 0.0, "cells": 0.0}
    pc = np.clip(p, 1e-6, 1 - 1e-6)
    bce = float(-np.mean(y * np.log(pc) + (1 - y) * np.log(1 - pc)))
    pred = p > 0.5
    truth = y > 0.5
    union = int(np.count_nonzero(pred | truth))
    iou = float(np.count_nonzero(pred & truth)) / union if union else 1.0
    bins = np.minimum((p * n_bins).astype(np.int64), n_bins - 1)
    sum_p = np.bincount(bins, weights=p, minlength=n_bins)
    sum_y = np.bincount(bins, weights=y, minlength=n_bins)
    ece = float(np.sum(np.abs(sum_p - sum_y)) / n)
    return {"bce": bce, "brier": float(np.mean((p - y) ** 2)), "iou": iou, "ece": ece,
            "free_fraction": float(y.mean()), "cells": float(n)}


def fit_temperature(logits: np.ndarray, targets: np.ndarray, weights: np.ndarray) -> float:
    """The temperature T minimising the weighted BCE of `sigmoid(logits / T)` (golden-section search on log T
    over [0.1, 10]).

    Args:
        logits: Coarse logits, any shape.
        targets: Free fraction of each coarse cell's unknown cells, same shape.
        weights: Unknown cells of each coarse cell, same shape.
    """
    z, t, w = (np.asarray(a, dtype=np.float64).ravel() for a in (logits, targets, weights))
    keep = w > 0
    z, t, w = z[keep], t[keep], w[keep]
    if z.size == 0:
        return 1.0

    def loss(log_temp: float) -> float:
        s = z / np.exp(log_temp)
        # BCE with logits, stable: max(s, 0) - s t + log(1 + exp(-|s|))
        return float(np.sum(w * (np.maximum(s, 0) - s * t + np.log1p(np.exp(-np.abs(s))))))

    lo, hi = np.log(0.1), np.log(10.0)
    g = (np.sqrt(5.0) - 1) / 2
    a, b = hi - g * (hi - lo), lo + g * (hi - lo)
    fa, fb = loss(a), loss(b)
    for _ in range(60):
        if fa < fb:
            hi, b, fb = b, a, fa
            a = hi - g * (hi - lo)
            fa = loss(a)
        else:
            lo, a, fa = a, b, fb
            b = lo + g * (hi - lo)
            fb = loss(b)
    return float(np.exp((lo + hi) / 2))
