"""The fleet file (`deploy/crazyflies.yaml`, fileversion 1): radios, arena, map <-> arena transform, flight
envelope, link-loss policy, battery thresholds, motion capture.

One pydantic model, `FleetFile`, describes the file; it both reads it (`load_fleet`, into the typed `Fleet` the
bridge flies) and writes it (`FleetFile.to_yaml`, used by `placement.fleet_yaml`), so a written file always loads.
Its defaults are taken from `Geofence`, `ArenaTransform`, `FlightSettings` and `Fleet` (written once, there). An
unknown key, a wrong type or an out-of-range value is a `SwarmError` of one line naming the file and the field path.

`read_fleet` (and `load_fleet`) also read Crazyswarm2's own `crazyflies.yaml` as it is, told apart by its
`robots:` key (`services.bridge_cf.crazyswarm2`); `read_fleet` returns the loader's notes with the fleet.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Annotated, Any, Literal, Self

import yaml
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, Strict, ValidationError, model_validator

from services.fleet.fsm import FlightSettings
from services.fleet.mocap import MocapFrame, MocapSettings, MocapSystem
from services.fleet.safety import Geofence
from services.fleet.settings import DroneEntry, Fleet
from services.fleet.transform import ArenaTransform
from shared.bus.keys import check_id
from shared.errors import SwarmError

FILE_VERSION: Literal[1] = 1
FleetFormat = Literal["marvel", "crazyswarm2"]


Finite = Annotated[float, Strict(), Field(allow_inf_nan=False)]
"""A finite number (an int is taken as a float; a bool, a string, NaN or an infinity is refused)."""
Positive = Annotated[Finite, Field(gt=0)]
NonNegative = Annotated[Finite, Field(ge=0)]
OnLoss = Literal["hover", "emergency_stop_watchdog"]


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ArenaSpec(_Section):
    """`arena`: the geofence box [m, arena frame]; defaults and the margin rule are `Geofence`'s."""

    x_min: Finite = Geofence.x_min
    x_max: Finite = Geofence.x_max
    y_min: Finite = Geofence.y_min
    y_max: Finite = Geofence.y_max
    z_max: Positive = Geofence.z_max
    margin_m: NonNegative = Geofence.margin_m

    @model_validator(mode="after")
    def _fits_its_margins(self) -> Self:
        self.geofence()  # Geofence checks the box against its margins (a ValueError pydantic reports)
        return self

    @classmethod
    def from_geofence(cls, fence: Geofence) -> Self:
        """The section of a geofence (its `tolerance_m` is not part of the file)."""
        return cls(**{k: getattr(fence, k) for k in cls.model_fields})

    def geofence(self) -> Geofence:
        """The typed geofence."""
        return Geofence(**self.model_dump())


class TransformSpec(_Section):
    """`transform`: map frame -> arena frame; defaults are `ArenaTransform`'s."""

    scale: Positive = ArenaTransform.scale
    origin_m: tuple[Finite, Finite] = ArenaTransform.origin_m
    yaw_offset_deg: Finite = ArenaTransform.yaw_offset_deg

    def arena_transform(self) -> ArenaTransform:
        """The typed transform."""
        return ArenaTransform(self.scale, self.origin_m, self.yaw_offset_deg)


class FlightSpec(_Section):
    """`flight`: the flight envelope; fields and defaults are `FlightSettings`'s (`height_m` is checked against
    `arena.z_max` by `FleetFile`)."""

    height_m: Positive = FlightSettings.height_m
    speed_m_s: Positive = FlightSettings.speed_m_s
    yaw_rate_deg_s: Positive = FlightSettings.yaw_rate_deg_s
    takeoff_s: NonNegative = FlightSettings.takeoff_s
    land_s: NonNegative = FlightSettings.land_s
    min_goto_s: NonNegative = FlightSettings.min_goto_s

    @classmethod
    def from_settings(cls, settings: FlightSettings) -> Self:
        """The section of typed flight settings."""
        return cls(**asdict(settings))

    def settings(self) -> FlightSettings:
        """The typed flight settings."""
        return FlightSettings(**self.model_dump())


class LinkSpec(_Section):
    """`link`: telemetry timeout [s] and link-loss policy (see `Fleet.on_link_loss`); defaults are `Fleet`'s."""

    telemetry_timeout_s: Positive = Fleet.telemetry_timeout_s
    on_loss: OnLoss = Fleet.on_link_loss


