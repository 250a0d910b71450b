"""Issue-3 planners: each completes a small generated map; the oracle is the practical limit; bounds hold."""

from __future__ import annotations

import zlib

import numpy as np
import pytest

from shared.eval.bounds import lower_bounds
from shared.eval.episode import run_episode
from shared.planning.allocation import minmax_tours, objective
from shared.planning.registry import make_planner
from shared.planning.viewpoints import greedy_cover
from shared.world.mapgen import generate_map
from shared.world.world import ExplorationWorld

PLANNERS = ("nearest", "mmpf", "nbvp", "explorer", "oracle")
MAPS = (2, 5)


def _seed(m: int) -> int:
    return zlib.crc32(f"gen-{m}:0".encode()) & 0x7FFFFFFF


@pytest.fixture(scope="module")
def lengths() -> dict[tuple[str, int], float]:
    """Longest path of every planner on every small-set map (4 agents, same seeds)."""
    out = {}
    for m in MAPS:
        grid = generate_map(m)
        for p in PLANNERS:
            met, _ = run_episode(grid, make_planner(p), 4, seed=_seed(m))
            assert met.success, f"{p} failed on gen-{m}: {met.explored_rate:.3f} after {met.steps} steps"
            out[(p, m)] = met.trajectory_length_m
    return out


@pytest.mark.parametrize("planner", PLANNERS)
def test_that_each_planner_completes_the_small_maps(lengths: dict[tuple[str, int], float], planner: str) -> None:
    assert all(lengths[(planner, m)] > 0 for m in MAPS)


def test_that_the_oracle_is_no_longer_than_any_planner_on_the_same_seeds(lengths: dict[tuple[str, int], float]
                                                                        ) -> None:
    for m in MAPS:
        for p in PLANNERS:
            assert lengths[("oracle", m)] <= lengths[(p, m)] + 1e-9, (m, p)


def test_that_the_lower_bound_is_below_the_oracle_on_every_map(lengths: dict[tuple[str, int], float]) -> None:
    for m in MAPS:
        b = lower_bounds(ExplorationWorld(generate_map(m), 4, seed=_seed(m)))
        assert 0 < b.bound_m <= lengths[("oracle", m)]
        assert b.bound_m == max(b.area_m, b.distance_m, b.pigeonhole_m)


def test_that_minmax_tours_split_a_line_between_two_agents() -> None:
    # Fixture: agents at x = 0 and x = 100, viewpoints at x = 10, 20, 90 on a line
    pos = np.array([10.0, 20.0, 90.0])
    start = np.abs(np.array([[0.0], [100.0]]) - pos[None, :])
    between = np.abs(pos[:, None] - pos[None, :])
    # Test
    tours = minmax_tours(start, between)
    # Assert: agent 0 takes 10 then 20 (20 m), agent 1 takes 90 (10 m)
    assert tours == [[0, 1], [2]]
    assert objective(start, between, np.zeros(2), tours, tie_weight=0.0) == pytest.approx(20.0)
    # agent 0 has flown 50 m already: handing 20 to agent 1 would cost it 70 m more (max 80), so the split
    # stays and the objective is 50 + 20 = 70
    base = np.array([50.0, 0.0])
    tours = minmax_tours(start, between, base=base)
    assert tours == [[0, 1], [2]] and objective(start, between, base, tours, 0.0) == pytest.approx(70.0)
    # at 75 m flown, agent 0 keeps only x = 10 (75 + 10 = 85) and agent 1 takes 90 then 20 (10 + 70 = 80);
    # the alternatives are 75 + 20 = 95 (split as before) and 10 + 70 + 10 = 90 (agent 1 alone)
    base = np.array([75.0, 0.0])
    tours = minmax_tours(start, between, base=base, restarts=4)
    assert tours == [[0], [2, 1]] and objective(start, between, base, tours, 0.0) == pytest.approx(85.0)


def test_that_greedy_cover_takes_the_biggest_view_first_and_stops_below_the_minimum_gain() -> None:
    rows = np.array([[0, 0], [0, 1], [1, 0]])
    cover = np.array([[1, 1, 0, 0, 0], [1, 1, 1, 1, 0], [0, 0, 0, 1, 1]], dtype=bool)
    views = greedy_cover(rows, cover, min_gain=2)
    assert [(v.node, v.bin) for v in views] == [(0, 1)]  # then row 2 adds only point 4
    assert views[0].covered.tolist() == [0, 1, 2, 3]
    assert len(greedy_cover(rows, cover, min_gain=1)) == 2


