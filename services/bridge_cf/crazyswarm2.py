"""Crazyswarm2's `crazyflies.yaml`, as a lab has it, into the `Fleet` the radio bridge flies.

The layout read (Crazyswarm2's fileversion 1 to 3; the keys used here are the same in all three)::

    fileversion: 3                                  # optional
    robots:
      <name>: {enabled, uri, initial_position, type, firmware_params, ...}
    robot_types:
      <type>: {battery: {voltage_warning, voltage_critical}, firmware_params, connection, ...}
    all: {firmware_params, ...}
    marvel: {arena, transform, flight, link, battery, log_period_ms}   # ours, optional

What is used:

* Only robots with `enabled: true`, and only where their type's `connection` is `crazyflie` (Crazyswarm2's
  default). Crazyswarm2 uses `none` for a tracked object that is not a Crazyflie (a motion-capture marker, with no
  `uri`), and leaves such robots out; so does this loader, listing them in a note. Every robot's `type`, a
  disabled one's too, must name an entry of `robot_types`, as Crazyswarm2's server requires. Each flown robot's
  `uri` and `initial_position` are read; the initial yaw is 0, because Crazyswarm2
  has none. A name is made lower case (drone ids are `[a-z0-9_-]`), and a note says so.
* `robot_types.<type>.battery`: as in Crazyswarm2, where its chooser checks them before a flight, they are
  pre-flight levels of the idle voltage: below `voltage_critical` the drone does not take off, below
  `voltage_warning` the report says so. The in-flight thresholds (warn, land) are the fleet's, from
  `marvel.battery` or their defaults: a resting cell reads higher than one under the motors' load, so an idle
  level is no in-flight one.
* The `firmware_params` of `all`, of the robot's type and of the robot, merged in that order into
  `{"group.name": value}` per drone. The later one wins, as in Crazyswarm2's server. The bridge sets them after
  connecting.
* `marvel:` holds the sections that Crazyswarm2 does not have, with the same keys, defaults and checks as our own
  fleet file (`services.bridge_cf.fleet`). An unknown key there is an error. Without the section every default
  applies. Crazyswarm2's launch file hands the whole file to its server as ROS parameters, and the server reads
  only the keys it knows, so one file can serve both programs. In such a file, leave out a section you do not
  need rather than writing it empty: a bare `arena:` is a YAML null, and ROS 2 parameters have no null.

Nothing is dropped silently:

* Keys that Crazyswarm2 defines and marvel does not use get one `info` note each.
* Keys that neither program knows are named with their path in one `warning`. Crazyswarm2's optional keys vary
  across its versions, so this is not an error.
* Disabled robots get one `info` note.

A wrong value in a key that marvel uses is a one-line `SwarmError` naming the file and the path, as for our own
format.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import replace
from typing import Annotated, Any, ClassVar, TypeVar

from pydantic import BaseModel, ConfigDict, Field, Strict, ValidationError

from services.bridge_cf.fleet import (
    DroneSpec,
    Finite,
    FleetFile,
    FleetNote,
    LoadedFleet,
    Positive,
    describe_error,
)
from services.fleet.settings import ParamValue
from shared.bus.keys import check_id
from shared.errors import SwarmError

NEWEST_FILEVERSION = 3
"""The newest Crazyswarm2 `fileversion` this reader knows. A newer file is read the same way, with a warning."""

MISSION_SECTIONS = tuple(k for k in FleetFile.model_fields if k not in ("fileversion", "crazyflies"))
"""What `marvel:` may hold: our own fleet file's sections other than its version and drones."""

TOP_KEYS = ("fileversion", "robots", "robot_types", "all", "marvel")
"""Top-level keys read here."""
TOP_IGNORED = ("relative",)
"""Top-level keys that Crazyswarm2's server reads and marvel does not use."""

class _Cs2(BaseModel):
    """A Crazyswarm2 mapping. Keys not declared are kept (`model_extra`) so they can be reported. The keys in
    `IGNORED` are Crazyswarm2's own but are not used here."""

    model_config = ConfigDict(extra="allow", frozen=True)
    IGNORED: ClassVar[tuple[str, ...]] = ()


class Cs2Battery(_Cs2):
    """`robot_types.<type>.battery` [V]."""

    voltage_warning: Positive | None = None
    voltage_critical: Positive | None = None


