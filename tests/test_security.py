"""The secure profile: the ACL generated from the stream table, the security folder, and a real secured router
process (`marvel router --security DIR`) with real Zenoh clients: who may connect, which forged writes are
dropped, and that the router's log names the denials."""

from __future__ import annotations

import collections
import json
import os
import shutil
import stat
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from cryptography import x509
from helpers import wait_until

from services.cli import main as cli_main
from shared.bus.exposure import check_exposure
from shared.bus.security import (
    acl_allows,
    add_instances,
    build_acl,
    default_instances,
    key_includes,
    make_authority,
    read_manifest,
    secure_config_entries,
    verify_signed_by,
    write_keys,
)
from shared.bus.streams import Streams
from shared.bus.zenoh_bus import Bus, BusSettings, free_tcp_endpoint, zenoh_config
from shared.errors import ConfigError, SwarmError
from shared.msgs.models import EStop

ROOT = Path(__file__).resolve().parents[1]
MISSION = "sec"
TEAM = ("cf1", "cf2")
N_FORGED = 1000
ROLES = ("router", "map-server", "arbiter", "sensor-sim", "bridge", "operator", "launcher", "monitor", "planner")


# ------------------------------------------------------------------------------------------ (a) the ACL dict
@pytest.fixture(scope="module")
def acl() -> dict[str, object]:
    return build_acl(default_instances(TEAM))


def test_that_the_acl_denies_by_default_and_binds_each_subject_to_cert_and_user(acl: dict) -> None:
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    names = {s["id"] for s in acl["subjects"]}
    assert {"planner/cf1", "planner/cf2", "operator/cli", "router/base", "bridge/sim"} <= names
    for s in acl["subjects"]:
        assert s["cert_common_names"] == [s["id"]] and s["usernames"] == [s["id"]]
    assert not acl_allows(acl, "intruder/x", "declare_subscriber", "marvel/m/agent/cf1/state")


def test_that_a_planner_writes_only_its_own_agent_keys(acl: dict) -> None:
    allow = lambda key: acl_allows(acl, "planner/cf1", "put", key)  # noqa: E731
    assert allow("marvel/m/agent/cf1/intent") and allow("marvel/m/agent/cf1/observation")
    assert allow("marvel/m/heartbeat/planner/cf1")
    for key in ("marvel/m/agent/cf2/intent", "marvel/m/agent/cf2/goal", "marvel/m/agent/cf1/goal",
                "marvel/m/agent/cf1/state", "marvel/m/estop", "marvel/m/land_all", "marvel/m/mission/end",
                "marvel/m/heartbeat/planner/cf2", "marvel/m/heartbeat/arbiter/main", "marvel/m/agent/*/intent",
                "marvel/m/agent/**", "marvel/m/map/delta"):
        assert not allow(key), key


def test_that_every_writer_of_the_stream_table_may_write_and_no_other_role_may(acl: dict) -> None:
    checked = 0
    for stream in Streams.all():
        message = "reply" if stream.queryable else "put"
        for role in ROLES:
            inst = {"planner": "cf1", "bridge": "sim", "operator": "cli", "router": "base"}.get(role, "main")
            own = {"agent": inst if role in stream.scoped else "cf2", "role": role, "instance": inst}
            key = f"marvel/m/{stream.pattern.format(**{p: own[p] for p in stream.parts})}"
            writer = role in stream.writers or "*" in stream.writers or role == "router"
            assert acl_allows(acl, f"{role}/{inst}", message, key) is writer, (stream.name, role, key)
            checked += 1
    assert checked == len(Streams.all()) * len(ROLES)
    assert acl_allows(acl, "operator/cli", "put", "marvel/m/estop")
    assert acl_allows(acl, "arbiter/main", "put", "marvel/m/agent/cf2/goal")
    assert write_keys(Streams.GOAL, "planner", "cf1") == []


def test_that_only_the_map_server_serves_the_queryable_streams(acl: dict) -> None:
    for key in ("marvel/m/map/info", "marvel/m/map/snapshot"):
        for message in ("declare_queryable", "reply"):
            assert acl_allows(acl, "map-server/main", message, key)
            assert not acl_allows(acl, "planner/cf1", message, key)
            assert not acl_allows(acl, "monitor/main", message, key)
        assert acl_allows(acl, "planner/cf1", "query", key)


