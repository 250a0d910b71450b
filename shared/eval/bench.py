"""The lockstep benchmark: episodes over maps x team sizes x seeds in parallel processes, and their report.

Every episode is fully seeded: its seed is derived from the map name and the seed number, so the same map and
seed give the same episode whatever else the run contains.
"""

from __future__ import annotations

import json
import os
import re
import sys
import time
import zlib
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, TextIO

from shared.eval.episode import run_episode
from shared.eval.report import coverage_curves, markdown_table, summarise
from shared.planning.registry import make_planner
from shared.world.config import WorldConfig
from shared.world.maps import MapSource, resolve_maps


@dataclass(frozen=True)
class BenchSettings:
    """One benchmark run."""

    planners: tuple[str, ...] = ("nearest",)
    """Planner names."""
    maps: str = "generated:10"
    """Map specification: a folder of reference PNGs, a file, or generated:N."""
    agents: tuple[int, ...] = (4,)
    """Team sizes."""
    fov_deg: tuple[float, ...] = (120.0,)
    """Sensor fields of view [deg]."""
    range_m: tuple[float, ...] = (10.0,)
    """Sensor ranges [m]."""
    seeds: int = 1
    """Episodes per map and setting (seed numbers 0..seeds-1)."""
    workers: int = 1
    """Worker processes."""
    out: str = "runs/bench"
    """Output folder."""
    limit: int | None = None
    """Use only the first `limit` maps."""
    sticky_frontier_passes: int = WorldConfig().sticky_frontier_passes
    """World setting, see WorldConfig."""


@dataclass(frozen=True)
class Job:
    """One episode to run."""

    planner: str
    source: MapSource
    n_agents: int
    fov_deg: float
    range_m: float
    seed_index: int
    sticky: int

    @property
    def episode_seed(self) -> int:
        """Seed of the episode: a hash of the map name and seed number."""
        return zlib.crc32(f"{self.source.name}:{self.seed_index}".encode()) & 0x7FFFFFFF

    @property
    def key(self) -> str:
        """File-name stem of the episode's JSON."""
        planner = re.sub(r"[^A-Za-z0-9.-]+", "-", self.planner)
        return f"{planner}_{self.n_agents}a_fov{self.fov_deg:g}_r{self.range_m:g}_{self.source.name}_s{self.seed_index}"


def run_job(job: Job) -> dict[str, Any]:
    """Run one job (in a worker process) and return its metrics as a dict."""
    cfg = WorldConfig(fov_deg=job.fov_deg, range_m=job.range_m, sticky_frontier_passes=job.sticky)
    metrics, _ = run_episode(job.source.load(), make_planner(job.planner), job.n_agents, cfg, job.episode_seed)
    d = metrics.to_dict()
    d["seed_index"] = job.seed_index
    d["key"] = job.key
    return d


def make_jobs(s: BenchSettings) -> list[Job]:
    """All jobs of a benchmark run, in a stable order."""
    sources = resolve_maps(s.maps, s.limit)
    for p in s.planners:
        make_planner(p)  # fail fast on unknown names
    return [Job(p, src, n, fov, rng, k, s.sticky_frontier_passes)
            for p in s.planners for n in s.agents for fov in s.fov_deg for rng in s.range_m
            for src in sources for k in range(s.seeds)]


class Progress:
    """A one-line progress bar on a stream."""

    def __init__(self, total: int, stream: TextIO = sys.stderr, width: int = 30) -> None:
        self.total, self.done, self.stream, self.width = total, 0, stream, width
        self.t0 = time.monotonic()

    def advance(self, note: str = "") -> None:
        """Count one finished item and redraw."""
        self.done += 1
        frac = self.done / max(self.total, 1)
        el = time.monotonic() - self.t0
        eta = el / frac - el if frac > 0 else 0.0
        bar = "#" * int(frac * self.width) + "." * (self.width - int(frac * self.width))
        self.stream.write(f"\r[{bar}] {self.done}/{self.total} {el:6.0f}s eta {eta:5.0f}s {note[:40]:<40}")
        if self.done == self.total:
            self.stream.write("\n")
        self.stream.flush()


def run_bench(s: BenchSettings, progress: bool = True) -> dict[str, Any]:
    """Run a benchmark and write its outputs.

    Writes `episodes/<key>.json` per episode, `summary.json`, `report.md` and `coverage.png` into `s.out`.

    Returns:
        The summary dict (also in summary.json).
    """
    out = Path(s.out)
    (out / "episodes").mkdir(parents=True, exist_ok=True)
    jobs = make_jobs(s)
    bar = Progress(len(jobs)) if progress else None
    results: list[dict[str, Any]] = []
    t0 = time.monotonic()

    def _keep(d: dict[str, Any]) -> None:
        (out / "episodes" / f"{d['key']}.json").write_text(json.dumps(d))
        results.append(d)
        if bar:
            bar.advance(f"{d['key']}: {d['trajectory_length_m']:.0f} m")

    if s.workers <= 1:
        for j in jobs:
            _keep(run_job(j))
    else:
        with ProcessPoolExecutor(max_workers=s.workers) as pool:
            futures = [pool.submit(run_job, j) for j in jobs]
            for f in as_completed(futures):
                _keep(f.result())
    order = {j.key: i for i, j in enumerate(jobs)}
    results.sort(key=lambda d: order[d["key"]])
    rows = summarise(results)
    summary = {
        "settings": {**asdict(s), "planners": list(s.planners), "agents": list(s.agents)},
        "wall_time_s": time.monotonic() - t0,
        "cpu_count": os.cpu_count(),
        "rows": rows,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    table = markdown_table(rows)
    (out / "report.md").write_text(f"# Benchmark: {', '.join(s.planners)} on {s.maps}\n\n{table}\n")
    coverage_curves(results, out / "coverage.png")
    return summary