class Cs2RobotType(_Cs2):
    """One entry of `robot_types`."""

    IGNORED: ClassVar[tuple[str, ...]] = ("big_quad", "firmware_logging", "reference_frame")
    battery: Cs2Battery | None = None
    firmware_params: Any = None
    connection: Annotated[str, Strict()] = "crazyflie"
    motion_capture: Any = None
    big_quad: Any = None
    firmware_logging: Any = None
    reference_frame: Any = None


class Cs2MotionCapture(_Cs2):
    """`robot_types.<type>.motion_capture`: whether the type's robots are tracked, and (for Crazyswarm2's own
    marker tracking) their marker and dynamics configurations in `motion_capture.yaml`."""

    IGNORED: ClassVar[tuple[str, ...]] = ("tracking",)
    enabled: Annotated[bool, Strict()] = True
    marker: Annotated[str, Strict()] | None = None
    dynamics: Annotated[str, Strict()] | None = None
    tracking: Any = None


class Cs2Robot(_Cs2):
    """One enabled entry of `robots` (a disabled one is not read beyond `enabled`)."""

    IGNORED: ClassVar[tuple[str, ...]] = ("firmware_logging", "reference_frame", "id")
    enabled: Annotated[bool, Strict()]
    uri: Annotated[str, Strict(), Field(min_length=1)]
    initial_position: tuple[Finite, Finite, Finite]
    type: Annotated[str, Strict()]
    firmware_params: Any = None
    firmware_logging: Any = None
    reference_frame: Any = None
    id: Any = None


class Cs2All(_Cs2):
    """`all`: settings for every robot."""

    IGNORED: ClassVar[tuple[str, ...]] = ("firmware_logging", "broadcasts", "reference_frame")
    firmware_params: Any = None
    firmware_logging: Any = None
    broadcasts: Any = None
    reference_frame: Any = None


class Cs2MocapParams(_Cs2):
    """The `ros__parameters` of Crazyswarm2's `motion_capture.yaml` (its `motion_capture_tracking` node)."""

    IGNORED: ClassVar[tuple[str, ...]] = ("topics", "mode", "rigid_bodies", "interface_ip", "port")
    type: Annotated[str, Strict()]
    hostname: Annotated[str, Strict(), Field(min_length=1)]
    marker_configurations: dict[str, Any] = Field(default_factory=dict)
    dynamics_configurations: dict[str, Any] = Field(default_factory=dict)
    topics: Any = None
    mode: Any = None
    rigid_bodies: Any = None
    interface_ip: Any = None
    port: Any = None


class _Report:
    """The loader's notes, collected while it reads."""

    def __init__(self) -> None:
        self.notes: list[FleetNote] = []
        self.unknown: list[str] = []

    def info(self, text: str) -> None:
        self.notes.append(FleetNote("info", text))

    def keys_of(self, section: _Cs2, path: str) -> None:
        """One `info` note per Crazyswarm2 key that is set and not used; unknown keys are collected."""
        for key in section.IGNORED:
            if key in section.model_fields_set:
                self.info(f"ignored: {path}.{key} (Crazyswarm2's, not used by marvel)")
        self.unknown += [f"{path}.{key}" for key in section.model_extra or {}]

    def done(self) -> tuple[FleetNote, ...]:
        if self.unknown:
            self.notes.append(FleetNote("warning", "unknown keys (neither Crazyswarm2's nor marvel's; not used): "
                                        + ", ".join(self.unknown)))
        return tuple(self.notes)


S = TypeVar("S", bound=_Cs2)


def _section(model: type[S], raw: object, where: str, path: str) -> S:
    """`raw` validated as `model`. Raises SwarmError naming `path` (None is an empty mapping)."""
    if raw is None:
        raw = {}
    if not isinstance(raw, dict):
        raise SwarmError(f"{where}: {path}: Input should be a mapping, got {raw!r}")
    try:
        return model.model_validate(raw)
    except ValidationError as e:
        raise SwarmError(describe_error(e, where, f"{path}.")) from None


def _param_value(value: object, where: str, path: str, report: _Report) -> ParamValue:
    """A firmware parameter's value: a number, or a bool (0 or 1). Text that is a number is taken as that
    number, with a note. PyYAML reads YAML 1.1, where `1e-3` (no dot) is text, and Crazyswarm2's samples
    write it that way."""
    if isinstance(value, bool):
        return int(value)
    if isinstance(value, int | float) and math.isfinite(value):
        return value
    if isinstance(value, str):
        try:
            number = float(value)
        except ValueError:
            pass
        else:
            if math.isfinite(number):
                report.info(f"{path}: {value!r} is text in YAML 1.1; taken as the number {number:g}")
                return number
    raise SwarmError(f"{where}: {path}: a firmware parameter must be a finite number or a bool, got {value!r}")


