"""Self-supervised data of the map predictor: beliefs at many coverage levels from lockstep rollouts, labelled by
the ground truth.

An episode draws a rollout setting (planner, team size, FoV, range) and a seed from its episode number, plays a
lockstep episode on one map and keeps the belief each time the explored rate first passes one of a few sorted
coverage targets drawn for it. In a lockstep world a known cell holds its ground-truth value, so a belief is its
map plus a known-cell mask: a chunk stores each map once (uint8 cell codes) and each sample as its bit-packed
known mask (uint8), which is 1 bit per cell instead of 8. Chunks are plain tensors (`torch.load(weights_only=True)`)
written atomically as `chunk-NNNNN.pt`; a dataset folder is resumable (existing chunks are kept) and the same
settings give the same chunks.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from shared.errors import SwarmError
from shared.eval.bench import episode_seed
from shared.planning.registry import make_planner
from shared.sim.loop import PlannerDecider, StepOutcome, run_loop
from shared.world.cells import FREE, OUTSIDE, UNKNOWN
from shared.world.config import WorldConfig
from shared.world.maps import GridMap
from shared.world.mapspec import MapSource
from shared.world.world import ExplorationWorld

CHUNK_FORMAT = 1
"""Version of the chunk layout, checked when a chunk is read."""


@dataclass(frozen=True)
class RolloutSetting:
    """How one data episode is played."""

    planner: str
    n_agents: int
    fov_deg: float
    range_m: float
    seed: int


@dataclass(frozen=True)
class DataSpec:
    """What a dataset is made of (the `[data]` section of a predictor config, less where it is written)."""

    planners: tuple[str, ...] = ("explorer", "nearest")
    agents: tuple[int, ...] = (2, 4, 8)
    fov_deg: tuple[float, ...] = (90.0, 120.0, 180.0)
    range_m: tuple[float, ...] = (10.0, 12.0, 15.0)
    coverages_per_episode: int = 8
    coverage_range: tuple[float, float] = (0.05, 0.97)
    max_steps: int = 128
    seed: int = 0


@dataclass(frozen=True)
class Snapshot:
    """One belief of an episode: which cells were known, and when."""

    known: np.ndarray
    """(H, W) bool."""
    explored: float
    """Explored rate of the belief (known free / ground-truth free)."""
    step: int
    target: int
    """Index of the first target this belief reached (the others it passed in the same step come after it)."""


def episode_setting(spec: DataSpec, episode: int) -> tuple[RolloutSetting, np.ndarray]:
    """The rollout setting and the sorted coverage targets of data episode `episode` (pure, seeded)."""
    rng = np.random.default_rng(np.random.SeedSequence([spec.seed, episode, 0x70726564]))
    setting = RolloutSetting(planner=spec.planners[int(rng.integers(len(spec.planners)))],
                             n_agents=int(spec.agents[int(rng.integers(len(spec.agents)))]),
                             fov_deg=float(spec.fov_deg[int(rng.integers(len(spec.fov_deg)))]),
                             range_m=float(spec.range_m[int(rng.integers(len(spec.range_m)))]),
                             seed=int(rng.integers(2**31)))
    lo, hi = spec.coverage_range
    targets = np.sort(rng.uniform(lo, hi, size=spec.coverages_per_episode))
    return setting, targets


def rollout_snapshots(grid: GridMap, setting: RolloutSetting, targets: Sequence[float], max_steps: int = 128
                      ) -> list[Snapshot]:
    """Play one lockstep episode and keep the belief where the explored rate first reaches each target.

    Targets already passed by the start state give the start belief; several targets passed in one step give
    one snapshot; targets never reached give none.

    Args:
        grid: Ground-truth map.
        setting: Planner, team and sensor of the episode.
        targets: Sorted explored-rate targets in [0, 1].
        max_steps: Decision steps before the episode is cut.
    """
    cfg = WorldConfig(fov_deg=setting.fov_deg, range_m=setting.range_m, max_steps=max_steps)
    world = ExplorationWorld(grid, setting.n_agents, cfg, setting.seed)
    planner = make_planner(setting.planner)
    planner.reset(setting.n_agents, cfg, setting.seed)
    todo = list(targets)
    out: list[Snapshot] = []

    def take(w: ExplorationWorld) -> None:
        rate = w.belief.explored_rate()
        if todo and rate >= todo[0]:
            first = len(targets) - len(todo)
            while todo and rate >= todo[0]:
                todo.pop(0)
            out.append(Snapshot(known=w.belief.known_mask().copy(), explored=rate, step=w.step_count, target=first))

    def on_step(w: ExplorationWorld, _outcome: StepOutcome) -> None:
        take(w)
        if not todo:
            w.done = True  # nothing more to keep: stop the episode early (the world is ours alone)

    take(world)
    if todo and not world.done:
        gt = grid if getattr(planner, "needs_ground_truth", False) else None
        run_loop(world, PlannerDecider(planner, gt), on_step)
    return out


def belief_from(gt: np.ndarray, known: np.ndarray) -> np.ndarray:
    """The belief codes of a lockstep belief: ground truth where known, UNKNOWN elsewhere, OUTSIDE kept."""
    out = np.where(known, gt, np.uint8(UNKNOWN)).astype(np.uint8)
    out[gt == OUTSIDE] = OUTSIDE
    return out


def make_chunk(sources: Sequence[MapSource], episodes: Sequence[int], spec: DataSpec,
               map_order: Sequence[int]) -> dict[str, Any]:
    """Play the given data episodes and pack their snapshots as a chunk of plain tensors.

    Args:
        sources: The dataset's maps.
        episodes: Data episode numbers; episode e plays map `sources[map_order[e % len(map_order)]]`.
        spec: Settings of the dataset.
        map_order: A permutation of the map indices (so consecutive episodes visit unrelated maps).

    Returns:
        See `pack_chunk`.
    """
    t0 = time.perf_counter()
    played: list[tuple[GridMap, RolloutSetting, list[Snapshot]]] = []
    for e in episodes:
        grid = sources[int(map_order[e % len(map_order)])].load()
        setting, targets = episode_setting(spec, e)
        played.append((grid, setting, rollout_snapshots(grid, setting, targets.tolist(), spec.max_steps)))
    return pack_chunk(played, list(episodes), list(spec.planners), time.perf_counter() - t0)


def selection_chunk(sources: Sequence[MapSource], planner: str, n_agents: int, fov_deg: float, range_m: float,
                    coverages: Sequence[float], max_steps: int = 128) -> dict[str, Any]:
    """Beliefs of model-selection maps at fixed explored rates: one episode per map, with the benchmark's start
    state of that map (`shared.eval.bench.episode_seed`), one belief per coverage it reaches (`target` says which).
    """
    t0 = time.perf_counter()
    played = []
    for src in sources:
        grid = src.load()
        setting = RolloutSetting(planner, n_agents, fov_deg, range_m, episode_seed(src.name))
        snaps = rollout_snapshots(grid, setting, list(coverages), max_steps)
        played.append((grid, setting, snaps))
    return pack_chunk(played, list(range(len(played))), [planner], time.perf_counter() - t0)


def pack_chunk(played: Sequence[tuple[GridMap, RolloutSetting, Sequence[Snapshot]]], episodes: Sequence[int],
               planners: list[str], rollout_s: float) -> dict[str, Any]:
    """Episodes' snapshots as a chunk of plain tensors.

    Returns:
        `format`, `height`, `width`, `gts` (M, H, W) uint8 codes (maps smaller than the chunk's largest are padded
        with OUTSIDE), `map_names`, `known_bits` (N, ceil(H W / 8)) uint8 packed known masks, `map_row` (N) int64
        into `gts`, `explored` (N) float32, `step`, `target`, `episode`, `n_agents` (N) int64, `fov_deg`,
        `range_m` (N) float32, `planner` (N) int64 into `planners`, `planners`, and `rollout_s`.
    """
    grids = [g for g, _s, _n in played]
    rows = [(m, snap, episodes[m], setting) for m, (_g, setting, snaps) in enumerate(played) for snap in snaps]
    h = max(g.shape[0] for g in grids)
    w = max(g.shape[1] for g in grids)
    gts = np.full((len(grids), h, w), OUTSIDE, dtype=np.uint8)
    for i, g in enumerate(grids):
        gts[i, : g.shape[0], : g.shape[1]] = g.gt
    known = np.zeros((len(rows), h, w), dtype=bool)
    for j, (_m, snap, _e, _st) in enumerate(rows):
        known[j, : snap.known.shape[0], : snap.known.shape[1]] = snap.known
    bits = np.packbits(known.reshape(len(rows), -1), axis=1) if rows else np.zeros((0, (h * w + 7) // 8), np.uint8)
    return {
        "format": CHUNK_FORMAT, "height": h, "width": w,
        "gts": torch.from_numpy(gts), "map_names": [g.name for g in grids],
        "known_bits": torch.from_numpy(np.ascontiguousarray(bits)),
        "map_row": torch.tensor([r[0] for r in rows], dtype=torch.int64),
        "explored": torch.tensor([r[1].explored for r in rows], dtype=torch.float32),
        "step": torch.tensor([r[1].step for r in rows], dtype=torch.int64),
        "target": torch.tensor([r[1].target for r in rows], dtype=torch.int64),
        "episode": torch.tensor([r[2] for r in rows], dtype=torch.int64),
        "n_agents": torch.tensor([r[3].n_agents for r in rows], dtype=torch.int64),
        "fov_deg": torch.tensor([r[3].fov_deg for r in rows], dtype=torch.float32),
        "range_m": torch.tensor([r[3].range_m for r in rows], dtype=torch.float32),
        "planner": torch.tensor([planners.index(r[3].planner) for r in rows], dtype=torch.int64),
        "planners": planners, "rollout_s": float(rollout_s),
    }


def chunk_beliefs(chunk: dict[str, Any], rows: np.ndarray | Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """Beliefs and ground-truth free masks of some samples of a chunk.

    Returns:
        (beliefs, gt_free): (n, H, W) uint8 codes and (n, H, W) bool.
    """
    h, w = int(chunk["height"]), int(chunk["width"])
    idx = torch.as_tensor(np.asarray(rows, dtype=np.int64))
    bits = chunk["known_bits"][idx].numpy()
    known = np.unpackbits(bits, axis=1, count=h * w).reshape(len(idx), h, w).astype(bool)
    gt = chunk["gts"][chunk["map_row"][idx]].numpy()
    belief = np.where(known, gt, np.uint8(UNKNOWN)).astype(np.uint8)
    belief[gt == OUTSIDE] = OUTSIDE
    return belief, gt == FREE


def load_chunk(path: str | Path) -> dict[str, Any]:
    """Read a chunk (plain data only).

    Raises:
        SwarmError: not a chunk of this format.
    """
    blob = torch.load(Path(path), map_location="cpu", weights_only=True)
    if not isinstance(blob, dict) or blob.get("format") != CHUNK_FORMAT:
        raise SwarmError(f"{path}: not a predictor data chunk of format {CHUNK_FORMAT}")
    return blob


def chunk_path(folder: str | Path, index: int) -> Path:
    """Where chunk `index` of a dataset folder lives."""
    return Path(folder) / f"chunk-{index:05d}.pt"


def _write_chunk(job: tuple[Sequence[MapSource], list[int], DataSpec, list[int], str]) -> tuple[str, int, float]:
    sources, episodes, spec, order, path = job
    torch.set_num_threads(1)
    chunk = make_chunk(sources, episodes, spec, order)
    tmp = Path(path).with_suffix(".tmp")
    torch.save(chunk, tmp)
    os.replace(tmp, path)
    return path, int(chunk["map_row"].numel()), float(chunk["rollout_s"])


def write_dataset(folder: str | Path, sources: Sequence[MapSource], spec: DataSpec, episodes: int,
                  episodes_per_chunk: int, workers: int = 1) -> dict[str, float]:
    """Write the chunks of a dataset folder that are not there yet (resumable: chunks are whole or absent).

    Returns:
        `chunks`, `samples` and `rollout_s` of the chunks written now, `wall_s`, and `samples_per_core_s`
        (samples per second of one core's rollout time).
    """
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    order = np.random.default_rng(np.random.SeedSequence([spec.seed, 0x6F72646572])).permutation(len(sources))
    n_chunks = (episodes + episodes_per_chunk - 1) // episodes_per_chunk
    jobs = []
    for k in range(n_chunks):
        p = chunk_path(out, k)
        if not p.is_file():
            eps = list(range(k * episodes_per_chunk, min((k + 1) * episodes_per_chunk, episodes)))
            jobs.append((list(sources), eps, spec, order.tolist(), str(p)))
    t0 = time.perf_counter()
    if workers > 1 and len(jobs) > 1:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            done = list(pool.map(_write_chunk, jobs))
    else:
        done = [_write_chunk(j) for j in jobs]
    samples = sum(d[1] for d in done)
    rollout_s = sum(d[2] for d in done)
    return {"chunks": float(len(done)), "samples": float(samples), "rollout_s": rollout_s,
            "wall_s": time.perf_counter() - t0, "samples_per_core_s": samples / max(rollout_s, 1e-9)}


def dataset_chunks(folder: str | Path) -> list[Path]:
    """The chunk files of a dataset folder, in order."""
    return sorted(Path(folder).glob("chunk-*.pt"))


def prior_free_fraction(chunks: Sequence[Path]) -> float:
    """The free fraction of the unknown in-map cells over every sample of the chunks (the prior-mean baseline)."""
    free = total = 0
    for path in chunks:
        c = load_chunk(path)
        n = int(c["map_row"].numel())
        for lo in range(0, n, 256):
            belief, gt_free = chunk_beliefs(c, np.arange(lo, min(lo + 256, n)))
            unknown = belief == UNKNOWN
            free += int(np.count_nonzero(unknown & gt_free))
            total += int(np.count_nonzero(unknown))
    return free / total if total else 0.5