def test_that_planner_specs_set_settings_and_reject_unknown_ones() -> None:
    from shared.errors import UnknownPlanner

    p = make_planner("explorer:restarts=2,idle_short_steps=false")
    assert p.settings.restarts == 2 and p.settings.idle_short_steps is False
    with pytest.raises(UnknownPlanner, match="unknown setting"):
        make_planner("explorer:nope=1")
    with pytest.raises(UnknownPlanner, match="bad value"):
        make_planner("nbvp:n_samples=many")
    with pytest.raises(UnknownPlanner, match="takes no settings"):
        make_planner("nearest:x=1")


def _two_opt_plain(start_cost: np.ndarray, between: np.ndarray, agent: int, tour: list[int]) -> list[int]:
    """The plain first-improvement 2-opt double loop, re-pricing every candidate tour in full."""
    from shared.planning.allocation import tour_length

    best, improved = list(tour), True
    while improved and len(best) > 2:
        improved = False
        cur = tour_length(start_cost, between, agent, best)
        for i in range(len(best) - 1):
            for j in range(i + 1, len(best)):
                cand = best[:i] + best[i : j + 1][::-1] + best[j + 1 :]
                length = tour_length(start_cost, between, agent, cand)
                if length < cur - 1e-9:
                    best, cur, improved = cand, length, True
    return best


@pytest.mark.parametrize("small_tour", [0, 100], ids=["priced-as-matrices", "priced-one-by-one"])
def test_that_the_priced_2_opt_takes_the_same_reversals_as_the_plain_double_loop(
        small_tour: int, monkeypatch: pytest.MonkeyPatch) -> None:
    from shared.planning import allocation
    from shared.planning.allocation import _two_opt

    monkeypatch.setattr(allocation, "SMALL_TOUR", small_tour)
    rng = np.random.default_rng(7)
    for k in range(120):  # symmetric, asymmetric and tied (whole-metre) costs, 1-30 viewpoints
        v = int(rng.integers(1, 31))
        pts, agents = rng.uniform(0, 100, (v, 2)), rng.uniform(0, 100, (2, 2))
        between = np.linalg.norm(pts[:, None] - pts[None], axis=2)
        if k % 3 == 1:
            between = between * rng.uniform(0.8, 1.2, between.shape)
        if k % 3 == 2:
            between = np.round(between)
        start = np.linalg.norm(agents[:, None] - pts[None], axis=2)
        tour = [int(x) for x in rng.permutation(v)]
        assert _two_opt(start, between, 1, tour) == _two_opt_plain(start, between, 1, tour), k


def _construct_plain(start_cost: np.ndarray, between: np.ndarray, base: np.ndarray, tie_weight: float,
                     order: list[int]) -> list[list[int]]:
    """Cheapest insertion, one tour and one position at a time, with the objective of each choice in full."""
    from shared.planning.allocation import tour_length

    n_agents = start_cost.shape[0]
    tours: list[list[int]] = [[] for _ in range(n_agents)]
    for v in order:
        best: tuple[float, float, int, int] | None = None
        for a in range(n_agents):
            t = tours[a]
            for pos in range(len(t) + 1):
                before = start_cost[a, v] if pos == 0 else between[t[pos - 1], v]
                if pos == len(t):
                    add = float(before)
                else:
                    old = start_cost[a, t[pos]] if pos == 0 else between[t[pos - 1], t[pos]]
                    add = float((before + between[v, t[pos]]) - old)
                new = np.array([tour_length(start_cost, between, b, tours[b]) for b in range(n_agents)])
                new[a] += add
                key = (float((base + new).max()) + tie_weight * float(new.sum()), add, a, pos)
                if best is None or key < best:
                    best = key
        assert best is not None
        tours[best[2]].insert(best[3], v)
    return tours


def test_that_the_matrix_priced_construction_inserts_like_one_tour_at_a_time() -> None:
    from shared.planning.allocation import _construct

    rng = np.random.default_rng(11)
    for k in range(150):  # 1-12 agents, 0-25 viewpoints; real, whole-metre (tied) costs, flown paths or none
        n_agents, v = int(rng.integers(1, 13)), int(rng.integers(0, 26))
        start, between = rng.uniform(0, 40, (n_agents, v)), rng.uniform(0, 40, (v, v))
        if k % 2:
            start, between = np.round(start / 8), np.round(between / 8)
        np.fill_diagonal(between, 0.0)
        base = rng.uniform(0, 10, n_agents) if k % 3 else np.zeros(n_agents)
        order = [int(x) for x in rng.permutation(v)]
        got = _construct(start, between, base, 0.05, [[] for _ in range(n_agents)], order)
        assert got == _construct_plain(start, between, base, 0.05, order), k