def firmware_params(raw: object, where: str, path: str, report: _Report) -> dict[str, ParamValue]:
    """`firmware_params` (group -> name -> value) as `{"group.name": value}`.

    Raises:
        SwarmError: not a mapping of groups to mappings of names to numbers (the message names the path).
    """
    if raw is None:
        return {}
    if not isinstance(raw, dict):
        raise SwarmError(f"{where}: {path}: Input should be a mapping of parameter groups, got {raw!r}")
    out: dict[str, ParamValue] = {}
    for group, names in raw.items():
        if not isinstance(group, str) or not group or "." in group:
            raise SwarmError(f"{where}: {path}: {group!r} is not a parameter group name")
        if not isinstance(names, dict):
            raise SwarmError(f"{where}: {path}.{group}: Input should be a mapping of parameter names to values, "
                             f"got {names!r}")
        for name, value in names.items():
            if not isinstance(name, str) or not name or "." in name:
                raise SwarmError(f"{where}: {path}.{group}: {name!r} is not a parameter name")
            out[f"{group}.{name}"] = _param_value(value, where, f"{path}.{group}.{name}", report)
    return out


def _drone_name(name: object, where: str, taken: Mapping[str, str], report: _Report) -> str:
    """The drone id of robot `name`: lower case (noted when that changes it), checked, and not already taken."""
    if not isinstance(name, str):
        raise SwarmError(f"{where}: robots.{name}: Input should be a valid string, got {name!r}")
    drone = name.lower()
    try:
        check_id(drone, "drone name")
    except SwarmError as e:
        raise SwarmError(f"{where}: robots.{name}: {e}") from None
    if drone in taken:
        raise SwarmError(f"{where}: robots.{taken[drone]} and robots.{name} would both be drone {drone!r}")
    if drone != name:
        report.info(f"robots.{name} flies as drone {drone!r} (drone names are lower case)")
    return drone


def _preflight(kind: Cs2RobotType, type_name: str, where: str) -> tuple[float | None, float | None]:
    """The drone's pre-flight levels (warn_v, min_v) from its type's battery, as Crazyswarm2 means them: checks of
    the idle voltage before take-off (None: no such check), checked: critical below warning."""
    b = kind.battery
    warn = b.voltage_warning if b else None
    low = b.voltage_critical if b else None
    if warn is not None and low is not None and low >= warn:
        raise SwarmError(f"{where}: robot_types.{type_name}.battery: voltage_critical {low:g} V must be below "
                         f"voltage_warning {warn:g} V")
    return warn, low


def _fileversion(raw: dict[str, Any], where: str) -> int | None:
    version = raw.get("fileversion")
    if version is not None and (isinstance(version, bool) or not isinstance(version, int) or version < 0):
        raise SwarmError(f"{where}: fileversion: Input should be a whole number, got {version!r}")
    return version


def _mission(raw: object, where: str) -> dict[str, Any]:
    """The `marvel:` section's mapping (its keys checked; values are checked by `FleetFile`)."""
    if raw is None:
        return {}
    if not isinstance(raw, dict):
        raise SwarmError(f"{where}: marvel: Input should be a mapping, got {raw!r}")
    for key in raw:
        if key not in MISSION_SECTIONS:
            raise SwarmError(f"{where}: marvel.{key}: unknown key (known keys: {', '.join(MISSION_SECTIONS)})")
    return raw


def _mocap_params(raw: object, where: str, report: _Report) -> Cs2MocapParams:
    """The node parameters of a parsed `motion_capture.yaml` (`/motion_capture_tracking: ros__parameters:`)."""
    if not isinstance(raw, dict):
        raise SwarmError(f"{where}: expected a mapping at the top level")
    nodes = {k: v for k, v in raw.items() if str(k).strip("/") == "motion_capture_tracking"}
    if len(nodes) != 1:
        raise SwarmError(f"{where}: no /motion_capture_tracking node (keys: {', '.join(map(str, raw)) or 'none'})")
    (node_key, node), = nodes.items()
    params = node.get("ros__parameters") if isinstance(node, dict) else None
    params = _section(Cs2MocapParams, params, where, f"{node_key}.ros__parameters")
    report.keys_of(params, "motion_capture.ros__parameters")
    return params


