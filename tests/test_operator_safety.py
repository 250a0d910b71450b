"""Only the operator commands the drones, nothing outlives its launcher, and an operator's command ends the mission
truthfully. Real `marvel up` missions on the default one-host bus (a Unix-domain socket in a private directory),
another local user (nobody) attacking it through zenoh, `marvel estop` from another process, and the launcher
killed with SIGKILL."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from helpers import await_for, free_tcp_endpoint, spawn

from services.bench.procs import group_pids
from services.estop import Confirmations
from services.launcher.ending import CommandEnd
from services.launcher.up import _duplicates_in
from services.lifetime import LAUNCHER_PID_ENV
from shared.bus.local import runtime_dir, socket_path
from shared.bus.streams import Streams
from shared.bus.zenoh_bus import Bus, BusSettings
from shared.errors import SwarmError

REPO = Path(__file__).resolve().parents[1]


# ------------------------------------------------------------------------------------------------ pure decisions
def test_that_an_operators_estop_ends_the_mission_once_every_drone_is_stopped_or_its_wait_is_over() -> None:
    end = CommandEnd(me="launcher-main", estop_wait_s=5.0)
    team = ["cf1", "cf2"]
    end.on_command("land", "launcher-main", "mission end", 1.0)  # its own land-all is no operator's
    assert end.command is None and end.decide({"cf1": "landed", "cf2": "landed"}, team, 1.5) is None
    end.on_command("estop", "operator-cli", "operator", 10.0)
    end.on_command("estop", "arbiter-main", "relay: operator", 10.1)  # the relay is the same command
    assert end.command is not None and end.command.sender == "operator-cli"
    assert end.decide({"cf1": "estop", "cf2": "flying"}, team, 10.2) is None
    assert end.decide({"cf1": "estop", "cf2": "estop"}, team, 10.4) is None  # carried out: watchers see it first
    assert end.decide({"cf1": "estop", "cf2": "estop"}, team, 11.3) is None
    assert end.decide({"cf1": "estop", "cf2": "estop"}, team, 11.4) == "estop"  # linger_s (1 s) after the last
    fig = end.figures(team)
    assert fig is not None and fig["unconfirmed"] == [] and fig["confirmed_after_s"] == {"cf1": 0.2, "cf2": 0.4}
    late = CommandEnd(me="launcher-main", estop_wait_s=5.0, linger_s=0.0)
    late.on_command("estop", "dashboard-main", "dashboard", 0.0)
    assert late.decide({"cf1": "estop", "cf2": "lost"}, team, 4.9) is None
    assert late.decide({"cf1": "estop", "cf2": "lost"}, team, 5.0) == "estop"
    assert late.unconfirmed(team) == ["cf2"]


def test_that_an_estop_after_a_land_all_wins_and_a_land_all_needs_every_drone_down() -> None:
    end = CommandEnd(me="launcher-main", land_wait_s=60.0)
    end.on_command("land", "operator-cli", "go home", 0.0)
    assert end.decide({"cf1": "landing"}, ["cf1"], 1.0) is None  # landing is not landed yet
    end.on_command("estop", "dashboard-main", "dashboard", 2.0)
    assert end.command is not None and end.command.command == "estop"
    end.on_command("land", "operator-cli", "again", 3.0)  # weaker: ignored
    assert end.command.command == "estop"
    assert end.decide({"cf1": "estop"}, ["cf1"], 3.5) is None
    assert end.decide({"cf1": "estop"}, ["cf1"], 4.5) == "estop"


def test_that_the_estop_command_counts_only_confirming_modes_of_expected_drones() -> None:
    c = Confirmations("land", frozenset({"cf1", "cf2"}), sent_s=1.0)
    c.on_state("cf1", "flying", 1.01)
    c.on_state("cf9", "landing", 1.02)  # not expected
    c.on_state("cf1", "landing", 1.05)
    assert c.missing() == ["cf2"] and not c.done()
    assert any("cf2: NOT CONFIRMED (last mode: no state)" in x for x in c.lines())
    c.on_state("cf2", "estop", 1.2)
    assert c.done() and c.confirmed == pytest.approx({"cf1": 0.05, "cf2": 0.2})


def test_that_the_socket_directory_must_be_this_users_and_closed_to_others(tmp_path: Path,
                                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    d = tmp_path / "rt"
    d.mkdir(mode=0o700)
    monkeypatch.setenv("MARVEL_RUNTIME_DIR", str(d))
    assert socket_path("m1") == d / "m1.sock"
    d.chmod(0o755)
    with pytest.raises(SwarmError, match="open to other users"):
        runtime_dir()
    d.chmod(0o700)
    os.chown(d, 65534, 65534)
    with pytest.raises(SwarmError, match="belongs to uid 65534"):
        runtime_dir()
    link = tmp_path / "link"
    link.symlink_to(tmp_path / "elsewhere")
    (tmp_path / "elsewhere").mkdir(mode=0o700)
    monkeypatch.setenv("MARVEL_RUNTIME_DIR", str(link))
    with pytest.raises(SwarmError, match="symbolic link"):
        runtime_dir()
    monkeypatch.setenv("MARVEL_RUNTIME_DIR", "/tmp/" + "x" * 120)
    with pytest.raises(SwarmError, match="longer than"):
        socket_path("m1")


def test_that_a_child_whose_launcher_is_already_gone_does_not_start() -> None:
    env = dict(os.environ, **{LAUNCHER_PID_ENV: "1"})  # not its parent: its launcher died before it ran
    r = subprocess.run([sys.executable, "-m", "services.cli", "planners"], env=env, capture_output=True, text=True,
                       timeout=60, cwd=REPO, check=False)
    assert r.returncode == 0 and r.stdout == "" and "the launcher (pid 1) is gone: not starting" in r.stderr


# ------------------------------------------------------------------------------------------------ real missions
@pytest.fixture
def private_dir(monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    """A short private socket directory for this test's missions (socket paths are limited to 107 bytes)."""
    d = Path(tempfile.mkdtemp(prefix="mv", dir="/tmp"))
    monkeypatch.setenv("MARVEL_RUNTIME_DIR", str(d))
    yield d
    for f in d.iterdir():
        f.unlink()
    d.rmdir()