def test_that_an_instance_declares_only_its_own_liveliness_token_and_a_bridge_its_drones(acl: dict) -> None:
    assert acl_allows(acl, "planner/cf1", "liveliness_token", "marvel/m/alive/planner/cf1/abc123")
    assert not acl_allows(acl, "planner/cf1", "liveliness_token", "marvel/m/alive/planner/cf2/abc123")
    assert not acl_allows(acl, "planner/cf1", "liveliness_token", "marvel/m/alive/drone/cf1/abc123")
    assert acl_allows(acl, "bridge/sim", "liveliness_token", "marvel/m/alive/drone/cf1/abc123")
    assert acl_allows(acl, "bridge/sim", "liveliness_token", "marvel/m/alive/bridge/sim/abc123")
    assert not acl_allows(acl, "bridge/sim", "liveliness_token", "marvel/m/alive/bridge/crazyflie/abc123")


def test_that_reading_stays_allowed_to_every_identity(acl: dict) -> None:
    for ident in ("planner/cf2", "monitor/main", "launcher/main", "bridge/crazyflie"):
        for message in ("declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query"):
            assert acl_allows(acl, ident, message, "marvel/m/**"), (ident, message)
        assert acl_allows(acl, ident, "put", "marvel/m/agent/cf1/goal", flow="egress")  # delivery to it


def test_that_key_inclusion_is_what_the_acl_matches() -> None:
    assert key_includes("marvel/*/agent/cf1/intent", "marvel/m/agent/cf1/intent")
    assert key_includes("**", "marvel/m/x") and key_includes("marvel/**", "marvel")
    assert not key_includes("marvel/*/agent/cf1/intent", "marvel/m/agent/*/intent")  # superset: no match
    assert not key_includes("marvel/*/agent/*/state", "marvel/m/agent/**")
    assert not key_includes("marvel/*/estop", "marvel/m/estop/x")


# ------------------------------------------------------------------------------------------ the folder
@pytest.fixture(scope="module")
def sec_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_authority(tmp_path_factory.mktemp("sec") / "lab", default_instances(TEAM), hosts=["10.0.0.1",
                                                                                                  "base.local"])


def test_that_init_writes_private_keys_and_refuses_to_replace_its_ca(sec_dir: Path, tmp_path: Path) -> None:
    for path in (sec_dir / "ca.key", sec_dir / "planner/cf1/key.pem", sec_dir / "planner/cf1/credential.json",
                 sec_dir / "router/base/users.txt"):
        assert stat.S_IMODE(path.stat().st_mode) == 0o600, path
    cert = x509.load_pem_x509_certificate((sec_dir / "router/base/cert.pem").read_bytes())
    sans = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert {str(v) for v in sans.get_values_for_type(x509.DNSName)} == {"base.local", "localhost"}
    assert {str(v) for v in sans.get_values_for_type(x509.IPAddress)} == {"10.0.0.1", "127.0.0.1"}
    cn = x509.load_pem_x509_certificate((sec_dir / "planner/cf2/cert.pem").read_bytes()).subject
    assert cn.rfc4514_string() == "CN=planner/cf2"
    with pytest.raises(ConfigError, match="already has a CA"):
        make_authority(sec_dir, default_instances(TEAM))
    assert cli_main(["security", "init", str(sec_dir)]) == 2