def _marker_points(params: Cs2MocapParams | None, marker: str | None) -> int | None:
    """The number of points of a marker configuration (None: not known)."""
    if params is None or marker is None:
        return None
    conf = params.marker_configurations.get(marker)
    points = conf.get("points") if isinstance(conf, dict) else None
    return len(points) if isinstance(points, dict) else None


def _max_speed(params: Cs2MocapParams | None, dynamics: set[str], where: str) -> float | None:
    """The largest speed any of these dynamics configurations allows (the norm of its `max_velocity`) [m/s]."""
    speeds = []
    for name in sorted(dynamics):
        conf = params.dynamics_configurations.get(name) if params is not None else None
        v = conf.get("max_velocity") if isinstance(conf, dict) else None
        if v is None:
            continue
        if not (isinstance(v, list) and len(v) == 3 and all(isinstance(x, int | float) and x > 0 for x in v)):
            raise SwarmError(f"{where}: dynamics_configurations.{name}.max_velocity: three positive numbers, got "
                             f"{v!r}")
        speeds.append(math.hypot(*v))
    return max(speeds) if speeds else None


def _mocap_section(own: object, params: Cs2MocapParams | None, tracked: dict[str, tuple[str, Cs2MotionCapture]],
                   where: str, mocap_where: str, report: _Report) -> dict[str, Any] | None:
    """Our `mocap` section for the fleet: system and host from `motion_capture.yaml`, a rigid body per tracked
    robot (named as the robot), position only where its marker configuration has fewer than 3 points, the
    jump limit from its dynamics; the rest (rates, thresholds, frame) from `marvel.mocap`."""
    section = dict(own) if isinstance(own, dict) else {}
    if own is not None and not isinstance(own, dict):
        raise SwarmError(f"{where}: marvel.mocap: Input should be a mapping, got {own!r}")
    if params is None and not section:
        if tracked:
            report.info("robot types enable motion_capture, but no motion_capture.yaml was given (and marvel.mocap "
                        "has no system): flown without motion capture")
        return None
    if params is not None:
        for key in ("system", "hostname", "tracked", "bodies", "position_only"):
            if key in section:
                raise SwarmError(f"{where}: marvel.mocap.{key}: given by {mocap_where} already")
        section["system"], section["hostname"] = params.type, params.hostname
        section["tracked"] = list(tracked)
        section["bodies"] = {drone: robot for drone, (robot, _) in tracked.items()}
        section["position_only"] = [d for d, (_, mc) in tracked.items() if (_marker_points(params, mc.marker) or 3) < 3]
        speed = _max_speed(params, {mc.dynamics for _, mc in tracked.values() if mc.dynamics}, mocap_where)
        if speed is not None and "max_speed_m_s" not in section:
            section["max_speed_m_s"] = round(speed, 3)
    return section


