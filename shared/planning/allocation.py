"""Min-max routing: split viewpoints among agents into open tours so that the longest total path is short.

Pure functions over cost matrices (no world state): the explorer and the oracle both use them.

The objective of an assignment is `max_a (base_a + tour_a) + tie_weight * sum_a tour_a`, where `tour_a` is the length
of agent a's open tour from its start through its viewpoints in order and `base_a` the path it has already flown;
this is the benchmark's metric (the longest agent path) with a small preference for less total travel.
"""

from __future__ import annotations

import itertools
import operator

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
    return _value(base, [tour_length(start_cost, between, a, t) for a, t in enumerate(tours)], tie_weight)


def _best_insertion(start_cost: np.ndarray, between: np.ndarray, agent: int, tour: list[int], v: int
                    ) -> tuple[float, int]:
    """Cheapest position to insert v into one tour: (added length, position; the first of equal ones)."""
    if not tour:
        return float(start_cost[agent, v]), 0
    row = between[v]
    to_v = between[:, v]
    best = (float(start_cost[agent, v] + row[tour[0]] - start_cost[agent, tour[0]]), 0)
    for p in range(1, len(tour)):
        u, w = tour[p - 1], tour[p]
        add = float(to_v[u] + row[w] - between[u, w])
        if add < best[0]:
            best = (add, p)
    last = float(to_v[tour[-1]])
    return (last, len(tour)) if last < best[0] else best


SMALL_TOUR = 12
"""Tours up to this many viewpoints are 2-opted in plain Python (numpy's per-call overhead dominates below it)."""


def _two_opt(start_cost: np.ndarray, between: np.ndarray, agent: int, tour: list[int]) -> list[int]:
    """Improve one open tour with 2-opt segment reversals (first improvement, until none applies).

    The reversals of `tour[i..j]` are scanned in (i, j) order and the first that shortens the tour is taken, then
    the scan goes on from (i, j + 1) over the new tour, as the plain double loop does; but every reversal is priced
    from its two changed end edges and prefix sums of the edges in both directions (so `between` need not be
    symmetric), in O(1) each: all at once as a matrix for long tours, one by one in Python for short ones (the
    same float operations either way, so the same reversals).
    """
    t = [int(v) for v in tour]
    n = len(t)
    if n <= 2:
        return t
    price = _reversal_prices_small if n <= SMALL_TOUR else _reversal_prices
    improved, cursor = False, 0  # cursor: the first (i, j) still to try, as a row-major index
    while True:
        ta = np.asarray(t, dtype=np.int64)
        hit = price(start_cost[agent, ta], between[ta[:, None], ta], cursor)
        if hit < 0:
            if not improved:
                return t
            improved, cursor = False, 0  # another pass over the improved tour
            continue
        i, j = divmod(hit, n)
        t[i : j + 1] = t[i : j + 1][::-1]
        improved, cursor = True, hit + 1


def _reversal_prices(start: np.ndarray, sub: np.ndarray, cursor: int) -> int:
    """The first reversal at or after row-major index `cursor` that shortens the tour (-1: none), all priced at once.

    `start`: (n,) cost from the agent to each stop; `sub`: (n, n) costs between the stops, in tour order."""
    n = start.size
    edges = np.diagonal(sub, 1)
    fwd = np.concatenate(([0.0], np.cumsum(edges)))  # fwd[k]: along the tour from t[0] to t[k]
    bwd = np.concatenate(([0.0], np.cumsum(np.diagonal(sub, -1))))  # the same edges, flown backwards
    into = np.vstack((start[None, :], sub[:-1]))  # [i, j]: before i -> t[j]
    out = np.hstack((sub[:, 1:], np.zeros((n, 1))))  # [i, j]: t[i] -> after j (0 at the end)
    old_out = np.concatenate((edges, [0.0]))
    delta = (into - np.diag(into)[:, None]) + (out - old_out[None, :]) \
        + (bwd[None, :] - bwd[:, None]) - (fwd[None, :] - fwd[:, None])
    rows, cols = np.indices((n, n))
    hits = np.flatnonzero(((cols > rows) & (delta < -1e-9)).ravel()[cursor:])
    return cursor + int(hits[0]) if hits.size else -1


