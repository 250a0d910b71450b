"""One training episode in a worker process: the student policy acts (or the teacher, with probability beta), the
teacher labels every decision, and every decision becomes a compact record (`shared.policy.records`).
"""

from __future__ import annotations

import io
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from shared.planning.protocol import Planner
from shared.planning.registry import make_planner
from shared.policy.checkpoint import NetConfig
from shared.policy.planner import greedy_mask
from shared.policy.records import ActionRecord, GraphRecord, action_record, collate, policy_record, privileged_record
from shared.sim.loop import StepOutcome, plan_in_order, run_loop
from shared.world.actions import ActionSet
from shared.world.config import WorldConfig
from shared.world.headings import BIN_CENTRES_DEG, wrap_deg
from shared.world.mapspec import MapSource
from shared.world.view import Decision
from shared.world.world import ExplorationWorld


@dataclass(frozen=True)
class RolloutJob:
    """Everything a worker needs for one episode."""

    episode: int
    source: MapSource
    seed: int
    world: WorldConfig
    n_agents: int
    net: NetConfig
    weights: bytes | None
    """Serialized policy state_dict (None: the teacher acts alone)."""
    beta: float = 1.0
    """Probability that the teacher's action is executed."""
    sample: bool = False
    """Student actions are sampled (SAC) rather than greedy."""
    teacher: str = "explorer"
    """Teacher planner spec; empty for no labels."""
    privileged: bool = False
    """Also record the privileged views (SAC)."""


@dataclass
class Decision_:
    """One agent's decision at one step."""

    agent: int
    step: int
    obs: GraphRecord
    actions: ActionRecord
    label: int
    """Teacher's action in the pruned action space (-1 without teacher)."""
    action: int
    """Executed action in the pruned action space."""
    reward: float = 0.0
    done: bool = False
    priv: GraphRecord | None = None
    team_nodes: np.ndarray | None = None
    next_nodes: np.ndarray | None = None

    def critic_view(self) -> tuple[GraphRecord, np.ndarray, np.ndarray]:
        """(privileged record, team nodes, team next nodes): the critic's inputs, recorded with `privileged`."""
        if self.priv is None or self.team_nodes is None or self.next_nodes is None:
            raise ValueError(f"agent {self.agent} step {self.step}: recorded without the privileged view")
        return self.priv, self.team_nodes, self.next_nodes


@dataclass
class EpisodeResult:
    """Records and metrics of one episode."""

    episode: int
    decisions: list[Decision_] = field(default_factory=list)
    trajectory_length_m: float = 0.0
    success: bool = False
    explored_rate: float = 0.0
    steps: int = 0
    wall_time_s: float = 0.0


def teacher_label(acts: ActionSet, d: Decision, use_headings: bool) -> int:
    """The teacher's decision as a flat action: its target's slot and the candidate nearest its heading."""
    slots = np.flatnonzero(acts.current_edge[: acts.n_real] == d.target_node)
    if slots.size == 0:
        return -1
    slot = int(slots[0])
    if not use_headings:
        return slot * acts.n_candidates
    diff = np.abs(wrap_deg(BIN_CENTRES_DEG[acts.bins[slot]] - d.heading_deg))
    return slot * acts.n_candidates + int(np.argmin(diff))


def _load(net_cfg: NetConfig, weights: bytes | None) -> torch.nn.Module | None:
    if weights is None:
        return None
    net = net_cfg.policy()
    net.load_state_dict(torch.load(io.BytesIO(weights), map_location="cpu", weights_only=True))
    net.eval()
    return net


