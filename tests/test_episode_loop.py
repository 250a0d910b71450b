"""The one episode loop (`shared.sim.loop`): the env, the benchmark and the trainer step through it, and each gives
exactly what a plain hand-written loop over `ExplorationWorld` gives."""

from __future__ import annotations

import dataclasses
import io
from typing import Any

import numpy as np
import pytest
import torch

from services.trainer.rollout import Decision_, RolloutJob, play, teacher_label
from shared.eval.episode import run_episode
from shared.planning.registry import make_planner
from shared.policy.checkpoint import NetConfig
from shared.policy.planner import greedy_mask
from shared.policy.records import action_record, collate, policy_record, privileged_record
from shared.sim import loop
from shared.sim.env import ExplorationEnv
from shared.sim.rewards import step_rewards
from shared.world.config import WorldConfig
from shared.world.maps import GridMap
from shared.world.mapspec import resolve_maps
from shared.world.view import AgentView, Decision
from shared.world.world import ExplorationWorld


def _equal(a: Any, b: Any) -> bool:
    """Deep equality of records: dataclasses, containers, numpy arrays (exact), scalars."""
    if dataclasses.is_dataclass(a) and not isinstance(a, type):
        return type(a) is type(b) and all(_equal(getattr(a, f.name), getattr(b, f.name))
                                          for f in dataclasses.fields(a))
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_equal(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return (isinstance(b, (list, tuple)) and len(a) == len(b)
                and all(_equal(x, y) for x, y in zip(a, b, strict=True)))
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and np.array_equal(a, b)
    return bool(a == b)


@pytest.fixture
def counted_steps(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """Counts the calls of `shared.sim.loop.apply_step` made by `run_loop` (one entry per step: the step count)."""
    calls: list[int] = []
    real = loop.apply_step

    def counting(world: ExplorationWorld, decisions: list[Decision]) -> loop.StepOutcome:
        out = real(world, decisions)
        calls.append(world.step_count)
        return out

    monkeypatch.setattr(loop, "apply_step", counting)
    return calls


# ---------------------------------------------------------------------- benchmark
class _TeamNearest:
    """A planner that decides for the whole team in one `plan_team` call (nearest frontier, no claims)."""

    name = "team-nearest"
    needs_ground_truth = False

    def __init__(self) -> None:
        self.inner = make_planner("nearest")
        self.team_calls = 0

    def reset(self, n_agents: int, cfg: WorldConfig, seed: int) -> None:
        self.inner.reset(n_agents, cfg, seed)

    def plan(self, view: AgentView) -> Decision:
        raise AssertionError("plan_team planners are never asked agent by agent")

    def plan_team(self, views: list[AgentView]) -> list[Decision]:
        self.team_calls += 1
        return [self.inner.plan(v) for v in views]


def _reference_episode(grid: GridMap, n_agents: int, cfg: WorldConfig, seed: int, team: bool) -> ExplorationWorld:
    """A plain lockstep loop: sequential claims, or all views at once."""
    planner = make_planner("nearest")
    planner.reset(n_agents, cfg, seed)
    world = ExplorationWorld(grid, n_agents, cfg, seed)
    while not world.done:
        if team:
            views = [world.view(i) for i in range(n_agents)]
            world.step([planner.plan(v) for v in views])
            continue
        claims: dict[int, Decision] = {}
        for i in range(n_agents):
            claims[i] = planner.plan(world.view(i, claims))
        world.step([claims[i] for i in range(n_agents)])
    return world


@pytest.mark.parametrize("team", [False, True], ids=["plan", "plan_team"])
def test_that_run_episode_goes_through_the_one_loop_and_matches_a_plain_loop(
        open_room: GridMap, counted_steps: list[int], team: bool) -> None:
    # Fixture
    cfg = WorldConfig(max_steps=15)
    planner = _TeamNearest() if team else make_planner("nearest")
    # Test
    m, _ = run_episode(open_room, planner, 3, cfg, seed=4)
    # Assert: every step went through loop.apply_step, the batched planner was called once per step
    assert m.steps > 0 and counted_steps == list(range(1, m.steps + 1))
    if team:
        assert isinstance(planner, _TeamNearest) and planner.team_calls == m.steps
    assert len(m.decision_ms) == 3 * m.steps
    # and the episode equals the plain loop's, bit for bit
    ref = _reference_episode(open_room, 3, cfg, 4, team).metrics
    assert (m.steps, m.trajectory_length_m, m.explored_rate, m.success) == (
        ref.steps, ref.trajectory_length_m, ref.explored_rate, ref.success)
    assert m.max_length_history == ref.max_length_history and m.explored_history == ref.explored_history


# ---------------------------------------------------------------------- env
def test_that_the_env_steps_like_a_plain_loop_over_the_world(monkeypatch: pytest.MonkeyPatch) -> None:
    import shared.sim.env as env_module

    # Fixture: the env, a counter on its step function, and a plain world seeded as reset() seeds it
    maps = resolve_maps("generated:2")
    cfg = WorldConfig(initial_heading="random", max_steps=10)
    env = ExplorationEnv(maps, n_agents=2, cfg=cfg)
    stepped: list[int] = []
    real = env_module.apply_step
    monkeypatch.setattr(env_module, "apply_step", lambda w, d: (stepped.append(1), real(w, d))[1])
    obs, _ = env.reset(seed=9)
    seeds = np.random.default_rng(9)
    index = int(seeds.integers(len(maps)))
    world = ExplorationWorld(maps[index].load(), 2, cfg, int(seeds.integers(2**31 - 1)))
    pick = np.random.default_rng(0)
    n = 0
    while env.agents:
        ref_acts = [world.observe(i, pad=True) for i in range(2)]
        for i, a in enumerate(env.possible_agents):
            assert np.array_equal(obs[a]["node_inputs"], ref_acts[i][0]["node_inputs"])
            assert np.array_equal(obs[a]["action_mask"], ref_acts[i][1].mask)
        actions = {a: int(pick.choice(np.flatnonzero(obs[a]["action_mask"]))) for a in env.agents}
        # Test
        obs, rewards, terms, truncs, infos = env.step(actions)
        n += 1
        # Assert: same rewards and end flags as the plain step
        info = world.step([ref_acts[i][1].decode(actions[a]) for i, a in enumerate(env.possible_agents)])
        r = step_rewards(info, cfg, world.metrics.success)
        assert [rewards[a] for a in env.possible_agents] == [float(x) for x in r]
        terminated = info.done and world.metrics.end_reason != "max_steps"
        assert all(terms[a] == terminated and truncs[a] == (info.done and not terminated)
                   for a in env.possible_agents)
        assert [infos[a]["redirected"] for a in env.possible_agents] == [bool(x) for x in info.redirected]
    assert len(stepped) == n == world.step_count and env.world is not None
    assert env.world.metrics.trajectory_length_m == world.metrics.trajectory_length_m
    assert env.world.metrics.max_length_history == world.metrics.max_length_history


# ---------------------------------------------------------------------- trainer
def _reference_play(job: RolloutJob) -> list[Decision_]:
    """The trainer's episode as a plain loop (the records `play` must reproduce)."""
    rng = np.random.default_rng(np.random.SeedSequence([job.seed, job.episode]))
    gen = torch.Generator().manual_seed(int(rng.integers(2**31)))
    world = ExplorationWorld(job.source.load(), job.n_agents, job.world, seed=int(rng.integers(2**31)))
    teacher = make_planner(job.teacher) if job.teacher else None
    if teacher is not None:
        teacher.reset(job.n_agents, job.world, job.episode)
    student = None
    if job.weights is not None:
        student = job.net.policy()
        student.load_state_dict(torch.load(io.BytesIO(job.weights), map_location="cpu", weights_only=True))
        student.eval()
    out: list[Decision_] = []
    while not world.done:
        recs, sets, privs = [], [], []
        for i in range(job.n_agents):
            obs, acts = world.observe(i, pad=False)
            recs.append(policy_record(world.graph, obs["node_inputs"], int(obs["current_index"][0])))
            sets.append(acts)
            priv = None
            if job.privileged:
                pv = world.observe_privileged(i, world.observe(i, pad=True)[0])
                g = world.graph
                priv = privileged_record(pv, np.minimum(g.distribution[: g.n_nodes], 255).astype(np.uint8),
                                         g.heading_visited[: g.n_nodes])
            privs.append(priv)
        arecs = [action_record(a) for a in sets]
        student_actions = [-1] * job.n_agents
        if student is not None:
            batch = collate(recs, arecs, job.world)
            if not job.net.use_headings:
                batch["action_mask"] = greedy_mask(batch["action_mask"], sets[0].n_candidates)
            with torch.inference_mode():
                logp = student(batch)
            if job.sample:
                student_actions = torch.multinomial(torch.exp(logp), 1, generator=gen).squeeze(1).tolist()
            else:
                student_actions = torch.argmax(logp, dim=1).tolist()
        labels, teacher_dec = [-1] * job.n_agents, [None] * job.n_agents
        if teacher is not None:
            claims: dict[int, Decision] = {}
            for i in range(job.n_agents):
                claims[i] = teacher.plan(world.view(i, claims))
                teacher_dec[i] = claims[i]
                labels[i] = teacher_label(sets[i], claims[i], job.net.use_headings)
        decisions, executed = [], []
        for i in range(job.n_agents):
            d = teacher_dec[i]
            if d is not None and (student is None or rng.random() < job.beta):
                decisions.append(d)
                executed.append(labels[i])
            else:
                a = int(student_actions[i])
                if not sets[i].mask[a]:
                    a = sets[i].first_valid()
                decisions.append(sets[i].decode(a))
                executed.append(a)
        team = world.nodes.copy()
        info = world.step(decisions)
        rewards = step_rewards(info, job.world, world.metrics.success)
        out.extend(Decision_(agent=i, step=world.step_count - 1, obs=recs[i], actions=arecs[i], label=labels[i],
                             action=executed[i], reward=float(rewards[i]), done=bool(info.done), priv=privs[i],
                             team_nodes=team, next_nodes=info.targets.copy()) for i in range(job.n_agents))
    return out


def _tiny_weights(net: NetConfig) -> bytes:
    torch.manual_seed(0)
    buf = io.BytesIO()
    torch.save(net.policy().state_dict(), buf)
    return buf.getvalue()


@pytest.mark.parametrize("kind", ["teacher", "mixed", "privileged-sampled"])
def test_that_play_gives_the_records_of_a_plain_loop(kind: str, counted_steps: list[int]) -> None:
    # Fixture: a tiny episode of each rollout kind
    net = NetConfig(dim=16, layers=1, heads=2)
    base = RolloutJob(episode=3, source=resolve_maps("generated:1")[0], seed=5,
                      world=WorldConfig(initial_heading="random", max_steps=6), n_agents=2, net=net, weights=None,
                      teacher="explorer")
    job = {"teacher": base,
           "mixed": dataclasses.replace(base, weights=_tiny_weights(net), beta=0.5),
           "privileged-sampled": dataclasses.replace(base, weights=_tiny_weights(net), beta=0.0, sample=True,
                                                     teacher="", privileged=True)}[kind]
    # Test
    result = play(job)
    # Assert: the one loop stepped every step; the records and metrics equal the plain loop's exactly
    assert result.steps == 6 and counted_steps == list(range(1, 7))
    expected = _reference_play(job)
    assert len(result.decisions) == len(expected) == 12
    assert _equal(result.decisions, expected)
    if kind == "mixed":  # both teacher and student actions were executed
        assert any(d.action != d.label for d in result.decisions)
    if kind == "privileged-sampled":
        assert all(d.priv is not None and d.label == -1 for d in result.decisions)
