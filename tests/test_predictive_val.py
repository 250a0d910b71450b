"""The validation driver's tables: per-map ratios, wins, phases and resumed stages."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from services.bench.predictive_val import LEARNED, analyse, main, path_at, stage_jobs
from shared.eval.bench import BenchSettings, make_jobs
from shared.policy.predictor import PredictorNet, PredictorNetConfig, save_predictor


def _row(planner: str, map_name: str, path_m: float, agents: int = 4) -> dict[str, object]:
    row: dict[str, object] = {"planner": planner, "agents": agents, "fov_deg": 120.0, "range_m": 10.0,
                              "map": map_name, "success": 1, "longest_path_m": path_m, "decision_ms_p95": 5.0}
    for level in (25, 50, 75, 90, 99):
        row[f"path_at_{level}_m"] = path_m * level / 100
    return row


def test_that_ratios_are_per_map_on_the_maps_both_ran_and_wins_are_counted() -> None:
    rows = [_row("explorer", "a", 100.0), _row("explorer", "b", 200.0), _row("explorer", "c", 300.0),
            _row(LEARNED, "a", 90.0), _row(LEARNED, "b", 220.0),  # c not run yet: compared on a and b only
            _row("oracle", "a", 50.0), _row("oracle", "b", 100.0)]
    (s,) = analyse(rows)["settings"]
    e = s["planners"][LEARNED]
    assert e["ratio_to_explorer"] == pytest.approx((0.9 + 1.1) / 2) and e["maps_vs_explorer"] == 2
    assert e["maps_shorter_than_explorer"] == 1
    assert e["ratio_to_oracle"] == pytest.approx((1.8 + 2.2) / 2)
    assert e["phases_vs_oracle_m"]["50%"] == pytest.approx(((90 - 50) * 0.5 + (220 - 100) * 0.5) / 2)
    assert e["largest_gap_maps"][0] == {"map": "b", "ratio_to_oracle": 2.2}
    assert s["planners"]["explorer"]["ratio_to_oracle"] == pytest.approx(2.0)


def test_that_the_path_at_a_rate_is_read_where_the_rate_is_first_reached() -> None:
    ep = {"explored_history": [0.1, 0.3, 0.6, 0.95], "max_length_history": [0.0, 10.0, 20.0, 30.0]}
    assert path_at(ep, 0.25) == 10.0 and path_at(ep, 0.6) == 20.0 and path_at(ep, 0.99) == 30.0


def test_that_a_stage_runs_its_episodes_and_a_second_call_keeps_them(tmp_path: Path) -> None:
    weights = save_predictor(tmp_path / "p.pt", PredictorNet(PredictorNetConfig()), 1.0, 0.3125)
    args = ["--maps", "generated:1", "--stages", "ablation", "--out", str(tmp_path / "eps"), "--results",
            str(tmp_path / "res"), "--workers", "1", "--quiet", "--weights", str(weights)]
    assert main(args) == 0
    first = json.loads((tmp_path / "res" / "val.json").read_text())
    assert [s["agents"] for s in first["settings"]] == [2, 4, 8]
    assert set(first["settings"][0]["planners"]) == {"predictive:predictor=prior,p_free=0.3125"}  # its prior mean
    stamps = {f.name: f.stat().st_mtime_ns for f in (tmp_path / "eps" / "episodes").glob("*.json")}
    assert len(stamps) == 3
    assert main([*args, "--analyse-only"]) == 0 and main(args) == 0
    assert {f.name: f.stat().st_mtime_ns for f in (tmp_path / "eps" / "episodes").glob("*.json")} == stamps
    assert json.loads((tmp_path / "res" / "val.json").read_text())["settings"] == first["settings"]
    assert len((tmp_path / "res" / "episodes.csv").read_text().splitlines()) == 4


def test_that_a_stage_is_the_same_episodes_as_marvel_bench_of_its_planners_and_settings() -> None:
    ours = {j.key: j for j in stage_jobs("table1", "generated:2", None)}
    bench = {j.key: j for j in make_jobs(BenchSettings(planners=("explorer", LEARNED), maps="generated:2",
                                                        suite="table1"))}
    assert ours == bench and len(ours) == 12