class _TeacherStudentDecider:
    """The trainer's `TeamDecider` and step hook for one episode.

    Deciding: the student policy proposes an action per agent (greedy or sampled), the teacher plans for the team
    in id order with `claims`, and each agent executes the teacher's decision with probability `job.beta` (always
    without a student) or else the student's (a masked action falls back to the lowest valid one). `record`, the
    step hook, turns the step's decisions into labelled `Decision_` records with the step's rewards.
    """

    def __init__(self, job: RolloutJob, rng: np.random.Generator, gen: torch.Generator, teacher: Planner | None,
                 student: torch.nn.Module | None) -> None:
        self.job, self.rng, self.gen, self.teacher, self.student = job, rng, gen, teacher, student
        self.records: list[Decision_] = []
        self._pending: tuple[list[GraphRecord], list[ActionRecord], list[int], list[int],
                             list[GraphRecord | None]] | None = None

    def __call__(self, world: ExplorationWorld) -> list[Decision]:
        """The executed decisions of the team; the step's records wait for `record`."""
        job, student, teacher = self.job, self.student, self.teacher
        recs: list[GraphRecord] = []
        sets: list[ActionSet] = []
        privs: list[GraphRecord | None] = []
        for i in range(job.n_agents):
            obs, acts = world.observe(i, pad=False)
            recs.append(policy_record(world.graph, obs["node_inputs"], int(obs["current_index"][0])))
            sets.append(acts)
            if job.privileged:
                priv = world.observe_privileged(i, world.observe(i, pad=True)[0])
                g = world.graph
                privs.append(privileged_record(priv, np.minimum(g.distribution[: g.n_nodes], 255).astype(np.uint8),
                                               g.heading_visited[: g.n_nodes]))
            else:
                privs.append(None)
        arecs = [action_record(a) for a in sets]
        student_actions = [-1] * job.n_agents
        if student is not None:
            batch = collate(recs, arecs, job.world, edge_mask=False)
            if not job.net.use_headings:
                batch["action_mask"] = greedy_mask(batch["action_mask"], sets[0].n_candidates)
            with torch.inference_mode():
                logp = student(batch)
            if job.sample:
                student_actions = torch.multinomial(torch.exp(logp), 1, generator=self.gen).squeeze(1).tolist()
            else:
                student_actions = torch.argmax(logp, dim=1).tolist()
        labels = [-1] * job.n_agents
        teacher_dec: list[Decision | None] = [None] * job.n_agents
        if teacher is not None:
            planned = plan_in_order(world, teacher)
            teacher_dec = list(planned)
            labels = [teacher_label(sets[i], d, job.net.use_headings) for i, d in enumerate(planned)]
        decisions, executed = [], []
        for i in range(job.n_agents):
            use_teacher = teacher_dec[i] is not None and (student is None or self.rng.random() < job.beta)
            if use_teacher:
                d = teacher_dec[i]
                assert d is not None
                decisions.append(d)
                executed.append(labels[i])
            else:
                a = int(student_actions[i])
                if not sets[i].mask[a]:
                    a = sets[i].first_valid()
                decisions.append(sets[i].decode(a))
                executed.append(a)
        self._pending = (recs, arecs, labels, executed, privs)
        return decisions

    def record(self, world: ExplorationWorld, out: StepOutcome) -> None:
        """Step hook: one labelled record per agent for the step just taken."""
        assert self._pending is not None
        recs, arecs, labels, executed, privs = self._pending
        info = out.info
        for i in range(self.job.n_agents):
            self.records.append(Decision_(agent=i, step=world.step_count - 1, obs=recs[i], actions=arecs[i],
                                          label=labels[i], action=executed[i], reward=float(out.rewards[i]),
                                          done=bool(info.done), priv=privs[i], team_nodes=out.team_nodes,
                                          next_nodes=info.targets.copy()))
        self._pending = None


VALIDATION_SEED = 12345
"""Run seed of every validation episode (the same start states for every run and every point of the curve)."""
VALIDATION_EPISODE_BASE = 10_000_000
"""Validation map k is episode VALIDATION_EPISODE_BASE + k (far from any training episode number)."""


def episode_draws(seed: int, episode: int) -> tuple[np.random.Generator, int, int]:
    """The random stream of an episode and its first two draws: (rng, torch seed, world seed). `play` and
    anything that must reproduce an episode's start state (the validation references) use this one function."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, episode]))
    torch_seed = int(rng.integers(2**31))
    world_seed = int(rng.integers(2**31))
    return rng, torch_seed, world_seed


def validation_job_keys(k: int) -> tuple[int, int]:
    """(seed, episode) of validation map k."""
    return VALIDATION_SEED, VALIDATION_EPISODE_BASE + k


def play(job: RolloutJob) -> EpisodeResult:
    """Play one episode and return its labelled records (runs in a worker with one torch thread).

    The episode runs through the shared loop (`shared.sim.loop.run_loop`) with the trainer's teacher/student
    decider and its record-labelling step hook.
    """
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    rng, torch_seed, world_seed = episode_draws(job.seed, job.episode)
    gen = torch.Generator().manual_seed(torch_seed)
    grid = job.source.load()
    world = ExplorationWorld(grid, job.n_agents, job.world, seed=world_seed)
    teacher = make_planner(job.teacher) if job.teacher else None
    if teacher is not None:
        teacher.reset(job.n_agents, job.world, job.episode)
    decider = _TeacherStudentDecider(job, rng, gen, teacher, _load(job.net, job.weights))
    m = run_loop(world, decider, decider.record)
    out = EpisodeResult(episode=job.episode, decisions=decider.records)
    out.trajectory_length_m, out.success, out.explored_rate, out.steps = (m.trajectory_length_m, m.success,
                                                                         m.explored_rate, m.steps)
    out.wall_time_s = time.perf_counter() - t0
    return out