def test_that_add_signs_with_the_existing_ca_and_regenerates_the_acl(tmp_path: Path) -> None:
    d = make_authority(tmp_path / "s", default_instances(["cf1"]))
    ca_before = (d / "ca.pem").read_bytes()
    assert cli_main(["security", "add", str(d), "planner/cf5", "monitor/laptop"]) == 0
    assert (d / "ca.pem").read_bytes() == ca_before
    assert verify_signed_by(d, "planner", "cf5") and verify_signed_by(d, "monitor", "laptop")
    acl = json.loads((d / "router/base/acl.json5").read_text())
    assert acl_allows(acl, "planner/cf5", "put", "marvel/m/agent/cf5/intent")
    assert "planner/cf5:" in (d / "router/base/users.txt").read_text()
    assert "planner/cf5" in read_manifest(d)["instances"]
    with pytest.raises(ConfigError, match="already exists"):
        add_instances(d, [("planner", "cf5")])
    key_before = (d / "planner/cf5/key.pem").read_bytes()
    add_instances(d, [("planner", "cf5")], force=True)  # rotation
    assert (d / "planner/cf5/key.pem").read_bytes() != key_before
    other = make_authority(tmp_path / "other", default_instances(["cf1"]))
    shutil.copy(other / "planner/cf1/cert.pem", d / "planner/cf1/cert.pem")
    assert not verify_signed_by(d, "planner", "cf1")


def test_that_bad_input_is_a_one_line_error(sec_dir: Path, tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(ConfigError, match="does not exist"):
        secure_config_entries(tmp_path / "nowhere", "planner", "cf1", router=False)
    with pytest.raises(ConfigError, match=r"planner/cf9 is missing.*marvel security add"):
        secure_config_entries(sec_dir, "planner", "cf9", router=False)
    with pytest.raises(ConfigError, match=r"users\.txt"):
        secure_config_entries(sec_dir, "planner", "cf1", router=True)
    ok = BusSettings(mission=MISSION, connect=("tls/127.0.0.1:7447",), security=str(sec_dir))
    assert json.loads(zenoh_config(ok, ("planner", "cf1")).get_json("transport/link/tls/enable_mtls")) is True
    with pytest.raises(SwarmError, match=r"tcp/127.0.0.1:7447 is not TLS: use tls/127.0.0.1:7447"):
        zenoh_config(BusSettings(mission=MISSION, connect=("tcp/127.0.0.1:7447",), security=str(sec_dir)),
                     ("planner", "cf1"))
    with pytest.raises(SwarmError, match="peer"):
        zenoh_config(BusSettings(mission=MISSION, mode="peer", connect=ok.connect, security=str(sec_dir)),
                     ("planner", "cf1"))
    capsys.readouterr()
    assert cli_main(["router", "--security", str(sec_dir), "--listen", "tcp/0.0.0.0:7447"]) == 2
    assert cli_main(["estop", "--security", str(tmp_path / "nowhere"), "--connect", "tls/127.0.0.1:1"]) == 2
    assert cli_main(["security", "add", str(tmp_path / "nowhere"), "planner/cf5"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(line.startswith("marvel: error: ") for line in err), err
    assert "tcp/0.0.0.0:7447 is not TLS" in err[0] and "does not exist" in err[1]


def test_that_a_secured_tls_endpoint_is_not_insecure() -> None:
    assert check_exposure(["tls/0.0.0.0:7447", "tls/10.0.0.1:7447"], insecure=False, secured=True) == []
    with pytest.raises(SwarmError, match="--insecure"):
        check_exposure(["tcp/0.0.0.0:7447"], insecure=False, secured=True)
    with pytest.raises(SwarmError, match="--insecure"):
        check_exposure(["tls/0.0.0.0:7447"], insecure=False, secured=False)


# ------------------------------------------------------------------------------------------ a real secured router
class Router:
    """`marvel router --security DIR` as a child process, its log in a file."""

    def __init__(self, sec: Path, log: Path) -> None:
        self.endpoint = free_tcp_endpoint().replace("tcp/", "tls/")
        self.unnamed = free_tcp_endpoint("127.0.0.2").replace("tcp/", "tls/")  # not in the certificate's SANs
        self.log = log
        env = {k: v for k, v in os.environ.items() if k != "RUST_LOG"}  # the router's own default filter
        with log.open("w") as out:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "services.cli", "router", "--security", str(sec), "--listen", self.endpoint,
                 "--listen", self.unnamed, "--mission", MISSION],
                cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 30
        while "zenoh router listening" not in self.text():
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.stop()
                raise AssertionError(f"the secured router did not start:\n{self.text()[-3000:]}")
            time.sleep(0.1)

    def text(self) -> str:
        return self.log.read_text(errors="replace")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)


@pytest.fixture(scope="module")
def router(sec_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Router]:
    r = Router(sec_dir, tmp_path_factory.mktemp("router") / "router.log")
    try:
        yield r
    finally:
        r.stop()


def _settings(router: Router, sec: Path | str) -> BusSettings:
    return BusSettings(mission=MISSION, connect=(router.endpoint,), security=str(sec), connect_timeout_ms=1500)


# ------------------------------------------------------------------------------------------ (b) who may connect
def test_that_clients_without_a_certificate_of_the_ca_or_with_a_wrong_password_cannot_connect(
        router: Router, sec_dir: Path, tmp_path: Path) -> None:
    with Bus(_settings(router, sec_dir), "planner", "cf1") as ok:  # the router is up and the legit identity joins
        assert ok.session.info.routers_zid()
    # 1. no client certificate: the right CA and the right user/password, mTLS off
    c = zenoh.Config()
    c.insert_json5("mode", '"client"')
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("connect/endpoints", json.dumps([router.endpoint]))
    c.insert_json5("connect/timeout_ms", "1500")
    c.insert_json5("connect/exit_on_failure", "true")
    c.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(sec_dir / "ca.pem")))
    c.insert_json5("transport/auth/usrpwd", (sec_dir / "planner/cf1/credential.json").read_text())
    with pytest.raises(zenoh.ZError):
        zenoh.open(c).close()
    # 2. a certificate of another CA, with the same CN, the right CA for the router and the right user/password
    other = make_authority(tmp_path / "other", default_instances(["cf1"]))
    forged = tmp_path / "forged"
    (forged / "planner/cf1").mkdir(parents=True)
    shutil.copy(sec_dir / "ca.pem", forged / "ca.pem")
    shutil.copy(sec_dir / "planner/cf1/credential.json", forged / "planner/cf1/credential.json")
    for name in ("cert.pem", "key.pem"):
        shutil.copy(other / "planner/cf1" / name, forged / "planner/cf1" / name)
    with pytest.raises(SwarmError, match="cannot join"):
        Bus(_settings(router, forged), "planner", "cf1").close()
    # 3. the right certificate and key, a wrong password
    shutil.copy(sec_dir / "planner/cf1/cert.pem", forged / "planner/cf1/cert.pem")
    shutil.copy(sec_dir / "planner/cf1/key.pem", forged / "planner/cf1/key.pem")
    (forged / "planner/cf1/credential.json").write_text(json.dumps({"user": "planner/cf1", "password": "guess"}))
    with pytest.raises(SwarmError, match="cannot join"):
        Bus(_settings(router, forged), "planner", "cf1").close()
    # 4. everything right, but the router dialled at an address its certificate does not name
    unnamed = BusSettings(mission=MISSION, connect=(router.unnamed,), security=str(sec_dir), connect_timeout_ms=1500)
    with pytest.raises(SwarmError, match="cannot join"):
        Bus(unnamed, "planner", "cf1").close()


