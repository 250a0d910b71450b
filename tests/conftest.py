"""Shared fixtures: small hand-built maps and worlds."""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

from shared.world.cells import FREE, OCCUPIED
from shared.world.maps import GridMap


def _shared_val() -> Path | None:
    """The reference validation maps: $MARVEL_SHARED, ../shared next to the checkout, or /work/shared."""
    roots = [os.environ.get("MARVEL_SHARED", ""), str(Path(__file__).resolve().parents[2] / "shared"),
             "/work/shared"]
    for r in roots:
        if r and (Path(r) / "maps" / "marvel_val").is_dir():
            return Path(r) / "maps" / "marvel_val"
    return None


SHARED_VAL = _shared_val()

SYSTEM_FILES = frozenset({
    "test_bridge_e2e.py", "test_cli.py", "test_cli_settings.py", "test_dashboard.py", "test_disk_faults.py",
    "test_estop_urgent.py", "test_failover.py", "test_faults.py", "test_foxglove_live.py", "test_mocap_mission.py",
    "test_multihost.py", "test_operator_safety.py", "test_recording.py", "test_security.py", "test_services.py",
    "test_static_checks.py", "test_train.py", "test_trainer_idle.py", "test_virtual_cf.py",
})
"""Files whose tests start processes, network namespaces, browsers or training runs: the `system` tier. Every other
test is `unit` unless it is marked `system` itself (a slow test in a unit file)."""


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Give every test its tier marker (`unit` or `system`), so `pytest -m unit` runs the fast tier."""
    for item in items:
        if item.get_closest_marker("system") or item.get_closest_marker("unit"):
            continue
        item.add_marker(pytest.mark.system if item.path.name in SYSTEM_FILES else pytest.mark.unit)


def room(width: int = 80, height: int = 80, wall: int = 2) -> np.ndarray:
    """A ground truth: one free rectangular room with walls `wall` cells thick at the border."""
    gt = np.full((height, width), OCCUPIED, dtype=np.uint8)
    gt[wall:-wall, wall:-wall] = FREE
    return gt


@pytest.fixture
def open_room() -> GridMap:
    """An 80x80-cell free room (32 m), start at (40, 40)."""
    return GridMap(name="room", gt=room(), start_cell=(40, 40))


@pytest.fixture
def val_dir() -> Path:
    """The shared validation maps; tests using it are skipped where ../shared is absent."""
    if SHARED_VAL is None:
        pytest.skip("../shared/maps/marvel_val not present")
    return SHARED_VAL


# Hypothesis profiles of the fuzz tests (tests/test_fuzz.py, RL-07 in docs/reliability.md §6), chosen by
# $HYPOTHESIS_PROFILE: `ci` (the default: 200 examples per test, the same ones every run, so CI is reproducible) and
# `campaign` (10,000 per test, new ones every run: deploy/campaigns/fuzz.sh). No example database (it would leave
# .hypothesis/ in the checkout); a failure prints the blob that replays it (@reproduce_failure).
try:
    from hypothesis import HealthCheck
    from hypothesis import settings as _hypothesis_settings
except ImportError:  # the test extra is not installed: only test_fuzz.py needs it
    pass
else:
    _slow = [HealthCheck.too_slow, HealthCheck.data_too_large]
    _hypothesis_settings.register_profile("ci", max_examples=200, deadline=None, database=None, derandomize=True,
                                          print_blob=True, suppress_health_check=_slow)
    _hypothesis_settings.register_profile("campaign", max_examples=10_000, deadline=None, database=None,
                                          print_blob=True, suppress_health_check=_slow)
    _hypothesis_settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


# mypy over the whole tree takes about a minute of one core on a fresh clone (no cache). When the session holds
# the mypy test, mypy starts as soon as collection ends, at nice 19, and the test collects its result: it runs on
# the CPU the real-process tests leave idle while they wait on their missions, and the scheduler hands the CPU to
# any of them at once (nice 19 against 0 gets about 1.5 % of a contended core), so their timings do not change.
MYPY_TEST = "test_that_mypy_finds_nothing"


class BackgroundCheck:
    """A check started early at low priority (`popen`), its output in `out`."""

    def __init__(self, args: list[str], cwd: Path) -> None:
        self.out = tempfile.TemporaryFile(mode="w+")  # noqa: SIM115 (open while the check runs; closed in end())
        self.popen = subprocess.Popen(args, cwd=cwd, stdout=self.out, stderr=subprocess.STDOUT, text=True)
        os.setpriority(os.PRIO_PROCESS, self.popen.pid, 19)

    def result(self, timeout_s: float) -> tuple[int, str]:
        """Wait for it; (exit status, output)."""
        rc = self.popen.wait(timeout_s)
        self.out.seek(0)
        return rc, self.out.read()

    def end(self) -> None:
        """End it if it still runs (by its own id) and drop its output."""
        if self.popen.poll() is None:
            self.popen.kill()
            self.popen.wait()
        self.out.close()


BACKGROUND: dict[str, BackgroundCheck] = {}


def pytest_collection_finish(session: pytest.Session) -> None:
    if any(item.name == MYPY_TEST for item in session.items):
        BACKGROUND["mypy"] = BackgroundCheck([sys.executable, "-m", "mypy"], Path(__file__).resolve().parents[1])


def pytest_sessionfinish(session: pytest.Session) -> None:
    for check in BACKGROUND.values():
        check.end()


@pytest.fixture(scope="session")
def mission_mcap(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 4-drone mission of about 12 s (at 10x) on generated:3, recorded by `marvel up` (mission id `rec`): one
    recording for the recording, replay and dashboard tests."""
    import json

    from helpers import start_up

    tmp = tmp_path_factory.mktemp("rec")
    proc, _ep = start_up(tmp, "rec", 4, "generated:3", "--speed", "10", "--max-time", "12")
    proc.wait(120)
    report = json.loads((tmp / "latest" / "report.json").read_text())
    assert report["end_reason"] == "time_limit", (tmp / "up.log").read_text()[-2000:]  # (exit code 1)
    return tmp / "latest" / "mission.mcap"