def _up(tmp: Path, mission: str, *extra: str) -> subprocess.Popen[bytes]:
    """`marvel up` on the default bus (no --listen), 4 drones at 5x."""
    return spawn("up", "--agents", "4", "--map", "generated:0", "--speed", "5", "--mission", mission,
                 "--no-monitor", "--out", str(tmp), "--max-time", "240", *extra, log=tmp / f"{mission}.log")


def _endpoint_of(log: Path, proc: subprocess.Popen[bytes]) -> str:
    """The bus endpoint the launcher printed."""
    found: list[str] = []

    def printed() -> bool:
        assert proc.poll() is None, log.read_text()
        found[:] = [ln.split()[1] for ln in log.read_text().splitlines() if ln.startswith("bus: ")]
        return bool(found)

    await_for(printed, 60, "the launcher's bus line")
    return found[0]


def _tcp_listeners_of(pid: int) -> list[str]:
    """The TCP sockets process `pid` listens on (from /proc: inodes of its fds among the listening sockets)."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    out = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            f = line.split()
            if f[3] == "0A" and f[9] in inodes:  # 0A: LISTEN
                out.append(f[1])
    return out


class Watch:
    """A subscriber of this test's user on the mission bus: what arrives of the attack, and the mission."""

    def __init__(self, endpoint: str, mission: str) -> None:
        self.bus = Bus(BusSettings(mission=mission, connect=(endpoint,), connect_timeout_ms=10_000), "test", "watch")
        self.lock = threading.Lock()
        self.estops: list[str] = []
        self.attack_goals: list[str] = []
        self.tokens: list[tuple[str, bool]] = []
        self.modes: dict[str, str] = {}
        self.coverage = 0.0
        self.bus.subscribe(Streams.ESTOP, lambda m, _k: self._add(self.estops, m.hdr.sender))
        self.bus.subscribe(Streams.GOAL, lambda m, _k: self._add(self.attack_goals, m.agent)
                           if m.reason == "attack" else None)
        self.poses: dict[str, tuple[float, float]] = {}
        self.bus.subscribe(Streams.STATE, lambda m, _k: (self.modes.__setitem__(m.agent, m.mode),
                                                          self.poses.__setitem__(m.agent, (m.x_m, m.y_m))))
        self.bus.subscribe(Streams.MISSION, lambda m, _k: setattr(self, "coverage", m.coverage))
        self.bus.watch_alive(lambda key, alive: self._add(self.tokens, (key, alive)))

    def _add(self, into: list, item: object) -> None:  # type: ignore[type-arg]
        with self.lock:
            into.append(item)