# ------------------------------------------------------------------------------------------ (c) forged writes
def test_that_a_planners_forged_puts_are_dropped_and_its_own_and_the_operators_delivered(
        router: Router, sec_dir: Path) -> None:
    got: collections.Counter[str] = collections.Counter()
    lock = threading.Lock()
    end, ready = threading.Event(), threading.Event()

    def on_sample(payload: bytes, key: str) -> None:
        if payload == b"ready":  # the sentinel: not counted
            ready.set()
            return
        with lock:
            got[key.removeprefix(f"marvel/{MISSION}/")] += 1
        if payload == b"end":
            end.set()

    with Bus(_settings(router, sec_dir), "monitor", "main") as mon, \
            Bus(_settings(router, sec_dir), "planner", "cf1") as planner:
        mon.subscribe_raw(f"marvel/{MISSION}/**", on_sample)
        root = f"marvel/{MISSION}"

        def ping() -> bool:  # the sentinel round trip, on the planner's own key (the only kind it may write)
            planner.put_raw(f"{root}/agent/cf1/intent", b"ready")
            return ready.wait(0.05)

        assert wait_until(ping, 10.0, 0.0), "the monitor's subscription never saw the planner's puts"
        for i in range(N_FORGED):
            body = i.to_bytes(4, "little") * 50  # 200 bytes
            planner.put_raw(f"{root}/agent/cf2/intent", body)
            planner.put_raw(f"{root}/agent/cf2/goal", body)
            planner.put_raw(f"{root}/estop", body)
            planner.put_raw(f"{root}/agent/cf1/intent", body)  # positive control: its own key
        planner.put_raw(f"{root}/agent/cf1/intent", b"end")  # same session and priority: after every put above
        assert end.wait(10), dict(got)  # and with it every put before it
        with lock:
            before = dict(got)
        with Bus(_settings(router, sec_dir), "operator", "cli") as op:
            op.publish(Streams.ESTOP, EStop(hdr=op.stamp(), reason="test"))
            assert wait_until(lambda: got["estop"] == 1, 5.0), dict(got)
    assert before.get("agent/cf2/intent", 0) == 0
    assert before.get("agent/cf2/goal", 0) == 0
    assert before.get("estop", 0) == 0
    assert before["agent/cf1/intent"] == N_FORGED + 1
    assert got["estop"] == 1