def from_crazyswarm2(raw: dict[str, Any], where: str, mocap_raw: object = None,
                     mocap_where: str = "motion_capture.yaml") -> LoadedFleet:
    """The fleet of a parsed Crazyswarm2 `crazyflies.yaml` (see the module docstring for what is read).

    Args:
        raw: The parsed file (a mapping with `robots`).
        where: The file, for messages.
        mocap_raw: The parsed `motion_capture.yaml` beside it (None: none).
        mocap_where: That file, for messages.

    Raises:
        SwarmError: a value marvel uses is wrong, no robot is enabled, or a robot names a type `robot_types`
            lacks (one line: the file, the path, what is wrong).
    """
    report = _Report()
    mocap_params = _mocap_params(mocap_raw, mocap_where, report) if mocap_raw is not None else None
    version = _fileversion(raw, where)
    if version is not None and version > NEWEST_FILEVERSION:
        report.notes.append(FleetNote("warning", f"fileversion {version} is newer than {NEWEST_FILEVERSION}, the "
                                                 f"newest this reader knows; read as {NEWEST_FILEVERSION}"))
    for key in raw:
        if key in TOP_IGNORED:
            report.info(f"ignored: {key} (Crazyswarm2's, not used by marvel)")
        elif key not in TOP_KEYS:
            report.unknown.append(str(key))
    robots = raw.get("robots")
    if not isinstance(robots, dict) or not robots:
        raise SwarmError(f"{where}: robots: no robots listed" if not robots
                         else f"{where}: robots: Input should be a mapping, got {robots!r}")
    types_raw = raw.get("robot_types") or {}
    if not isinstance(types_raw, dict):
        raise SwarmError(f"{where}: robot_types: Input should be a mapping, got {types_raw!r}")
    every = _section(Cs2All, raw.get("all"), where, "all")
    report.keys_of(every, "all")
    all_params = firmware_params(every.firmware_params, where, "all.firmware_params", report)

    kinds: dict[str, Cs2RobotType] = {}
    type_params: dict[str, dict[str, ParamValue]] = {}
    disabled: list[str] = []
    drones: dict[str, DroneSpec] = {}
    extras: dict[str, tuple[str, dict[str, ParamValue]]] = {}  # drone -> (its type, its merged parameters)
    taken: dict[str, str] = {}
    radioless: list[str] = []
    mocaps: dict[str, Cs2MotionCapture] = {}
    tracked: dict[str, tuple[str, Cs2MotionCapture]] = {}  # drone -> (its robot's name, its type's mocap block)
    for name, entry in robots.items():
        path = f"robots.{name}"
        if not isinstance(entry, dict):
            raise SwarmError(f"{where}: {path}: Input should be a mapping, got {entry!r}")
        enabled = entry.get("enabled")
        if not isinstance(enabled, bool):
            why = "Field required" if enabled is None else f"Input should be a valid boolean, got {enabled!r}"
            raise SwarmError(f"{where}: {path}.enabled: {why}")
        # every robot's type is looked up, a disabled one's too, as Crazyswarm2's server does
        type_name = entry.get("type")
        if not isinstance(type_name, str) or type_name not in types_raw:
            known = ", ".join(map(str, types_raw)) or "none"
            why = "Field required" if type_name is None else f"unknown robot type {type_name!r}"
            raise SwarmError(f"{where}: {path}.type: {why} (robot_types: {known})")
        if type_name not in kinds:
            tpath = f"robot_types.{type_name}"
            kind = kinds[type_name] = _section(Cs2RobotType, types_raw[type_name], where, tpath)
            report.keys_of(kind, tpath)
            if kind.battery is not None:
                report.keys_of(kind.battery, f"{tpath}.battery")
            if kind.motion_capture is not None:
                mocaps[type_name] = _section(Cs2MotionCapture, kind.motion_capture, where, f"{tpath}.motion_capture")
                report.keys_of(mocaps[type_name], f"{tpath}.motion_capture")
            type_params[type_name] = firmware_params(kind.firmware_params, where, f"{tpath}.firmware_params", report)
            if kind.connection not in ("crazyflie", "none"):
                report.unknown.append(f"{tpath}.connection: {kind.connection!r}")
        if not enabled:
            disabled.append(str(name))
            continue
        connection = kinds[type_name].connection
        if connection != "crazyflie":  # no radio to fly it by (a motion-capture marker, say): Crazyswarm2 skips it
            radioless.append(f"{name} ({connection})")
            continue
        robot = _section(Cs2Robot, entry, where, path)
        report.keys_of(robot, path)
        drone = _drone_name(name, where, taken, report)
        taken[drone] = str(name)
        params = {**all_params, **type_params[robot.type],
                  **firmware_params(robot.firmware_params, where, f"{path}.firmware_params", report)}
        drones[drone] = DroneSpec(uri=robot.uri, initial_position=robot.initial_position)
        extras[drone] = (robot.type, params)
        mc = mocaps.get(robot.type)
        if mc is not None and mc.enabled:
            tracked[drone] = (str(name), mc)
    if disabled:
        report.info(f"disabled, not flown: {', '.join(disabled)}")
    if radioless:
        report.info(f"no Crazyflie radio (their type's connection), not flown: {', '.join(radioless)}")
    unused = [str(t) for t in types_raw if t not in kinds]
    if unused:
        report.info(f"robot types no robot uses (not read): {', '.join(unused)}")
    if not drones:
        raise SwarmError(f"{where}: robots: no enabled Crazyflie (enabled: true, its type's connection crazyflie)")

    mission = _mission(raw.get("marvel"), where)
    mocap = _mocap_section(mission.pop("mocap", None), mocap_params, tracked, where, mocap_where, report)
    if mocap is not None:
        mission["mocap"] = mocap
    spec = FleetFile.checked({"fileversion": 1, **mission, "crazyflies": drones}, where, "marvel.")
    fleet = spec.to_fleet()
    entries = []
    for d in fleet.drones:
        type_name, params = extras[d.name]
        warn, low = _preflight(kinds[type_name], type_name, where)
        entries.append(replace(d, preflight_warn_v=warn, preflight_min_v=low, firmware_params=params))
    return LoadedFleet(replace(fleet, drones=tuple(entries)), "crazyswarm2", version, report.done())