def _reversal_prices_small(start: np.ndarray, sub: np.ndarray, cursor: int) -> int:
    """`_reversal_prices`, one reversal at a time (faster for short tours)."""
    n = start.size
    c = sub.tolist()
    s = start.tolist()
    fwd, bwd = [0.0], [0.0]
    for k in range(n - 1):
        fwd.append(fwd[-1] + c[k][k + 1])
        bwd.append(bwd[-1] + c[k + 1][k])
    i0, j0 = divmod(cursor, n)
    for i in range(i0, n - 1):
        into_row = s if i == 0 else c[i - 1]
        into_ii = into_row[i]
        row_i = c[i]
        for j in range(max(i + 1, j0) if i == i0 else i + 1, n):
            out, old_out = (row_i[j + 1], c[j][j + 1]) if j < n - 1 else (0.0, 0.0)
            delta = (into_row[j] - into_ii) + (out - old_out) + (bwd[j] - bwd[i]) - (fwd[j] - fwd[i])
            if delta < -1e-9:
                return i * n + j
    return -1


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
    """2-opt every tour, then relocate viewpoints off the agent that sets the maximum while that helps.

    A relocation of v from the worst tour to agent a's (at its cheapest insertion, then 2-opt) is taken if it lowers
    the objective; trials are tried in the worst tour's order, then agent order, and the first that helps is
    taken. Each trial's objective comes from the tour lengths kept per agent (only the two changed tours are
    priced again), and a trial is skipped without building it when the tours other than a's already reach the
    current objective: a's tour can only add to the maximum and the sum (costs are non-negative), so such a
    trial cannot help. The moves taken are those of pricing every trial in full.
    """
    n_agents = start_cost.shape[0]
    tours = [_two_opt(start_cost, between, a, t) for a, t in enumerate(tours)]
    lengths = [tour_length(start_cost, between, a, t) for a, t in enumerate(tours)]
    flown = base.tolist()
    current = _value(flown, lengths, tie_weight)
    for _ in range(max_rounds):
        worst = int(np.argmax(base + np.asarray(lengths)))
        moved = False
        for v in list(tours[worst]):
            src = [x for x in tours[worst] if x != v]
            trial_lengths = list(lengths)
            trial_lengths[worst] = tour_length(start_cost, between, worst, src)
            floors = _floors_without_each(base, trial_lengths, tie_weight)
            for a in range(n_agents):
                if a == worst or floors[a] - 1e-9 >= current - 1e-6:
                    continue
                _, pos = _best_insertion(start_cost, between, a, tours[a], v)
                grown = _two_opt(start_cost, between, a, [*tours[a][:pos], v, *tours[a][pos:]])
                trial_lengths[a] = tour_length(start_cost, between, a, grown)
                value = _value(flown, trial_lengths, tie_weight)
                if value < current - 1e-6:  # (tours is this function's own list: replaced in place)
                    tours[worst], tours[a] = src, grown
                    lengths, current, moved = trial_lengths, value, True
                    break
                trial_lengths[a] = lengths[a]
            if moved:
                break
        if not moved:
            break
    return tours


def _value(base: np.ndarray | list[float], lengths: list[float], tie_weight: float) -> float:
    """`objective` from the agents' tour lengths."""
    flown = base.tolist() if isinstance(base, np.ndarray) else base
    return max(map(operator.add, flown, lengths)) + tie_weight * float(sum(lengths))


def _floors_without_each(base: np.ndarray, lengths: list[float], tie_weight: float) -> np.ndarray:
    """Per agent a: the objective of the other agents' tours alone (a lower bound of any objective with a's tour
    changed, for non-negative costs)."""
    with_base = base + np.asarray(lengths)
    n = with_base.size
    if n == 1:
        return np.zeros(1)
    order = np.argsort(-with_base, kind="stable")
    top = np.full(n, with_base[order[0]])
    top[order[0]] = with_base[order[1]]
    total = float(sum(lengths))
    return top + tie_weight * (total - np.asarray(lengths))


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
