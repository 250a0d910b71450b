"""The fleet file model (`services.bridge_cf.fleet.FleetFile`): the shipped file loads, a written file loads back
to the values it was written from, every invalid field is a one-line `SwarmError` naming the file and the field,
and the defaults are written once."""

from __future__ import annotations

from dataclasses import fields
from pathlib import Path

import pytest
import yaml

from services.bridge_cf.fleet import FleetFile, FlightSpec, LinkSpec, load_fleet
from services.bridge_cf.placement import fleet_yaml
from services.fleet.fsm import FlightSettings
from services.fleet.safety import Geofence
from services.fleet.settings import DroneEntry
from services.fleet.transform import ArenaTransform
from services.launcher.team import VIRTUAL_ARENA, virtual_fleet_text
from shared.errors import SwarmError

SHIPPED = Path(__file__).parents[1] / "deploy" / "crazyflies.yaml"
ONE = "crazyflies: {cf1: {uri: 'radio://0/80/2M/E7E7E7E701'}}\n"


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "crazyflies.yaml"
    p.write_text(text)
    return p


def error_of(tmp_path: Path, text: str) -> str:
    with pytest.raises(SwarmError) as e:
        load_fleet(write(tmp_path, text))
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(f"{tmp_path / 'crazyflies.yaml'}: ")
    return msg


# ---------------------------------------------------------------------------------------------- loading
def test_that_the_shipped_fleet_file_loads_to_its_values() -> None:
    f = load_fleet(SHIPPED)

    assert f.drones[0] == DroneEntry("cf1", "radio://0/80/2M/E7E7E7E701", (-0.5, 0.5, 0.0), 0.0)
    assert [d.name for d in f.drones] == ["cf1", "cf2", "cf3", "cf4"]
    assert f.geofence == Geofence(-2.0, 2.0, -2.0, 2.0, 1.5, 0.2)
    assert f.transform == ArenaTransform(0.04, (0.0, 0.0), 0.0)
    assert f.flight == FlightSettings()
    assert (f.battery_warn_v, f.battery_land_v, f.telemetry_timeout_s, f.on_link_loss, f.log_period_ms) == (
        3.5, 3.3, 1.0, "hover", 50)


def test_that_absent_and_empty_sections_take_the_defaults(tmp_path: Path) -> None:
    bare = load_fleet(write(tmp_path, "fileversion: 1\n" + ONE))
    empty = load_fleet(write(tmp_path, "fileversion: 1\narena:\nflight: {}\nlink:\n" + ONE))

    assert bare == empty
    assert bare.geofence == Geofence() and bare.transform == ArenaTransform() and bare.flight == FlightSettings()
    assert bare.drones == (DroneEntry("cf1", "radio://0/80/2M/E7E7E7E701", (0.0, 0.0, 0.0), 0.0),)


def test_that_ints_are_taken_as_floats(tmp_path: Path) -> None:
    f = load_fleet(write(tmp_path, "fileversion: 1\nflight: {speed_m_s: 1}\n"
                                   "crazyflies: {cf1: {uri: x, initial_position: [1, 0, 0], initial_yaw_deg: 45}}"))

    assert f.flight.speed_m_s == 1.0 and isinstance(f.flight.speed_m_s, float)
    assert f.drones[0].initial_xyz_m == (1.0, 0.0, 0.0) and isinstance(f.drones[0].initial_yaw_deg, float)


