"""Every setting is defined once, in its settings dataclass: the command-line options are generated from it, and
every value set on `marvel up` reaches the child process that uses it, through the child's own parser.

Each settings class is filled with a value other than its default in every option field (`varied`); its
generated argv (`to_argv`) is read back by the real `marvel` parser into an equal object. Then a mission with every
`UpSettings` field varied is turned into its children's command lines (`service_commands`), and each child's
parser and `settings_from` must give back the settings the launcher meant, with the mission's values in them.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import math
import typing
from pathlib import Path
from typing import Any, Literal

import pytest

from services import SERVICES
from services.arbiter.service import ArbiterServiceSettings
from services.bridge_cf.service import BridgeCfSettings
from services.bridge_sim.service import BridgeSimSettings, SimDroneSpec
from services.cli import _bus_settings, build_parser
from services.dashboard.server import DashboardSettings
from services.launcher.commands import mission_children
from services.launcher.settings import UpSettings
from services.launcher.team import virtual_fleet_text
from services.map_server.service import MapServerSettings
from services.monitor.render import RenderSettings
from services.monitor.service import MonitorSettings
from services.planner.settings import PlannerSettings
from services.sensor_sim.service import SensorSettings
from shared.bus.zenoh_bus import BusSettings
from shared.coord.arbiter import ArbiterSettings
from shared.errors import ConfigError
from shared.eval.bench import BenchSettings
from shared.options import OPTION_KEY, Option, add_options, from_options, option, option_fields, to_argv

# Values for fields whose generic variation would be refused by the settings' own checks.
OVERRIDES: dict[type, dict[str, Any]] = {
    UpSettings: {"map": "generated:7", "planner": "nearest", "fov_deg": 90.0, "range_m": 12.5, "done_coverage": 0.95,
                 "max_error_share": 0.25, "bridge": "sim", "crazyflies": None, "bridge_instance": "radio-b",
                 "services": (), "connect": None, "endpoint": "tcp/127.0.0.1:7999", "security": None,
                 "faults": "drop=0.05,seed=3", "dashboard_port": 8123, "foxglove_port": 8124, "host": "base-1",
                 "run_id": "run-42", "mission": "m2", "resume": None, "planner_processes": None},
    MapServerSettings: {"map": "generated:7", "fov_deg": 90.0, "range_m": 12.5, "done_coverage": 0.95,
                        "team": ("cf1", "cf2")},
    SensorSettings: {"fov_deg": 90.0, "range_m": 12.5},
    PlannerSettings: {"agent": "cf2", "agents": (), "team": ("cf1", "cf2"), "planner": "nearest", "fov_deg": 90.0,
                      "range_m": 12.5},
    BridgeSimSettings: {"drones": (SimDroneSpec("cf1", -4.0, 0.5, math.radians(270.0)), SimDroneSpec("cf2", 3.0, 4.0)),
                        "rt_priority": 20, "realtime": False},
    BridgeCfSettings: {"agents": ("cf1", "cf3"), "rt_priority": 20, "realtime": False},
    ArbiterSettings: {"fence_m": (-64.0, -65.2, 35.6, 34.4)},
    BusSettings: {"mode": "peer", "extra": (("scouting/gossip/enabled", "false"), ("a/b", "1")),
                  "connect": ("tcp/127.0.0.1:7001", "tcp/127.0.0.1:7002"), "run_id": "run-42"},
    DashboardSettings: {"allow_hosts": ("lab.local", "base")},
    RenderSettings: {"maps": Path("maps/val")},
    BenchSettings: {"planners": ("nearest", "explorer:restarts=8,max_views=9"), "maps": "generated:3", "agents": (2, 8),
                    "fov_deg": (90.0, 180.0), "range_m": (12.0,), "suite": "table1", "workers": 1,
                    "ray_address": "10.0.0.1:6379"},
}


def varied(cls: type) -> Any:
    """`cls` with every option field (nested settings classes too) set to a value other than its default."""
    hints = typing.get_type_hints(cls)
    kwargs: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        if f.name in OVERRIDES.get(cls, {}):
            kwargs[f.name] = OVERRIDES[cls][f.name]
        elif OPTION_KEY in f.metadata:
            kwargs[f.name] = _other(hints[f.name], f)
        elif dataclasses.is_dataclass(hints[f.name]) and option_fields(hints[f.name]):
            kwargs[f.name] = varied(hints[f.name])
    return cls(**kwargs)


def _other(tp: Any, f: dataclasses.Field[Any]) -> Any:
    default = f.default if f.default is not dataclasses.MISSING else (
        f.default_factory() if f.default_factory is not dataclasses.MISSING else None)
    args = [a for a in typing.get_args(tp) if a is not type(None)]
    base = args[0] if typing.get_origin(tp) in (typing.Union, __import__("types").UnionType) else tp
    if typing.get_origin(base) is Literal:
        return next(v for v in typing.get_args(base) if v != default)
    if typing.get_origin(base) is tuple:
        return ("a1", "b2")
    return {bool: lambda: not default, int: lambda: (default or 0) + 3, str: lambda: "x7",
            float: lambda: (default or 0.0) * 2 + 0.375}[base]()


def parse(cmd: str, argv: list[str], service: str | None = None) -> argparse.Namespace:
    """The real `marvel` parser's reading of `marvel CMD [SERVICE] ARGV`."""
    head = [cmd, service] if service else [cmd]
    return build_parser(cmd, service).parse_args([*head, *argv])


