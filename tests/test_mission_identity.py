"""Mission identities, the resume rule and run folders (pure; no processes)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from services.launcher.run_folder import make_run_folder, resolve_run
from shared.msgs.identity import Resume, differences, new_run_id, resume_choice
from shared.msgs.models import MissionIdentity
from shared.world.mapgen import write_generated_maps
from shared.world.maps import GridMap
from shared.world.mapspec import load_one


def ident(**changes: object) -> MissionIdentity:
    base: dict[str, object] = {"mission": "up", "run_id": "20261216-100000-aaaaaa", "map_name": "gen-0",
                               "map_sha256": "a" * 64, "cell_m": 0.4, "fov_deg": 120.0, "range_m": 10.0,
                               "team": ["cf1", "cf2"]}
    base.update(changes)
    return MissionIdentity.model_validate(base)


def test_that_only_the_same_run_resumes_without_asking() -> None:
    assert resume_choice(ident(), ident(), resume_asked=False).choice is Resume.RESUME
    other_run = ident(run_id="20261216-110000-bbbbbb")
    d = resume_choice(other_run, ident(), resume_asked=False)
    assert d.choice is Resume.FRESH and "empty belief" in d.reason and "--resume" in d.reason
    assert resume_choice(other_run, ident(), resume_asked=True).choice is Resume.RESUME


@pytest.mark.parametrize("change", [{"map_sha256": "b" * 64, "map_name": "gen-3"}, {"mission": "lab1"},
                                    {"fov_deg": 90.0}, {"range_m": 12.0}, {"cell_m": 0.2},
                                    {"team": ["cf1", "cf2", "cf3"]}])
def test_that_a_snapshot_of_another_map_or_mission_is_refused_even_when_resume_is_asked(change: dict) -> None:
    stored = ident(run_id="20261216-110000-bbbbbb", **change)
    for asked in (False, True):
        d = resume_choice(stored, ident(), resume_asked=asked, path="x/map.snapshot")
        assert d.choice is Resume.REFUSE
        assert "x/map.snapshot" in d.reason and len(differences(stored, ident())) == 1
    if "map_name" in change:  # the error names both maps
        assert "gen-3" in d.reason and "gen-0" in d.reason


def test_that_a_snapshot_without_identity_is_refused() -> None:
    assert resume_choice(None, ident(), resume_asked=True).choice is Resume.REFUSE


def test_that_the_map_hash_is_of_the_content_not_the_file(tmp_path: Path) -> None:
    write_generated_maps([3], tmp_path / "a")
    (tmp_path / "b").mkdir()
    os.replace(tmp_path / "a" / "3.png", tmp_path / "b" / "renamed.png")
    from_file = load_one(str(tmp_path / "b" / "renamed.png"))
    generated = load_one("generated:3")
    assert from_file.sha256() == generated.sha256()
    assert load_one("generated:4").sha256() != generated.sha256()
    moved = GridMap(generated.name, generated.gt, (generated.start_cell[0] + 1, generated.start_cell[1]))
    assert moved.sha256() != generated.sha256()  # the start cell is part of the map


def test_that_run_ids_are_unique_and_carry_the_time() -> None:
    ids = {new_run_id(0.0) for _ in range(50)}
    assert len(ids) == 50
    assert new_run_id(1_800_000_000.0, "abc123").endswith("-abc123")


def test_that_each_run_gets_its_own_folder_and_latest_follows(tmp_path: Path) -> None:
    a = make_run_folder(tmp_path, "up", wall_s=1_800_000_000.0)
    b = make_run_folder(tmp_path, "up", wall_s=1_800_000_000.0)  # the same second
    c = make_run_folder(tmp_path, "lab1", wall_s=1_800_000_001.0)
    assert len({a, b, c}) == 3 and b.name == a.name + "-2" and c.name.endswith("-lab1")
    assert (tmp_path / "latest").resolve() == c.resolve()
    assert resolve_run(tmp_path, "latest") == c.resolve()
    assert resolve_run(tmp_path, a.name) == a.resolve()
    with pytest.raises(FileNotFoundError):
        resolve_run(tmp_path, "nope")


def test_that_a_planner_failing_more_than_the_share_of_its_decisions_fails_the_mission() -> None:
    from services.launcher.up import MissionResult, failing_planners

    counts = {"planner-cf1": {"errors": 1, "decisions": 40}, "planner-cf2": {"errors": 12, "decisions": 40},
              "planner-cf3": {"errors": 3, "decisions": 0}}
    assert failing_planners(counts, 0.1) == ("planner-cf2: 12/40", "planner-cf3: 3/0")
    assert failing_planners(counts, 0.5) == ("planner-cf3: 3/0",)
    ok = MissionResult("coverage", "r", Path("."), {}, ())
    bad = MissionResult("coverage", "r", Path("."), {}, failing_planners(counts, 0.1))
    assert ok.ok and not bad.ok
