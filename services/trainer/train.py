"""`marvel train --config FILE`: imitation of the explorer (DAgger), then discrete SAC, from one command.

The loop is deterministic and resumable: episodes are dispatched in rounds of `workers` jobs that all use the
weights of the round's start and are consumed in episode order; every random draw comes from generators whose
state is checkpointed with the networks, the optimisers and the data, atomically (write, then rename). After any
interruption (kill -9 included) the same command continues from the last checkpoint and reproduces the same
curve from there. Logs: TensorBoard under `<out>/tb`, the learning curve in `<out>/curve.json`. The checkpoint is
plain data (tensors, numbers, strings; the decisions of the dataset and the replay as tensors, `store.py`) and is
read with `torch.load(weights_only=True)`, so resuming a run folder from someone else cannot run code; a checkpoint
that holds pickled objects is refused with a clear error.

Decisions: `run.nice` (default 10) only orders the run against processes of its own scheduling group;
`marvel train --idle` adds SCHED_IDLE and, where the kernel groups by session (autogroup), its session's group at
nice 19 (`services.trainer.priority`), so a mission sharing the cores keeps its latencies. It is a start-up
option, not a config field: it changes nothing that is trained.
"""

from __future__ import annotations

import io
import json
import os
import pickle
import random
import sys
import time
from collections import deque
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch

from services.trainer.card import write_card
from services.trainer.config import TrainConfig
from services.trainer.learner import SACLearner, Transition, bc_step, retain_freed_memory
from services.trainer.rollout import Decision_, EpisodeResult, RolloutJob, episode_draws, play, validation_job_keys
from services.trainer.store import (
    decisions_from_tensors,
    decisions_to_tensors,
    transitions_from_tensors,
    transitions_to_tensors,
)
from shared.errors import SwarmError
from shared.eval.bench import Progress
from shared.planning.registry import make_planner
from shared.policy.checkpoint import save_policy
from shared.policy.settings import WEIGHTS_DIR
from shared.world.config import WorldConfig
from shared.world.mapspec import MapSource, maps_exist, resolve_maps


def learner_device(name: str) -> torch.device:
    """`run.device` as a torch device: `auto` is CUDA where torch sees one, else the CPU.

    Raises:
        SwarmError: `cuda` where torch sees no CUDA device.
    """
    if name == "cuda" and not torch.cuda.is_available():
        raise SwarmError("run.device = \"cuda\", but torch sees no CUDA device here (use \"cpu\" or \"auto\")")
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def _cpu(state: dict[str, Any]) -> dict[str, Any]:
    """A state dict's tensors on the CPU (the same tensors where they are there already)."""
    return {k: v.cpu() if isinstance(v, torch.Tensor) else v for k, v in state.items()}


def _identity(m: MapSource) -> str:
    """What a map is, whatever its name: its file's real path or its generator seed."""
    return str(Path(m.path).resolve()) if m.path is not None else f"generated:{m.seed}"


def _maps(spec: str, fallback: str, limit: int | None = None) -> list[MapSource]:
    return resolve_maps(spec if maps_exist(spec) else fallback, limit)