SERVICE_CLASSES = {"map-server": MapServerSettings, "sensor-sim": SensorSettings, "arbiter": ArbiterServiceSettings,
                   "bridge-sim": BridgeSimSettings, "bridge-crazyflie": BridgeCfSettings, "planner": PlannerSettings,
                   "monitor": MonitorSettings}


def _module(service: str) -> Any:
    return importlib.import_module(SERVICES[service])


def same(a: Any, b: Any) -> bool:
    """Equal settings, take-off yaw compared to 1e-12 rad (it travels in degrees)."""
    if isinstance(a, BridgeSimSettings) and isinstance(b, BridgeSimSettings):
        yaws = all(math.isclose(x.yaw_rad, y.yaw_rad, abs_tol=1e-12) for x, y in zip(a.drones, b.drones, strict=True))
        strip = tuple(dataclasses.replace(d, yaw_rad=0.0) for d in a.drones)
        return yaws and dataclasses.replace(a, drones=strip) == dataclasses.replace(
            b, drones=tuple(dataclasses.replace(d, yaw_rad=0.0) for d in b.drones))
    return bool(a == b)


# ------------------------------------------------------------------------------------------------ each class alone
@pytest.mark.parametrize("service", sorted(SERVICE_CLASSES))
def test_that_every_service_setting_round_trips_through_its_generated_options(service: str) -> None:
    cls = SERVICE_CLASSES[service]
    s = varied(cls)
    argv = to_argv(s)
    back = _module(service).settings_from(parse("service", argv, service))
    if cls is MapServerSettings:  # its run id is the bus option's
        back = dataclasses.replace(back, run_id=s.run_id)
    assert same(back, s), (argv, back, s)
    n_fields = len(option_fields(cls))
    assert len({a for a in argv if a.startswith("--")}) >= n_fields - 1  # every field differs (run_id: bus)


def test_that_the_benchmark_settings_round_trip_through_marvel_bench() -> None:
    b = varied(BenchSettings)
    argv = to_argv(b)
    assert from_options(BenchSettings, parse("bench", argv)) == b
    assert len([a for a in argv if a.startswith("--")]) == len(option_fields(BenchSettings))


def test_that_the_render_settings_round_trip_through_marvel_render() -> None:
    r = varied(RenderSettings)
    assert from_options(RenderSettings, parse("render", ["runs/x/mission.mcap", *to_argv(r)])) == r


def test_that_the_bus_options_round_trip() -> None:
    b = varied(BusSettings)
    assert _bus_settings(parse("service", to_argv(b), "arbiter")) == b


def test_that_every_up_setting_round_trips_through_marvel_up_options() -> None:
    s = varied(UpSettings)
    argv = to_argv(s)
    assert from_options(UpSettings, parse("up", argv)) == s
    differ = [f.name for f in dataclasses.fields(UpSettings) if getattr(s, f.name) != f.default]
    assert len([a for a in argv if a.startswith("--")]) == len(differ) > 30


def test_that_defaults_give_no_argv_and_parse_back_to_the_defaults() -> None:
    assert to_argv(UpSettings()) == [] and from_options(UpSettings, parse("up", [])) == UpSettings()
    assert to_argv(MapServerSettings()) == []


