"""Radio-bridge units in cflib's own test style: `MagicMock(spec=Crazyflie)` with real `Caller`s for the link
callbacks; the frame transform, geofence, battery watch, fleet file and flight state machine as pure code."""

from __future__ import annotations

import math
import struct
import time
from pathlib import Path
from unittest.mock import MagicMock

import pytest
from cflib.crazyflie import Crazyflie
from cflib.crtp.crtpstack import CRTPPacket, CRTPPort
from cflib.utils.callbacks import Caller

from services.bridge_cf.backend import link_stats
from services.bridge_cf.drone import ESTOP_REPEATS, POSE_VARIABLES, CflibDrone
from services.bridge_cf.fleet import load_fleet
from services.bridge_cf.link_stats import LOG_DATA_CHANNEL, LOG_PORT, PING_HEADER, WINDOW_S, LinkMeter
from services.fleet.fsm import Command, FlightFsm, FlightSettings
from services.fleet.safety import BatteryWatch, Geofence
from services.fleet.transform import ArenaTransform
from shared.errors import SwarmError
from shared.msgs.models import Header


def mock_cf() -> MagicMock:
    cf = MagicMock(spec=Crazyflie)
    cf.connection_lost = Caller()
    cf.connected = Caller()
    cf.high_level_commander = MagicMock()
    cf.supervisor = MagicMock()
    cf.log = MagicMock()
    cf.link = None  # LogConfig.start() sends nothing without a link
    cf.log.add_config.side_effect = lambda lc: setattr(lc, "cf", cf)  # what cflib's Log.add_config does
    return cf


# ---------------------------------------------------------------- adapter (units at the cflib boundary)
def test_that_go_to_is_sent_with_yaw_in_radians_and_absolute() -> None:
    cf = mock_cf()
    CflibDrone(cf, lambda *a: None, lambda r: None).execute(Command("go_to", 1.0, -0.5, 0.5, math.pi / 2, 3.0))
    cf.high_level_commander.go_to.assert_called_once_with(1.0, -0.5, 0.5, math.pi / 2, 3.0, relative=False)


def test_that_arm_takeoff_land_and_estop_use_the_supervisor_and_commander() -> None:
    cf = mock_cf()
    d = CflibDrone(cf, lambda *a: None, lambda r: None)
    for c in (Command("arm"), Command("takeoff", z_m=0.5, duration_s=2.5), Command("land", duration_s=2.0),
              Command("emergency_stop")):
        d.execute(c)
    cf.supervisor.send_arming_request.assert_called_once_with(True)
    cf.high_level_commander.takeoff.assert_called_once_with(0.5, 2.5)
    cf.high_level_commander.land.assert_called_once_with(0.0, 2.0)
    assert cf.supervisor.send_emergency_stop.call_count == ESTOP_REPEATS
    d.execute(Command("watchdog"))
    cf.supervisor.send_emergency_stop_watchdog.assert_called_once_with()


def test_that_prepare_sets_only_parameters_the_firmware_has() -> None:
    # Fixture: a TOC without the deprecated commander.enHighLevel
    cf = mock_cf()
    cf.param = MagicMock()
    cf.param.toc.get_element_by_complete_name.side_effect = lambda n: None if n == "commander.enHighLevel" else n
    d = CflibDrone(cf, lambda *a: None, lambda r: None)
    # Test
    done = d.prepare(reset_estimator=True)
    # Assert: the Kalman reset is 1 then 0; nothing is set that would raise KeyError
    assert done == ["kalman.resetEstimation", "kalman.resetEstimation"]
    assert [c.args for c in cf.param.set_value.call_args_list] == [("kalman.resetEstimation", "1"),
                                                                   ("kalman.resetEstimation", "0")]