def test_that_another_local_user_cannot_command_the_default_mission_and_the_operators_estop_ends_it(
        tmp_path: Path, private_dir: Path) -> None:
    proc = _up(tmp_path, "os1")
    watch: Watch | None = None
    try:
        endpoint = _endpoint_of(tmp_path / "os1.log", proc)
        assert endpoint == f"unixsock-stream/{private_dir}/os1.sock"
        watch = Watch(endpoint, "os1")
        await_for(lambda: watch is not None and watch.coverage > 0.15, 150, "15 % coverage")
        assert _tcp_listeners_of(proc.pid) == [], "the launcher listens on a TCP port"
        tokens_before = len(watch.tokens)
        attack = subprocess.run([sys.executable, "-m", "services.bench.other_user", endpoint, "os1"],
                                capture_output=True, text=True, timeout=120, cwd=REPO, check=False)
        assert attack.returncode == 0, attack.stderr
        report = json.loads(attack.stdout.strip().splitlines()[-1])
        assert report["uid"] == 65534
        sent = {name: r["sent"] for name, r in report["results"].items()}
        time.sleep(1.0)
        with watch.lock:
            delivered = {"estop": len(watch.estops), "goal": watch.attack_goals.count("cf2"),
                         "land_goal": watch.attack_goals.count("cf3"),
                         "tokens": sum(1 for k, _a in watch.tokens[tokens_before:]
                              if "/alive/map-server/" in k or "/alive/arbiter/" in k or "/attacker/" in k)}
        print(f"\nanother user's attacks: {len(sent)} attempts, sent {sum(sent.values())}, delivered {delivered}; "
              f"errors: {sorted({r['error'][:80] for r in report['results'].values() if r['error']})}")
        assert not any(sent.values()) and not any(delivered.values()), (report, delivered)
        assert "estop" not in watch.modes.values()

        # a second launcher of the same mission on this host is refused in one line, and starts nothing
        again = subprocess.run([sys.executable, "-m", "services.cli", "up", "--agents", "4", "--map", "generated:0",
                                "--mission", "os1", "--no-monitor", "--out", str(tmp_path / "again")],
                               capture_output=True, text=True, timeout=120, cwd=REPO, check=False)
        assert again.returncode == 2 and again.stderr.strip().splitlines()[-1].startswith(
            "marvel: error: mission 'os1' is already running on this host"), again.stderr
        assert not list((tmp_path / "again").glob("*/logs")), "the refused launcher started services"

        # the same user's operator, from another terminal, by mission id alone
        t0 = time.monotonic()
        r = subprocess.run([sys.executable, "-m", "services.cli", "estop", "--mission", "os1"], capture_output=True,
                           text=True, timeout=60, cwd=REPO, check=False)
        assert r.returncode == 0, r.stdout + r.stderr
        assert "4 of 4 drones confirmed" in r.stdout and r.stdout.count("confirmed estop after") == 4, r.stdout
        frozen = dict(watch.poses)
        time.sleep(0.5)
        assert watch.poses == frozen  # nothing moves after the e-stop
        rc = proc.wait(60)
        t_exit = time.monotonic() - t0
    finally:
        if watch is not None:
            watch.bus.close()
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)
    fig = json.loads((tmp_path / "latest" / "report.json").read_text())
    print(f"e-stop -> launcher exit: {t_exit:.2f} s, end {fig['end_reason']}, exit code {rc}")
    assert rc == 3 and fig["end_reason"] == "estop", fig["end_reason"]
    cmd = fig["operator_command"]
    assert cmd["sender"] == "operator-cli" and cmd["unconfirmed"] == [] and len(cmd["confirmed_after_s"]) == 4
    assert "end: estop" in (tmp_path / "latest" / "report.md").read_text()
    assert not socket_path("os1", create=False).exists(), "the mission's socket outlived it"


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _flying(work: Path, mission: str, coverage: float) -> subprocess.Popen[bytes]:
    """`marvel up` in its own folder, once its team has explored `coverage` of the map."""
    work.mkdir()
    proc = _up(work, mission)
    try:
        watch = Watch(_endpoint_of(work / f"{mission}.log", proc), mission)
        try:
            await_for(lambda: watch.coverage > coverage, 150, f"{100 * coverage:.0f} % coverage")
        finally:
            watch.bus.close()
    except BaseException:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(10)
        raise
    return proc


