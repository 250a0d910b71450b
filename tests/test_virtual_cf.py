"""virtual-cf against the real, unmodified cflib 0.1.34 over real UDP on 127.0.0.1: connection set-up and the TOC
cache, log blocks, parameters, arming, the high-level commander, e-stop and its watchdog, fault switches,
malformed packets and the CLI process; plus the pure vehicle model and wire formats on a fake clock."""

from __future__ import annotations

import itertools
import json
import math
import queue
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import cflib.crtp
import pytest
from cflib.crazyflie import Crazyflie
from cflib.crazyflie.high_level_commander import HighLevelCommander
from cflib.crazyflie.log import LogConfig, LogTocElement
from cflib.crazyflie.param import ParamTocElement
from cflib.crazyflie.syncCrazyflie import SyncCrazyflie
from cflib.crtp.crtpstack import CRTPPort
from helpers import wait_until

from services.bridge_cf.link_stats import LinkMeter
from services.fleet.vehicle import Pose, Vehicle, VehicleSettings
from services.virtual_cf.control import control
from services.virtual_cf.fleet import VirtualFleet
from services.virtual_cf.protocol import (
    LOG_VARIABLES,
    CrtpFirmware,
    Port,
    datagram,
    decode_hl,
    default_params,
    toc_item,
)
from services.virtual_cf.udp_vehicle import VirtualCfSettings, VirtualCrazyflie

REPO = Path(__file__).resolve().parents[1]
POSE_LOG = ("stateEstimate.x", "stateEstimate.y", "stateEstimate.z", "stateEstimate.yaw", "pm.vbat")


@pytest.fixture(scope="module", autouse=True)
def _drivers() -> None:
    cflib.crtp.init_drivers()


@pytest.fixture
def vcf() -> Iterator[VirtualCrazyflie]:
    """A started virtual Crazyflie at (0.5, -0.5, 0) yaw 30 deg on a free port."""
    v = VirtualCrazyflie(VirtualCfSettings(name="cf1", vehicle=VehicleSettings(x_m=0.5, y_m=-0.5, yaw_deg=30.0,
                                                                            watchdog_timeout_s=0.4)))
    v.start()
    yield v
    v.stop()


@contextmanager
def connected(uri: str, cache_dir: Path | None = None, timeout_s: float = 15.0) -> Iterator[SyncCrazyflie]:
    """A fully connected SyncCrazyflie (opened in a thread: cflib's UDP open blocks forever on a silent peer)."""
    cf = Crazyflie(rw_cache=str(cache_dir) if cache_dir else None)
    full = threading.Event()
    cf.fully_connected.add_callback(lambda _uri: full.set())
    scf = SyncCrazyflie(uri, cf=cf)
    opener = threading.Thread(target=scf.open_link, daemon=True)
    opener.start()
    opener.join(timeout_s)
    assert scf.is_link_open(), f"no connection to {uri}"
    assert full.wait(timeout_s), "parameters never fully updated"
    try:
        yield scf
    finally:
        scf.close_link()


class Samples:
    """Log samples as (receive time [s, monotonic], firmware timestamp [ms], values)."""

    def __init__(self) -> None:
        self.rows: list[tuple[float, int, dict[str, float]]] = []

    def __call__(self, timestamp: int, data: dict[str, float], _conf: LogConfig) -> None:
        self.rows.append((time.monotonic(), timestamp, dict(data)))

    def between(self, t0: float, t1: float) -> list[tuple[float, int, dict[str, float]]]:
        return [r for r in list(self.rows) if t0 <= r[0] < t1]

    def last(self) -> dict[str, float]:
        return self.rows[-1][2]


def start_log(cf: Crazyflie, names: tuple[str, ...] = POSE_LOG, period_ms: int = 50) -> Samples:
    lc = LogConfig(name="test", period_in_ms=period_ms)
    for n in names:
        lc.add_variable(n)
    samples = Samples()
    cf.log.add_config(lc)
    lc.data_received_cb.add_callback(samples)
    lc.start()
    assert wait_until(lambda: len(samples.rows) >= 2, 3.0), "no log data"
    return samples


def near(pose: dict[str, float], x: float, y: float, z: float, yaw: float | None = None, tol: float = 0.03) -> bool:
    ok = (abs(pose["stateEstimate.x"] - x) < tol and abs(pose["stateEstimate.y"] - y) < tol
          and abs(pose["stateEstimate.z"] - z) < tol)
    return ok and (yaw is None or abs(pose["stateEstimate.yaw"] - yaw) < 1.0)