def test_that_the_pose_log_converts_yaw_degrees_to_radians() -> None:
    cf = mock_cf()
    got = []
    d = CflibDrone(cf, lambda *a: got.append(a), lambda r: None)
    lc = d.start_pose_log(50)
    cf.log.add_config.assert_called_once_with(lc)
    assert [v.name for v in lc.variables] == list(POSE_VARIABLES) and lc.period_in_ms == 50
    d._pose(1234, {"stateEstimate.x": 1.0, "stateEstimate.y": 2.0, "stateEstimate.z": 0.5,
                   "stateEstimate.yaw": 90.0}, lc)
    assert got == [(1.0, 2.0, 0.5, pytest.approx(math.pi / 2), 1234)]
    with pytest.raises(ValueError, match="outside cflib's"):
        d.start_pose_log(5)


def test_that_a_lost_link_is_reported_once_and_stops_commands() -> None:
    cf = mock_cf()
    reasons = []
    d = CflibDrone(cf, lambda *a: None, reasons.append)
    cf.connection_lost.call("radio://0/80/2M/E7E7E7E701", "Too many packets lost")
    cf.connection_lost.call("radio://0/80/2M/E7E7E7E701", "again")
    assert reasons == ["radio://0/80/2M/E7E7E7E701: Too many packets lost"]
    d.execute(Command("go_to", 1, 1, 1, 0, 1))
    cf.high_level_commander.go_to.assert_not_called()


def test_that_a_reopened_link_sends_again_and_a_later_loss_is_reported_again() -> None:
    cf = mock_cf()
    reasons: list[str] = []
    d = CflibDrone(cf, lambda *a: None, reasons.append)
    cf.connection_lost.call("udp://127.0.0.1:19850", "Connection refused")
    d.link_back()
    d.execute(Command("go_to", 1, 1, 1, 0, 1))
    cf.connection_lost.call("udp://127.0.0.1:19850", "Connection refused again")
    assert cf.high_level_commander.go_to.call_count == 1 and len(reasons) == 2


# ---------------------------------------------------------------- link statistics
def _ping(sent_s: float, header: int = PING_HEADER) -> bytes:
    return struct.pack("<Bd", header, sent_s)  # what cflib's `Latency.ping` sends, and the firmware echoes


def test_that_the_link_meter_times_cflibs_pings_and_counts_packets_per_second() -> None:
    # Fixture: hand-set clocks (monotonic for rates and the window, wall for cflib's ping stamps)
    mono, wall = [100.0], [5000.0]
    sut = LinkMeter(clock=lambda: mono[0], wall=lambda: wall[0])
    # Test: 20 answers 1..20 ms late, 3 foreign or impossible ones, 40 received packets of which 20 log data
    for k in range(1, 21):
        assert sut.on_echo(_ping(wall[0] - k / 1000.0)) == pytest.approx(k)
    assert sut.on_echo(_ping(wall[0] - 0.001, header=1)) is None  # someone else's echo
    assert sut.on_echo(_ping(wall[0] + 1.0)) is None and sut.on_echo(b"\x00\x01") is None
    for k in range(40):
        sut.on_packet(LOG_PORT if k % 2 else 15, LOG_DATA_CHANNEL)
    for _ in range(10):
        sut.on_sent()
    mono[0] += 2.0
    snap = sut.snapshot()
    # Assert: p50 and p95 of 1..20 by linear interpolation (numpy's, as cflib's); rates over the 2 s
    assert snap.rtt_ms == pytest.approx(tuple(range(1, 21)))
    assert snap.latency_p50_ms == pytest.approx(10.5) and snap.latency_p95_ms == pytest.approx(19.05)
    assert (snap.rx_hz, snap.telemetry_hz, snap.tx_hz) == (20.0, 10.0, 5.0)
    assert snap.link_quality_pct is None  # no Crazyradio here
    # the next period starts empty; the window forgets answers older than WINDOW_S
    mono[0] += 1.0
    later = sut.snapshot()
    assert later.rtt_ms == () and later.rx_hz == 0.0 and later.latency_p50_ms == pytest.approx(10.5)
    mono[0] += WINDOW_S
    assert sut.snapshot().latency_p95_ms is None