def test_that_a_sigkilled_launcher_takes_its_mission_with_it_and_the_next_run_is_its_own(
        tmp_path: Path, private_dir: Path) -> None:
    first = _flying(tmp_path / "a", "os2", 0.1)
    try:
        children = [p for p in group_pids(first.pid) if p != first.pid]
        assert len(children) >= 8, children  # map server, sensor, arbiter, bridge, 4 planners
        os.kill(first.pid, signal.SIGKILL)
        t_kill = time.monotonic()
        first.wait(10)
        await_for(lambda: not any(_alive(p) for p in children), 10, "every child of the killed launcher to end")
        gone_s = time.monotonic() - t_kill
    finally:
        for p in group_pids(first.pid):
            os.kill(p, signal.SIGKILL)
    print(f"\nlast orphan gone {gone_s:.2f} s after the launcher's SIGKILL ({len(children)} children)")
    assert gone_s <= 3.0

    second = _flying(tmp_path / "b", "os2", 0.05)
    try:
        r = subprocess.run([sys.executable, "-m", "services.cli", "estop", "--land", "--mission", "os2"],
                           capture_output=True, text=True, timeout=60, cwd=REPO, check=False)
        assert r.returncode == 0 and "4 of 4 drones confirmed" in r.stdout, r.stdout + r.stderr
        rc = second.wait(120)
    finally:
        if second.poll() is None:
            os.killpg(second.pid, signal.SIGKILL)
            second.wait(10)
    fig = json.loads((tmp_path / "b" / "latest" / "report.json").read_text())
    assert rc == 3 and fig["end_reason"] == "land-all", fig["end_reason"]
    assert sum(fig["restarts"].values()) == 0 and fig["operator_command"]["sender"] == "operator-cli"


def test_that_a_launcher_refuses_a_bus_where_another_runs_services_are_live(tmp_path: Path) -> None:
    ep = free_tcp_endpoint()
    router = Bus(BusSettings(mission="fr", listen=(ep,), mode="router"), "router", "test")
    stray = Bus(BusSettings(mission="fr", connect=(ep,)), "arbiter", "main")
    try:
        stray.claim()
        await_for(lambda: bool(router.live_instances("arbiter", "main", 0.5)), 10, "the stray's token at the router")
        r = subprocess.run([sys.executable, "-m", "services.cli", "up", "--connect", ep, "--mission", "fr",
                            "--agents", "2", "--map", "generated:0", "--no-monitor", "--out", str(tmp_path)],
                           capture_output=True, text=True, timeout=120, cwd=REPO, check=False)
    finally:
        stray.close()
        router.close()
    err = r.stderr.strip().splitlines()
    assert r.returncode == 2 and err[-1].startswith("marvel: error: mission 'fr' already has services on this "
                                                    "bus (arbiter/main)"), r.stderr
    assert not list(tmp_path.glob("*/logs/*.log")), "a service was started"


def test_that_estop_of_a_mission_that_is_not_there_says_so_and_fails(tmp_path: Path, private_dir: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "services.cli", "estop", "--mission", "upx"], capture_output=True,
                       text=True, timeout=60, cwd=REPO, check=False)
    assert r.returncode == 2 and r.stderr.strip().startswith("marvel: error: no mission 'upx' is running on this "
                                                             "host"), r.stderr
    ep = free_tcp_endpoint()
    router = Bus(BusSettings(mission="t", listen=(ep,), mode="router"), "router", "test")
    try:
        r = subprocess.run([sys.executable, "-m", "services.cli", "estop", "--connect", ep, "--mission", "empty"],
                           capture_output=True, text=True, timeout=60, cwd=REPO, check=False)
    finally:
        router.close()
    assert r.returncode == 1 and "nothing of mission 'empty' is alive" in r.stdout, r.stdout + r.stderr


RADIO_FLEET = """fileversion: 1
arena: {x_min: -2.0, x_max: 2.0, y_min: -2.0, y_max: 2.0, z_max: 1.5, margin_m: 0.2}
transform: {scale: 0.04, origin_m: [0.568, -0.616], yaw_offset_deg: 0.0}
crazyflies:
  cf1: {uri: "radio://0/80/2M/E7E7E7E701", initial_position: [0.408, -0.616, 0.0], initial_yaw_deg: 90.0}
  cf2: {uri: "radio://0/80/2M/E7E7E7E702", initial_position: [0.568, -0.776, 0.0], initial_yaw_deg: 90.0}
"""


