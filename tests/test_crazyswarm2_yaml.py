"""Crazyswarm2's `crazyflies.yaml` as the radio bridge's fleet file (`services.bridge_cf.crazyswarm2`), the radio
plan (`services.bridge_cf.radio_plan`, `marvel fleet check`), and what the bridge does with both at its start:
real files in tmp_path, the CLI called in-process (no mission, no child process)."""

from __future__ import annotations

import logging
import threading
from pathlib import Path
from unittest.mock import MagicMock

import pytest
from cflib.crazyflie import Crazyflie
from cflib.crazyflie.param import ParamTocElement
from cflib.utils.callbacks import Caller

from services.bridge_cf.backend import _connect_all, _prepare
from services.bridge_cf.drone import CflibDrone
from services.bridge_cf.fleet import read_fleet
from services.bridge_cf.radio_plan import (
    MAX_DRONES_PER_RADIO,
    parse_radio_uri,
    plan_radios,
    read_checked,
)
from services.bridge_cf.service import BridgeCfSettings, check_fleet, settings_from
from services.cli import build_parser
from services.cli import main as marvel
from services.fleet.core import FleetCore
from services.fleet.fsm import FlightSettings
from services.fleet.safety import Geofence
from services.fleet.settings import DroneEntry
from services.fleet.transform import ArenaTransform
from services.launcher.commands import service_commands
from services.launcher.settings import UpSettings
from services.launcher.team import virtual_fleet_text
from shared.errors import SwarmError

# A lab's file in Crazyswarm2's layout: four robots (one disabled), two robot types with different battery
# thresholds, `all` with firmware parameters and logging, one robot with parameters of its own.
LAB = """\
fileversion: 3
robots:
  cf1:
    enabled: true
    uri: radio://0/80/2M/E7E7E7E701
    initial_position: [-0.5, 0.5, 0.0]
    type: mocap_marker
  cf2:
    enabled: true
    uri: radio://0/80/2M/E7E7E7E702
    initial_position: [0.5, 0.5, 0]
    type: lighthouse
    firmware_params:
      stabilizer: {controller: 2}
      kalman: {pNAcc_xy: 1.5}
  cf3:
    enabled: false
    uri: radio://0/80/2M/E7E7E7E703
    initial_position: [0.0, 0.0, 0.0]
    type: mocap_marker
  cf4:
    enabled: true
    uri: radio://0/80/2M/E7E7E7E704
    initial_position: [0.5, -0.5, 0.0]
    type: mocap_marker
robot_types:
  mocap_marker:
    motion_capture: {tracking: librigidbodytracker, marker: default_single_marker, dynamics: default}
    big_quad: false
    battery: {voltage_warning: 3.8, voltage_critical: 3.7}
  lighthouse:
    motion_capture: {tracking: vendor}
    big_quad: false
    battery: {voltage_warning: 3.6, voltage_critical: 3.4}
    firmware_params:
      stabilizer: {estimator: 2}
all:
  firmware_logging:
    enabled: true
    default_topics: {pose: {frequency: 10}, status: {frequency: 1}}
  firmware_params:
    commander: {enHighLevel: 1}
    stabilizer: {estimator: 1, controller: 1}
    locSrv: {extPosStdDev: 1e-3}
  broadcasts: {num_repeats: 15, delay_between_repeats_ms: 1}
"""