def test_that_the_adapter_feeds_the_meter_from_cflibs_callbacks_and_the_message_clamps_quality() -> None:
    # Fixture: a mock Crazyflie with real Callers where cflib has them
    cf = mock_cf()
    cf.packet_received, cf.packet_sent = Caller(), Caller()
    cf.link_statistics = MagicMock()
    for name in ("link_quality_updated", "uplink_rate_updated", "downlink_rate_updated"):
        setattr(cf.link_statistics, name, Caller())
    meter = LinkMeter()
    CflibDrone(cf, lambda *a: None, lambda r: None, meter=meter)
    (echo, port, channel), _ = cf.add_header_callback.call_args
    # Test
    pk = CRTPPacket(0, _ping(time.time() - 0.004))
    pk.set_header(CRTPPort.LINKCTRL, 0)
    echo(pk)
    cf.packet_received.call(pk)
    cf.packet_sent.call(pk)
    cf.link_statistics.link_quality_updated.call(100.4)
    cf.link_statistics.uplink_rate_updated.call(250.0)
    msg = link_stats(Header(sender="bridge-crazyflie", seq=0, t_mono_ns=0, t_wall_ns=0), "cf1", meter.snapshot(),
                     True, 2)
    # Assert: one round trip of about 4 ms; quality clamped to cflib's 0..100 %
    assert (port, channel) == (CRTPPort.LINKCTRL, 0)
    assert len(msg.rtt_ms) == 1 and 3.9 < msg.rtt_ms[0] < 50.0
    assert msg.link_quality_pct == 100.0 and msg.uplink_rate_hz == 250.0 and msg.downlink_rate_hz is None
    assert msg.rx_hz > 0 and msg.tx_hz > 0 and msg.reconnects == 2 and msg.up


# ---------------------------------------------------------------- frame transform
@pytest.mark.parametrize("yaw_offset", [0.0, 90.0, -30.0])
def test_that_the_transform_round_trips_and_mirrors_y(yaw_offset: float) -> None:
    t = ArenaTransform(scale=0.04, origin_m=(-1.0, 1.5), yaw_offset_deg=yaw_offset)
    for x, y, yaw in [(0.0, 0.0, 0.0), (25.0, -10.0, 1.0), (-40.0, 60.0, 5.5)]:
        ax, ay, ayaw = t.to_arena(x, y, yaw)
        bx, by, byaw = t.to_map(ax, ay, ayaw)
        assert (bx, by) == pytest.approx((x, y)) and math.isclose(byaw % (2 * math.pi), yaw % (2 * math.pi),
                                                                  abs_tol=1e-9)
    t0 = ArenaTransform(scale=0.04, origin_m=(0.0, 0.0))
    assert t0.to_arena(25.0, 25.0, math.pi / 2) == pytest.approx((1.0, -1.0, -math.pi / 2))  # map +y (down) = arena -y
    with pytest.raises(ValueError, match="scale must be a positive number"):
        ArenaTransform(scale=0.0)


# ---------------------------------------------------------------- geofence and battery
def test_that_the_geofence_clamps_near_misses_and_refuses_bad_goals() -> None:
    g = Geofence(-2, 2, -2, 2, z_max=1.5, margin_m=0.2, tolerance_m=0.3)
    assert g.check(0.0, 0.0, 0.5) == (0.0, 0.0, 0.5)
    assert g.check(1.9, -2.0, 0.5) == pytest.approx((1.8, -1.8, 0.5))  # within tolerance: clamped
    assert "outside" in str(g.check(2.5, 0.0, 0.5))
    assert g.check(float("nan"), 0.0, 0.5) == "not finite"
    assert "height" in str(g.check(0.0, 0.0, 3.0))


def test_that_the_battery_watch_warns_with_hysteresis_and_lands_after_a_sustained_dip() -> None:
    b = BatteryWatch(warn_v=3.5, land_v=3.3, hysteresis_v=0.05, hold_s=2.0)
    assert b.update(3.9, 0.0) == "ok"
    assert b.update(3.45, 1.0) == "warn"
    assert b.update(3.52, 2.0) == "warn"  # not above warn + hysteresis
    assert b.update(3.6, 3.0) == "ok"
    assert b.update(3.2, 4.0) == "warn"  # a dip: not yet
    assert b.update(3.6, 4.5) == "ok"
    b.update(3.2, 5.0)
    assert b.update(3.25, 7.1) == "land" and b.update(4.0, 8.0) == "land"


