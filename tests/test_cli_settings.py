"""Every setting of a command is checked before any process starts: a bad value gives one `marvel: error: ...`
line and exit 2, and no child process (seen by a Python audit hook on every process-creating call)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

SPAWN_EVENTS = ("subprocess.Popen", "os.fork", "os.forkpty", "os.posix_spawn", "os.spawn", "os.exec", "os.system")

HARNESS = f"""
import os, sys
events = {SPAWN_EVENTS!r}
log = os.environ["SPAWN_LOG"]
def hook(event, args):
    if event in events:
        with open(log, "a") as f:
            f.write(event + "\\n")
sys.addaudithook(hook)
from services.cli import main
sys.exit(main(sys.argv[1:]))
"""


def marvel_watched(tmp: Path, *args: str) -> tuple[int, list[str], list[str]]:
    """Run `marvel ARGS` in a fresh interpreter under the audit hook: (exit code, stderr lines, spawn events)."""
    log = tmp / "spawns.log"
    log.unlink(missing_ok=True)
    r = subprocess.run([sys.executable, "-c", HARNESS, *args], capture_output=True, text=True, timeout=120,
                       cwd=tmp, env=dict(os.environ, SPAWN_LOG=str(log)), check=False)
    events = log.read_text().split() if log.exists() else []
    return r.returncode, r.stderr.strip().splitlines(), events


def test_that_the_audit_hook_sees_a_real_child_process(tmp_path: Path) -> None:
    # the positive control: a benchmark with two workers forks
    rc, err, events = marvel_watched(tmp_path, "bench", "--planner", "nearest", "--maps", "generated:1", "--agents",
                                     "1", "--workers", "2", "--quiet", "--out", str(tmp_path / "b"))
    assert rc == 0, err
    assert events, "the hook saw no process creation"


UP = ("up", "--no-monitor", "--max-time", "60")
BAD = [
    pytest.param(("--fov", "0"), "field of view", id="fov-0"),
    pytest.param(("--range", "-5"), "sensor range", id="range-neg"),
    pytest.param(("--agents", "0"), "at least one", id="agents-0"),
    pytest.param(("--planner", "nope"), "unknown planner 'nope'", id="unknown-planner"),
    pytest.param(("--planner", "explorer:restarts=abc"), "bad value 'abc' for restarts", id="bad-setting"),
    pytest.param(("--planner", "explorer:nope=1"), "unknown setting 'nope'", id="unknown-setting"),
    pytest.param(("--map", "no/such/map.png"), "no such map", id="missing-map"),
    pytest.param(("--agents", "200"), "start nodes for 200 agents", id="team-too-big"),
    pytest.param(("--mission", "Bad Mission"), "invalid mission id", id="mission-id"),
    pytest.param(("--speed", "0"), "time_scale", id="speed-0"),
    pytest.param(("--fov", "abc"), "invalid float value", id="fov-not-a-number"),
    pytest.param(("--planner-processes", "5"), "--planner-processes must be within 1-4", id="planner-processes"),
    pytest.param(("--agents", "8", "--planner-processes", "2", "--services", "planner-cf2"),
                 "--services planner-cf2: no such planner process", id="planner-not-a-process"),
]


@pytest.mark.parametrize(("extra", "says"), BAD)
def test_that_a_bad_mission_setting_stops_marvel_up_before_any_process(tmp_path: Path, extra: tuple[str, ...],
                                                                        says: str) -> None:
    rc, err, events = marvel_watched(tmp_path, *UP, *extra)
    assert rc == 2
    assert len(err) == 1 and err[0].startswith("marvel: error: ") and says in err[0], err
    assert events == [], f"a process was started: {events}"
    assert not (tmp_path / "runs").exists()  # no run folder either


@pytest.mark.parametrize(("cmd", "extra", "says"), [
    (("sim",), ("--fov", "0"), "field of view"),
    (("sim",), ("--range", "-5"), "sensor range"),
    (("sim",), ("--agents", "0"), "at least one agent"),
    (("sim",), ("--planner", "explorer:restarts=abc"), "bad value"),
    (("bench", "--workers", "2"), ("--fov", "0"), "field of view"),
    (("bench", "--workers", "2"), ("--range", "-5"), "sensor range"),
    (("bench", "--workers", "2"), ("--agents", "0"), "at least one agent"),
    (("bench", "--workers", "2"), ("--planner", "nearest,nope"), "unknown planner 'nope'"),
    (("bench", "--workers", "2"), ("--agents", "2,x"), "whole numbers"),
    (("up", "--print-commands"), ("--fov", "400"), "field of view"),
    (("up", "--print-commands", "--agents", "49", "--takeoff-field", "25", "--map", "generated:3"),
     ("--planning-hosts", "5"), "--planning-hosts must be within 1-4"),
    (("service", "map-server", "--connect", "tcp/127.0.0.1:9"), ("--fov", "0"), "field of view"),
    (("router",), ("--listen", "tcp/0.0.0.0:7447"), "--insecure"),
    (("up", "--no-monitor"), ("--listen", "tcp/0.0.0.0:7447"), "--insecure"),
])
def test_that_other_commands_refuse_bad_settings_on_one_line(tmp_path: Path, cmd: tuple[str, ...],
                                                            extra: tuple[str, ...], says: str) -> None:
    rc, err, events = marvel_watched(tmp_path, *cmd, *extra)
    assert rc == 2
    assert len(err) == 1 and err[0].startswith("marvel: error: ") and says in err[0], err
    assert events == []
