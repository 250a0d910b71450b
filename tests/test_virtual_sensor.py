"""The virtual sensor's scan schedule: by travelled distance, independent of the state rate; arrivals once."""

from __future__ import annotations

import itertools
import math

from services.sensor_sim.service import SensorSettings, VirtualSensor
from shared.msgs.models import AgentState, Header
from shared.world.mapgen import generate_map


def state(x: float, y: float, yaw_deg: float = 0.0, goal: int = -1, at: bool = False, seq: int = 1) -> AgentState:
    return AgentState(hdr=Header(sender="bridge-sim", seq=seq, t_mono_ns=seq, t_wall_ns=seq), agent="cf1", x_m=x,
                      y_m=y, z_m=1.0, yaw_rad=math.radians(yaw_deg), goal_id=goal, at_goal=at)


def test_that_scans_are_spaced_by_distance_whatever_the_state_rate() -> None:
    for n_states in (2, 9, 41):
        s = VirtualSensor(SensorSettings(spacing_m=4.0 / 6.0), generate_map(0))
        poses, _ = s.poses_for(state(0.0, 0.0))
        assert len(poses) == 1  # first state: one scan
        total = []
        for k in range(1, n_states):
            p, _ = s.poses_for(state(4.0 * k / (n_states - 1), 0.0, seq=k + 1))
            total += p
        assert len(total) == 6, n_states
        xs = [p[0] for p in total]
        assert xs[-1] == __import__("pytest").approx(4.0) and all(b > a for a, b in itertools.pairwise(xs))


def test_that_an_arrival_is_marked_once_and_a_turn_alone_triggers_a_scan() -> None:
    s = VirtualSensor(SensorSettings(yaw_step_deg=20.0), generate_map(0))
    s.poses_for(state(0.0, 0.0))
    poses, arrival = s.poses_for(state(0.0, 0.0, yaw_deg=30.0, goal=3, at=True, seq=2))
    assert arrival and len(poses) == 1
    poses, arrival = s.poses_for(state(0.0, 0.0, yaw_deg=30.0, goal=3, at=True, seq=3))
    assert not arrival and poses == []
    poses, arrival = s.poses_for(state(0.0, 0.0, yaw_deg=30.0, goal=4, at=True, seq=4))
    assert arrival and poses == []  # same pose: an arrival without a new scan