# ---------------------------------------------------------------------------------------------- writing
def test_that_a_written_fleet_loads_back_to_its_values(tmp_path: Path) -> None:
    flight = FlightSettings(speed_m_s=1.0, yaw_rate_deg_s=360.0, takeoff_s=1.0, land_s=1.0, min_goto_s=0.1)
    tr = ArenaTransform(0.05, (0.12345678, -0.5), 30.0)
    text = fleet_yaml([("cf1", 0.1, -0.2, 90.0), ("cf7", -0.333333, 0.5, -12.3456)], ["udp://127.0.0.1:1", "u2"],
                      tr, flight, LinkSpec(on_loss="emergency_stop_watchdog", telemetry_timeout_s=0.5),
                      Geofence(z_max=1.2))

    f = load_fleet(write(tmp_path, text))

    assert f.flight == flight and f.geofence == Geofence(z_max=1.2)
    assert f.transform == ArenaTransform(0.05, (0.1235, -0.5), 30.0)
    assert f.on_link_loss == "emergency_stop_watchdog" and f.telemetry_timeout_s == 0.5
    assert f.drones == (DroneEntry("cf1", "udp://127.0.0.1:1", (0.1, -0.2, 0.0), 90.0),
                        DroneEntry("cf7", "u2", (-0.3333, 0.5, 0.0), -12.35))
    assert list(yaml.safe_load(text)) == [k for k in FleetFile.model_fields if k != "mocap"]  # the model's order


def test_that_the_defaults_are_written_when_nothing_is_given(tmp_path: Path) -> None:
    f = load_fleet(write(tmp_path, fleet_yaml([("cf1", 0.0, 0.0, 0.0)], ["u"], ArenaTransform())))

    assert f == load_fleet(write(tmp_path, "fileversion: 1\ncrazyflies: {cf1: {uri: u}}"))


def test_that_a_virtual_fleet_loads_back(tmp_path: Path) -> None:
    text = virtual_fleet_text("generated:0", 4, flight=FlightSettings(speed_m_s=0.7))

    f = load_fleet(write(tmp_path, text))

    assert [d.uri for d in f.drones] == [f"udp://127.0.0.1:{19850 + i}" for i in range(4)]
    assert f.geofence == VIRTUAL_ARENA and f.flight == FlightSettings(speed_m_s=0.7)
    assert FleetFile.model_validate(yaml.safe_load(text)).to_yaml() == text  # writing is a fixed point


def test_that_unwritable_values_are_refused_by_the_writer() -> None:
    with pytest.raises(SwarmError, match=r"^fleet_yaml: flight.height_m: .*arena.z_max"):
        fleet_yaml([("cf1", 0.0, 0.0, 0.0)], ["u"], ArenaTransform(), FlightSettings(height_m=3.0))
    with pytest.raises(SwarmError, match="drone name"):
        fleet_yaml([("CF 1", 0.0, 0.0, 0.0)], ["u"], ArenaTransform())


# ---------------------------------------------------------------------------------------------- errors
@pytest.mark.parametrize(("text", "where"), [
    ("fileversion: 1\nbogus: 1\n" + ONE, "bogus: unknown key (known keys: fileversion, arena,"),
    ("fileversion: 1\narena: {x_mn: 0}\n" + ONE, "arena.x_mn: unknown key (known keys: x_min, x_max,"),
    ("fileversion: 1\nflight: {speed: 1}\n" + ONE, "flight.speed: unknown key"),
    ("fileversion: 1\nlink: {on_lost: hover}\n" + ONE, "link.on_lost: unknown key"),
    ("fileversion: 1\ncrazyflies: {cf1: {uri: x, yaw: 3}}", "crazyflies.cf1.yaw: unknown key (known keys: uri,"),
])
def test_that_an_unknown_key_is_named(tmp_path: Path, text: str, where: str) -> None:
    assert where in error_of(tmp_path, text)