def write(tmp_path: Path, text: str, name: str = "crazyflies.yaml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def robots(*uris: str) -> str:
    """A Crazyswarm2 file with one enabled robot per URI (cf1, cf2, ...) of one type."""
    body = "".join(f"  cf{i + 1}: {{enabled: true, uri: '{u}', initial_position: [0, 0, 0], type: t}}\n"
                   for i, u in enumerate(uris))
    return f"robots:\n{body}robot_types:\n  t: {{battery: {{voltage_warning: 3.6, voltage_critical: 3.4}}}}\n"


def error_of(tmp_path: Path, text: str) -> str:
    with pytest.raises(SwarmError) as e:
        read_fleet(write(tmp_path, text))
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(f"{tmp_path / 'crazyflies.yaml'}: ")
    return msg


# ---------------------------------------------------------------------------------------------- loading
def test_that_a_crazyswarm2_file_loads_its_enabled_robots_with_their_types_thresholds_and_merged_params(
        tmp_path: Path) -> None:
    loaded = read_fleet(write(tmp_path, LAB))
    f = loaded.fleet

    assert (loaded.format, loaded.fileversion) == ("crazyswarm2", 3)
    assert [d.name for d in f.drones] == ["cf1", "cf2", "cf4"]  # cf3 is disabled
    common = {"commander.enHighLevel": 1, "locSrv.extPosStdDev": 0.001}
    assert f.drones[0] == DroneEntry("cf1", "radio://0/80/2M/E7E7E7E701", (-0.5, 0.5, 0.0), 0.0, None, None,
                                     {**common, "stabilizer.estimator": 1, "stabilizer.controller": 1},
                                     preflight_warn_v=3.8, preflight_min_v=3.7)
    # all < robot type < robot
    assert f.drones[1] == DroneEntry("cf2", "radio://0/80/2M/E7E7E7E702", (0.5, 0.5, 0.0), 0.0, None, None,
                                     {**common, "stabilizer.estimator": 2, "stabilizer.controller": 2,
                                      "kalman.pNAcc_xy": 1.5}, preflight_warn_v=3.6, preflight_min_v=3.4)
    assert f.drones[2].firmware_params == f.drones[0].firmware_params
    # Crazyswarm2's battery levels are its pre-flight checks: the in-flight thresholds are the fleet's
    assert [f.battery_thresholds(n) for n in ("cf1", "cf2", "cf4")] == [(3.5, 3.3)] * 3
    # what Crazyswarm2 has not: our defaults
    assert f.geofence == Geofence() and f.transform == ArenaTransform() and f.flight == FlightSettings()
    assert (f.battery_warn_v, f.battery_land_v, f.telemetry_timeout_s, f.on_link_loss, f.log_period_ms) == (
        3.5, 3.3, 1.0, "hover", 50)


def test_that_the_idle_voltage_is_checked_before_take_off_against_crazyswarm2s_levels(tmp_path: Path) -> None:
    core = FleetCore(read_fleet(write(tmp_path, LAB)).fleet)
    thresholds = {n: (s.battery.warn_v, s.battery.land_v) for n, s in core.drones.items()}
    assert thresholds == dict.fromkeys(("cf1", "cf2", "cf4"), (3.5, 3.3))  # in flight: the fleet's
    # cf1 (mocap_marker: warning 3.8, critical 3.7) reads 3.65 V at rest, cf2 (lighthouse: 3.6 / 3.4) 3.5 V,
    # cf4 (mocap_marker) 4.1 V
    for name, vbat in (("cf1", 3.65), ("cf2", 3.5), ("cf4", 4.1)):
        core.on_sample(name, 0.0, 0.0, 0.0, 0.0, vbat, now=0.0)
    starts = {n: [c.kind for c in core.start(n, now=0.1)] for n in ("cf1", "cf2", "cf4")}

    assert starts["cf1"] == [] and core.drones["cf1"].fsm.state == "landed"  # below critical: stays down
    assert starts["cf2"] == starts["cf4"] and starts["cf4"]  # arms and takes off
    events = [what for _t, n, what in core.events_since(0)]
    assert "take-off refused: idle battery 3.65 V below the pre-flight minimum 3.70 V" in events, events
    assert "idle battery 3.50 V below the pre-flight warning level 3.60 V: taking off" in events, events
    assert core.on_goal("cf1", 1.0, 1.0, 0.0, 0, now=0.2) == "retired"


def test_that_keys_crazyswarm2_defines_but_marvel_does_not_use_are_reported_one_line_each(tmp_path: Path) -> None:
    notes = read_fleet(write(tmp_path, LAB)).notes

    assert [n.text for n in notes if n.level == "info" and n.text.startswith("ignored: ")] == [
        f"ignored: {key} (Crazyswarm2's, not used by marvel)" for key in (
            "all.firmware_logging", "all.broadcasts", "robot_types.mocap_marker.big_quad",
            "robot_types.mocap_marker.motion_capture.tracking", "robot_types.lighthouse.big_quad",
            "robot_types.lighthouse.motion_capture.tracking")]
    assert "disabled, not flown: cf3" in [n.text for n in notes]
    assert ("all.firmware_params.locSrv.extPosStdDev: '1e-3' is text in YAML 1.1; taken as the number 0.001"
            in [n.text for n in notes])
    assert not [n for n in notes if n.level == "warning"]


def test_that_unknown_keys_are_named_with_their_path_in_one_warning(tmp_path: Path) -> None:
    text = LAB.replace("    type: lighthouse\n", "    type: lighthouse\n    colour: red\n").replace(
        "battery: {voltage_warning: 3.8, voltage_critical: 3.7}",
        "battery: {voltage_warning: 3.8, voltage_critical: 3.7, voltage_low: 3.75}") + "extras: 1\n"

    loaded = read_fleet(write(tmp_path, text))

    assert [n.text for n in loaded.notes if n.level == "warning"] == [
        ("unknown keys (neither Crazyswarm2's nor marvel's; not used): extras, "
        "robot_types.mocap_marker.battery.voltage_low, robots.cf2.colour")]
    assert [d.name for d in loaded.fleet.drones] == ["cf1", "cf2", "cf4"]  # a warning, not an error


def test_that_the_marvel_section_holds_our_own_sections(tmp_path: Path) -> None:
    text = LAB + ("marvel:\n  arena: {x_min: -1.5, x_max: 1.5, y_min: -1.5, y_max: 1.5, z_max: 1.2}\n"
                  "  transform: {scale: 0.03}\n  flight: {height_m: 0.6}\n  link: {on_loss: emergency_stop_watchdog}\n"
                  "  battery: {warn_v: 3.55, land_v: 3.35}\n  log_period_ms: 100\n")

    f = read_fleet(write(tmp_path, text)).fleet

    assert f.geofence == Geofence(-1.5, 1.5, -1.5, 1.5, 1.2) and f.transform == ArenaTransform(0.03)
    assert f.flight == FlightSettings(height_m=0.6) and f.on_link_loss == "emergency_stop_watchdog"
    assert (f.battery_warn_v, f.battery_land_v, f.log_period_ms) == (3.55, 3.35, 100)
    assert f.battery_thresholds("cf2") == (3.55, 3.35)  # in flight: marvel.battery (the type's are pre-flight)


def test_that_a_type_with_one_battery_level_checks_only_that_one_before_take_off(tmp_path: Path) -> None:
    text = ("robots:\n  cf1: {enabled: true, uri: u1, initial_position: [0, 0, 0], type: t}\n"
            "robot_types:\n  t: {battery: {voltage_critical: 3.2}}\nmarvel:\n  battery: {warn_v: 3.6, land_v: 3.4}\n")

    f = read_fleet(write(tmp_path, text)).fleet

    assert (f.drones[0].preflight_warn_v, f.drones[0].preflight_min_v) == (None, 3.2)
    assert f.battery_thresholds("cf1") == (3.6, 3.4)


def test_that_upper_case_names_become_drone_ids_with_a_note(tmp_path: Path) -> None:
    text = "robots:\n  C23: {enabled: true, uri: u, initial_position: [0, 0, 0], type: t}\nrobot_types:\n  t: {}\n"

    loaded = read_fleet(write(tmp_path, text))

    assert [d.name for d in loaded.fleet.drones] == ["c23"]
    assert "robots.C23 flies as drone 'c23' (drone names are lower case)" in [n.text for n in loaded.notes]


def test_that_robots_of_a_type_that_is_no_crazyflie_are_left_out_and_listed(tmp_path: Path) -> None:
    text = ("robots:\n  cf1: {enabled: true, uri: u, initial_position: [0, 0, 0], type: t}\n"
            "  box: {enabled: true, initial_position: [1, 0, 0], type: obj, id: 7}\n"  # a marker: no uri
            "robot_types:\n  t: {}\n  obj: {connection: none}\n")

    loaded = read_fleet(write(tmp_path, text))

    assert [d.name for d in loaded.fleet.drones] == ["cf1"]
    assert "no Crazyflie radio (their type's connection), not flown: box (none)" in [n.text for n in loaded.notes]


UPSTREAM = Path(__file__).parent / "data" / "crazyswarm2" / "crazyflies.yaml"
MARKER = """\
  obstacle:
    enabled: true
    initial_position: [1.0, 0.5, 0.0]
    type: marker
"""
MARKER_TYPE = """\
  marker:
    connection: none
    motion_capture: {enabled: true, marker: default_single_marker, dynamics: default}
"""


def test_that_crazyswarm2s_own_file_loads_and_with_a_marker_robot_added_lists_it(tmp_path: Path) -> None:
    plain = read_fleet(UPSTREAM)
    assert [d.name for d in plain.fleet.drones] == ["c23", "c24", "c25", "c26"]
    assert plain.format == "crazyswarm2"
    types = "# Definition of the various robot types\nrobot_types:\n"
    text = UPSTREAM.read_text().replace(types, MARKER + types + MARKER_TYPE)
    assert text.count("obstacle:") == 1 and text.count("connection: none") == 1

    loaded = read_fleet(write(tmp_path, text))

    assert [d.name for d in loaded.fleet.drones] == ["c23", "c24", "c25", "c26"]
    notes = [n.text for n in loaded.notes]
    assert "no Crazyflie radio (their type's connection), not flown: obstacle (none)" in notes, notes
    assert any(n.startswith("disabled, not flown: C04, C05") for n in notes), notes


def test_that_every_robots_type_is_looked_up_a_disabled_ones_too(tmp_path: Path) -> None:
    text = ("robots:\n  cf1: {enabled: true, uri: u, initial_position: [0, 0, 0], type: t}\n"
            "  cf2: {enabled: false, uri: v, initial_position: [1, 0, 0], type: gone}\n"
            "robot_types:\n  t: {}\n")
    assert error_of(tmp_path, text).endswith("robots.cf2.type: unknown robot type 'gone' (robot_types: t)")


@pytest.mark.parametrize(("text", "where"), [
    (robots("u").replace("[0, 0, 0]", "[0, .nan, 0]"),
     "robots.cf1.initial_position[1]: Input should be a finite number"),
    (robots("u").replace("initial_position: [0, 0, 0], ", ""), "robots.cf1.initial_position: Field required"),
    (robots("u").replace("enabled: true", "enabled: 'yes'"),
     "robots.cf1.enabled: Input should be a valid boolean, got 'yes'"),
    (robots("u").replace("type: t}", "type: nope}"), "robots.cf1.type: unknown robot type 'nope' (robot_types: t)"),
    (robots("u").replace("enabled: true", "enabled: false"), "robots: no enabled Crazyflie"),
    (robots("u").replace("voltage_critical: 3.4", "voltage_critical: 3.9"),
     "robot_types.t.battery: voltage_critical 3.9 V must be below voltage_warning 3.6 V"),
    (robots("u").replace("3.6", "fast"), "robot_types.t.battery.voltage_warning: Input should be a valid number"),
    (robots("u") + "all: {firmware_params: {stabilizer: {estimator: kalman}}}\n",
     "all.firmware_params.stabilizer.estimator: a firmware parameter must be a finite number or a bool, got 'kalman'"),
    (robots("u") + "all: {firmware_params: {stabilizer: 2}}\n",
     "all.firmware_params.stabilizer: Input should be a mapping of parameter names to values, got 2"),
    (robots("u") + "marvel: {arena: {x_mn: 0}}\n", "marvel.arena.x_mn: unknown key (known keys: x_min, x_max,"),
    (robots("u") + "marvel: {crazyflies: {}}\n",
     "marvel.crazyflies: unknown key (known keys: arena, transform, flight, link, battery, log_period_ms, mocap)"),
    (robots("u") + "marvel: {flight: {height_m: 1.8}, arena: {z_max: 1.5}}\n",
     "marvel.flight.height_m: Input should be at most arena.z_max (1.5), got 1.8"),
    (("robots:\n  C1: {enabled: true, uri: a, initial_position: [0, 0, 0], type: t}\n"
     "  c1: {enabled: true, uri: b, initial_position: [0, 0, 0], type: t}\nrobot_types:\n  t: {}\n"),
     "robots.C1 and robots.c1 would both be drone 'c1'"),
    ("robots:\n  cf.1: {enabled: true, uri: a, initial_position: [0, 0, 0], type: t}\nrobot_types:\n  t: {}\n",
     "robots.cf.1: invalid drone name 'cf.1'"),
    ("robots: {}\n", "robots: no robots listed"),
    (robots("u") + "fileversion: three\n", "fileversion: Input should be a whole number, got 'three'"),
])
def test_that_a_bad_value_marvel_uses_is_named_with_its_path(tmp_path: Path, text: str, where: str) -> None:
    assert where in error_of(tmp_path, text)


def test_that_a_newer_fileversion_is_read_with_a_warning(tmp_path: Path) -> None:
    loaded = read_fleet(write(tmp_path, "fileversion: 4\n" + robots("u")))

    assert loaded.fileversion == 4 and [d.name for d in loaded.fleet.drones] == ["cf1"]
    assert [n.text for n in loaded.notes if n.level == "warning"] == [
        "fileversion 4 is newer than 3, the newest this reader knows; read as 3"]


def test_that_our_own_format_still_loads_without_notes() -> None:
    loaded = read_fleet(Path(__file__).parents[1] / "deploy" / "crazyflies.yaml")

    assert (loaded.format, loaded.fileversion, loaded.notes) == ("marvel", 1, ())
    assert [(d.name, d.battery_warn_v, d.firmware_params) for d in loaded.fleet.drones] == [
        (f"cf{i}", None, {}) for i in range(1, 5)]
    assert loaded.fleet.battery_thresholds("cf1") == (3.5, 3.3)


# ---------------------------------------------------------------------------------------------- placement
def test_that_placement_prints_the_enabled_drones_only(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = write(tmp_path, LAB)

    rc = marvel(["up", "--bridge", "crazyflie", "--crazyflies", str(path), "--map", "generated:3", "--placement"])

    out = capsys.readouterr().out.splitlines()
    assert rc == 0
    lines = [line for line in out if not line.startswith("#")]
    assert [line.split(":")[0] for line in lines] == ["cf1", "cf2", "cf4"]
    # advice in keys the file's own format reads (Crazyswarm2's robots have initial_position, and no yaw)
    assert all("initial_yaw_deg" not in line and "{initial_position: [" in line for line in lines), lines


# ---------------------------------------------------------------------------------------------- radio plan
def test_that_radio_uris_are_read_as_cflib_reads_them() -> None:
    assert parse_radio_uri("radio://0/80/2M/E7E7E7E701") == ("0", 80, "2M", "E7E7E7E701")
    assert parse_radio_uri("radio://1/5/250K/e701") == ("1", 5, "250K", "000000E701")  # padded, upper case
    assert parse_radio_uri("radio://0") == ("0", 2, "2M", "E7E7E7E7E7")  # cflib's defaults
    for uri, why in [("radio://0/126/2M", "channel '126'"), ("radio://0/80/3M", "data rate '3M'"),
                     ("radio://0/80/2M/XYZ", "address 'XYZ'"), ("radio:///80", "expected radio://")]:
        with pytest.raises(ValueError, match=why):
            parse_radio_uri(uri)


def test_that_fleet_check_prints_drones_per_radio_and_lists_virtual_ones(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = write(tmp_path, robots("radio://0/80/2M/E7E7E7E701", "radio://1/90/2M/E7E7E7E702",
                                  "radio://0/80/2M/E7E7E7E703", "udp://127.0.0.1:19850"))

    rc = marvel(["fleet", "check", str(path)])

    assert rc == 0
    assert capsys.readouterr().out.splitlines() == [
        f"{path}: Crazyswarm2 format, 4 drones: cf1, cf2, cf3, cf4",
        "motion capture: none (the drones estimate their poses themselves)",
        "radio 0: channel 80, 2M, 2 drones",
        "  cf1: radio://0/80/2M/E7E7E7E701",
        "  cf3: radio://0/80/2M/E7E7E7E703",
        "radio 1: channel 90, 2M, 1 drone",
        "  cf2: radio://1/90/2M/E7E7E7E702",
        "virtual Crazyflies (udp://, not radio-checked), 1:",
        "  cf4: udp://127.0.0.1:19850"]


@pytest.mark.parametrize(("uris", "names"), [
    (("radio://0/80/2M/E7E7E7E701", "radio://0/80/2M/e7e7e7e701"), ("cf1 and cf2 share channel 80, 2M, address "
                                                                    "E7E7E7E701")),
    (("radio://0/80/2M/E7E7E7E701", "radio://1/80/2M/E7E7E7E701"), "cf1 and cf2 share channel 80, 2M"),
    (("udp://127.0.0.1:19850", "udp://127.0.0.1:19850"), "cf1 and cf2 have the same URI udp://127.0.0.1:19850"),
])
def test_that_fleet_check_refuses_duplicate_addresses_naming_both_drones(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], uris: tuple[str, str], names: str) -> None:
    rc = marvel(["fleet", "check", str(write(tmp_path, robots(*uris)))])

    errors = [line for line in capsys.readouterr().out.splitlines() if line.startswith("error: ")]
    assert rc == 1
    assert len(errors) == 1 and errors[0].startswith(f"error: {names}")


def test_that_the_bridge_refuses_to_start_on_duplicate_addresses(tmp_path: Path) -> None:
    # our own format too: the check is the bridge's, whatever the file's format
    path = write(tmp_path, "fileversion: 1\ncrazyflies:\n  cf1: {uri: 'radio://0/80/2M/E7E7E7E701'}\n"
                           "  cf2: {uri: 'radio://0/80/2M/E7E7E7E701'}\n")

    with pytest.raises(SwarmError, match=r"radio plan: cf1 and cf2 share channel 80, 2M, address E7E7E7E701"):
        check_fleet(str(path))
    with pytest.raises(SwarmError, match="cf1 and cf2 share"):  # and `marvel up`, before any process starts
        UpSettings(agents=2, bridge="crazyflie", crazyflies=str(path)).fleet()


def test_that_more_drones_than_a_radio_should_carry_warn(tmp_path: Path) -> None:
    n = MAX_DRONES_PER_RADIO + 1
    loaded, plan = read_checked(write(tmp_path, robots(*(f"radio://0/80/2M/E7E7E7E70{i}" for i in range(1, n + 1)))))

    assert len(loaded.fleet.drones) == n
    assert plan.warnings == [(f"radio 0 serves {n} drones, more than {MAX_DRONES_PER_RADIO} (Bitcraze: about 4-5 per "
                             "Crazyradio at 2M with logging); give the others a radio of their own")]
    assert not plan_radios(loaded.fleet.drones[:MAX_DRONES_PER_RADIO]).warnings


@pytest.mark.parametrize(("uris", "warned"), [
    (("radio://0/80/2M/E7E7E7E701", "radio://1/81/2M/E7E7E7E702"),
     "radio 0 (channel 80, 2M) and radio 1 (channel 81, 2M) are 1 channel apart, closer than 2"),
    (("radio://0/80/1M/E7E7E7E701", "radio://1/81/2M/E7E7E7E702"),
     "radio 0 (channel 80, 1M) and radio 1 (channel 81, 2M) are 1 channel apart, closer than 2"),
    (("radio://0/80/1M/E7E7E7E701", "radio://1/80/1M/E7E7E7E702"),
     "radio 0 (channel 80, 1M) and radio 1 (channel 80, 1M) are 0 channels apart, closer than 1"),
    (("radio://0/80/2M/E7E7E7E701", "radio://0/90/2M/E7E7E7E702"), ("radio 0 serves several channels or data rates "
                                                                    "(80 2M, 90 2M)")),
    (("radio://0/80/2M/E7E7E7E701", "radio://0/80/1M/E7E7E7E702"), ("radio 0 serves several channels or data rates "
                                                                    "(80 1M, 80 2M)")),
])
def test_that_a_crowded_radio_plan_warns(uris: tuple[str, str], warned: str) -> None:
    plan = plan_radios([DroneEntry(f"cf{i}", u, (0.0, 0.0, 0.0)) for i, u in enumerate(uris)])

    assert len(plan.warnings) == 1 and plan.warnings[0].startswith(warned)
    assert not plan.errors


@pytest.mark.parametrize("uris", [
    ("radio://0/80/2M/E7E7E7E701", "radio://1/82/2M/E7E7E7E702"),  # 2 channels apart at 2M
    ("radio://0/80/1M/E7E7E7E701", "radio://1/81/1M/E7E7E7E702"),  # 1 apart at 1M
    ("udp://127.0.0.1:1", "udp://127.0.0.1:2"),  # virtual: not radio-checked
])
def test_that_a_well_spaced_radio_plan_is_quiet(uris: tuple[str, str]) -> None:
    plan = plan_radios([DroneEntry(f"cf{i}", u, (0.0, 0.0, 0.0)) for i, u in enumerate(uris)])

    assert (plan.warnings, plan.errors) == ([], [])


def test_that_the_bridge_logs_the_notes_and_the_radio_plan(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    path = write(tmp_path, LAB.replace("    type: lighthouse\n", "    type: lighthouse\n    colour: red\n"))

    with caplog.at_level(logging.INFO, logger="marvel.bridge-cf"):
        fleet = check_fleet(str(path))

    logged = [(r.levelname, r.getMessage()) for r in caplog.records]
    assert [d.name for d in fleet.drones] == ["cf1", "cf2", "cf4"]
    assert ("INFO", f"{path}: ignored: all.broadcasts (Crazyswarm2's, not used by marvel)") in logged
    assert ("WARNING", f"{path}: unknown keys (neither Crazyswarm2's nor marvel's; not used): robots.cf2.colour"
            ) in logged
    assert ("INFO", "radio plan: radio 0: channel 80, 2M, 3 drones") in logged


# ---------------------------------------------------------------------------------------------- firmware parameters
def toc_element(group: str, name: str, type_id: int, read_only: bool = False) -> ParamTocElement:
    """A parameter TOC element as cflib decodes it from the firmware (type id, RO flag 0x40, group\\0name\\0)."""
    return ParamTocElement(0, bytes([type_id | (0x40 if read_only else 0)]) + f"{group}\0{name}\0".encode())


def mock_cf(toc: dict[str, ParamTocElement]) -> MagicMock:
    cf = MagicMock(spec=Crazyflie)
    cf.connection_lost = Caller()
    cf.param = MagicMock()
    cf.param.toc.get_element_by_complete_name.side_effect = toc.get
    return cf


def test_that_firmware_params_are_set_where_the_toc_has_them() -> None:
    # Fixture: a TOC with a float, a uint8 and a read-only parameter; one the firmware lacks
    cf = mock_cf({"kalman.pNAcc_xy": toc_element("kalman", "pNAcc_xy", 0x06),
                  "stabilizer.estimator": toc_element("stabilizer", "estimator", 0x08),
                  "stabilizer.controller": toc_element("stabilizer", "controller", 0x08),
                  "pm.vbatMV": toc_element("pm", "vbatMV", 0x09, read_only=True)})
    sut = CflibDrone(cf, lambda *a: None, lambda r: None)
    # Test
    done, skipped = sut.set_firmware_params({"kalman.pNAcc_xy": 1.5, "stabilizer.estimator": 2,
                                             "stabilizer.controller": 1.5, "pm.vbatMV": 3700, "ring.effect": 7})
    # Assert
    assert done == ["kalman.pNAcc_xy", "stabilizer.estimator"]
    assert [c.args for c in cf.param.set_value.call_args_list] == [("kalman.pNAcc_xy", 1.5),
                                                                   ("stabilizer.estimator", 2)]
    assert skipped == [("stabilizer.controller", "1.5 is not a whole number, and the parameter is uint8_t"),
                       ("pm.vbatMV", "read-only in the firmware"),
                       ("ring.effect", "not in the firmware's parameter TOC")]


class _FakeLink:
    """What `_connect_all` uses of a `CfLink`: its link 'connects' once every link of the fleet has been opened,
    so a bridge that waited for one link before opening the next would time out."""

    def __init__(self, name: str, opened: list[str], total: int, links: dict[str, _FakeLink], cf: MagicMock) -> None:
        self.name, self.uri, self.failed = name, f"radio://{len(links)}/80/2M", ""
        self.connected = threading.Event()
        self._opened, self._total, self._links = opened, total, links
        self.drone = CflibDrone(cf, lambda *a: None, lambda r: None)
        self.drone.start_pose_log = MagicMock()

    def open(self) -> None:
        self._opened.append(self.name)
        if len(self._opened) == self._total:
            for lk in self._links.values():
                lk.connected.set()


def test_that_every_link_is_opened_before_the_bridge_waits_for_any_and_params_are_logged(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    # Fixture: the LAB fleet on three radios' worth of fake links; the firmware lacks ring.effect
    fleet = read_fleet(write(tmp_path, LAB.replace("commander: {enHighLevel: 1}", "ring: {effect: 7}"))).fleet
    toc = {n: toc_element(*n.split("."), 0x06) for d in fleet.drones for n in d.firmware_params if n != "ring.effect"}
    opened: list[str] = []
    links: dict[str, _FakeLink] = {}
    for d in fleet.drones:
        links[d.name] = _FakeLink(d.name, opened, len(fleet.drones), links, mock_cf(toc))
    # Test
    settings = BridgeCfSettings("unused", connect_timeout_s=1.0)
    with caplog.at_level(logging.INFO, logger="marvel.bridge-cf"):
        _connect_all(links, fleet, settings)
        _prepare(FleetCore(fleet), links, fleet, settings)  # on the ground (no estimate yet): parameters set
    # Assert: all opened, none timed out; each parameter set or skipped is logged
    assert opened == ["cf1", "cf2", "cf4"]
    logged = [(r.levelname, r.getMessage()) for r in caplog.records]
    assert ("INFO", "cf2: firmware parameter stabilizer.controller = 2") in logged
    assert ("WARNING", "cf1: firmware parameter ring.effect not set: not in the firmware's parameter TOC") in logged
    assert sum(1 for lvl, m in logged if m.startswith("cf2: firmware parameter")) == len(fleet.drones[1].
                                                                                          firmware_params)


# ---------------------------------------------------------------------------------------------- radios split over hosts
def test_that_a_second_bridge_gets_its_own_instance(tmp_path: Path) -> None:
    # Fixture: a host that flies only its radio's two drones (a subset file), as a second bridge of the mission
    path = write(tmp_path, virtual_fleet_text("generated:0", 2))
    s = UpSettings(agents=2, map="generated:0", bridge="crazyflie", crazyflies=str(path), bridge_instance="radio-b")
    # Test
    bridge = dict(service_commands(s, "tcp/127.0.0.1:7447", "run1"))["bridge-crazyflie"]
    # Assert
    assert bridge[bridge.index("--instance") + 1] == "radio-b"
    assert "--instance" not in dict(service_commands(UpSettings(agents=2, map="generated:0", bridge="crazyflie",
                                                                crazyflies=str(path)), "tcp/127.0.0.1:7447",
                                                     "run1"))["bridge-crazyflie"]  # the default: unchanged
    with pytest.raises(SwarmError, match="invalid bridge instance"):
        UpSettings(bridge="crazyflie", crazyflies=str(path), bridge_instance="Radio B")
    args = build_parser("service", "bridge-crazyflie").parse_args(
        ["service", "bridge-crazyflie", "--crazyflies", str(path), "--instance", "radio-b"])
    assert settings_from(args).instance == "radio-b" and BridgeCfSettings(str(path)).instance == "crazyflie"



MOCAP_UPSTREAM = UPSTREAM.parent / "motion_capture.yaml"


def test_that_crazyswarm2s_own_crazyflies_and_motion_capture_pair_gives_a_vicon_body_per_tracked_robot(
        capsys: pytest.CaptureFixture[str]) -> None:
    rc = marvel(["fleet", "check", str(UPSTREAM)])
    out = capsys.readouterr().out.splitlines()
    assert rc == 0
    assert f"info: motion capture read from {MOCAP_UPSTREAM} (beside the file)" in out
    assert "info: ignored: motion_capture.ros__parameters.topics (Crazyswarm2's, not used by marvel)" in out
    # every flown robot's type (C10X, mocap_deck... in the file) enables motion capture: one body each, named as
    # the robot; the jump limit is the norm of the default dynamics' max_velocity [2, 2, 3] m/s
    assert ("motion capture: vicon at 192.168.2.15; external pose 50 Hz per drone, lost after 0.5 s unseen, jumps "
            "over 4.123 m/s refused; bodies: c23 <- C23, c24 <- C24, c25 <- C25, c26 <- C26") in out, out
    mc = read_fleet(UPSTREAM).fleet.mocap
    assert mc is not None and mc.firmware_params("c23") == {
        "stabilizer.estimator": 2, "locSrv.extPosStdDev": 0.01, "locSrv.extQuatStdDev": 0.05}


def test_that_a_single_marker_is_position_only_and_marvel_mocap_adds_our_settings_but_not_twice(
        tmp_path: Path) -> None:
    mocap = ("/motion_capture_tracking:\n  ros__parameters:\n    type: vrpn\n    hostname: 'localhost:3883'\n"
             "    marker_configurations:\n      default_single_marker: {offset: [0, 0, 0], points: {p0: [0, 0, 0]}}\n"
             "    dynamics_configurations:\n      default: {max_velocity: [1, 1, 1]}\n")
    text = LAB + "marvel:\n  mocap: {rate_hz: 30, lost_s: 0.3, frame: {yaw_deg: 90, offset_m: [1, 0, 0]}}\n"
    path, mc_path = write(tmp_path, text), write(tmp_path, mocap, "mc.yaml")
    loaded = read_fleet(path, mc_path)
    mc = loaded.fleet.mocap
    assert mc is not None and (mc.system, mc.hostname, mc.rate_hz, mc.lost_s) == ("vrpn", "localhost:3883", 30, 0.3)
    assert dict(mc.bodies) == {"cf1": "cf1", "cf2": "cf2", "cf4": "cf4"}  # every tracked type, cf3 disabled
    assert mc.position_only == {"cf1", "cf4"}  # their type's marker has one point: no orientation
    assert mc.max_speed_m_s == pytest.approx(3 ** 0.5, abs=1e-3) and mc.frame.yaw_deg == 90
    assert "locSrv.extQuatStdDev" not in mc.firmware_params("cf1")
    twice = LAB + "marvel:\n  mocap: {system: vicon, hostname: h}\n"
    with pytest.raises(SwarmError, match=r"marvel.mocap.system: given by .*mc.yaml already"):
        read_fleet(write(tmp_path, twice), mc_path)
    no_file = read_fleet(write(tmp_path, LAB, "lab.yaml"))
    assert no_file.fleet.mocap is None and any("no motion_capture.yaml was given" in n.text for n in no_file.notes)
    with pytest.raises(SwarmError, match="no /motion_capture_tracking node"):
        read_fleet(path, write(tmp_path, "other: {}\n", "bad.yaml"))


def test_that_our_own_mocap_section_names_bodies_refuses_strangers_and_the_radio_plan_counts_the_poses(
        tmp_path: Path) -> None:
    drones = "".join(f"  cf{i}: {{uri: radio://0/80/2M/E7E7E7E70{i}}}\n" for i in range(1, 6))
    text = ("fileversion: 1\nmocap: {system: optitrack, hostname: 10.0.0.5, rate_hz: 100, bodies: {cf2: CF-2}}\n"
            f"crazyflies:\n{drones}")
    fleet = read_fleet(write(tmp_path, text, "ours.yaml")).fleet
    assert fleet.mocap is not None and fleet.mocap.bodies["cf2"] == "CF-2" and fleet.mocap.bodies["cf1"] == "cf1"
    plan = plan_radios(fleet.drones, fleet.mocap)
    assert any("500 external poses per second (5 drones x 100 Hz)" in w for w in plan.warnings), plan.warnings
    strangers = text.replace("bodies: {cf2: CF-2}", "bodies: {cf9: X}")
    with pytest.raises(SwarmError, match="mocap: cf9 not in crazyflies"):
        read_fleet(write(tmp_path, strangers, "bad.yaml"))
    with pytest.raises(SwarmError, match="its mocap section"):
        read_fleet(write(tmp_path, text, "ours.yaml"), MOCAP_UPSTREAM)
