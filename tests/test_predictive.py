"""The predictive planner: the view score on a hand-made belief, its settings and short lockstep episodes."""

from __future__ import annotations

import numpy as np
import pytest

from services.launcher.settings import UpSettings
from services.planner.settings import PlannerSettings
from shared.errors import ConfigError, SwarmError, UnknownPlanner
from shared.eval.episode import run_episode
from shared.planning.predictive import (
    PredictivePlanner,
    PredictiveSettings,
    RayFan,
    likely_visible,
    padded_p_free,
    ray_information,
    view_information,
    weighted_cover,
)
from shared.planning.registry import make_planner, needs_ground_truth, parse_planner_spec
from shared.world.belief import Belief
from shared.world.cells import FREE, UNKNOWN
from shared.world.config import WorldConfig
from shared.world.headings import BIN_CENTRES_DEG
from shared.world.mapgen import generate_map
from shared.world.world import ExplorationWorld

RANGE_CELLS = 10.0


def _corridor_end(p_unknown: float) -> tuple[float, float]:
    """A 40 x 40 belief known free up to x = 10, unknown beyond; a sensor at (5, 20) facing +x and -x.

    Returns the predicted information (+x, -x) with every unknown cell predicted free with `p_unknown`.
    """
    b = Belief(np.full((40, 40), FREE, dtype=np.uint8), max_ray_cells=12)
    b.belief[:, :11] = FREE
    fan = RayFan(b, RANGE_CELLS, 5.0)
    p = np.where(b.belief == UNKNOWN, p_unknown, 1.0)
    rays = ray_information(fan, b.belief_pad.ravel(), padded_p_free(b, p), np.array([b.flat_index(5, 20)]))
    info = view_information(fan, rays, 120.0)[0]
    east = int(np.argmin(np.abs(BIN_CENTRES_DEG - 5.0)))
    west = int(np.argmin(np.abs(BIN_CENTRES_DEG - 185.0)))
    return float(info[east]), float(info[west])


def test_that_a_frontier_predicted_closed_scores_nothing_and_an_open_room_scores_its_area() -> None:
    closed_east, closed_west = _corridor_end(0.0)
    open_east, open_west = _corridor_end(1.0)
    half_east, _ = _corridor_end(0.5)
    assert closed_east == 0.0 and closed_west == 0.0 and open_west == 0.0  # nothing unknown behind the sensor
    # the wedge beyond x = 10 within 10 cells of (5, 20): a circular segment of about 37 cells at 120 deg
    assert 20.0 < open_east < 60.0
    # half-likely cells: each counts half, and the ones behind them are seen only if those are free
    assert 0.0 < half_east < 0.5 * open_east


def test_that_the_heading_counts_only_cells_likely_seen_free() -> None:
    b = Belief(np.full((40, 40), FREE, dtype=np.uint8), max_ray_cells=12)
    b.belief[:, :11] = FREE
    fan, origin, flat = RayFan(b, RANGE_CELLS, 1.0), int(b.flat_index(5, 20)), b.belief_pad.ravel()
    p = np.where(b.belief == UNKNOWN, 0.6, 1.0)
    near = likely_visible(fan, flat, padded_p_free(b, p), origin, 0.5)
    far = likely_visible(fan, flat, padded_p_free(b, np.ones((40, 40))), origin, 0.5)
    xs = b.interior_index(near) % 40
    assert near.size and set(xs.tolist()) == {11}  # 0.6 x 0.6 < 0.5: only the first unknown column counts
    assert far.size > 3 * near.size and np.all(b.belief_pad.ravel()[far] == UNKNOWN)


def test_that_the_cover_skips_views_of_little_predicted_information() -> None:
    rows = np.array([[0, 0], [1, 0], [2, 0]])
    cover = np.array([[1, 1, 0, 0], [0, 0, 1, 1], [1, 1, 1, 1]], dtype=bool)
    s = PredictiveSettings(min_gain=1, min_info_cells=3.0)
    views = weighted_cover(rows, cover, np.array([10.0, 1.0, 4.0]), s)
    # the 4-point view predicted to reveal 4 cells beats the 2-point one of 10 cells only per point
    assert [v.node for v in views] == [0]
    views = weighted_cover(rows, cover, np.array([10.0, 8.0, 4.0]), s)
    assert [v.node for v in views] == [0, 1]


def test_that_specs_parse_into_settings_and_bad_ones_are_refused() -> None:
    name, s = parse_planner_spec("predictive:predictor=truth,info_weight=2,min_info_cells=1.5,restarts=2")
    assert name == "predictive" and isinstance(s, PredictiveSettings)
    assert (s.predictor, s.info_weight, s.min_info_cells, s.restarts) == ("truth", 2.0, 1.5, 2)
    assert make_planner("predictive:predictor=truth").needs_ground_truth
    assert not make_planner("predictive:predictor=prior,p_free=0.4").needs_ground_truth
    with pytest.raises(UnknownPlanner, match="predictor must be one of"):
        parse_planner_spec("predictive:predictor=psychic")
    with pytest.raises(UnknownPlanner, match="p_free"):
        parse_planner_spec("predictive:p_free=1.5")
    with pytest.raises(SwarmError, match=r"no-such\.pt"):
        make_planner("predictive:predictor=learned,weights=no-such.pt")


def test_that_truth_is_refused_without_a_ground_truth() -> None:
    w = ExplorationWorld(generate_map(2), 2, seed=0)
    p = PredictivePlanner(PredictiveSettings(predictor="truth"))
    p.reset(2, w.cfg, 0)
    with pytest.raises(SwarmError, match="lockstep"):
        p.plan(w.view(0, {}))


@pytest.mark.parametrize("spec", ["predictive:predictor=prior", "predictive:predictor=truth"])
def test_that_a_lockstep_episode_completes(spec: str) -> None:
    m, _ = run_episode(generate_map(1), make_planner(spec), 4, WorldConfig(max_steps=128), seed=3)
    assert m.success and m.end_reason == "explored"


@pytest.mark.parametrize("spec", ["oracle", "predictive:predictor=truth"])
def test_that_a_mission_refuses_a_planner_that_reads_the_ground_truth(spec: str) -> None:
    assert needs_ground_truth(spec)
    with pytest.raises(ConfigError, match="ground truth"):
        UpSettings(planner=spec)
    with pytest.raises(ConfigError, match="ground truth"):
        PlannerSettings(agent="cf1", team=("cf1",), planner=spec)
    assert not needs_ground_truth("predictive:predictor=prior") and not needs_ground_truth("explorer")
