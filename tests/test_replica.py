"""Map replicas fed by packed observations hold exactly the lockstep belief and pass counts."""

from __future__ import annotations

import numpy as np
import pytest

from shared.msgs.cells import pack_cells, pack_values, unpack_cells, unpack_values
from shared.world.belief import Belief
from shared.world.config import WorldConfig
from shared.world.mapgen import generate_map
from shared.world.replica import MapFrame, MapReplica, PlanningMap, reach_cells


def test_that_cell_lists_round_trip_and_compress() -> None:
    rng = np.random.default_rng(0)
    idx = np.unique(rng.integers(0, 62_500, size=600))
    data = pack_cells(idx)
    assert np.array_equal(unpack_cells(data, 62_500), idx)
    assert len(data) < idx.size * 4
    vals = rng.choice(np.array([1, 255], dtype=np.uint8), size=idx.size)
    assert np.array_equal(unpack_values(pack_values(vals), idx.size), vals)
    assert unpack_cells(b"", 10).size == 0


@pytest.mark.parametrize(("data", "why"), [(b"not zlib", "corrupt compressed data"),
                                          (pack_cells(np.array([5, 20])), "out of range"),
                                          (b"x" * 3, "corrupt compressed data")])
def test_that_bad_cell_lists_raise_value_error(data: bytes, why: str) -> None:
    with pytest.raises(ValueError, match=why):
        unpack_cells(data, 10)


def test_that_a_compressed_bomb_is_refused() -> None:
    import zlib

    bomb = zlib.compress(b"\x01\x00\x00\x00" * (1 << 21))
    with pytest.raises(ValueError, match="too long"):
        unpack_cells(bomb, 1 << 30)
    with pytest.raises(ValueError, match="expected 4 cell values"):
        unpack_values(pack_values(np.ones(5, dtype=np.uint8)), 4)


def test_that_a_replica_fed_footprints_equals_the_scanned_belief() -> None:
    grid = generate_map(3)
    cfg = WorldConfig()
    truth = Belief(grid.gt, reach_cells(cfg))
    sensor = Belief(grid.gt, reach_cells(cfg))
    rep = PlanningMap(*grid.shape, grid.start_cell, cfg)
    sx, sy = grid.start_cell
    poses = [((sx, sy), 0.0, 360.0), ((sx, sy), 90.0, 120.0), ((sx, sy), 200.0, 120.0)]
    for cell, yaw, fov in poses:
        truth.scan(cell, yaw, fov, cfg.range_cells)
        written, passed = sensor.footprint(cell, yaw, fov, cfg.range_cells)
        cells, pas = rep.interior(written), rep.interior(passed)
        rep.apply(cells, sensor.gt_pad.ravel()[written], pas)
    assert np.array_equal(rep.belief.belief_pad, truth.belief_pad)
    assert np.array_equal(rep.belief.passes_pad, truth.passes_pad)
    rep.refresh()
    assert rep.graph.n_nodes > 0 and rep.frontiers.reps.shape[0] > 0


def test_that_snapshots_round_trip_and_bad_ones_are_refused() -> None:
    cfg = WorldConfig()
    a = MapReplica(20, 30, cfg)
    a.apply(np.array([0, 5, 599]), np.array([255, 1, 255], dtype=np.uint8), np.array([5]))
    data, passes = a.snapshot_bytes()
    b = MapReplica(20, 30, cfg)
    b.load_snapshot(data, passes, 7)
    assert b.rev == 7 and np.array_equal(a.belief.belief_pad, b.belief.belief_pad)
    assert np.array_equal(a.belief.passes_pad, b.belief.passes_pad)
    with pytest.raises(ValueError, match="expected 620"):
        MapReplica(20, 31, cfg).load_snapshot(data, passes, 1)
    with pytest.raises(ValueError, match="FREE"):
        a.apply(np.array([1]), np.array([127], dtype=np.uint8), np.zeros(0, dtype=np.int64))


def test_that_the_map_frame_is_metres_from_the_start_cell() -> None:
    f = MapFrame((100, 50), 0.4)
    assert f.to_m((110, 40)) == pytest.approx((4.0, -4.0))
    assert f.to_cell(4.0, -4.0) == (110, 40)


def test_that_merging_a_stale_snapshot_keeps_our_knowledge_and_returns_what_the_server_lost() -> None:
    cfg = WorldConfig()
    server = MapReplica(20, 30, cfg)
    server.apply(np.array([0, 1]), np.array([255, 1], dtype=np.uint8), np.zeros(0, dtype=np.int64))
    stale, _ = server.snapshot_bytes()
    mine = MapReplica(20, 30, cfg)
    mine.apply(np.array([1, 7, 8]), np.array([1, 255, 255], dtype=np.uint8), np.zeros(0, dtype=np.int64))
    lost, values = mine.merge_snapshot(stale, rev=4)
    assert mine.rev == 4
    assert list(lost) == [7, 8] and list(values) == [255, 255]  # known here, unknown at the server
    assert list(mine.values_at(np.array([0, 1, 7, 8]))) == [255, 1, 255, 255]  # nothing forgotten, cell 0 gained


def test_that_tracking_frontiers_around_the_changes_equals_recomputing_the_whole_map() -> None:
    # two replicas fed the same scans (batches of 1-3, as deltas arrive): one tracks frontiers only around what
    # changed, the other recomputes the whole belief; frontiers, retired cells and the sticky rule's pass resets
    # must agree after every batch
    grid = generate_map(3)
    cfg = WorldConfig()
    sensor = Belief(grid.gt, reach_cells(cfg))
    local = PlanningMap(*grid.shape, grid.start_cell, cfg)
    whole = PlanningMap(*grid.shape, grid.start_cell, cfg)
    rng = np.random.default_rng(1)
    free = np.argwhere(grid.gt == 255)
    sx, sy = grid.start_cell
    poses = [((int(c[1]), int(c[0])), float(rng.uniform(0, 360)), 120.0) for c in free[rng.choice(len(free), 30)]]
    scans = [((sx, sy), 0.0, 360.0)] + [poses[k] for k in rng.integers(0, len(poses), 150)]  # repeats: passes
    i, n_retired_seen = 0, 0
    while i < len(scans):
        for cell, yaw, fov in scans[i: i + int(rng.integers(1, 4))]:
            written, passed = sensor.footprint(cell, yaw, fov, cfg.range_cells)
            for rep in (local, whole):
                rep.apply(local.interior(written), sensor.gt_pad.ravel()[written], local.interior(passed))
            i += 1
        local.track_frontiers()
        a, b = local.frontiers, whole.tracker.update()
        assert np.array_equal(a.mask, b.mask) and np.array_equal(a.reps, b.reps)
        assert np.array_equal(a.voxel_keys, b.voxel_keys) and a.n_retired == b.n_retired
        assert np.array_equal(local.belief.passes_pad, whole.belief.passes_pad)
        n_retired_seen = max(n_retired_seen, a.n_retired)
    assert n_retired_seen > 0  # the sticky rule was exercised
    local.track_frontiers()  # nothing changed: the same frontiers
    assert np.array_equal(local.frontiers.mask, b.mask)