class BatterySpec(_Section):
    """`battery`: warning and landing voltages [V]; defaults are `Fleet`'s."""

    warn_v: Positive = Fleet.battery_warn_v
    land_v: Positive = Fleet.battery_land_v

    @model_validator(mode="after")
    def _land_below_warn(self) -> Self:
        if self.land_v >= self.warn_v:
            raise ValueError(f"land_v ({self.land_v:g}) must be below warn_v ({self.warn_v:g})")
        return self


class MocapFrameSpec(_Section):
    """`mocap.frame`: where the mocap frame lies in the arena; defaults are `MocapFrame`'s."""

    yaw_deg: Finite = MocapFrame.yaw_deg
    offset_m: tuple[Finite, Finite, Finite] = MocapFrame.offset_m


class MocapSpec(_Section):
    """`mocap`: the motion-capture system the bridge reads (see `MocapSettings`; defaults are its). The drones in
    `tracked` (default: every drone) are tracked, each by a rigid body named as the drone unless `bodies` says
    otherwise."""

    system: MocapSystem
    hostname: Annotated[str, Strict(), Field(min_length=1)]
    tracked: tuple[str, ...] | None = None
    bodies: dict[str, Annotated[str, Strict(), Field(min_length=1)]] = Field(default_factory=dict)
    position_only: tuple[str, ...] = ()
    rate_hz: Annotated[Finite, Field(gt=0, le=200)] = MocapSettings.rate_hz
    lost_s: Positive = MocapSettings.lost_s
    max_speed_m_s: Positive = MocapSettings.max_speed_m_s
    system_lost_s: Positive = MocapSettings.system_lost_s
    frame: MocapFrameSpec = Field(default_factory=MocapFrameSpec)
    pos_std_m: Positive = MocapSettings.pos_std_m
    quat_std_rad: Positive = MocapSettings.quat_std_rad

    def settings(self, drones: tuple[str, ...]) -> MocapSettings:
        """The typed settings for a fleet of these drones."""
        tracked = drones if self.tracked is None else tuple(d for d in drones if d in self.tracked)
        return MocapSettings(system=self.system, hostname=self.hostname,
                             bodies={d: self.bodies.get(d, d) for d in tracked},
                             position_only=frozenset(self.position_only), rate_hz=self.rate_hz, lost_s=self.lost_s,
                             max_speed_m_s=self.max_speed_m_s, system_lost_s=self.system_lost_s,
                             frame=MocapFrame(self.frame.yaw_deg, self.frame.offset_m), pos_std_m=self.pos_std_m,
                             quat_std_rad=self.quat_std_rad)


class DroneSpec(_Section):
    """One entry of `crazyflies`: the radio URI and the take-off pose [m, deg, arena frame]."""

    uri: Annotated[str, Strict(), Field(min_length=1)]
    initial_position: tuple[Finite, Finite, Finite] = (0.0, 0.0, 0.0)
    initial_yaw_deg: Finite = DroneEntry.initial_yaw_deg


def _drone_name(name: str) -> str:
    try:
        return check_id(name, "drone name")
    except SwarmError as e:
        raise ValueError(str(e)) from e


def _some_drones(drones: dict[str, DroneSpec]) -> dict[str, DroneSpec]:
    if not drones:
        raise ValueError("no crazyflies listed")
    return drones


DroneName = Annotated[str, Strict(), AfterValidator(_drone_name)]
_SECTIONS = ("arena", "transform", "flight", "link", "battery", "mocap", "crazyflies")