class Trainer:
    """State of one training run (everything in here is checkpointed)."""

    def __init__(self, cfg: TrainConfig) -> None:
        self.cfg = cfg
        self.out = Path(cfg.run.out)
        self.out.mkdir(parents=True, exist_ok=True)
        torch.manual_seed(cfg.run.seed)
        self.device = learner_device(cfg.run.device)
        self.policy = cfg.net.policy().to(self.device)
        self.opt_bc = torch.optim.Adam(self.policy.parameters(), lr=cfg.imitation.lr)
        self.world = WorldConfig(fov_deg=cfg.env.fov_deg, range_m=cfg.env.range_m, max_steps=cfg.env.max_steps,
                                 initial_heading="random")
        self.sac = SACLearner(self.policy, cfg.net, cfg.sac, self.world, cfg.env.n_agents)
        self.train_maps = _maps(cfg.env.maps, cfg.env.fallback_maps)
        self.val_maps = _maps(cfg.validation.maps, cfg.validation.fallback_maps, cfg.validation.n_maps)
        shared_maps = {_identity(m) for m in self.train_maps} & {_identity(m) for m in self.val_maps}
        if shared_maps:
            raise SwarmError(f"{len(shared_maps)} validation map(s) are also training maps (e.g. "
                             f"{min(shared_maps)}): model selection must use maps the run does not train on")
        self.episode = 0
        """Episodes finished over both phases."""
        self.dataset: deque[Decision_] = deque(maxlen=cfg.imitation.dataset_size)
        self.replay: deque[Transition] = deque(maxlen=cfg.sac.replay_size)
        self.curve: list[dict[str, Any]] = []
        self.train_time_s = 0.0
        self.counters = {"env_steps": 0, "updates": 0, "samples": 0, "rollout_s": 0.0, "update_s": 0.0}
        """Agent decisions played, gradient iterations, training samples through them (batch size per iteration),
        and the time spent collecting and learning."""
        self.rng = random.Random(cfg.run.seed)
        self.best: dict[str, Any] | None = None
        """The best validation point so far (see RunConfig.export_checkpoint) and `best_policy`, its weights."""
        self.best_policy: dict[str, Any] | None = None

    # ------------------------------------------------------------------ checkpoints
    @property
    def ckpt_path(self) -> Path:
        """The run's checkpoint file."""
        return self.out / "checkpoint.pt"

    def save(self) -> None:
        """Write the checkpoint atomically."""
        state = {"episode": self.episode, "policy": self.policy.state_dict(), "opt_bc": self.opt_bc.state_dict(),
                 "sac": self.sac.state_dict(), "curve": self.curve, "train_time_s": self.train_time_s,
                 "rng": self.rng.getstate(), "torch_rng": torch.get_rng_state(), "config": asdict(self.cfg),
                 "counters": self.counters, "best": self.best, "best_policy": self.best_policy,
                 "dataset": decisions_to_tensors(list(self.dataset)), "replay": transitions_to_tensors(self.replay)}
        tmp = self.ckpt_path.with_suffix(".tmp")
        torch.save(state, tmp)
        os.replace(tmp, self.ckpt_path)
        (self.out / "curve.json").write_text(json.dumps(self.curve, indent=1))

    def load(self) -> bool:
        """Resume from the checkpoint if there is one."""
        if not self.ckpt_path.is_file():
            return False
        try:  # plain data only: unpickling a run folder from someone else must not run their code
            state = torch.load(self.ckpt_path, map_location="cpu", weights_only=True)
        except pickle.UnpicklingError as e:
            raise SwarmError(f"{self.ckpt_path}: not a plain-data checkpoint (it holds pickled objects, as runs "
                             f"written before the plain format did, and loading it could run code); start a new "
                             f"run in another folder: {str(e).splitlines()[0]}") from e
        self.episode = int(state["episode"])
        self.policy.load_state_dict(state["policy"])
        self.opt_bc.load_state_dict(state["opt_bc"])
        self.sac.load_state_dict(state["sac"])
        self.curve = list(state["curve"])
        self.train_time_s = float(state["train_time_s"])
        self.rng.setstate(state["rng"])
        self.counters = {**self.counters, **state.get("counters", {})}  # "samples" is newer than some runs
        self.best, self.best_policy = state.get("best"), state.get("best_policy")
        torch.set_rng_state(state["torch_rng"])
        self.dataset.extend(decisions_from_tensors(state["dataset"]))
        self.replay.extend(transitions_from_tensors(state["replay"]))
        return True

    # ------------------------------------------------------------------ rollouts
    def _weights(self) -> bytes:
        buf = io.BytesIO()
        torch.save(_cpu(self.policy.state_dict()), buf)
        return buf.getvalue()

    def _job(self, episode: int, beta: float, sample: bool, privileged: bool, teacher: str) -> RolloutJob:
        src = self.train_maps[episode % len(self.train_maps)]
        return RolloutJob(episode=episode, source=src, seed=self.cfg.run.seed, world=self.world,
                          n_agents=self.cfg.env.n_agents, net=self.cfg.net, weights=self._weights(), beta=beta,
                          sample=sample, teacher=teacher, privileged=privileged)

    def _rounds(self, pool: Any, jobs: list[RolloutJob]) -> list[EpisodeResult]:
        if pool is None:
            return [play(j) for j in jobs]
        return list(pool.map(play, jobs))

    def validate(self) -> dict[str, Any]:
        """Greedy policy on the validation maps (fixed seeds, protocol start headings)."""
        cfg = WorldConfig(fov_deg=self.cfg.env.fov_deg, range_m=self.cfg.env.range_m)
        lengths, success = [], []
        for k, src in enumerate(self.val_maps):
            seed, episode = validation_job_keys(k)
            job = RolloutJob(episode=episode, source=src, seed=seed, world=cfg, n_agents=self.cfg.env.n_agents,
                             net=self.cfg.net, weights=self._weights(), beta=0.0, teacher="")
            r = play(job)
            lengths.append(r.trajectory_length_m)
            success.append(r.success)
        return {"val_length_m": float(np.mean(lengths)), "val_success": float(np.mean(success)),
                "val_lengths_m": lengths}

    def references(self) -> dict[str, float]:
        """Mean longest path of `explorer` (the teacher) and `nearest` on the validation maps with the validation
        start states, for the learning curve (computed once, kept in the run folder)."""
        path = self.out / "references.json"
        if path.is_file():
            return {k: float(v) for k, v in json.loads(path.read_text()).items()}
        from shared.eval.episode import run_episode

        cfg = WorldConfig(fov_deg=self.cfg.env.fov_deg, range_m=self.cfg.env.range_m)
        out = {}
        for name in ("explorer", "nearest"):
            lengths = []
            for k, src in enumerate(self.val_maps):
                _rng, _torch_seed, world_seed = episode_draws(*validation_job_keys(k))  # the start state `play` gives
                metrics, _ = run_episode(src.load(), make_planner(name), self.cfg.env.n_agents, cfg, world_seed)
                lengths.append(metrics.trajectory_length_m)
            out[name] = float(np.mean(lengths))
        path.write_text(json.dumps(out, indent=1))
        return out

    # ------------------------------------------------------------------ the loop
    def run(self, progress: bool = True, idle: bool = False) -> dict[str, Any]:
        """Train to the end of both phases (resuming if a checkpoint exists); `idle`: under idle scheduling
        (`services.trainer.priority`: SCHED_IDLE, and the session's autogroup at nice 19 when it runs alone)."""
        from torch.utils.tensorboard import SummaryWriter

        cfg = self.cfg
        torch.set_num_threads(cfg.run.torch_threads)
        retain_freed_memory()
        if cfg.run.nice > 0:
            os.nice(cfg.run.nice)
        if idle:  # before the rollout workers start: they inherit it
            from services.trainer.priority import apply_idle_scheduling

            for line in apply_idle_scheduling():
                print(f"marvel train: {line}", file=sys.stderr, flush=True)
        resumed = self.load()
        writer = SummaryWriter(str(self.out / "tb"))
        total = cfg.imitation.episodes + cfg.sac.episodes
        bar = Progress(total) if progress else None
        if bar:
            bar.done = self.episode
        if not resumed and not self.curve:
            self._log_validation(writer, phase="start")
        workers = max(1, cfg.workers)
        pool: Any = None
        if cfg.ray_address:
            pool = RayRollouts(cfg.ray_address)
        elif workers > 1:
            pool = ProcessPoolExecutor(max_workers=workers)
        try:
            while self.episode < total:
                t0 = time.perf_counter()
                in_bc = self.episode < cfg.imitation.episodes
                n = min(workers, (cfg.imitation.episodes if in_bc else total) - self.episode)
                jobs = []
                for e in range(self.episode, self.episode + n):
                    if in_bc:
                        frac = e / max(1, cfg.imitation.episodes - 1)
                        beta = cfg.imitation.beta_start + (cfg.imitation.beta_end - cfg.imitation.beta_start) * frac
                        jobs.append(self._job(e, beta, False, False, cfg.imitation.teacher))
                    else:
                        jobs.append(self._job(e, 0.0, True, True, ""))
                results = self._rounds(pool, jobs)
                t1 = time.perf_counter()
                self.counters["rollout_s"] += t1 - t0
                stats: dict[str, float] = {}
                samples0, update_s0 = self.counters["samples"], self.counters["update_s"]
                for r in results:
                    self.episode += 1
                    self.counters["env_steps"] += r.steps * cfg.env.n_agents
                    t2 = time.perf_counter()
                    if in_bc:
                        self.dataset.extend(d for d in r.decisions if d.label >= 0)
                        stats = self._bc_updates()
                    else:
                        self._add_transitions(r)
                        stats = self._sac_updates()
                    self.counters["update_s"] += time.perf_counter() - t2
                    writer.add_scalar("charts/episode_length_m", r.trajectory_length_m, self.episode)
                    writer.add_scalar("charts/explored_rate", r.explored_rate, self.episode)
                    writer.add_scalar("charts/success", float(r.success), self.episode)
                    writer.add_scalar("charts/episode_return",
                                      float(np.mean([d.reward for d in r.decisions])) if r.decisions else 0.0,
                                      self.episode)
                    for k, v in stats.items():
                        writer.add_scalar(k, v, self.episode)
                    if bar:
                        bar.advance(f"{'bc' if in_bc else 'sac'} ep {self.episode}: {r.trajectory_length_m:.0f} m")
                self.train_time_s += time.perf_counter() - t0
                steps = sum(r.steps for r in results) * cfg.env.n_agents
                writer.add_scalar("charts/SPS", steps / max(time.perf_counter() - t0, 1e-9), self.episode)
                if self.counters["samples"] > samples0:
                    writer.add_scalar("charts/learn_samples_per_s", (self.counters["samples"] - samples0)
                                      / max(self.counters["update_s"] - update_s0, 1e-9), self.episode)
                phase_end = self.episode in (cfg.imitation.episodes, total)
                if self.episode % cfg.validation.every < n or phase_end:
                    self._log_validation(writer, phase="bc" if in_bc else "sac")
                if self.episode % cfg.run.checkpoint_every < n or phase_end:
                    self.save()
        finally:
            if pool is not None:
                pool.shutdown()
            writer.close()
        self.save()
        if cfg.run.export:
            self.publish()
        return {"episodes": self.episode, "train_time_s": self.train_time_s, "curve": self.curve,
                "counters": dict(self.counters)}

    def _bc_updates(self) -> dict[str, float]:
        c = self.cfg.imitation
        if len(self.dataset) < c.batch_size:
            return {}
        losses = []
        for _ in range(c.updates_per_episode):
            idx = self.rng.sample(range(len(self.dataset)), c.batch_size)
            losses.append(bc_step(self.policy, self.opt_bc, [self.dataset[i] for i in idx], self.world, self.cfg.net))
            self.counters["updates"] += 1
            self.counters["samples"] += c.batch_size
        return {"losses/bc": float(np.mean(losses))}

    def _add_transitions(self, r: EpisodeResult) -> None:
        n = self.cfg.env.n_agents
        ds = r.decisions
        for j, d in enumerate(ds):
            nxt = ds[j + n] if j + n < len(ds) and not d.done else None
            self.replay.append(Transition(now=d, nxt=nxt))

    def _sac_updates(self) -> dict[str, float]:
        c = self.cfg.sac
        if len(self.replay) < max(c.min_replay, c.batch_size):
            return {}
        out: dict[str, list[float]] = {}
        for _ in range(c.updates_per_episode):
            idx = self.rng.sample(range(len(self.replay)), c.batch_size)
            for k, v in self.sac.update([self.replay[i] for i in idx]).items():
                out.setdefault(k, []).append(v)
            self.counters["updates"] += 1
            self.counters["samples"] += c.batch_size
        return {k: float(np.mean(v)) for k, v in out.items()}

    def _log_validation(self, writer: Any, phase: str) -> None:
        v = self.validate()
        point = {"episode": self.episode, "train_time_s": self.train_time_s, "phase": phase, **v,
                 **{k: self.counters[k] for k in ("env_steps", "updates", "samples")}}
        self.curve.append(point)
        if self.best is None or (v["val_success"], -v["val_length_m"]) > (self.best["val_success"],
                                                                          -self.best["val_length_m"]):
            self.best = point
            self.best_policy = {k: t.detach().cpu().clone() for k, t in self.policy.state_dict().items()}
        writer.add_scalar("charts/val_length_m", v["val_length_m"], self.episode)
        writer.add_scalar("charts/val_success", v["val_success"], self.episode)
        (self.out / "curve.json").write_text(json.dumps(self.curve, indent=1))

    def publish(self) -> Path:
        """Export the policy to policy_weights/<name>/ with its model card, curve and validation references."""
        cfg = self.cfg
        folder = WEIGHTS_DIR / cfg.run.name
        self.export(folder / "policy.pt")
        c = self.counters
        extra = (f"\n## Throughput\n* {c['env_steps'] / max(c['rollout_s'], 1e-9):.1f} agent decisions/s while "
                 f"collecting, {c['updates'] / max(c['update_s'], 1e-9):.2f} gradient iterations/s while learning "
                 f"({c['env_steps']} decisions, {c['updates']} iterations).\n"
                 f"* {c['samples'] / max(c['update_s'], 1e-9):.1f} training samples/s through a gradient step "
                 f"({c['samples']} samples in {c['update_s'] / 3600:.2f} h of learning, {cfg.run.torch_threads} "
                 f"torch threads).\n")
        if cfg.run.export_checkpoint == "best" and self.best is not None:
            b = self.best
            extra += (f"\n## Exported checkpoint\n* The best validation point, not the final policy: episode "
                      f"{b['episode']} ({b['phase']}), {b['val_length_m']:.1f} m, success "
                      f"{100 * b['val_success']:.0f} % on the validation maps (`run.export_checkpoint = \"best\"`; "
                      f"points tracked from the first validation after the checkpoint that introduced it).\n")
        return write_card(folder, cfg, self.curve, self.train_time_s, self.episode, extra,
                          reference=self.references())

    def export(self, path: Path) -> Path:
        """Write the policy `run.export_checkpoint` names (final or best validation point) as a weights file."""
        best_policy = self.best_policy if self.cfg.run.export_checkpoint == "best" else None
        best = best_policy is not None
        net = self.cfg.net.policy()
        net.load_state_dict(best_policy if best_policy is not None else _cpu(self.policy.state_dict()))
        meta = {"name": self.cfg.run.name, "episodes": self.episode, "train_time_s": self.train_time_s,
                "exported": "best" if best else "final",
                "curve": self.best if best else (self.curve[-1] if self.curve else None)}
        return save_policy(path, net, self.cfg.net, meta)