@pytest.mark.parametrize(("text", "where"), [
    # wrong types
    ("fileversion: 1\nflight: {speed_m_s: fast}\n" + ONE,
     "flight.speed_m_s: Input should be a valid number, got 'fast'"),
    ("fileversion: 1\nflight: {height_m: '0.5'}\n" + ONE, "flight.height_m: Input should be a valid number"),
    ("fileversion: 1\narena: {z_max: true}\n" + ONE, "arena.z_max: Input should be a valid number, got True"),
    ("fileversion: 1\ntransform: {scale: .nan}\n" + ONE, "transform.scale: Input should be a finite number"),
    ("fileversion: 1\nlog_period_ms: 50.5\n" + ONE, "log_period_ms: Input should be a valid integer"),
    ("fileversion: 1\narena: 3\n" + ONE, "arena: Input should be a mapping, got 3"),
    ("fileversion: 1\ncrazyflies: {cf1: {uri: 7}}", "crazyflies.cf1.uri: Input should be a valid string, got 7"),
    ("fileversion: 1\ncrazyflies: {cf1: {initial_position: [0, 0, 0]}}", "crazyflies.cf1.uri: Field required"),
    ("fileversion: 1\ncrazyflies: {cf1: {uri: x, initial_position: [0, .inf, 0]}}",
     "crazyflies.cf1.initial_position[1]: Input should be a finite number"),
    ("fileversion: 1\ncrazyflies: {cf1: {uri: x, initial_position: [0, 0]}}",
     "crazyflies.cf1.initial_position[2]: too few items"),
    ("fileversion: 1\ntransform: {origin_m: 0}\n" + ONE, "transform.origin_m: Input should be a valid tuple"),
    # out of range
    ("fileversion: 1\nflight: {speed_m_s: -1}\n" + ONE, "flight.speed_m_s: Input should be greater than 0, got -1"),
    ("fileversion: 1\nflight: {yaw_rate_deg_s: 0}\n" + ONE, "flight.yaw_rate_deg_s: Input should be greater than 0"),
    ("fileversion: 1\nflight: {takeoff_s: -0.5}\n" + ONE, "flight.takeoff_s: Input should be greater than or equal"),
    ("fileversion: 1\nflight: {height_m: 1.8}\narena: {z_max: 1.5}\n" + ONE,
     "flight.height_m: Input should be at most arena.z_max (1.5), got 1.8"),
    ("fileversion: 1\nlog_period_ms: 5\n" + ONE, "log_period_ms: Input should be greater than or equal to 10, got 5"),
    ("fileversion: 1\nlog_period_ms: 2551\n" + ONE, "log_period_ms: Input should be less than or equal to 2550"),
    ("fileversion: 1\ntransform: {scale: 0}\n" + ONE, "transform.scale: Input should be greater than 0"),
    ("fileversion: 1\narena: {x_min: 0, x_max: 0.2}\n" + ONE, "arena: the geofence is smaller than its margins"),
    ("fileversion: 1\nbattery: {warn_v: 3.2, land_v: 3.3}\n" + ONE, "battery: land_v (3.3) must be below warn_v"),
    # policy, names, drones, version
    ("fileversion: 1\nlink: {on_loss: pray}\n" + ONE,
     "link.on_loss: Input should be 'hover' or 'emergency_stop_watchdog', got 'pray'"),
    ("fileversion: 1\ncrazyflies: {CF 1: {uri: x}}", "crazyflies.CF 1: invalid drone name 'CF 1'"),
    ("fileversion: 1\ncrazyflies: {7: {uri: x}}", "crazyflies.7: Input should be a valid string, got 7"),
    ("fileversion: 1\n", "crazyflies: no crazyflies listed"),
    ("fileversion: 1\ncrazyflies: {}", "crazyflies: no crazyflies listed"),
    ("fileversion: 2\n" + ONE, "fileversion: Input should be 1, got 2"),
    (ONE, "fileversion: Field required"),
    ("- 1\n", "expected a mapping at the top level"),
    ("[unclosed", "cannot read the fleet file: expected ',' or ']'"),
])
def test_that_a_bad_field_is_named(tmp_path: Path, text: str, where: str) -> None:
    assert where in error_of(tmp_path, text)


def test_that_only_the_first_of_several_errors_is_spelled_out(tmp_path: Path) -> None:
    msg = error_of(tmp_path, "fileversion: 1\nflight: {speed_m_s: -1, land_s: -1}\n" + ONE)

    assert msg.endswith("flight.speed_m_s: Input should be greater than 0, got -1 (and 1 more)")


# ---------------------------------------------------------------------------------------------- defaults
def test_that_the_flight_defaults_are_written_once() -> None:
    assert FlightSettings() == FlightSpec().settings()
    assert [f.name for f in fields(FlightSettings)] == list(FlightSpec.model_fields)
    assert FleetFile(fileversion=1, crazyflies={"cf1": {"uri": "u"}}).flight == FlightSpec.from_settings(
        FlightSettings())