# ---------------------------------------------------------------- flight state machine
def test_that_no_go_to_is_sent_before_take_off_has_finished() -> None:
    f = FlightFsm(FlightSettings(takeoff_s=2.0, speed_m_s=0.5))
    assert f.on_connected() == [Command("arm")]
    assert f.on_goal(1.0, 0.0, 0.5, 0.0, 7)
    assert f.tick(0.0) == []  # armed, not flying
    assert f.take_off(0.0)[0].kind == "takeoff"
    f.on_pose(0.0, 0.0, 0.5, 0.0)
    assert f.tick(1.0) == [] and f.state == "takeoff"
    cmds = f.tick(2.0)
    assert f.state == "flying" and [c.kind for c in cmds] == ["go_to"] and cmds[0].duration_s == pytest.approx(2.0)


def test_that_go_tos_never_overlap_and_only_the_newest_waiting_goal_is_kept() -> None:
    f = FlightFsm(FlightSettings(takeoff_s=0.0, speed_m_s=1.0, yaw_rate_deg_s=90.0))
    f.on_connected()
    f.take_off(0.0)
    f.on_pose(0.0, 0.0, 0.5, 0.0)
    f.on_goal(2.0, 0.0, 0.5, 0.0, 1)
    assert f.tick(0.0)[0].duration_s == pytest.approx(2.0)
    f.on_goal(2.0, 1.0, 0.5, 0.0, 2)
    f.on_goal(2.0, 2.0, 0.5, math.pi, 3)
    assert f.tick(1.0) == []  # the first go_to is still running
    f.on_pose(2.0, 0.0, 0.5, 0.0)
    cmds = f.tick(2.0)
    assert len(cmds) == 1 and cmds[0].y_m == 2.0 and cmds[0].duration_s == pytest.approx(2.0)  # 180 deg at 90/s
    assert f.current_goal == 3


def test_that_landing_estop_and_link_loss_end_the_mission_states() -> None:
    f = FlightFsm(FlightSettings(takeoff_s=0.0, land_s=1.0))
    f.on_connected()
    f.take_off(0.0)
    f.tick(0.0)
    assert f.land(1.0)[0].kind == "land" and not f.on_goal(1, 1, 0.5, 0, 1)
    f.tick(2.0)
    assert f.state == "landed" and f.land(3.0) == []
    g = FlightFsm()
    g.on_connected()
    assert g.emergency_stop() == [Command("emergency_stop")] and g.emergency_stop() == [] and g.take_off(0) == []
    h = FlightFsm(FlightSettings(takeoff_s=0.0))
    h.on_connected()
    h.take_off(0.0)
    h.on_link_lost()
    assert h.state == "lost" and not h.on_goal(1, 1, 0.5, 0, 1)


def test_that_at_goal_needs_position_and_yaw() -> None:
    f = FlightFsm(FlightSettings(takeoff_s=0.0))
    f.on_connected()
    f.take_off(0.0)
    f.on_pose(0.0, 0.0, 0.5, 0.0)
    f.on_goal(1.0, 0.0, 0.5, math.pi / 2, 4)
    f.tick(0.0)
    f.on_pose(1.0, 0.0, 0.5, 0.0)
    assert not f.at_goal()
    f.on_pose(1.01, 0.0, 0.5, math.pi / 2)
    assert f.at_goal()


# ---------------------------------------------------------------- fleet file
def test_that_the_shipped_fleet_file_loads() -> None:
    f = load_fleet(Path(__file__).parents[1] / "deploy" / "crazyflies.yaml")
    assert [d.name for d in f.drones] == ["cf1", "cf2", "cf3", "cf4"] and f.transform.scale == 0.04
    assert f.on_link_loss == "hover" and f.flight.height_m <= f.geofence.z_max