class RayRollouts:
    """Rollout workers on an existing Ray cluster (one CPU each), with the executor's `map` and `shutdown`.

    Results come back in job order, so a run on Ray gives the same curve as one with local workers.
    """

    def __init__(self, address: str) -> None:
        try:
            import ray
        except ImportError as exc:
            raise SwarmError("--ray needs the ray package: pip install 'marvel-swarm[ray]'") from exc
        ray.init(address=address, ignore_reinit_error=True, log_to_driver=False)
        self._ray = ray
        self._play = ray.remote(num_cpus=1)(play)

    def map(self, fn: Any, jobs: list[RolloutJob]) -> list[EpisodeResult]:
        """Play every job on the cluster (`fn` is always `play`: Ray runs its own remote copy)."""
        assert fn is play
        return list(self._ray.get([self._play.remote(j) for j in jobs]))

    def shutdown(self) -> None:
        """Disconnect from the cluster (the cluster keeps running)."""
        self._ray.shutdown()


def main(cfg: TrainConfig, progress: bool = True, idle: bool = False) -> dict[str, Any]:
    """Train (or resume) a run and return its summary; `idle`: under idle scheduling (see `Trainer.run`)."""
    return Trainer(cfg).run(progress=progress, idle=idle)


if __name__ == "__main__":  # pragma: no cover - use `marvel train`
    from services.trainer.config import load_config

    main(load_config(sys.argv[1] if len(sys.argv) > 1 else None))
