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
    """Improve one open tour with 2-opt segment reversals (first improvement, until none applies).

    The reversals of `tour[i..j]` are scanned in (i, j) order and the first that shortens the tour is taken, then
    the scan goes on from (i, j + 1) over the new tour, as the plain double loop does; but every reversal is priced
    at once, as a matrix, from its two changed end edges and prefix sums of the edges in both directions (so
    `between` need not be symmetric): O(n^2) numpy work per reversal taken instead of O(n^3) Python work per pass.
    """
    t = np.asarray(tour, dtype=np.int64)
    n = t.size
    if n <= 2:
        return [int(v) for v in t]
    rows, cols = np.indices((n, n))
    upper = cols > rows
    improved, cursor = False, 0  # cursor: the first (i, j) still to try, as a row-major index
    while True:
        edges = between[t[:-1], t[1:]]
        fwd = np.concatenate(([0.0], np.cumsum(edges)))  # fwd[k]: along the tour from t[0] to t[k]
        bwd = np.concatenate(([0.0], np.cumsum(between[t[1:], t[:-1]])))  # the same edges, flown backwards
        into = np.vstack((start_cost[agent, t][None, :], between[t[:-1]][:, t]))  # [i, j]: before i -> t[j]
        out = np.hstack((between[t][:, t[1:]], np.zeros((n, 1))))  # [i, j]: t[i] -> after j (0 at the end)
        old_out = np.concatenate((edges, [0.0]))
        delta = (into - np.diag(into)[:, None]) + (out - old_out[None, :]) \
            + (bwd[None, :] - bwd[:, None]) - (fwd[None, :] - fwd[:, None])
        hits = np.flatnonzero((upper & (delta < -1e-9)).ravel()[cursor:])
        if hits.size == 0:
            if not improved:
                return [int(v) for v in t]
            improved, cursor = False, 0  # another pass over the improved tour
            continue
        i, j = divmod(cursor + int(hits[0]), n)
        t[i : j + 1] = t[i : j + 1][::-1].copy()
        improved, cursor = True, i * n + j + 1


def _construct(start_cost: np.ndarray, between: np.ndarray, base: np.ndarray, tie_weight: float,
               tours: list[list[int]], order: list[int]) -> list[list[int]]:
    """Insert viewpoints in `order`, each where it raises the objective least (ties: the smaller added length,
    then the lower agent, then the earlier position).

    Each viewpoint's insertion is priced at every position of every tour at once: one row per slot between two
    consecutive stops (the start, each viewpoint, the open end), with the same float operations as pricing one
    tour at a time, so the tours are the same; the objective of each choice comes from an agents x agents matrix
    (row a: the lengths with agent a's tour grown), summed and maximised per row.
    """
    n_agents = start_cost.shape[0]
    lengths = np.array([tour_length(start_cost, between, a, t) for a, t in enumerate(tours)])
    agents = np.arange(n_agents)
    for v in order:
        slot_agent, prev, nxt, pos = _slots(tours)
        first = np.where(prev < 0, start_cost[slot_agent, v], between[np.maximum(prev, 0), v])
        ends = nxt < 0
        after = np.where(ends, 0.0, between[v, np.maximum(nxt, 0)])
        removed = np.where(ends, 0.0, np.where(prev < 0, start_cost[slot_agent, np.maximum(nxt, 0)],
                                                 between[np.maximum(prev, 0), np.maximum(nxt, 0)]))
        cost = (first + after) - removed
        by_agent = np.lexsort((pos, cost, slot_agent))  # per agent: cheapest slot first, earliest on ties
        best = by_agent[np.searchsorted(slot_agent, agents)]  # each agent's first slot in that order
        add, at = cost[best], pos[best]
        grown = np.tile(lengths, (n_agents, 1))
        grown[agents, agents] += add
        value = (base[None, :] + grown).max(axis=1) + tie_weight * grown.sum(axis=1)
        a = int(np.lexsort((agents, add, value))[0])
        tours[a].insert(int(at[a]), int(v))
        lengths[a] += add[a]
    return tours


def _slots(tours: list[list[int]]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Every insertion slot of every tour, agent by agent: (agent, stop before (-1: the start), stop after (-1:
    the open end), position in the tour)."""
    agent: list[int] = []
    prev: list[int] = []
    nxt: list[int] = []
    pos: list[int] = []
    for a, t in enumerate(tours):
        stops = [-1, *t]
        agent += [a] * (len(t) + 1)
        prev += stops
        nxt += [*t, -1]
        pos += range(len(t) + 1)
    return (np.asarray(agent, dtype=np.int64), np.asarray(prev, dtype=np.int64), np.asarray(nxt, dtype=np.int64),
            np.asarray(pos, dtype=np.int64))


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
