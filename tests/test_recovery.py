"""Recovery of lost scans (RL-04, docs/reliability.md §5): gaps in a sensor's scan numbers are asked for again and
merged once."""

from __future__ import annotations

from shared.bus.recovery import GapTracker, RecoverySettings, SentHistory


def test_that_a_gap_is_asked_for_after_the_wait_again_after_the_retry_and_given_up_at_last() -> None:
    g = GapTracker(RecoverySettings(wait_s=0.1, retry_s=0.3, give_up_s=1.0))
    for seq in (0, 1, 4):
        assert g.on_seq("sensor", 1, seq, 0.0)
    assert g.pending() == 2 and g.due(0.05) == {}
    assert g.due(0.1) == {("sensor", 1): [2, 3]}
    assert g.due(0.2) == {}  # asked 0.1 s ago
    assert g.on_seq("sensor", 1, 3, 0.25)  # one answer arrives
    assert g.due(0.45) == {("sensor", 1): [2]}
    assert g.due(1.1) == {} and g.lost == 1 and g.recovered == 1 and g.pending() == 0


def test_that_copies_and_older_epochs_are_refused_and_a_restarted_sender_numbers_anew() -> None:
    g = GapTracker()
    assert g.on_seq("sensor", 5, 0, 0.0) and g.on_seq("sensor", 5, 1, 0.0)
    assert not g.on_seq("sensor", 5, 1, 0.1)  # a copy
    assert g.on_seq("sensor", 9, 0, 0.2)  # restarted: a new epoch starts from 0
    assert not g.on_seq("sensor", 5, 2, 0.3)  # a late one of the old epoch
    assert g.duplicates == 2 and g.pending() == 0


def test_that_a_huge_jump_asks_only_for_the_last_max_gap_numbers() -> None:
    g = GapTracker(RecoverySettings(max_gap=10, max_ask=4, wait_s=0.0))
    g.on_seq("s", 0, 0, 0.0)
    g.on_seq("s", 0, 10_000, 0.0)  # a corrupt or hostile number must not make a million-entry list
    assert g.pending() == 10
    assert g.due(0.0) == {("s", 0): [9990, 9991, 9992, 9993]}  # at most max_ask per request


def test_that_the_history_keeps_the_last_messages_and_counts_what_it_no_longer_has() -> None:
    h: SentHistory[str] = SentHistory(capacity=3)
    for i in range(5):
        h.add(i, f"m{i}")
    assert h.get([1, 2, 4]) == ["m2", "m4"] and h.resent == 2 and h.too_old == 1


def test_that_the_virtual_sensor_numbers_its_scans_and_sends_again_only_what_is_asked_of_it() -> None:
    from services.sensor_sim.service import SensorSettings, VirtualSensor
    from shared.msgs.codec import HeaderStamper
    from shared.msgs.models import ObservationNack
    from shared.world.mapgen import generate_map

    class _Bus:
        stamp = HeaderStamper("sensor-sim-main")

    sensor = VirtualSensor(SensorSettings(), generate_map(0))
    scans = [sensor.observe(_Bus(), "cf1", (0.0, 0.0, yaw), 120.0) for yaw in (0.0, 90.0, 180.0)]
    assert [o.scan_seq for o in scans if o] == [0, 1, 2] and {o.scan_epoch for o in scans if o} == {sensor.epoch_ns}
    nack = ObservationNack(hdr=_Bus.stamp(), sensor="sensor-sim-main", scan_epoch=sensor.epoch_ns, seqs=[1, 7])
    assert sensor.resend(nack, "sensor-sim-main") == [scans[1]]  # 7 was never sent
    assert sensor.resend(nack, "sensor-sim-other") == []  # asked of another sensor
    stale = nack.model_copy(update={"scan_epoch": sensor.epoch_ns - 1})
    assert sensor.resend(stale, "sensor-sim-main") == []  # asked of this sensor before a restart


def test_that_the_map_server_publishes_again_the_deltas_a_planner_missed_stamped_anew_and_only_for_its_epoch() -> None:
    import numpy as np

    from services.map_server.service import MapServer, MapServerSettings
    from shared.msgs.cells import pack_cells, pack_values
    from shared.msgs.codec import HeaderStamper, Rejections
    from shared.msgs.models import MapDeltaNack, Observation

    class _Keys:
        mission = "test"

    class _Bus:
        stamp = HeaderStamper("map-server-main")
        keys = _Keys()
        rejections = Rejections()

    srv = MapServer(MapServerSettings(map="generated:0"), _Bus())  # type: ignore[arg-type]
    deltas = []
    for i in range(3):  # three scans of one new cell each: revisions 1, 2, 3
        obs = Observation(hdr=_Bus.stamp(), agent="cf1", cells=pack_cells(np.array([srv.replica.n_cells // 2 + i])),
                          values=pack_values(np.array([255], dtype=np.uint8)))
        d = srv.on_observation(obs)
        assert d is not None
        deltas.append(d)
    # Test
    nack = MapDeltaNack(hdr=_Bus.stamp(), agent="cf2", epoch=srv.epoch, revs=[3, 2, 2, 99])
    again = srv.resend(nack, now_s=10.0)
    # Assert: revisions 2 and 3 once each, in order, same content, new headers; 99 never existed
    assert [d.rev for d in again] == [2, 3]
    assert [d.cells for d in again] == [deltas[1].cells, deltas[2].cells]
    assert all(a.hdr.seq > d.hdr.seq for a, d in zip(again, deltas[1:], strict=True))
    assert srv.history.too_old == 1
    assert srv.resend(nack, now_s=10.01) == [] and _Bus.rejections.total == 1  # too soon after the last: refused
    assert [d.rev for d in srv.resend(nack, now_s=10.1)] == [2, 3]
    assert srv.resend(nack.model_copy(update={"epoch": srv.epoch - 1}), now_s=11.0) == []  # another epoch's