class FleetFile(_Section):
    """The fleet file, fileversion 1: read by `load_fleet`, written by `placement.fleet_yaml` (`to_yaml`).

    An absent or empty section takes its defaults; `crazyflies` maps drone names (`check_id`) to their entries.
    """

    fileversion: Literal[1]
    arena: ArenaSpec = Field(default_factory=ArenaSpec)
    transform: TransformSpec = Field(default_factory=TransformSpec)
    flight: FlightSpec = Field(default_factory=FlightSpec)
    link: LinkSpec = Field(default_factory=LinkSpec)
    battery: BatterySpec = Field(default_factory=BatterySpec)
    log_period_ms: Annotated[int, Strict(), Field(ge=10, le=2550)] = Fleet.log_period_ms
    mocap: MocapSpec | None = None
    crazyflies: Annotated[dict[DroneName, DroneSpec], AfterValidator(_some_drones)] = Field(
        default_factory=dict, validate_default=True)

    @model_validator(mode="before")
    @classmethod
    def _empty_sections(cls, data: Any) -> Any:
        # `arena:` with nothing under it (all commented out) means the defaults, as `arena: {}` does
        if isinstance(data, dict):
            return {k: v for k, v in data.items() if not (k in _SECTIONS and v is None)}
        return data

    @model_validator(mode="after")
    def _under_the_ceiling(self) -> Self:
        if self.flight.height_m > self.arena.z_max:
            raise ValueError(f"flight.height_m: Input should be at most arena.z_max ({self.arena.z_max:g}), "
                             f"got {self.flight.height_m:g}")
        return self

    @model_validator(mode="after")
    def _mocap_of_its_drones(self) -> Self:
        if self.mocap is not None:
            named = (*(self.mocap.tracked or ()), *self.mocap.bodies, *self.mocap.position_only)
            strangers = [d for d in named if d not in self.crazyflies]
            if strangers:
                raise ValueError(f"mocap: {', '.join(map(str, strangers))} not in crazyflies")
        return self

    @classmethod
    def checked(cls, data: object, where: str, prefix: str = "") -> Self:
        """Validate a mapping (a parsed file, or sections built in code).

        Args:
            data: The mapping.
            where: The file (or caller) an error names first.
            prefix: Put before every field path an error names (`marvel.` for the section of a Crazyswarm2 file).

        Raises:
            SwarmError: one line: `where`, the path of the first bad field and what is wrong with it.
        """
        if not isinstance(data, dict):
            raise SwarmError(f"{where}: expected a mapping at the top level")
        try:
            return cls.model_validate(data)
        except ValidationError as e:
            raise SwarmError(describe_error(e, where, prefix)) from None

    @classmethod
    def load(cls, path: str | Path) -> Self:
        """Read and validate a fleet file.

        Raises:
            SwarmError: an unreadable file, or an invalid field (the message names the file and the field path).
        """
        p = Path(path)
        return cls.checked(read_yaml(p), str(p))

    def to_yaml(self) -> str:
        """The file text (yaml.safe_dump): every field written, in the model's order (no `mocap` without one)."""
        data = self.model_dump(mode="json")
        if data.get("mocap") is None:
            data.pop("mocap", None)
        return yaml.safe_dump(data, sort_keys=False, default_flow_style=None, width=200)

    def to_fleet(self) -> Fleet:
        """The typed fleet the bridge flies."""
        drones = tuple(DroneEntry(name, d.uri, d.initial_position, d.initial_yaw_deg)
                       for name, d in self.crazyflies.items())
        mocap = None if self.mocap is None else self.mocap.settings(tuple(self.crazyflies))
        return Fleet(drones=drones, geofence=self.arena.geofence(), transform=self.transform.arena_transform(),
                     flight=self.flight.settings(), battery_warn_v=self.battery.warn_v,
                     battery_land_v=self.battery.land_v, telemetry_timeout_s=self.link.telemetry_timeout_s,
                     on_link_loss=self.link.on_loss, log_period_ms=self.log_period_ms, mocap=mocap)


def _known_keys(loc: tuple[int | str, ...]) -> list[str]:
    """The keys allowed where the unknown key at `loc` stands."""
    model: type[BaseModel] = FleetFile
    parts = list(loc[:-1])
    while parts:
        head = parts.pop(0)
        if model is FleetFile and head == "crazyflies":
            if not parts:
                return []
            parts.pop(0)
            model = DroneSpec
            continue
        field = model.model_fields.get(str(head))
        ann = field.annotation if field else None
        if not (isinstance(ann, type) and issubclass(ann, BaseModel)):
            return []
        model = ann
    return list(model.model_fields)