# ------------------------------------------------------------------------------------------------ up -> children
LAUNCHER_ONLY = {
    "endpoint", "out", "max_time_s", "monitor", "record", "grace_s", "stall_s", "planner_nice", "max_restarts",
    "max_error_share", "restart_delay_s", "bridge", "insecure", "services", "connect", "run_id", "host",
    "join_timeout_s", "lead_lost_s", "dashboard_nice", "resume",
}
"""`UpSettings` fields the launcher itself uses (the run id and resume reach children as the launcher's own
`run_id` argument and the snapshot it copies)."""
DERIVED = {"agents", "seed", "crazyflies", "dashboard_port", "foxglove_port", "realtime", "planner_processes"}
"""Fields a child gets through what the launcher works out from them (checked below one by one)."""


def _forwarded() -> dict[str, tuple[tuple[str, str], ...]]:
    return {f.name: f.metadata[OPTION_KEY].forward for f in dataclasses.fields(UpSettings)
            if f.metadata[OPTION_KEY].forward}


def test_that_every_up_setting_is_forwarded_derived_or_the_launchers_own() -> None:
    names = {f.name for f in dataclasses.fields(UpSettings)}
    assert set(_forwarded()) | DERIVED | LAUNCHER_ONLY == names
    assert not set(_forwarded()) & (DERIVED | LAUNCHER_ONLY) and not DERIVED & LAUNCHER_ONLY


def _children_read_back(s: UpSettings) -> dict[str, tuple[Any, BusSettings, Any]]:
    """name -> (settings the child's parser reads from its argv, its bus settings, what the launcher meant)."""
    out = {}
    for c in mission_children(s, "tcp/127.0.0.1:7447", "run-42", snapshot="/tmp/x/map.snapshot"):
        assert c.argv()[0] == c.service
        ns = parse("service", c.argv()[1:], c.service)
        read = _module(c.service).settings_from(ns)
        if isinstance(read, MapServerSettings):
            assert read.run_id == "run-42"
            read = dataclasses.replace(read, run_id="")
        assert same(read, c.settings), (c.name, c.argv(), read, c.settings)
        assert _bus_settings(ns) == c.bus
        assert ns.realtime == c.realtime
        out[c.name] = (read, c.bus, c.settings)
    return out


def _check_forwarded(s: UpSettings, children: dict[str, tuple[Any, BusSettings, Any]]) -> int:
    checked = 0
    for up_name, targets in _forwarded().items():
        for cls_name, child_field in targets:
            holders = [(read, bus) for read, bus, _m in children.values()
                       if type(read).__name__ == cls_name] + [
                (bus, bus) for read, bus, _m in children.values() if cls_name == "BusSettings"]
            if cls_name == ("BridgeCfSettings" if s.bridge == "sim" else "BridgeSimSettings"):
                continue  # the other bridge
            assert holders, (up_name, cls_name)
            for obj, _bus in holders:
                assert getattr(obj, child_field) == getattr(s, up_name), (up_name, cls_name, child_field)
                checked += 1
    return checked


def test_that_every_forwarded_up_setting_reaches_the_child_that_uses_it() -> None:
    s = varied(UpSettings)
    children = _children_read_back(s)
    assert _check_forwarded(s, children) > 10
    team = tuple(f"cf{i + 1}" for i in range(s.agents))
    for i, a in enumerate(team):  # derived: the team, each planner's seed
        planner = children[f"planner-{a}"][0]
        assert planner.team == team and planner.agent == a and planner.seed == s.seed + i
    assert children["map-server"][0].team == team
    assert children["dashboard"][0].port == s.dashboard_port
    assert children["foxglove"][0].port == s.foxglove_port
    assert [d.agent for d in children["bridge-sim"][0].drones] == list(team)
    assert not any(parse("service", c.argv()[1:], c.service).realtime  # --no-realtime
                   for c in mission_children(s, "tcp/127.0.0.1:7447", "run-42"))
    rt = [c.name for c in mission_children(dataclasses.replace(s, realtime=True), "tcp/127.0.0.1:7447", "run-42")
          if parse("service", c.argv()[1:], c.service).realtime]
    assert sorted(rt) == ["arbiter", "map-server", "sensor-sim"]


