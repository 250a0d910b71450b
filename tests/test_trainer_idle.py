"""Idle scheduling of a training run (`marvel train --idle`): SCHED_IDLE for the run and its workers, and its
session's autogroup at nice 19 only when the session holds nothing else."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[1]
AUTOGROUP = Path("/proc/sys/kernel/sched_autogroup_enabled")
autogroup_on = pytest.mark.skipif(not AUTOGROUP.is_file() or AUTOGROUP.read_text().strip() != "1",
                                  reason="kernel autogroup scheduling is off")
PROBE = """
import json, os, subprocess, sys, threading
from services.trainer.priority import apply_idle_scheduling
lines = apply_idle_scheduling()
later = []
t = threading.Thread(target=lambda: later.append(os.sched_getscheduler(0)))
t.start(); t.join()
child = subprocess.run([sys.executable, "-c", "import os; print(os.sched_getscheduler(0))"], capture_output=True,
                       text=True).stdout
print(json.dumps({"lines": lines, "me": os.sched_getscheduler(0), "thread": later[0], "child": int(child),
                  "autogroup": open("/proc/self/autogroup").read().strip(), "IDLE": os.SCHED_IDLE}))
"""


def _run(args: list[str]) -> dict[str, Any]:
    out = subprocess.run(args, check=False, capture_output=True, text=True, cwd=ROOT, timeout=30,
                         start_new_session=True)
    assert out.returncode == 0, out.stderr
    r: dict[str, Any] = json.loads(out.stdout.strip().splitlines()[-1])
    return r


@pytest.mark.timeout(30)
@autogroup_on
def test_that_idle_scheduling_covers_the_process_its_later_threads_and_children_and_its_own_session() -> None:
    # Test: in a session of its own (as from a terminal of its own)
    r = _run([sys.executable, "-c", PROBE])
    # Assert
    assert r["me"] == r["IDLE"] and r["thread"] == r["IDLE"] and r["child"] == r["IDLE"]
    assert str(r["autogroup"]).endswith("nice 19")
    lines = [str(x) for x in r["lines"]]
    assert lines[0].startswith("SCHED_IDLE on") and "at nice 19" in lines[1]


@pytest.mark.timeout(30)
@autogroup_on
def test_that_the_autogroup_is_left_alone_when_another_process_shares_the_session() -> None:
    # Fixture: a shell whose background `sleep` is neither the probe's ancestor nor its descendant
    script = f"sleep 20 & {sys.executable} -c '{PROBE}'; kill $!"
    # Test
    r = _run(["bash", "-c", script])
    # Assert: still SCHED_IDLE, but the session keeps its nice (a mission there would have slowed down too)
    assert r["me"] == r["IDLE"]
    assert str(r["autogroup"]).endswith("nice 0")
    assert "autogroup left at its nice: 1 other processes share this session" in str(r["lines"])


@pytest.mark.timeout(60)
def test_that_marvel_train_idle_applies_idle_scheduling_before_training(tmp_path: Path) -> None:
    # Fixture: a run with no episodes (the start-up validation on one small map only)
    cfg = tmp_path / "train.toml"
    cfg.write_text((ROOT / "deploy" / "train" / "smoke.toml").read_text()
                   .replace('"runs/train/smoke"', f'"{tmp_path / "run"}"')
                   .replace("episodes = 3", "episodes = 0").replace("episodes = 2", "episodes = 0"))
    # Test
    out = subprocess.run([sys.executable, "-m", "services.cli", "train", "--config", str(cfg), "--quiet", "--idle"],
                         check=False, capture_output=True, text=True, cwd=ROOT, timeout=50, start_new_session=True)
    # Assert
    assert out.returncode == 0, out.stderr
    assert "marvel train: SCHED_IDLE on" in out.stderr
    assert "marvel train: " in out.stderr.split("SCHED_IDLE on", 1)[1]  # the autogroup line follows
    assert "trained 0 episodes" in out.stdout