def describe_error(err: ValidationError, where: str, prefix: str = "") -> str:
    """One line for the first error: `where: prefix.field.path: what is wrong, got VALUE`."""
    first = err.errors()[0]
    loc = first["loc"]
    # a list index is [i]; a mapping key (a drone name, even a number) is .name
    joined = "".join(f"[{part}]" if isinstance(part, int) and loc[i + 1:i + 2] != ("[key]",) else f".{part}"
                     for i, part in enumerate(loc) if part != "[key]").lstrip(".")
    path = prefix + joined if joined else ""
    kind, value = first["type"], first["input"]
    if kind == "value_error":
        # a whole-file check (`_under_the_ceiling`) has no path of its own: its message starts with the field's
        msg = str(first["ctx"]["error"]) if joined else prefix + str(first["ctx"]["error"])
    elif kind == "extra_forbidden":
        known = _known_keys(loc)
        msg = "unknown key" + (f" (known keys: {', '.join(known)})" if known else "")
    elif kind == "missing":
        msg = "too few items" if loc and isinstance(loc[-1], int) else first["msg"]
    else:
        msg = "Input should be a mapping" if kind == "model_type" else first["msg"]
        if not isinstance(value, dict | list):
            msg += f", got {value!r}"
    more = err.error_count() - 1
    return f"{where}: {path + ': ' if path else ''}{msg}" + (f" (and {more} more)" if more else "")


def read_yaml(path: Path) -> object:
    """The parsed YAML of a fleet file.

    Raises:
        SwarmError: the file cannot be read or is no YAML (one line: the file, the problem, line and column).
    """
    try:
        return yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as e:
        mark = getattr(e, "problem_mark", None)
        why = (f"{getattr(e, 'problem', None) or e} at line {mark.line + 1}, column {mark.column + 1}" if mark
               else " ".join(str(e).split()))
        raise SwarmError(f"{path}: cannot read the fleet file: {why}") from e


@dataclass(frozen=True)
class FleetNote:
    """A remark of the loader, for the bridge's log and `marvel fleet check`.

    Attributes:
        level: `info` (a key read but not used, a robot left out, a name changed) or `warning` (a key neither
            format knows, a newer file version).
        text: One line, naming the key's path where there is one.
    """

    level: Literal["info", "warning"]
    text: str


@dataclass(frozen=True)
class LoadedFleet:
    """A fleet file as read: the fleet, the file's format and version, and the loader's notes."""

    fleet: Fleet
    format: FleetFormat
    fileversion: int | None
    notes: tuple[FleetNote, ...] = ()


MOCAP_FILE = "motion_capture.yaml"
"""Crazyswarm2's motion-capture file, read when it lies beside a Crazyswarm2 `crazyflies.yaml` (its config folder)."""


def read_fleet(path: str | Path, mocap_path: str | Path | None = None) -> LoadedFleet:
    """Read a fleet file of either format: Crazyswarm2's `crazyflies.yaml` (it has `robots:`;
    `services.bridge_cf.crazyswarm2`), with its `motion_capture.yaml` (`mocap_path`, or the one beside it), or our
    own (fileversion 1, `crazyflies:`, motion capture in its `mocap` section).

    Raises:
        SwarmError: an unreadable file, an invalid field (the message names the file and the field path), or a
            `mocap_path` with a fleet file of our own format.
    """
    p = Path(path)
    raw = read_yaml(p)
    if isinstance(raw, dict) and "robots" in raw:
        from services.bridge_cf.crazyswarm2 import from_crazyswarm2

        beside = p.parent / MOCAP_FILE
        m = Path(mocap_path) if mocap_path is not None else beside if beside.is_file() else None
        loaded = from_crazyswarm2(raw, str(p), None if m is None else read_yaml(m), str(m))
        if m is not None and mocap_path is None:
            loaded = replace(loaded, notes=(FleetNote("info", f"motion capture read from {m} (beside the file)"),
                                            *loaded.notes))
        return loaded
    if mocap_path is not None:
        raise SwarmError(f"{p}: a fleet file of our own format holds its motion capture in its mocap section; "
                         f"{mocap_path} is for a Crazyswarm2 crazyflies.yaml")
    return LoadedFleet(FleetFile.checked(raw, str(p)).to_fleet(), "marvel", FILE_VERSION)


def load_fleet(path: str | Path) -> Fleet:
    """Read and validate a fleet file of either format (`read_fleet`) into the typed `Fleet`.

    Raises:
        SwarmError: an unreadable file, or an invalid field (the message names the file and the field path).
    """
    return read_fleet(path).fleet
