"""Min-max routing: split viewpoints among agents into open tours so that the longest total path is short.

Pure functions over cost matrices (no world state): the explorer and the oracle both use them.

The objective of an assignment is `max_a (base_a + tour_a) + tie_weight * sum_a tour_a`, where `tour_a` is the length
of agent a's open tour from its start through its viewpoints in order and `base_a` the path it has already flown;
this is the benchmark's metric (the longest agent path) with a small preference for less total travel.
"""

from __future__ import annotations

import itertools

import numpy as np


def tour_length(start_cost: np.ndarray, between: np.ndarray, agent: int, tour: list[int]) -> float:
    """Length of one agent's open tour."""
    if not tour:
        return 0.0
    total = float(start_cost[agent, tour[0]])
    for u, v in itertools.pairwise(tour):
        total += float(between[u, v])
    return total


def objective(start_cost: np.ndarray, between: np.ndarray, base: np.ndarray, tours: list[list[int]],
              tie_weight: float = 0.05) -> float:
    """max over agents of base + tour, plus `tie_weight` times the sum of tours."""
    lengths = [tour_length(start_cost, between, a, t) for a, t in enumerate(tours)]
    return max(float(base[a]) + lengths[a] for a in range(len(tours))) + tie_weight * float(sum(lengths))


def _best_insertion(start_cost: np.ndarray, between: np.ndarray, agent: int, tour: list[int], v: int
                    ) -> tuple[float, int]:
    """Cheapest position to insert v into one tour: (added length, position)."""
    if not tour:
        return float(start_cost[agent, v]), 0
    prev = np.concatenate(([-1], tour))
    nxt = np.concatenate((tour, [-1]))
    add = np.empty(len(prev))
    add[0] = start_cost[agent, v] + between[v, nxt[0]] - start_cost[agent, nxt[0]]
    mid = np.arange(1, len(prev) - 1)
    if mid.size:
        add[mid] = between[prev[mid], v] + between[v, nxt[mid]] - between[prev[mid], nxt[mid]]
    add[-1] = between[prev[-1], v] if len(prev) > 1 else add[-1]
    p = int(np.argmin(add))
    return float(add[p]), p


def _two_opt(start_cost: np.ndarray, between: np.ndarray, agent: int, tour: list[int]) -> list[int]:
    """Improve one open tour with 2-opt segment reversals (first improvement, until none applies)."""
    best = list(tour)
    improved = True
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


def _construct(start_cost: np.ndarray, between: np.ndarray, base: np.ndarray, tie_weight: float,
               tours: list[list[int]], order: list[int]) -> list[list[int]]:
    """Insert viewpoints in `order`, each where it raises the objective least."""
    n_agents = start_cost.shape[0]
    lengths = np.array([tour_length(start_cost, between, a, t) for a, t in enumerate(tours)])
    for v in order:
        best: tuple[float, float, int, int] | None = None
        for a in range(n_agents):
            add, pos = _best_insertion(start_cost, between, a, tours[a], int(v))
            new = lengths.copy()
            new[a] += add
            key = (float((base + new).max()) + tie_weight * float(new.sum()), add, a, pos)
            if best is None or key < best:
                best = key
        assert best is not None
        _, add, a, pos = best
        tours[a].insert(pos, int(v))
        lengths[a] += add
    return tours


def _improve(start_cost: np.ndarray, between: np.ndarray, base: np.ndarray, tie_weight: float,
             tours: list[list[int]], max_rounds: int) -> list[list[int]]:
    """2-opt every tour, then relocate viewpoints off the agent that sets the maximum while that helps."""
    n_agents = start_cost.shape[0]
    tours = [_two_opt(start_cost, between, a, t) for a, t in enumerate(tours)]
    current = objective(start_cost, between, base, tours, tie_weight)
    for _ in range(max_rounds):
        lengths = np.array([tour_length(start_cost, between, a, t) for a, t in enumerate(tours)])
        worst = int(np.argmax(base + lengths))
        moved = False
        for v in list(tours[worst]):
            trial_src = [x for x in tours[worst] if x != v]
            for a in range(n_agents):
                if a == worst:
                    continue
                _, pos = _best_insertion(start_cost, between, a, tours[a], v)
                trial = [list(t) for t in tours]
                trial[worst] = trial_src
                trial[a] = _two_opt(start_cost, between, a, [*tours[a][:pos], v, *tours[a][pos:]])
                value = objective(start_cost, between, base, trial, tie_weight)
                if value < current - 1e-6:
                    tours, current, moved = trial, value, True
                    break
            if moved:
                break
        if not moved:
            break
    return tours


def minmax_tours(start_cost: np.ndarray, between: np.ndarray, base: np.ndarray | None = None,
                 tie_weight: float = 0.05, max_rounds: int = 30, initial: list[list[int]] | None = None,
                 restarts: int = 0, seed: int = 0) -> list[list[int]]:
    """Assign every viewpoint to one agent's open tour, minimising the longest agent path.

    Construction: viewpoints farthest from the team first (or the tours of `initial`, completed), each inserted
    where it raises the objective least. Improvement: 2-opt every tour and relocate viewpoints off the agent
    that sets the maximum, until no move helps or `max_rounds` passes. With `restarts`, further constructions
    in random orders are improved the same way and the best result is kept.

    Args:
        start_cost: (A, V) cost from each agent to each viewpoint [m].
        between: (V, V) cost between viewpoints [m] (need not be symmetric).
        base: (A,) path already flown by each agent [m] (zeros if None).
        tie_weight: Weight of the total tour length in the objective.
        max_rounds: Improvement passes.
        initial: Optional tours to start from (a warm start: viewpoints missing from them are inserted).
        restarts: Extra random-order constructions.
        seed: Seeds the random orders.

    Returns:
        One list of viewpoint indices per agent, in visiting order.
    """
    n_agents, n_views = start_cost.shape
    base = np.zeros(n_agents) if base is None else np.asarray(base, dtype=np.float64)
    if n_views == 0:
        return [[] for _ in range(n_agents)]
    tours: list[list[int]] = [list(t) for t in initial] if initial is not None else [[] for _ in range(n_agents)]
    placed = {v for t in tours for v in t}
    order = [int(v) for v in np.argsort(-start_cost.min(axis=0), kind="stable") if int(v) not in placed]
    best = _improve(start_cost, between, base, tie_weight,
                    _construct(start_cost, between, base, tie_weight, tours, order), max_rounds)
    best_value = objective(start_cost, between, base, best, tie_weight)
    rng = np.random.default_rng(seed)
    for _ in range(restarts):
        cand = _construct(start_cost, between, base, tie_weight, [[] for _ in range(n_agents)],
                          [int(v) for v in rng.permutation(n_views)])
        cand = _improve(start_cost, between, base, tie_weight, cand, max_rounds)
        value = objective(start_cost, between, base, cand, tie_weight)
        if value < best_value - 1e-9:
            best, best_value = cand, value
    return best