@pytest.mark.parametrize(("text", "words"), [
    ("fileversion: 2\ncrazyflies: {cf1: {uri: x}}", "fileversion"),
    ("fileversion: 1\n", "no crazyflies"),
    ("fileversion: 1\ncrazyflies: {CF 1: {uri: x}}", "drone name"),
    ("fileversion: 1\nlink: {on_loss: pray}\ncrazyflies: {cf1: {uri: x}}", "on_loss"),
    ("fileversion: 1\nflight: {speed_m_s: fast}\ncrazyflies: {cf1: {uri: x}}", "speed_m_s"),
    ("fileversion: 1\narena: {x_min: 0, x_max: 0.2}\ncrazyflies: {cf1: {uri: x}}", "margins"),
    ("[unclosed", "cannot read"),
])
def test_that_bad_fleet_files_name_the_problem(tmp_path: Path, text: str, words: str) -> None:
    p = tmp_path / "f.yaml"
    p.write_text(text)
    with pytest.raises(SwarmError, match=words):
        load_fleet(p)


# ---------------------------------------------------------------- closing: links close only once the drones are down
class _FakeRuntime:
    """The inbox of `land_before_close`: pose samples a drone sends while it lands (none for a drone that hangs)."""

    def __init__(self, samples: list[object]) -> None:
        self.samples = samples

    def drain(self, timeout_s: float) -> list[object]:
        time.sleep(timeout_s)
        from services.runtime import Received

        out = [Received(s, time.monotonic()) for s in self.samples[:1]]
        del self.samples[:1]
        return out


class _FakeLink:
    def __init__(self) -> None:
        self.sent: list[str] = []
        self.drone = self

    def execute(self, c: Command) -> None:
        self.sent.append(c.kind)


def _closing(monkeypatch: pytest.MonkeyPatch, samples: list[object], extra_s: float) -> tuple[_FakeLink, float]:
    import logging
    from dataclasses import replace

    from services.bridge.server import land_before_close
    from services.bridge_cf.backend import CfBackend
    from services.bridge_cf.service import BridgeCfSettings
    from services.fleet.core import FleetCore

    fleet = load_fleet(Path(__file__).parents[1] / "deploy" / "crazyflies.yaml")
    fleet = replace(fleet, flight=replace(fleet.flight, land_s=0.2))
    core = FleetCore(fleet, ("cf1",))
    core.on_connected("cf1", time.monotonic())
    core.on_sample("cf1", 0.0, 0.0, 0.5, 0.0, 4.0, time.monotonic())
    link = _FakeLink()
    t0 = time.monotonic()
    backend = CfBackend({"cf1": link}, fleet, BridgeCfSettings(fleet_path=""))  # type: ignore[dict-item]
    land_before_close(core, backend, _FakeRuntime(samples), logging.getLogger("marvel.bridge-cf"),  # type: ignore[arg-type]
                      fleet.flight.land_s + extra_s)
    return link, time.monotonic() - t0


def test_that_the_links_close_once_the_drone_reports_landed_and_an_error_names_one_that_never_does(
        monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture) -> None:
    from services.bridge.server import PoseSample

    down = [PoseSample("cf1", 0.0, 0.0, z, 0.0, 4.0) for z in (0.3, 0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)]
    with caplog.at_level("INFO", logger="marvel.bridge-cf"):
        link, took = _closing(monkeypatch, down, extra_s=3.0)
    assert link.sent == ["land"] and took < 1.5  # closed once it was low and still, long before the 3.2 s deadline
    assert "cf1: landed" in caplog.text and "not landed" not in caplog.text
    caplog.clear()
    with caplog.at_level("INFO", logger="marvel.bridge-cf"):
        _, took = _closing(monkeypatch, [], extra_s=0.5)  # its telemetry stops: it may still be in the air
    assert took >= 0.2 + 0.5
    errors = [r.getMessage() for r in caplog.records if r.levelname == "ERROR"]
    assert len(errors) == 1 and errors[0].startswith("cf1: not landed") and "z 0.50 m" in errors[0], errors
