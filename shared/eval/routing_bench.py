"""Min-max routing: the hand-written allocator against OR-Tools (if installed) on random instances.

Why the explorer and oracle do not depend on a routing solver: on these instances the insertion + relocate +
2-opt heuristic with random restarts matches or beats OR-Tools' routing solver (guided local search with a global
span cost, the usual min-max formulation) at equal time, and the explorer's own instances (a handful of
viewpoints) take about a millisecond. Run: `python -m shared.eval.routing_bench` (`pip install ortools` to
include the comparison).
"""

from __future__ import annotations

import functools
import json
import sys
import time
from typing import Any

import numpy as np

from shared.planning.allocation import minmax_tours, objective


def instance(n_views: int, n_agents: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Random viewpoints in a 100 m square, agents near the centre; Euclidean costs."""
    rng = np.random.default_rng(seed)
    pts = rng.uniform(0, 100, (n_views, 2))
    agents = rng.uniform(40, 60, (n_agents, 2))
    return (np.linalg.norm(agents[:, None] - pts[None], axis=2), np.linalg.norm(pts[:, None] - pts[None], axis=2))


def ortools_tours(start: np.ndarray, between: np.ndarray, seconds: float) -> list[list[int]] | None:
    """Open min-max tours with OR-Tools (None if it is not installed)."""
    try:
        from ortools.constraint_solver import pywrapcp, routing_enums_pb2
    except ImportError:
        return None
    a, v = start.shape
    n = v + a + 1  # viewpoints, agent starts, one shared free end
    m = np.full((n, n), 1e6)
    m[:v, :v] = between
    m[v : v + a, :v] = start
    m[:, v + a] = 0.0
    cost = (m * 1000).astype(np.int64)
    man = pywrapcp.RoutingIndexManager(n, a, [v + i for i in range(a)], [v + a] * a)
    model = pywrapcp.RoutingModel(man)
    cb = model.RegisterTransitCallback(lambda i, j: int(cost[man.IndexToNode(i), man.IndexToNode(j)]))
    model.SetArcCostEvaluatorOfAllVehicles(cb)
    model.AddDimension(cb, 0, 10**12, True, "d")
    model.GetDimensionOrDie("d").SetGlobalSpanCostCoefficient(100)
    params = pywrapcp.DefaultRoutingSearchParameters()
    params.first_solution_strategy = routing_enums_pb2.FirstSolutionStrategy.PATH_CHEAPEST_ARC
    params.local_search_metaheuristic = routing_enums_pb2.LocalSearchMetaheuristic.GUIDED_LOCAL_SEARCH
    params.time_limit.FromMilliseconds(int(seconds * 1000))
    sol = model.SolveWithParameters(params)
    tours = []
    for k in range(a):
        i, t = sol.Value(model.NextVar(model.Start(k))), []
        while not model.IsEnd(i):
            t.append(man.IndexToNode(i))
            i = sol.Value(model.NextVar(i))
        tours.append(t)
    return tours


def run(sizes: tuple[tuple[int, int], ...] = ((6, 4), (50, 4), (50, 8)), seeds: int = 3) -> list[dict[str, Any]]:
    """Objective (longest tour, m) and time of each method per instance size, averaged over seeds."""
    rows = []
    for n_views, n_agents in sizes:
        res: dict[str, list[float]] = {}
        for s in range(seeds):
            start, between = instance(n_views, n_agents, s)
            base = np.zeros(n_agents)
            insertion = functools.partial(minmax_tours, start, between, tie_weight=0.0)
            for name, fn in (("insertion", insertion),
                             ("insertion+20 restarts", functools.partial(insertion, restarts=20))):
                t0 = time.perf_counter()
                tours = fn()
                res.setdefault(f"{name} s", []).append(time.perf_counter() - t0)
                res.setdefault(f"{name} m", []).append(objective(start, between, base, tours, 0.0))
            for limit in (0.2, 1.0):
                t0 = time.perf_counter()
                solved = ortools_tours(start, between, limit)
                if solved is not None:
                    res.setdefault(f"ortools {limit:g}s s", []).append(time.perf_counter() - t0)
                    res.setdefault(f"ortools {limit:g}s m", []).append(objective(start, between, base, solved, 0.0))
        rows.append({"views": n_views, "agents": n_agents, **{k: float(np.mean(v)) for k, v in res.items()}})
    return rows


if __name__ == "__main__":
    json.dump(run(), sys.stdout, indent=1)
    print()
