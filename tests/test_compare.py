"""Merging benchmark summaries of separate campaigns into one table."""

from __future__ import annotations

import json
from pathlib import Path

from shared.eval.compare import load_rows, markdown


def _summary(path: Path, planner: str, mean: float, agents: int = 4, fov: float = 120.0) -> Path:
    row = {"planner": planner, "n_agents": agents, "fov_deg": fov, "range_m": 10.0, "episodes": 3,
           "success_rate": 2 / 3, "trajectory_length_m": {"mean": mean, "std": 1.25, "median": mean, "n": 3}}
    path.write_text(json.dumps({"rows": [row]}))
    return path


def test_that_summaries_of_separate_campaigns_share_one_row_per_setting(tmp_path: Path) -> None:
    # Fixture
    a = _summary(tmp_path / "a.json", "explorer", 300.0)
    b = _summary(tmp_path / "b.json", "marvel", 380.04)
    c = _summary(tmp_path / "c.json", "marvel", 390.0, fov=90.0)
    # Test
    text = markdown(load_rows([a, b, c]), ["explorer", "marvel"])
    # Assert: Table-1 setting first, planners in the given order, missing cells dashed
    rows = text.strip().splitlines()
    assert rows[0] == "| agents | FoV | range | explorer | marvel |"
    assert rows[2] == "| 4 | 120° | 10 m | 300.0 ± 1.2 (67 %, 3) | 380.0 ± 1.2 (67 %, 3) |"
    assert rows[3] == "| 4 | 90° | 10 m | - | 390.0 ± 1.2 (67 %, 3) |"
