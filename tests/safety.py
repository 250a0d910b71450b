"""The safety invariants every test mission is checked for (issue RL cards: "zero separation or geofence
violations across every test mission"): minimum separation and geofence, computed from the states the mission's
monitor recorded (`services/monitor/invariants.py`)."""

from __future__ import annotations

from pathlib import Path

from services.launcher.commands import mission_fence
from services.launcher.settings import UpSettings
from services.monitor.invariants import InvariantReport, check_recording

MIN_SEPARATION_M = 1.0
"""The arbiter's default separation."""


def assert_safe(run: Path, map_spec: str, agents: int, min_samples: int = 100) -> InvariantReport:
    """Check the recording of the `marvel up` run folder `run` (its `mission.mcap`) on `map_spec` with `agents`
    drones: no two drones closer than the separation, none outside the fence the launcher gave the arbiter."""
    fence = mission_fence(UpSettings(map=map_spec, agents=agents))
    report = check_recording(run / "mission.mcap", MIN_SEPARATION_M, fence)
    print(report.summary())  # the measured minimum separation, in the test log (-s)
    assert len(report.drones) == agents and report.samples >= min_samples, report.summary()
    assert report.fence_violations == (), report.fence_violations[:5]
    assert report.ok, f"{report.summary()}; encounters {report.close_encounters}"
    return report
