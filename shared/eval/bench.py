"""The lockstep benchmark: episodes over maps x settings x seeds in parallel processes (or on a Ray cluster), and
their report.

Every episode is fully seeded: its seed is derived from the map name and the seed number, so the same map and
seed give the same start state for every planner, and a rerun reproduces the episode exactly. Each episode also
records the lower bound of its start state (`bounds.py`), so every report can show planner / bound and
planner / oracle ratios per map.
"""

from __future__ import annotations

import json
import os
import re
import sys
import time
import zlib
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, TextIO

from shared.errors import ConfigError, SwarmError
from shared.eval.bounds import lower_bounds
from shared.eval.episode import run_episode
from shared.eval.report import write_report
from shared.options import option
from shared.planning.registry import make_planner, parse_planner_spec
from shared.policy.threads import one_torch_thread
from shared.world.config import WorldConfig
from shared.world.mapspec import MapSource, resolve_maps
from shared.world.world import ExplorationWorld

Setting = tuple[int, float, float]
"""(agents, FoV [deg], range [m])."""

SUITES: dict[str, tuple[Setting, ...]] = {
    "paper": (
        (2, 120.0, 10.0), (4, 120.0, 10.0), (8, 120.0, 10.0),  # Table 1: team size
        (4, 90.0, 10.0), (4, 180.0, 10.0),  # Table 2: field of view
        (4, 120.0, 12.0), (4, 120.0, 15.0),  # Table 3: sensor range
    ),
    "table1": ((2, 120.0, 10.0), (4, 120.0, 10.0), (8, 120.0, 10.0)),
}
"""Named sets of settings; `paper` is the MARVEL paper's Tables 1-3."""


def parse_planner_list(text: str) -> tuple[str, ...]:
    """Planner specs separated by spaces or by commas that are not inside a spec's settings
    (`nearest,explorer:restarts=8,seed=2` is two specs)."""
    out: list[str] = []
    for raw in text.replace(" ", ",").split(","):
        part = raw.strip()
        if not part:
            continue
        if "=" in part and ":" not in part and out:
            out[-1] += "," + part  # a further setting of the previous spec
        else:
            out.append(part)
    return tuple(out)


@dataclass(frozen=True)
class BenchSettings:
    """One benchmark run."""

    planners: tuple[str, ...] = option(("nearest",), flag="--planner", parse=parse_planner_list,
                                       show=",".join, metavar="SPECS",
                                       help="planner spec(s), comma-separated; a spec may carry settings: "
                                       "explorer:restarts=8")
    maps: str = option("generated:10", flag="--maps", help="DIR | FILE | generated:N (reference-format map PNGs)")
    agents: tuple[int, ...] = option((4,), flag="--agents", help="team sizes, e.g. 2,4,8 (crossed with --fov and "
                                     "--range unless a suite is given)")
    fov_deg: tuple[float, ...] = option((WorldConfig.fov_deg,), flag="--fov", unit="deg",
                                        help="field(s) of view, comma-separated")
    range_m: tuple[float, ...] = option((WorldConfig.range_m,), flag="--range", unit="m",
                                        help="sensor range(s), comma-separated")
    suite: str | None = option(None, flag="--suite", help="named settings instead of --agents/--fov/--range: paper "
                               "(Tables 1-3: 2/4/8 agents; FoV 90/180; range 12/15) or table1")
    seeds: int = option(1, flag="--seeds", help="episodes per map and setting (seed numbers 0..seeds-1)")
    workers: int = option(flag="--workers", factory=lambda: max(1, os.cpu_count() or 1),
                          help="local worker processes (one per core unless given)")
    ray_address: str | None = option(None, flag="--ray", metavar="ADDRESS",
                                     help="run the episodes on an existing Ray cluster at this address")
    out: str = option("runs/bench", flag="--out", help="output folder")
    limit: int | None = option(None, flag="--limit", help="use the first N maps only")
    sticky_frontier_passes: int = option(WorldConfig().sticky_frontier_passes, flag="--sticky-passes",
                                         help="sticky-frontier rule: scans through an unchanged frontier cell before "
                                         "it retires (0 = off; see WorldConfig)")
    resume: bool = option(False, flag="--resume", help="keep the episodes already in --out/episodes (same planner, "
                          "setting, map, seed) and run the rest")
    """The files are trusted as they are: resume only a run of the same code and weights."""

    def __post_init__(self) -> None:
        """Check every setting before any episode runs.

        Raises:
            SwarmError: a bad planner spec, team size, sensor setting, seed count or worker count (named).
        """
        if not self.planners:
            raise ConfigError("no planner given")
        for p in self.planners:
            parse_planner_spec(p)
        for n, fov, rng in self.combos():
            if n < 1:
                raise ConfigError(f"a team needs at least one agent, got {n}")
            WorldConfig(fov_deg=fov, range_m=rng, sticky_frontier_passes=self.sticky_frontier_passes)
        if self.seeds < 1 or self.workers < 1 or (self.limit is not None and self.limit < 1):
            raise ConfigError(f"seeds, workers and limit must be >= 1 (got {self.seeds}, {self.workers}, "
                              f"{self.limit})")
        if self.sticky_frontier_passes < 0:
            raise ConfigError(f"sticky passes must be >= 0, got {self.sticky_frontier_passes}")

    def combos(self) -> tuple[Setting, ...]:
        """The (agents, FoV, range) settings of this run."""
        if self.suite is not None:
            if self.suite not in SUITES:
                raise SwarmError(f"unknown suite {self.suite!r}; known: {', '.join(sorted(SUITES))}")
            return SUITES[self.suite]
        return tuple((n, f, r) for n in self.agents for f in self.fov_deg for r in self.range_m)