def test_that_planner_processes_split_the_team_in_order_and_each_drone_keeps_its_seed() -> None:
    s = UpSettings(agents=10, map="generated:0", seed=5, planner_processes=3)
    planners = {n: read for n, (read, _bus, _m) in _children_read_back(s).items() if n.startswith("planner-")}
    team = tuple(f"cf{i + 1}" for i in range(10))
    assert {n: p.served for n, p in planners.items()} == {
        "planner-cf1": team[0:3], "planner-cf4": team[3:7], "planner-cf8": team[7:10]}
    for p in planners.values():
        assert p.team == team
        assert [p.for_drone(a).seed for a in p.served] == [s.seed + team.index(a) for a in p.served]
    alone = _children_read_back(dataclasses.replace(s, planner_processes=None, agents=8))
    assert sorted(n for n in alone if n.startswith("planner-")) == sorted(f"planner-cf{i + 1}" for i in range(8))
    assert all(alone[f"planner-cf{i + 1}"][0].agent == f"cf{i + 1}" for i in range(8))  # --agent, as ever
    sizes = [len(g) for g in dataclasses.replace(s, planner_processes=None, agents=49).planner_groups(
        [f"cf{i + 1}" for i in range(49)])]
    assert len(sizes) == 4 and sum(sizes) == 49 and max(sizes) - min(sizes) <= 1  # up to 16 each, evened out
    # --print-commands --planning-hosts: each planner process on exactly one planning host
    from services.launcher.print_commands import host_services

    big = dataclasses.replace(s, agents=49, planner_processes=None)
    hosts = {h: svc for h, svc, _what in host_services(big, [f"cf{i + 1}" for i in range(49)], 3)}
    assert list(hosts) == ["base", "fleet", "planning-1", "planning-2", "planning-3"]
    leads = [n for h in ("planning-1", "planning-2", "planning-3") for n in hosts[h].split(",")]
    assert leads == [f"planner-{g[0]}" for g in big.planner_groups([f"cf{i + 1}" for i in range(49)])]
    with pytest.raises(ConfigError, match="secure profile runs one planner per drone"):
        dataclasses.replace(s, security="/tmp/sec", endpoint="tls/127.0.0.1:7447")


def test_that_the_radio_bridge_gets_the_fleet_file_and_instance(tmp_path: Path) -> None:
    fleet = tmp_path / "crazyflies.yaml"
    fleet.write_text(virtual_fleet_text("generated:0", 2))
    s = dataclasses.replace(varied(UpSettings), map="generated:0", agents=2, bridge="crazyflie",
                            crazyflies=str(fleet))
    children = _children_read_back(s)
    bridge = children["bridge-crazyflie"][0]
    assert bridge.fleet_path == str(fleet) and bridge.instance == "radio-b"
    assert _check_forwarded(s, children) > 10


# ------------------------------------------------------------------------------------------------ the helper itself
@dataclasses.dataclass(frozen=True, kw_only=True)
class _Demo:
    ids: tuple[str, ...] = option((), flag="--ids", help="ids")
    level: Literal["low", "high"] = option("low", flag="--level", help="level")
    gap_s: float | None = option(None, flag="--gap", help="gap", unit="s")
    name: str = option(flag="--name", help="required name")
    on: bool = option(True, flag="--no-on", help="turn it off")


def test_that_bad_values_are_usage_errors_naming_the_option(capsys: pytest.CaptureFixture[str]) -> None:
    p = argparse.ArgumentParser(prog="demo")
    add_options(p, _Demo)
    for argv, words in ((["--name", "a", "--level", "mid"], "--level"), (["--name", "a", "--gap", "x"], "--gap"),
                        ([], "--name")):
        with pytest.raises(SystemExit):
            p.parse_args(argv)
        assert words in capsys.readouterr().err
    d = from_options(_Demo, p.parse_args(["--name", "n", "--ids", "a,b", "--gap", "none", "--no-on"]))
    assert d == _Demo(name="n", ids=("a", "b"), on=False)
    assert "gap [s]" in p.format_help() and "(default: low)" in p.format_help()


def test_that_a_setting_declared_same_as_a_childs_takes_its_default_and_help() -> None:
    up = {f.name: f for f in dataclasses.fields(UpSettings)}
    child = {f.name: f for f in dataclasses.fields(ArbiterServiceSettings)}
    assert up["orphan_land_s"].default == child["orphan_land_s"].default
    mine: Option = up["orphan_land_s"].metadata[OPTION_KEY]
    assert mine.help == child["orphan_land_s"].metadata[OPTION_KEY].help
    assert mine.forward == (("ArbiterServiceSettings", "orphan_land_s"),)
    assert up["time_scale"].metadata[OPTION_KEY].flag == "--speed"