def _improve_plain(start_cost: np.ndarray, between: np.ndarray, base: np.ndarray, tie_weight: float,
                   tours: list[list[int]], max_rounds: int) -> list[list[int]]:
    """Relocation off the worst tour with every trial built and priced in full (first helping trial taken)."""
    from shared.planning.allocation import _two_opt, tour_length

    tours = [_two_opt(start_cost, between, a, t) for a, t in enumerate(tours)]
    current = objective(start_cost, between, base, tours, tie_weight)
    for _ in range(max_rounds):
        flown = [float(base[a]) + tour_length(start_cost, between, a, t) for a, t in enumerate(tours)]
        worst = int(np.argmax(flown))
        trials = []
        for v in tours[worst]:
            for a in range(len(tours)):
                if a != worst:
                    adds = []
                    for pos in range(len(tours[a]) + 1):
                        t = [*tours[a][:pos], v, *tours[a][pos:]]
                        adds.append(tour_length(start_cost, between, a, t) - tour_length(start_cost, between, a,
                                                                                          tours[a]))
                    pos = int(np.argmin(adds)) if adds else 0
                    trial = [list(t) for t in tours]
                    trial[worst] = [x for x in tours[worst] if x != v]
                    trial[a] = _two_opt(start_cost, between, a, [*tours[a][:pos], v, *tours[a][pos:]])
                    trials.append(trial)
        better = [t for t in trials if objective(start_cost, between, base, t, tie_weight) < current - 1e-6]
        if not better:
            return tours
        tours = better[0]
        current = objective(start_cost, between, base, tours, tie_weight)
    return tours


def test_that_the_relocation_step_moves_what_pricing_every_trial_in_full_moves() -> None:
    from shared.planning.allocation import _construct, _improve

    rng = np.random.default_rng(13)
    for k in range(150):  # 1-12 agents, 0-30 viewpoints; Euclidean and whole-metre (tied) costs, flown paths or none
        n_agents, v = int(rng.integers(1, 13)), int(rng.integers(0, 31))
        pts, agents = rng.uniform(0, 60, (v, 2)), rng.uniform(0, 60, (n_agents, 2))
        between = np.linalg.norm(pts[:, None] - pts[None], axis=2)
        start = np.linalg.norm(agents[:, None] - pts[None], axis=2)
        if k % 2:
            start, between = np.round(start / 8), np.round(between / 8)
        base = rng.uniform(0, 30, n_agents) if k % 3 else np.zeros(n_agents)
        tours = _construct(start, between, base, 0.05, [[] for _ in range(n_agents)],
                           [int(x) for x in rng.permutation(v)])
        got = _improve(start, between, base, 0.05, [list(t) for t in tours], 30)
        assert got == _improve_plain(start, between, base, 0.05, tours, 30), k


def test_that_the_gains_of_all_headings_at_once_count_each_headings_cells() -> None:
    from shared.planning.gain import MoveGain
    from shared.world.config import WorldConfig

    world = ExplorationWorld(generate_map(3), 2, WorldConfig(), seed=1)
    planner = make_planner("nearest")
    planner.reset(2, world.cfg, 1)
    for _ in range(4):  # a partly known map: some cells unknown, some already seen
        world.step([planner.plan(world.view(i)) for i in range(2)])
    g = world.graph
    rng = np.random.default_rng(3)
    checked = 0
    for _ in range(30):
        a = int(rng.integers(g.n_nodes))
        nbrs = g.neighbours(a)
        if not nbrs.size:
            continue
        move = MoveGain(world.belief, world.cfg, g.cell_of(a), g.cell_of(int(nbrs[0])), float(rng.uniform(0, 360)))
        heads = move.feasible_headings([float(rng.uniform(0, 360))])
        claimed = rng.random(world.belief.belief_pad.size) < 0.3
        for mask in (None, claimed):
            seen = [move.seen_cells(float(h)) for h in heads]
            want = [c.size if mask is None else np.count_nonzero(~mask[c]) for c in seen]
            assert move.gains(heads, mask).tolist() == want
        checked += int(max(want) > 0)
    assert checked >= 10  # moves that could reveal something
