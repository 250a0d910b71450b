"""The lockstep world: conflict redirect, yaw limit in a step, determinism, invalid decisions, episode end."""

from __future__ import annotations

import numpy as np
import pytest

from shared.errors import InvalidDecision, WorldError
from shared.eval.episode import run_episode
from shared.planning.registry import make_planner
from shared.world.config import WorldConfig
from shared.world.maps import GridMap
from shared.world.view import Decision
from shared.world.world import ExplorationWorld


def test_that_the_longer_mover_to_a_shared_target_is_redirected_to_a_free_neighbour(open_room: GridMap) -> None:
    # Fixture: agent 0 at (30, 40) is 4 m from (40, 40); agent 1 at (60, 40) is 8 m from it
    sut = ExplorationWorld(open_room, 2, start_cells=[(30, 40), (60, 40)])
    g = sut.graph
    target = g.node_at((40, 40))
    # Test
    info = sut.step([Decision(target, 0.0), Decision(target, 180.0)])
    # Assert: agent 0 keeps the target; agent 1 goes to the free node nearest (40, 40) among its own
    # neighbours: (40, 30), (40, 50) and (50, 40) all lie 4 m away; the lowest index, (40, 30), wins
    assert tuple(g.xy[info.targets[0]]) == (40, 40)
    assert tuple(g.xy[info.targets[1]]) == (40, 30)
    assert info.redirected.tolist() == [False, True]
    assert info.moved_m[1] == pytest.approx(np.hypot(20, 10) * 0.4)
    assert info.targets[1] in g.neighbours(g.node_at((60, 40)))


def test_that_a_step_clips_the_turn_to_35_degrees_per_metre(open_room: GridMap) -> None:
    sut = ExplorationWorld(open_room, 1, start_cells=[(40, 40)])  # heading 270
    info = sut.step([Decision(sut.graph.node_at((50, 40)), 90.0)])  # a 4 m move asking for a 180 degree turn
    assert info.headings_deg[0] == pytest.approx(130.0)  # -180 kept, clipped to -140


def test_that_a_decision_that_is_not_a_neighbour_is_refused(open_room: GridMap) -> None:
    sut = ExplorationWorld(open_room, 1, start_cells=[(40, 40)])
    far = sut.graph.node_at((40, 40))
    with pytest.raises(InvalidDecision):
        sut.step([Decision(far, 0.0)])  # staying is not a move
    with pytest.raises(InvalidDecision):
        sut.step([Decision(sut.graph.node_at((50, 40)), float("nan"))])


def test_that_start_cells_must_be_known_nodes(open_room: GridMap) -> None:
    with pytest.raises(WorldError):
        ExplorationWorld(open_room, 1, start_cells=[(41, 40)])
    with pytest.raises(WorldError):
        ExplorationWorld(open_room, 2, start_cells=[(40, 40)])


def test_that_the_same_seed_gives_the_same_episode_and_another_seed_another(open_room: GridMap) -> None:
    from shared.world.mapgen import generate_map

    grid = generate_map(5)
    a, _ = run_episode(grid, make_planner("nearest"), 3, seed=11)
    b, _ = run_episode(grid, make_planner("nearest"), 3, seed=11)
    c, _ = run_episode(grid, make_planner("nearest"), 3, seed=12)
    assert a.explored_history == b.explored_history
    assert a.agent_lengths_m == b.agent_lengths_m and a.overlap_history == b.overlap_history
    assert a.max_length_history != c.max_length_history


def test_that_a_room_is_explored_by_one_agent_and_metrics_add_up(open_room: GridMap) -> None:
    m, world = run_episode(open_room, make_planner("nearest"), 1, seed=0, keep_world=True)
    assert m.success and m.explored_rate > 0.99 and m.end_reason == "explored"
    assert m.trajectory_length_m == pytest.approx(m.sum_length_m) == pytest.approx(m.max_length_history[-1])
    assert len(m.explored_history) == m.steps + 1 and len(m.overlap_history) == m.steps + 1
    assert world is not None and len(world.track) == m.steps + 1
    assert m.dist_to_90_m is not None and m.dist_to_90_m <= m.trajectory_length_m


def test_that_an_episode_is_cut_at_the_step_limit(open_room: GridMap) -> None:
    m, _ = run_episode(open_room, make_planner("nearest"), 1, WorldConfig(max_steps=3), seed=0)
    assert m.steps == 3 and m.end_reason == "max_steps" and not m.success


def _isolated_room() -> GridMap:
    """A free 11x11 block holding one lattice node, with a thin corridor off the lattice rows."""
    from shared.world.cells import FREE, OCCUPIED

    gt = np.full((80, 130), OCCUPIED, dtype=np.uint8)
    gt[35:46, 35:46] = FREE
    gt[41:44, 45:125] = FREE
    return GridMap(name="isolated", gt=gt, start_cell=(40, 40))


def test_that_an_isolated_agent_can_only_stay_and_the_episode_runs_to_its_limit() -> None:
    sut = ExplorationWorld(_isolated_room(), 1, WorldConfig(max_steps=4))
    assert sut.graph.n_nodes == 1
    obs, acts = sut.observe(0)
    assert obs["action_mask"].sum() == 1 and acts.decode(acts.first_valid()).target_node == sut.nodes[0]
    while not sut.done:
        info = sut.step([acts.decode(acts.first_valid())])
        assert info.moved_m[0] == 0.0
    assert sut.metrics.end_reason == "max_steps" and not sut.metrics.success