# ---------------------------------------------------------------------------------------------- (a) connection
def test_that_cflib_fully_connects_and_a_second_connection_uses_the_toc_cache(
        vcf: VirtualCrazyflie, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # Fixture
    requests: list[bytes] = []
    handle = vcf.firmware.handle

    def spy(data: bytes) -> list[bytes]:
        requests.append(bytes(data))
        return handle(data)

    monkeypatch.setattr(vcf.firmware, "handle", spy)

    def toc_item_requests() -> int:
        return sum(1 for r in requests if len(r) >= 2 and r[0] >> 4 in (Port.LOG, Port.PARAM)
                   and r[0] & 3 == 0 and r[1] == 2)

    # Test
    with connected(vcf.uri, tmp_path) as scf:
        toc = scf.cf.log.toc.get_element_by_complete_name("stateEstimate.yaw")
        param = scf.cf.param.toc.get_element_by_complete_name("commander.enHighLevel")
        protocol = scf.cf.platform.get_protocol_version()
    cold_items = toc_item_requests()
    requests.clear()
    with connected(vcf.uri, tmp_path) as scf:
        cached_yaw = scf.cf.log.toc.get_element_by_complete_name("stateEstimate.yaw")

    # Assert
    assert protocol == 12
    assert toc is not None and toc.ctype == "float" and param.ctype == "uint8_t"
    assert cold_items == len(vcf.firmware.log_variables) + len(vcf.firmware.params)
    assert sorted(p.name for p in tmp_path.glob("*.json")) == sorted(
        [f"{vcf.firmware.log_crc:08X}.json", f"{vcf.firmware.param_crc:08X}.json"])
    assert toc_item_requests() == 0 and cached_yaw is not None and cached_yaw.ctype == "float"


# ---------------------------------------------------------------------------------------------- (b) log blocks
def test_that_a_50_ms_log_block_delivers_the_initial_pose_at_20_hz(vcf: VirtualCrazyflie) -> None:
    # Fixture
    with connected(vcf.uri) as scf:
        samples = start_log(scf.cf)

        # Test
        t0 = time.monotonic()
        time.sleep(1.0)
        window = samples.between(t0, t0 + 1.0)

    # Assert
    assert 14 <= len(window) <= 24
    gaps_ms = sorted(b[1] - a[1] for a, b in itertools.pairwise(window))
    assert 40 <= gaps_ms[len(gaps_ms) // 2] <= 60
    last = window[-1][2]
    assert near(last, 0.5, -0.5, 0.0, yaw=30.0, tol=1e-6)
    assert last["pm.vbat"] == pytest.approx(4.1, abs=1e-3)


# ---------------------------------------------------------------------------------------------- (c) flight
def test_that_arming_take_off_go_to_and_land_move_the_logged_pose(vcf: VirtualCrazyflie) -> None:
    # Fixture
    with connected(vcf.uri) as scf:
        samples = start_log(scf.cf)
        hlc = scf.cf.high_level_commander

        # Test
        scf.cf.supervisor.send_arming_request(True)
        assert wait_until(lambda: vcf.state().armed, 2.0)
        hlc.takeoff(0.5, 1.0)
        took_off = wait_until(lambda: near(samples.last(), 0.5, -0.5, 0.5), 3.0)
        flying_bit = scf.cf.supervisor.is_flying
        t_go = time.monotonic()
        hlc.go_to(1.0, 0.5, 0.5, math.pi / 2, 2.0)
        time.sleep(1.0)
        midway = samples.last()
        arrived = wait_until(lambda: near(samples.last(), 1.0, 0.5, 0.5, yaw=90.0), 3.0)
        t_arrive = time.monotonic() - t_go
        hlc.land(0.0, 1.0)
        landed = wait_until(lambda: not vcf.state().flying, 3.0)
        final = samples.last()

    # Assert
    assert took_off and flying_bit
    assert 0.55 < midway["stateEstimate.x"] < 0.95 and 40.0 < midway["stateEstimate.yaw"] < 80.0
    assert arrived and 1.8 <= t_arrive < 4.0
    assert landed and not vcf.state().armed and abs(final["stateEstimate.z"]) < 0.06
    go_to = next(e for e in vcf.events() if e.kind == "go_to")
    assert go_to.data["yaw_deg"] == pytest.approx(90.0, abs=1e-3) and go_to.data["x_m"] == 1.0
    assert [e.kind for e in vcf.events()] == ["arm", "takeoff", "go_to", "land", "landed", "motors_off"]


# ---------------------------------------------------------------------------------------------- (d) refused
def test_that_high_level_commands_before_arming_are_refused_and_counted(vcf: VirtualCrazyflie) -> None:
    # Fixture
    with connected(vcf.uri) as scf:
        samples = start_log(scf.cf)
        can_be_armed, is_armed = scf.cf.supervisor.can_be_armed, scf.cf.supervisor.is_armed

        # Test
        scf.cf.high_level_commander.takeoff(0.5, 0.3)
        scf.cf.high_level_commander.go_to(1.0, 1.0, 0.5, 0.0, 0.3)
        assert wait_until(lambda: vcf.counters().rejected == 2, 2.0)
        time.sleep(0.5)

    # Assert
    assert can_be_armed and not is_armed
    assert near(samples.last(), 0.5, -0.5, 0.0, yaw=30.0, tol=1e-6)
    assert [(e.kind, e.data.get("accepted"), e.data.get("reason")) for e in vcf.events()] == [
        ("takeoff", False, "not armed"), ("go_to", False, "not armed"), ("motors_off", None, None)]


# ---------------------------------------------------------------------------------------------- (e) e-stop
def test_that_an_emergency_stop_cuts_the_motors_and_locks_out_motion(vcf: VirtualCrazyflie) -> None:
    # Fixture
    with connected(vcf.uri) as scf:
        samples = start_log(scf.cf)
        scf.cf.supervisor.send_arming_request(True)
        assert wait_until(lambda: vcf.state().armed, 2.0)
        scf.cf.high_level_commander.takeoff(0.5, 0.4)
        assert wait_until(lambda: samples.last()["stateEstimate.z"] > 0.45, 3.0)

        # Test
        scf.cf.supervisor.send_emergency_stop()
        assert wait_until(lambda: vcf.state().locked, 2.0)
        rejected = vcf.counters().rejected
        scf.cf.high_level_commander.go_to(1.0, 1.0, 0.5, 0.0, 0.3)
        scf.cf.supervisor.send_arming_request(True)
        assert wait_until(lambda: vcf.counters().rejected == rejected + 2, 2.0)
        time.sleep(0.5)
        locked_bit = scf.cf.supervisor.is_locked

    # Assert
    s = vcf.state()
    assert s.locked and not s.armed and not s.flying and s.pose.z_m == 0.0
    assert near(samples.last(), 0.5, -0.5, 0.0) and locked_bit
    estop = [e for e in vcf.events() if e.kind == "estop"]
    assert len(estop) == 1 and estop[0].data["source"] == "supervisor"


# ---------------------------------------------------------------------------------------------- (f) params
def test_that_a_parameter_write_is_stored_and_read_back(vcf: VirtualCrazyflie) -> None:
    # Fixture
    updates: list[str] = []
    with connected(vcf.uri) as scf:
        before = scf.cf.param.get_value("commander.enHighLevel")
        scf.cf.param.add_update_callback(group="commander", name="enHighLevel", cb=lambda n, v: updates.append(v))

        # Test
        scf.cf.param.set_value("commander.enHighLevel", "1")
        assert wait_until(lambda: len(updates) == 1, 3.0)
        scf.cf.param.request_param_update("commander.enHighLevel")
        assert wait_until(lambda: len(updates) == 2, 3.0)
        scf.cf.param.set_value("stabilizer.estimator", "3")
        assert wait_until(lambda: vcf.param_value("stabilizer.estimator") == 3, 3.0)

    # Assert
    assert before == "0" and updates == ["1", "1"]
    assert vcf.param_value("commander.enHighLevel") == 1


# ---------------------------------------------------------------------------------------------- (g) drop link
def test_that_a_dropped_link_stops_log_data_until_it_is_restored(vcf: VirtualCrazyflie) -> None:
    # Fixture
    with connected(vcf.uri) as scf:
        samples = start_log(scf.cf)

        # Test
        t_drop = time.monotonic()
        vcf.drop_link(True)
        time.sleep(1.4)
        during = samples.between(t_drop + 0.2, time.monotonic())
        dropped = vcf.counters().dropped_tx
        vcf.drop_link(False)
        t_back = time.monotonic()
        resumed = wait_until(lambda: len(samples.between(t_back, time.monotonic())) >= 5, 2.0)

    # Assert
    assert during == [] and dropped >= 20
    assert resumed


# ---------------------------------------------------------------------------------------------- (h) delay
def test_that_the_delay_fault_delays_log_samples_by_the_set_delay(vcf: VirtualCrazyflie) -> None:
    # Fixture
    def offsets(rows: list[tuple[float, int, dict[str, float]]]) -> float:
        values = sorted(t - ts / 1000.0 for t, ts, _ in rows)
        return values[len(values) // 2]

    with connected(vcf.uri) as scf:
        samples = start_log(scf.cf)
        t0 = time.monotonic()
        time.sleep(0.6)
        base = offsets(samples.between(t0, time.monotonic()))

        # Test
        vcf.delay_s(0.3)
        time.sleep(0.5)
        t1 = time.monotonic()
        time.sleep(0.6)
        delayed_rows = samples.between(t1, time.monotonic())
        vcf.delay_s(0.0)

    # Assert
    assert len(delayed_rows) >= 8
    assert offsets(delayed_rows) - base == pytest.approx(0.3, abs=0.08)
    stamps = [ts for _, ts, _ in samples.rows]
    assert stamps == sorted(stamps)


# ---------------------------------------------------------------------------------------------- freeze, fleet
def test_that_a_frozen_vehicle_answers_params_but_sends_no_log_data_while_the_fleet_runs_on() -> None:
    # Fixture
    fleet = VirtualFleet([VirtualCfSettings(name="cf1"),
                          VirtualCfSettings(name="cf2", vehicle=VehicleSettings(x_m=1.0))]).start()
    updates: list[str] = []
    try:
        with connected(fleet.by_name("cf1").uri) as s1, connected(fleet.by_name("cf2").uri) as s2:
            log1, log2 = start_log(s1.cf), start_log(s2.cf)
            s1.cf.param.add_update_callback(group="stabilizer", name="estimator", cb=lambda n, v: updates.append(v))

            # Test
            fleet.by_name("cf1").freeze(True)
            t_freeze = time.monotonic()
            s1.cf.param.request_param_update("stabilizer.estimator")
            answered = wait_until(lambda: updates == ["2"], 2.0)
            time.sleep(0.8)
            frozen_rows = log1.between(t_freeze + 0.2, time.monotonic())
            other_rows = log2.between(t_freeze + 0.2, time.monotonic())
            fleet.by_name("cf1").freeze(False)
            t_thaw = time.monotonic()
            thawed = wait_until(lambda: len(log1.between(t_thaw, time.monotonic())) >= 3, 2.0)
    finally:
        t_stop = time.monotonic()
        fleet.stop()
        stop_s = time.monotonic() - t_stop

    # Assert
    assert answered and frozen_rows == [] and len(other_rows) >= 8 and thawed
    assert near(log2.last(), 1.0, 0.0, 0.0)
    assert stop_s < 1.0 and not any(t.is_alive() for v in fleet for t in v._threads)


# ---------------------------------------------------------------------------------------------- close in flight
def test_that_cflibs_close_link_in_flight_stops_the_motors(vcf: VirtualCrazyflie) -> None:
    # Fixture
    with connected(vcf.uri) as scf:
        scf.cf.supervisor.send_arming_request(True)
        scf.cf.high_level_commander.takeoff(0.5, 0.2)
        assert wait_until(lambda: vcf.pose().z_m > 0.45, 2.0)

        # Test (leaving the block closes the link: cflib sends a zero-thrust setpoint first)

    # Assert
    assert wait_until(lambda: not vcf.state().flying, 2.0) and vcf.pose().z_m == 0.0
    last = vcf.events()[-1]
    assert (last.kind, last.data) == ("motors_off", {"source": "setpoint", "was_flying": True})
    assert vcf.state().armed and not vcf.state().locked


# ---------------------------------------------------------------------------------------------- latency pings
def test_that_cflibs_own_latency_pings_are_echoed_delayed_by_the_delay_fault_and_silenced_by_drop(
        vcf: VirtualCrazyflie) -> None:
    # Fixture: cflib's `Latency` pings every 0.1 s once connected; the bridge's meter times every answer
    with connected(vcf.uri) as scf:
        p95: list[float] = []
        scf.cf.link_statistics.latency_updated.add_callback(p95.append)
        meter = LinkMeter()
        scf.cf.add_header_callback(lambda pk: meter.on_echo(bytes(pk.data)), CRTPPort.LINKCTRL, 0)
        assert wait_until(lambda: len(p95) >= 5, 3.0), "cflib's latency pings unanswered"
        base = meter.snapshot()

        # Test: 0.2 s delay, then frozen (telemetry stops, the link answers), then dropped
        vcf.delay_s(0.2)
        time.sleep(0.6)
        meter.snapshot()  # the pings already under way when the delay began
        time.sleep(0.8)
        delayed = meter.snapshot()
        vcf.delay_s(0.0)
        time.sleep(0.4)
        vcf.freeze(True)
        meter.snapshot()
        time.sleep(0.6)
        frozen = meter.snapshot()
        vcf.freeze(False)
        vcf.drop_link(True)
        time.sleep(0.3)
        meter.snapshot()
        time.sleep(0.6)
        dropped = meter.snapshot()
        vcf.drop_link(False)

    # Assert: answered at once on loopback; 200 ms more while delayed; still answered while frozen; none dropped
    assert base.latency_p50_ms is not None and base.latency_p50_ms < 50.0 and 0.0 < p95[4] < 100.0
    assert len(delayed.rtt_ms) >= 5 and min(delayed.rtt_ms) >= 200.0 and max(delayed.rtt_ms) < 300.0
    assert len(frozen.rtt_ms) >= 3 and max(frozen.rtt_ms) < 100.0
    assert dropped.rtt_ms == ()


# ---------------------------------------------------------------------------------------------- close, reopen
class _Inbox:
    """The runtime's `post` as the bridge's `CfLink` uses it: (time, item) in a queue."""

    def __init__(self) -> None:
        self.items: queue.Queue[tuple[float, object]] = queue.Queue()

    def post(self, item: object) -> None:
        self.items.put((time.monotonic(), item))

    def next(self, kinds: tuple[type, ...], timeout_s: float) -> tuple[float, object]:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                t, item = self.items.get(timeout=0.05)
            except queue.Empty:
                continue
            if isinstance(item, kinds):
                return t, item
        raise TimeoutError(f"no {kinds} within {timeout_s} s")


def test_that_a_closed_port_makes_cflib_close_the_link_and_the_bridge_reopens_it_in_flight(
        vcf: VirtualCrazyflie, tmp_path: Path) -> None:
    # Fixture: the bridge's link object, connected, its pose log running, the drone hovering at 0.5 m
    from services.bridge.server import LinkBack, LinkLost, PoseSample, ReopenFailed
    from services.bridge_cf.backend import CfLink
    from services.fleet.fsm import Command, CommandKind

    inbox = _Inbox()
    lk = CfLink("cf1", vcf.uri, inbox, str(tmp_path))  # type: ignore[arg-type]
    lk.open()
    assert lk.connected.wait(10.0) and not lk.failed
    lk.drone.prepare(reset_estimator=True)
    lk.drone.start_pose_log(50, battery=True)
    lk.drone.execute(Command(CommandKind.ARM))
    lk.drone.execute(Command(CommandKind.TAKEOFF, z_m=0.5, duration_s=0.3))
    try:
        assert wait_until(lambda: vcf.pose().z_m > 0.45, 2.0)
        # Test: the port closes; an attempt while closed; the port is back; another attempt
        t0 = time.monotonic()
        vcf.close_port(True)
        t_lost, lost = inbox.next((LinkLost,), 3.0)
        lk.reopen(50, 5.0)
        _, first = inbox.next((LinkBack, ReopenFailed), 8.0)
        vcf.close_port(False)
        t1 = time.monotonic()
        lk.reopen(50, 5.0)
        t_back, second = inbox.next((LinkBack, ReopenFailed), 8.0)
        t_pose, _ = inbox.next((PoseSample,), 3.0)
        lk.drone.execute(Command(CommandKind.GO_TO, 0.3, 0.0, 0.5, 0.0, 0.3))
        moved = wait_until(lambda: vcf.pose().x_m > 0.25, 2.0)
    finally:
        lk.drone.execute(Command(CommandKind.LAND, duration_s=0.2))
        wait_until(lambda: not vcf.state().flying, 2.0)
        lk.close()

    # Assert: cflib gave up within a ping period or two; the closed port refused the first attempt; the second
    # reconnected (TOCs from the cache) with telemetry and commands flowing, without a second take-off or reset
    assert t_lost - t0 < 1.0 and "Connection refused" in lost.why  # type: ignore[attr-defined]
    assert isinstance(first, ReopenFailed) and "Connection refused" in first.why
    assert isinstance(second, LinkBack) and t_back - t1 < 3.0 and t_pose >= t_back - 0.5 and moved
    kinds = [e.kind for e in vcf.events()]
    assert kinds.count("takeoff") == 1 and kinds.count("arm") == 1 and kinds.count("reset_estimation") == 1
    assert vcf.counters().dropped_tx > 0 and vcf.counters().errors == 0


def test_that_the_control_port_closes_and_reopens_a_vehicle_port(vcf: VirtualCrazyflie) -> None:
    fleet = VirtualFleet([])
    fleet.vehicles.append(vcf)
    assert control(fleet, {"name": "cf1", "fault": "close", "on": True}) == {"ok": True, "applied": ["cf1"]}
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.settimeout(1.0)
    probe.connect(("127.0.0.1", vcf.port))
    probe.send(b"\xff")
    with pytest.raises(ConnectionRefusedError):
        probe.recv(64)
    assert vcf.faults().closed
    assert control(fleet, {"name": "cf1", "fault": "close", "on": False})["ok"] and not vcf.faults().closed
    probe.send(b"\xff")
    assert probe.recv(64) == b"\xff"
    probe.close()


# ---------------------------------------------------------------------------------------------- (i) malformed
def test_that_malformed_and_unknown_datagrams_are_counted_and_the_vehicle_still_answers(
        vcf: VirtualCrazyflie) -> None:
    # Fixture
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.settimeout(2.0)
    sock.connect(("127.0.0.1", vcf.port))
    bad = [b"", bytes([0x5D]), bytes([0x8C, 7, 0, 0]), bytes([0x1C, 1, 2]), bytes([0xDD, 0]) + b"x" * 40,
           bytes([0x9D, 0x77])]

    # Test
    for d in bad:
        sock.send(d)
    sock.send(b"\xff")
    probe = sock.recv(64)
    sock.send(datagram(Port.LINKCTRL, 0, b"ping"))
    echo = sock.recv(64)
    sock.close()

    # Assert
    c = vcf.counters()
    assert (c.malformed, c.unknown, c.errors) == (4, 2, 0)
    assert probe == b"\xff" and echo == bytes([0xFC]) + b"ping"
    assert vcf.events() == [] and vcf.pose() == Pose(0.5, -0.5, 0.0, 30.0)


# ---------------------------------------------------------------------------------------------- (j) CLI
def test_that_the_cli_serves_a_fleet_file_until_sigint(tmp_path: Path) -> None:
    # Fixture
    ports = []
    for _ in range(3):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        ports.append(s.getsockname()[1])
        s.close()
    fleet = tmp_path / "crazyflies.yaml"
    fleet.write_text(
        "fileversion: 1\n"
        "crazyflies:\n"
        f"  cf1: {{uri: 'udp://127.0.0.1:{ports[0]}', initial_position: [-0.5, 0.5, 0.0]}}\n"
        f"  cf2: {{uri: 'udp://127.0.0.1:{ports[1]}', initial_position: [0.5, -0.25, 0.0], initial_yaw_deg: 45}}\n"
        "  cf3: {uri: 'radio://0/80/2M/E7E7E7E703'}\n")
    proc = subprocess.Popen([sys.executable, "-m", "services.virtual_cf.server", "--crazyflies", str(fleet),
                             "--control-port", str(ports[2])], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        lines = [proc.stdout.readline().strip() for _ in range(3)]

        # Test
        with connected(f"udp://127.0.0.1:{ports[1]}") as scf:
            pose = start_log(scf.cf).last()
        ctl = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        ctl.settimeout(3.0)
        ctl.sendto(json.dumps({"name": "cf2", "query": "events"}).encode(), ("127.0.0.1", ports[2]))
        report = json.loads(ctl.recv(65535))
        ctl.sendto(json.dumps({"fault": "delay", "value": 0.1}).encode(), ("127.0.0.1", ports[2]))
        ack = json.loads(ctl.recv(65535))
        ctl.close()
        proc.send_signal(signal.SIGINT)
        code = proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()

    # Assert
    assert lines == [f"virtual-cf cf1 udp://127.0.0.1:{ports[0]}", f"virtual-cf cf2 udp://127.0.0.1:{ports[1]}",
                     f"virtual-cf-control udp://127.0.0.1:{ports[2]}"]
    assert near(pose, 0.5, -0.25, 0.0, yaw=45.0, tol=1e-6)
    assert report["ok"] and report["pose"] == {"x_m": 0.5, "y_m": -0.25, "z_m": 0.0, "yaw_deg": 45.0}
    assert ack == {"ok": True, "applied": ["cf1", "cf2"]}
    assert code == 0


# ---------------------------------------------------------------------------------------------- (k) watchdog
def test_that_the_emergency_stop_watchdog_stops_a_vehicle_left_without_refreshes(vcf: VirtualCrazyflie) -> None:
    # Fixture
    with connected(vcf.uri) as scf:
        sup = scf.cf.supervisor
        sup.send_arming_request(True)
        scf.cf.high_level_commander.takeoff(0.5, 0.3)

        # Test
        for _ in range(8):  # refreshed every 0.1 s for 0.8 s: twice the 0.4 s timeout
            sup.send_emergency_stop_watchdog()
            time.sleep(0.1)
        alive = not vcf.state().locked and vcf.state().flying
        t_last = time.monotonic()
        locked = wait_until(lambda: vcf.state().locked, 2.0)
        t_locked = time.monotonic() - t_last

    # Assert
    assert alive and locked and 0.2 <= t_locked < 1.0
    assert vcf.pose().z_m == 0.0
    estop = [e for e in vcf.events() if e.kind == "estop"]
    assert [e.data["source"] for e in estop] == ["watchdog_timeout"]
    assert sum(1 for e in vcf.events() if e.kind == "watchdog") == 8


# ---------------------------------------------------------------------------------------------- pure model
class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_that_go_to_interpolates_linearly_and_turns_the_short_way() -> None:
    # Fixture
    clock = FakeClock()
    v = Vehicle(VehicleSettings(yaw_deg=170.0), clock)
    v.arm(True)
    v.takeoff(1.0, 1.0)
    clock.t += 1.0

    # Test
    v.go_to(2.0, 0.0, 1.0, -170.0, 2.0)
    clock.t += 1.0
    midway = v.pose()
    clock.t += 1.5
    end = v.pose()

    # Assert
    assert midway.x_m == pytest.approx(1.0) and abs(midway.yaw_deg) == pytest.approx(180.0)
    assert (end.x_m, end.y_m, end.z_m) == (2.0, 0.0, 1.0) and end.yaw_deg == pytest.approx(-170.0)


def test_that_freeze_holds_the_vehicle_and_battery_drains_linearly() -> None:
    # Fixture
    clock = FakeClock()
    v = Vehicle(VehicleSettings(vbat_start_v=4.1), clock)
    v.arm(True)
    v.takeoff(1.0, 2.0)
    v.set_drain(0.05)

    # Test
    clock.t += 1.0
    v.set_frozen(True)
    clock.t += 5.0
    frozen_z = v.pose().z_m
    v.set_frozen(False)
    clock.t += 0.5
    thawed_z = v.pose().z_m

    # Assert
    assert frozen_z == pytest.approx(0.5) and thawed_z == pytest.approx(0.75)
    assert v.state().vbat_v == pytest.approx(4.1 - 0.05 * 6.5)


def test_that_speedup_shortens_commanded_durations_and_a_landing_disarms() -> None:
    # Fixture
    clock = FakeClock()
    v = Vehicle(VehicleSettings(x_m=1.0, speedup=4.0), clock)
    v.arm(True)

    # Test
    v.takeoff(1.0, 2.0)
    clock.t += 0.25
    climbing_z = v.pose().z_m
    clock.t += 0.25
    v.go_to(0.5, 0.0, 0.0, 0.0, 2.0, relative=True)
    clock.t += 0.5
    v.land(0.0, 1.0)
    clock.t += 0.3
    s = v.state()

    # Assert
    assert climbing_z == pytest.approx(0.5)
    assert s.pose.x_m == pytest.approx(1.5) and s.pose.z_m == pytest.approx(0.0)
    assert not s.flying and not s.armed and [e.kind for e in v.events()][-1] == "landed"


def test_that_the_wire_formats_decode_with_cflibs_own_classes() -> None:
    # Fixture
    fw = CrtpFirmware(Vehicle(VehicleSettings()), FakeClock())
    sent: list[bytes] = []
    hlc = HighLevelCommander(type("Cf", (), {"send_packet": lambda self, pk: sent.append(bytes(pk.data)),
                                             "platform": type("P", (), {"get_protocol_version": lambda s: 12})()})())

    # Test
    hlc.takeoff(0.5, 2.5, yaw=None)
    hlc.go_to(1.0, -1.0, 0.5, math.pi / 2, 3.0, relative=True)
    takeoff, go_to = decode_hl(sent[0]), decode_hl(sent[1])
    log_el = LogTocElement(3, toc_item(LOG_VARIABLES[3].type_id, "stateEstimate", "yaw"))
    params = default_params(Pose(0, 0, 0, 0))
    param_el = ParamTocElement(0, toc_item(params[-1].type_id | 0x40, params[-1].group, params[-1].name))
    ping = fw.handle(datagram(Port.LINKCTRL, 0, struct.pack("<Bd", 0, 12.5)))
    legacy_estop = fw.handle(datagram(Port.LOCALIZATION, 1, b"\x03"))

    # Assert
    assert (takeoff.kind, takeoff.z_m, takeoff.yaw_rad, takeoff.duration_s) == ("takeoff", 0.5, None, 2.5)
    assert (go_to.kind, go_to.relative, go_to.yaw_rad) == ("go_to", True, pytest.approx(math.pi / 2))
    assert (log_el.group, log_el.name, log_el.ctype) == ("stateEstimate", "yaw", "float")
    assert (param_el.group, param_el.name, param_el.ctype, param_el.access) == ("firmware", "revision0",
                                                                               "uint32_t", 1)
    assert struct.unpack("<Bd", ping[0][1:]) == (0, 12.5)
    assert legacy_estop == [] and fw.vehicle.state().locked
    assert fw.vehicle.events()[-1].data == {"source": "localization"}


def test_that_a_mocap_drone_refuses_take_off_without_external_poses_drifts_without_them_and_holds_with_them() -> None:
    v = VirtualCrazyflie(VirtualCfSettings(name="cf1", vehicle=VehicleSettings(
        x_m=0.5, y_m=-0.5, external_pose=True, drift_m_s=0.2)))
    with v, connected(v.uri) as scf:
        cf = scf.cf
        cf.supervisor.send_arming_request(True)
        assert wait_until(lambda: v.state().armed, 2.0)
        cf.high_level_commander.takeoff(0.5, 1.0)
        assert wait_until(lambda: any(e.kind == "takeoff" for e in v.events()), 2.0)
        refused = next(e for e in v.events() if e.kind == "takeoff")
        # Test: cflib's own external-pose packets at 50 Hz, the body's true pose from the "mocap" (2 mm of noise)
        stop, sent = threading.Event(), [0]

        def mocap() -> None:
            k = 0
            while not stop.wait(0.02):
                p = v.vehicle.true_pose()
                k += 1
                noise = 0.002 * math.sin(1.7 * k)
                if k % 2:
                    cf.extpos.send_extpose(p.x_m + noise, p.y_m, p.z_m, 0.0, 0.0, 0.0, 1.0)
                else:
                    cf.extpos.send_extpos(p.x_m, p.y_m - noise, p.z_m)
                sent[0] += 1

        feeder = threading.Thread(target=mocap, daemon=True)
        feeder.start()
        time.sleep(0.3)
        took_off = cf.high_level_commander.takeoff(0.5, 1.0) is None and wait_until(lambda: v.state().flying, 2.0)
        time.sleep(1.5)
        held_err = v.vehicle.estimate_error_m()
        stop.set()
        feeder.join(1.0)
        time.sleep(1.0)  # no external poses: the estimate drifts at 0.2 m/s
        drifted_err = v.vehicle.estimate_error_m()
    c = v.counters()
    assert refused.data["accepted"] is False and refused.data["reason"] == "no position"
    assert took_off and held_err < 0.01 and 0.1 < drifted_err < 0.3, (held_err, drifted_err)
    assert c.extposes >= sent[0] - 2 and c.extposes > 80 and c.malformed == 0 and c.unknown == 0
    assert v.vehicle.external_poses == c.extposes


def test_that_virtual_cf_mocap_writes_a_vrpn_mocap_fleet_and_serves_the_bodies_to_the_real_mocap_client(
        tmp_path: Path) -> None:
    import motioncapture

    from services.bridge_cf.fleet import load_fleet

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        mocap_port = s.getsockname()[1]
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    udp.bind(("127.0.0.1", 0))
    base = udp.getsockname()[1]
    udp.close()
    fleet = tmp_path / "vcf.yaml"
    proc = subprocess.Popen([sys.executable, "-m", "services.cli", "virtual-cf", "--write", str(fleet), "--agents",
                             "2", "--base-port", str(base), "--mocap", "--mocap-port", str(mocap_port)], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        lines = [proc.stdout.readline().strip() for _ in range(4)]
        mc = motioncapture.connect("vrpn", {"hostname": f"127.0.0.1:{mocap_port}"})
        seen: dict[str, list[float]] = {}
        deadline = time.monotonic() + 5.0
        while len(seen) < 2 and time.monotonic() < deadline:
            mc.waitForNextFrame()
            seen.update({n: [float(v) for v in rb.position] for n, rb in mc.rigidBodies.items()})
        proc.send_signal(signal.SIGINT)
        code = proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    f = load_fleet(fleet)
    assert f.mocap is not None and (f.mocap.system, f.mocap.hostname) == ("vrpn", f"127.0.0.1:{mocap_port}")
    assert f"virtual-mocap vrpn 127.0.0.1:{mocap_port}: cf1, cf2" in lines and code == 0, lines
    for d in f.drones:  # each body where its drone stands (1 mm of noise)
        assert seen[d.name] == pytest.approx(list(d.initial_xyz_m), abs=0.006), (d.name, seen)
    plain = tmp_path / "plain.yaml"
    plain.write_text(f"fileversion: 1\ncrazyflies:\n  cf1: {{uri: 'udp://127.0.0.1:{base}'}}\n")
    refused = subprocess.run([sys.executable, "-m", "services.cli", "virtual-cf", "--crazyflies", str(plain),
                              "--mocap"], cwd=REPO, capture_output=True, text=True, timeout=30, check=False)
    assert refused.returncode == 2 and "--mocap needs a mocap section with system vrpn" in refused.stderr