def test_that_forged_liveliness_tokens_and_queryables_are_dropped(router: Router, sec_dir: Path) -> None:
    key = f"marvel/{MISSION}/map/info"
    with Bus(_settings(router, sec_dir), "monitor", "main") as mon, \
            Bus(_settings(router, sec_dir), "planner", "cf1") as planner, \
            Bus(_settings(router, sec_dir), "map-server", "main") as ms:
        planner.claim(unique=False)
        planner.declare_alive("planner", "cf2")
        planner.declare_alive("arbiter", "main")
        forged_q = planner.session.declare_queryable(key, lambda q: q.reply(key, b"forged"))
        legit_q = ms.session.declare_queryable(key, lambda q: q.reply(key, b"ok"))
        try:
            assert wait_until(lambda: planner.zid in mon.live_instances("planner", "cf1"), 5.0)
            assert mon.live_instances("planner", "cf2") == []
            assert mon.live_instances("arbiter", "main") == []
            replies = [r.ok.payload.to_bytes() for r in mon.session.get(key, timeout=2.0) if r.ok is not None]
            assert replies == [b"ok"]
        finally:
            forged_q.undeclare()
            legit_q.undeclare()


# ------------------------------------------------------------------------------------------ (d) the router's log
def test_that_the_router_log_names_the_denials(router: Router, sec_dir: Path) -> None:
    with Bus(_settings(router, sec_dir), "planner", "cf1") as planner:
        planner.put_raw(f"marvel/{MISSION}/agent/cf2/goal", b"forged")
        planner.put_raw(f"marvel/{MISSION}/land_all", b"forged")
        want = f"is unauthorized to Put (ingress) on marvel/{MISSION}/land_all"
        assert wait_until(lambda: want in router.text(), 5.0), router.text()[-3000:]
    denials = [line for line in router.text().splitlines() if "is unauthorized to Put (ingress)" in line]
    named = [line for line in denials if "CertCommonName(planner/cf1)" in line and "Username(planner/cf1)" in line]
    for k in ("agent/cf2/goal", "land_all"):
        assert any(line.endswith(f"on marvel/{MISSION}/{k}") for line in named), k


def test_that_the_readme_init_issues_what_a_one_host_secure_launch_needs(tmp_path: Path) -> None:
    """`security init ... --launchers base,fleet,planning` (the README's line) then `marvel up --security DIR` on one
    host: every identity the one-host launcher opens has its files (launcher/main was missing)."""
    from services.launcher.settings import UpSettings
    from services.launcher.up import _check_credentials

    sec = tmp_path / "sec"
    assert cli_main(["security", "init", str(sec), "--team", "cf1,cf2,cf3,cf4", "--hosts", "192.168.1.10",
                     "--launchers", "base,fleet,planning"]) == 0
    _check_credentials(UpSettings(agents=4, security=str(sec)), ["cf1", "cf2", "cf3", "cf4"])
    assert (sec / "launcher" / "main" / "cert.pem").is_file() and (sec / "launcher" / "base" / "cert.pem").is_file()