def episode_seed(map_name: str, seed_index: int = 0) -> int:
    """Seed of an episode: a hash of the map name and seed number (the same start state for every planner)."""
    return zlib.crc32(f"{map_name}:{seed_index}".encode()) & 0x7FFFFFFF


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
        """Seed of the episode (see `episode_seed`)."""
        return episode_seed(self.source.name, self.seed_index)

    @property
    def key(self) -> str:
        """File-name stem of the episode's JSON."""
        planner = re.sub(r"[^A-Za-z0-9.-]+", "-", self.planner)
        return f"{planner}_{self.n_agents}a_fov{self.fov_deg:g}_r{self.range_m:g}_{self.source.name}_s{self.seed_index}"


def run_job(job: Job) -> dict[str, Any]:
    """Run one job (in a worker process) and return its metrics and the start state's lower bound as a dict."""
    cfg = WorldConfig(fov_deg=job.fov_deg, range_m=job.range_m, sticky_frontier_passes=job.sticky)
    grid = job.source.load()
    bounds = lower_bounds(ExplorationWorld(grid, job.n_agents, cfg, job.episode_seed))
    planner = make_planner(job.planner)
    one_torch_thread()
    metrics, _ = run_episode(grid, planner, job.n_agents, cfg, job.episode_seed)
    d = metrics.to_dict()
    d.update(planner=job.planner, seed_index=job.seed_index, key=job.key, lower_bound_m=bounds.bound_m,
             lower_bound_parts={"area": bounds.area_m, "distance": bounds.distance_m,
                                "pigeonhole": bounds.pigeonhole_m})
    return d


def make_jobs(s: BenchSettings) -> list[Job]:
    """All jobs of a benchmark run, in a stable order."""
    sources = resolve_maps(s.maps, s.limit)
    return [Job(p, src, n, fov, rng, k, s.sticky_frontier_passes)
            for p in s.planners for (n, fov, rng) in s.combos() for src in sources for k in range(s.seeds)]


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


def _local(jobs: list[Job], workers: int) -> Iterable[dict[str, Any]]:
    if workers <= 1:
        for j in jobs:
            yield run_job(j)
        return
    with ProcessPoolExecutor(max_workers=workers) as pool:
        futures = [pool.submit(run_job, j) for j in jobs]
        for f in as_completed(futures):
            yield f.result()


def _on_ray(jobs: list[Job], address: str) -> Iterable[dict[str, Any]]:
    try:
        import ray
    except ImportError as exc:
        raise SwarmError("--ray needs the ray package: pip install 'marvel-swarm[ray]'") from exc
    ray.init(address=address, ignore_reinit_error=True, log_to_driver=False)
    remote = ray.remote(num_cpus=1)(run_job)
    pending = [remote.remote(j) for j in jobs]
    try:
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            yield ray.get(done[0])
    finally:
        ray.shutdown()


def kept_episode(out: Path, job: Job) -> dict[str, Any] | None:
    """The episode of `job` already written under `out/episodes/`, or None (missing, unreadable, another key)."""
    try:
        d = json.loads((out / "episodes" / f"{job.key}.json").read_text())
    except (OSError, ValueError):
        return None
    return d if isinstance(d, dict) and d.get("key") == job.key else None


def run_jobs(all_jobs: list[Job], out: Path, workers: int = 1, ray_address: str | None = None, resume: bool = False,
             progress: bool = True, on_episode: Callable[[dict[str, Any]], None] | None = None
             ) -> list[dict[str, Any]]:
    """Run jobs (those already in `out/episodes/` kept, with `resume`), writing `episodes/<key>.json` as each
    finishes; returns every job's episode dict in the order of `all_jobs`."""
    (out / "episodes").mkdir(parents=True, exist_ok=True)
    results = [d for d in (kept_episode(out, j) for j in all_jobs) if d is not None] if resume else []
    kept = {d["key"] for d in results}
    jobs = [j for j in all_jobs if j.key not in kept]
    if kept:
        print(f"resuming: {len(kept)} of {len(all_jobs)} episodes kept from {out / 'episodes'}", file=sys.stderr)
    bar = Progress(len(jobs)) if progress and jobs else None
    source = _on_ray(jobs, ray_address) if ray_address else _local(jobs, workers)
    for d in source:
        (out / "episodes" / f"{d['key']}.json").write_text(json.dumps(d))
        results.append(d)
        if on_episode:
            on_episode(d)
        if bar:
            bar.advance(f"{d['key']}: {d['trajectory_length_m']:.0f} m")
    order = {j.key: i for i, j in enumerate(all_jobs)}
    results.sort(key=lambda d: order[d["key"]])
    return results


def run_bench(s: BenchSettings, progress: bool = True,
              on_episode: Callable[[dict[str, Any]], None] | None = None) -> dict[str, Any]:
    """Run a benchmark and write its outputs.

    Writes `episodes/<key>.json` per episode (as soon as it finishes), then `summary.json`, `report.md` and the
    plots into `s.out`.

    Returns:
        The summary dict (also in summary.json).
    """
    t0 = time.monotonic()
    results = run_jobs(make_jobs(s), Path(s.out), s.workers, s.ray_address, s.resume, progress, on_episode)
    settings = {**asdict(s), "planners": list(s.planners), "agents": list(s.agents),
                "combos": [list(c) for c in s.combos()]}
    return write_report(results, Path(s.out), settings, wall_time_s=time.monotonic() - t0, cpu_count=os.cpu_count())