def test_that_a_service_that_fails_at_start_is_reported_with_its_own_error_line(tmp_path: Path,
                                                                                 private_dir: Path) -> None:
    if os.environ.get("MARVEL_HAVE_RADIO"):
        pytest.skip("a Crazyradio may be plugged in here")
    fleet = tmp_path / "radio.yaml"
    fleet.write_text(RADIO_FLEET)
    r = subprocess.run([sys.executable, "-m", "services.cli", "up", "--bridge", "crazyflie", "--crazyflies", str(fleet),
                        "--map", "generated:0", "--no-monitor", "--out", str(tmp_path / "runs")],
                       capture_output=True, text=True, timeout=180, cwd=REPO, check=False)
    last = r.stderr.strip().splitlines()[-1]
    assert r.returncode == 2 and last.startswith("marvel: error: the mission did not start: bridge-crazyflie exited"), \
        r.stderr
    assert "Cannot find a Crazyradio Dongle" in last and "cf1 (radio://0/80/2M/E7E7E7E701)" in last, last


def test_that_the_other_hosts_part_ends_when_the_lead_launcher_is_killed(tmp_path: Path) -> None:
    """Two launchers of one mission (the lead with the map server and arbiter, a fleet host with the bridge,
    sensor and planners), as on two machines: a SIGKILL of the lead ends its services at once and, once the map
    server has been gone for --lead-lost, the fleet host's part too."""
    ep = free_tcp_endpoint()
    common = ("--mission", "mh", "--run-id", "mh-run-1", "--agents", "2", "--map", "generated:0", "--speed", "5",
              "--no-monitor")
    (tmp_path / "base").mkdir()
    (tmp_path / "fleet").mkdir()
    base = spawn("up", *common, "--host", "base", "--services", "map-server,arbiter,monitor", "--listen", ep,
                 "--out", str(tmp_path / "base"), log=tmp_path / "base.log")
    fleet = spawn("up", *common, "--host", "fleet", "--services", "bridge,sensor-sim,planners", "--connect", ep,
                  "--lead-lost", "3", "--out", str(tmp_path / "fleet"), log=tmp_path / "fleet.log")
    try:
        time.sleep(2.0)
        watch = Watch(ep, "mh")
        try:
            await_for(lambda: watch.coverage > 0.1, 150, "10 % coverage")
        finally:
            watch.bus.close()
        base_children = [p for p in group_pids(base.pid) if p != base.pid]
        fleet_all = group_pids(fleet.pid)
        os.kill(base.pid, signal.SIGKILL)
        t_kill = time.monotonic()
        await_for(lambda: not any(_alive(p) for p in base_children), 10, "the lead's services to end")
        base_gone_s = time.monotonic() - t_kill
        fleet.wait(60)
        await_for(lambda: not any(_alive(p) for p in fleet_all), 10, "the fleet host's services to end")
        fleet_gone_s = time.monotonic() - t_kill
    finally:
        for p in (*group_pids(base.pid), *group_pids(fleet.pid)):
            os.kill(p, signal.SIGKILL)
    print(f"\nlead killed: its services gone after {base_gone_s:.2f} s, the fleet host's part after "
          f"{fleet_gone_s:.2f} s (--lead-lost 3)")
    assert base_gone_s <= 3.0 and fleet_gone_s <= 3.0 + 10.0
    fig = json.loads((tmp_path / "fleet" / "latest" / "report.json").read_text())
    assert fig["end_reason"] == "lead lost"


def test_that_a_service_refusing_its_twin_at_start_is_reported_as_the_foreign_services_refusal() -> None:
    # the launcher's own look can miss a token its router holds; the service that finds its twin then exits with
    # DuplicateInstance, and the launcher names the same services as its own check would
    err = SwarmError("the mission did not start: arbiter exited (code 2): marvel: error: arbiter 'main' is already "
                     "running (session 127ce8); refusing to start a second one; planner exited (code 2): marvel: "
                     "error: planner 'cf1' is already running (session 99ab) (while waiting for sensor-sim)")
    assert _duplicates_in(err) == ["arbiter/main", "planner/cf1"]
    assert _duplicates_in(SwarmError("the mission did not start: map-server exited (code 1): boom")) == []
