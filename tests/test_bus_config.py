"""The Zenoh config a service opens with: a config file's endpoints and mode survive unless the command line sets
them; multicast scouting is off whatever the file says."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

from shared.bus.exposure import check_exposure, is_exposed
from shared.bus.zenoh_bus import Bus, BusSettings, zenoh_config
from shared.errors import SwarmError


def _file(tmp: Path) -> str:
    path = tmp / "router.json5"
    path.write_text('{ mode: "router", listen: { endpoints: ["tls/127.0.0.1:7473"] },'
                    ' scouting: { multicast: { enabled: true } } }')
    return str(path)


def test_that_a_config_files_tls_endpoint_and_mode_are_kept(tmp_path: Path) -> None:
    c = zenoh_config(BusSettings(mission="t", config_file=_file(tmp_path)))
    assert json.loads(c.get_json("mode")) == "router"
    assert json.loads(c.get_json("listen/endpoints")) == ["tls/127.0.0.1:7473"]
    assert json.loads(c.get_json("scouting/multicast/enabled")) is False


def test_that_command_line_values_override_the_file_where_given(tmp_path: Path) -> None:
    c = zenoh_config(BusSettings(mission="t", config_file=_file(tmp_path), mode="client",
                                 listen=("tcp/127.0.0.1:7447",)))
    assert json.loads(c.get_json("mode")) == "client"
    assert json.loads(c.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]


def test_that_without_a_file_a_service_is_a_client_that_listens_nowhere() -> None:
    c = zenoh_config(BusSettings(mission="t"))
    assert json.loads(c.get_json("mode")) == "client"
    assert json.loads(c.get_json("listen/endpoints")) == []


def test_that_only_loopback_endpoints_count_as_not_exposed() -> None:
    for ep in ("tcp/127.0.0.1:7447", "tcp/127.3.4.5:1", "tcp/localhost:7447", "tcp/[::1]:7447", "udp/127.0.0.1:9"):
        assert not is_exposed(ep), ep
    for ep in ("tcp/0.0.0.0:7447", "tcp/192.168.1.10:7447", "tcp/[::]:7447", "tcp/base.lab:7447", "garbage"):
        assert is_exposed(ep), ep
    assert check_exposure(["tcp/127.0.0.1:1"], insecure=False) == []
    assert check_exposure(["tcp/0.0.0.0:1"], insecure=True) == ["tcp/0.0.0.0:1"]
    with pytest.raises(SwarmError, match="--insecure"):
        check_exposure(["tcp/10.0.0.2:7447"], insecure=False)


def test_that_the_shipped_zenoh_files_load_and_a_service_session_reaches_a_router_session() -> None:
    from helpers import free_tcp_endpoint

    deploy = Path(__file__).parents[1] / "deploy" / "zenoh"
    ep = free_tcp_endpoint()
    router = Bus(BusSettings(mission="zf", config_file=str(deploy / "router.json5"), listen=(ep,)), "router", "t")
    service = Bus(BusSettings(mission="zf", config_file=str(deploy / "service.json5"), connect=(ep,)), "arbiter", "t")
    try:
        for name, mode in (("router", "router"), ("service", "client")):
            c = zenoh_config(BusSettings(mission="zf", config_file=str(deploy / f"{name}.json5")))
            assert json.loads(c.get_json("mode")) == mode
            assert json.loads(c.get_json("transport/link/tx/lease")) == 2000
            assert json.loads(c.get_json("scouting/multicast/enabled")) is False
        service.claim()
        deadline = time.monotonic() + 10
        while not router.live_instances("arbiter", "t", 0.5) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert router.live_instances("arbiter", "t", 0.5)
    finally:
        service.close()
        router.close()
