"""The viewpoint graph: nodes, collision-free edges, incremental edges, utility, visited headings."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import room

from shared.world.belief import Belief
from shared.world.cells import FREE, OCCUPIED, UNKNOWN
from shared.world.config import WorldConfig
from shared.world.frontiers import FrontierTracker
from shared.world.graph import ViewpointGraph, path_to
from shared.world.headings import N_BINS


def _graph(gt: np.ndarray, start: tuple[int, int], belief: np.ndarray | None = None
           ) -> tuple[ViewpointGraph, Belief, FrontierTracker]:
    b = Belief(gt, 30)
    b.belief[...] = gt if belief is None else belief
    g = ViewpointGraph(WorldConfig(), b, start)
    t = FrontierTracker(b, start, 2, 0)
    g.update(t.update())
    return g, b, t


def test_that_an_open_room_gives_a_full_lattice_with_24_neighbours_inside() -> None:
    gt = room(80, 80)
    g, _, _ = _graph(gt, (40, 40))
    # lattice on x, y = 0, 10, ..., 70; x = 0 and y = 0 fall in the wall -> 7 x 7 nodes
    assert g.n_nodes == 49
    centre = g.node_at((40, 40))
    assert len(g.neighbours(centre)) == 24
    corner = g.node_at((10, 10))
    assert len(g.neighbours(corner)) == 8  # offsets 0..+2 in x and y, minus itself


def test_that_walls_block_edges_and_a_door_connects_the_other_side() -> None:
    gt = room(80, 80)
    gt[:, 44:46] = OCCUPIED  # wall between lattice columns x = 40 and x = 50
    gt[64:76, 44:46] = FREE  # a door low in the wall, around lattice row y = 70
    g, _, _ = _graph(gt, (40, 40))
    a, b = g.node_at((40, 40)), g.node_at((50, 40))
    assert a >= 0 and b >= 0  # the far side is in the start component through the door
    assert b not in g.neighbours(a)
    d, _ = g.distances([a])
    assert np.isfinite(d[0, b])  # reachable through the door
    assert d[0, b] > 16.0  # down to row 70 and back up on the other side


def test_that_edges_blocked_by_unknown_cells_open_once_the_cells_are_known() -> None:
    gt = room(80, 80)
    known = gt.copy()
    known[35:46, 44:46] = UNKNOWN  # a strip between (40, 40) and (50, 40)
    g, b, t = _graph(gt, (40, 40), known)
    a, c = g.node_at((40, 40)), g.node_at((50, 40))
    assert c not in g.neighbours(a)
    b.belief[...] = gt
    g.update(t.update())
    assert c in g.neighbours(a)


def test_that_utility_counts_frontiers_in_range_with_line_of_sight_only() -> None:
    gt = room(80, 80)
    known = np.full(gt.shape, UNKNOWN, dtype=np.uint8)
    known[30:51, 30:51] = FREE  # a known square; its border ring is frontier
    known[30:51, 44] = OCCUPIED  # a known wall inside, x = 44
    g, _, _ = _graph(gt, (40, 40), known)
    n = g.node_at((40, 40))
    reps = g.observable_reps(n)
    assert g.utility[n] == len(reps) > 1
    # everything observable lies on the node's side of the wall and within 9 m = 22.5 cells
    assert np.all(reps[:, 0] < 44)
    assert np.all(np.hypot(reps[:, 0] - 40, reps[:, 1] - 40) < 22.5)


def test_that_visited_headings_wrap_around_zero_without_marking_everything() -> None:
    g, _, _ = _graph(room(80, 80), (40, 40))
    n = g.node_at((40, 40))
    g.set_visited(n, 5.0)
    marked = np.flatnonzero(g.heading_visited[n]).tolist()
    # bin centres within +-60 of 5 deg: 5..65 (bins 0..6) and 305..355 (bins 30..35)
    assert marked == [0, 1, 2, 3, 4, 5, 6, 30, 31, 32, 33, 34, 35]
    assert len(marked) < N_BINS


def test_that_graph_distances_follow_edge_lengths() -> None:
    g, _, _ = _graph(room(80, 80), (40, 40))
    a, b = g.node_at((20, 20)), g.node_at((40, 30))
    d, p = g.distances([a])
    assert d[0, b] == pytest.approx(np.hypot(2, 1) * 4.0, abs=0.01)  # one edge of 2 x 1 lattice steps
    assert path_to(p[0], a, b) == [b]
    far = g.node_at((70, 70))
    assert d[0, far] == pytest.approx(5 * np.sqrt(2) * 4.0, abs=0.01)  # straight along the diagonal
    assert len(path_to(p[0], a, far)) == 3  # (2,2) + (2,2) + (1,1): the fewest edges of the equal-length paths
