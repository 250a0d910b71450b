"""The take-off field: a start area known before the mission, for teams larger than one scan's start nodes; the
lockstep world and the virtual sensor make the same cells known."""

from __future__ import annotations

import numpy as np
import pytest

from services.sensor_sim.service import SensorSettings, VirtualSensor
from shared.errors import ConfigError, WorldError
from shared.msgs.cells import unpack_cells, unpack_values
from shared.msgs.models import Header
from shared.world.cells import UNKNOWN
from shared.world.config import WorldConfig
from shared.world.mapgen import generate_map
from shared.world.world import ExplorationWorld


class _Bus:
    def stamp(self) -> Header:
        return Header(sender="sensor-sim-main", seq=1, t_mono_ns=1, t_wall_ns=1)


def test_that_a_team_larger_than_the_start_scan_needs_the_field_and_gets_distinct_start_nodes() -> None:
    grid = generate_map(3)
    with pytest.raises(WorldError, match="19 start nodes for 49 agents"):
        ExplorationWorld(grid, 49, WorldConfig(), 0)
    w = ExplorationWorld(grid, 49, WorldConfig(takeoff_field_m=25.0), 0)
    assert len(set(w.nodes.tolist())) == 49
    sx, sy = grid.start_cell
    r = 25.0 / 0.4
    ys, xs = np.nonzero(w.belief.belief != UNKNOWN)
    assert ((xs - sx) ** 2 + (ys - sy) ** 2 <= r * r).mean() > 0.8  # what is known lies mostly in the field


def test_that_no_field_changes_nothing_of_the_reference_start() -> None:
    grid = generate_map(0)
    a, b = ExplorationWorld(grid, 4, WorldConfig(), 7), ExplorationWorld(grid, 4, WorldConfig(takeoff_field_m=None), 7)
    assert np.array_equal(a.belief.belief, b.belief.belief) and np.array_equal(a.nodes, b.nodes)
    with pytest.raises(ConfigError, match="take-off field"):
        WorldConfig(takeoff_field_m=0.0)


def test_that_the_sensor_sends_the_field_the_world_knows() -> None:
    grid = generate_map(3)
    sensor = VirtualSensor(SensorSettings(takeoff_field_m=25.0), grid)
    obs = sensor.field(_Bus())  # type: ignore[arg-type]
    assert obs is not None and obs.agent == "base" and obs.scan_seq == 0
    cells = unpack_cells(obs.cells, grid.gt.size)
    values = unpack_values(obs.values, int(cells.size))
    assert np.array_equal(values, grid.gt.ravel()[cells])
    world = ExplorationWorld(grid, 4, WorldConfig(takeoff_field_m=25.0), 0)
    known = np.flatnonzero(world.belief.belief.ravel() != UNKNOWN)
    assert np.isin(cells, known).all()  # every cell of the field is known to the world as well
    assert VirtualSensor(SensorSettings(), grid).field(_Bus()) is None  # type: ignore[arg-type]
