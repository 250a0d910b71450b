"""CRTP as cflib 0.1.34 speaks it, and the firmware services of a virtual Crazyflie behind it (no sockets).

Wire: one CRTP packet per UDP datagram (cflib/crtp/udpdriver.py): byte 0 is the header
`port << 4 | 0b1100 | channel` (bits 2-3 are the legacy bits cflib always sets; cflib ignores them on receive),
bytes 1.. the payload, at most 30 bytes.

`CrtpFirmware.handle(datagram)` answers one incoming datagram with the datagrams the firmware would send back;
`CrtpFirmware.due_log_packets()` yields the log-data datagrams whose period has come. Every malformed or unknown
packet is counted (see `Counters`) and answered with nothing; it never raises.

Services (formats checked against cflib 0.1.34):

* LINKCTRL (15): ch 0 echo (the latency pings), ch 1 source ("Bitcraze Crazyflie" magic), ch 2 sink, the
  0xFF null probe of `UdpDriver.scan_interface` (answered with a null packet).
* PLATFORM (13): ch 1 protocol version (12: cflib then uses the supervisor port) and firmware version string;
  ch 0 legacy arming / crash recovery.
* LOG (5): TOC v1/v2 (info: count + CRC32, items: type byte + "group\\0name\\0"); control channel CREATE_BLOCK_V2,
  APPEND_BLOCK_V2, (v1) CREATE/APPEND, START (period in 10 ms units), STOP, DELETE, RESET; data on ch 2:
  block id, 3-byte little-endian timestamp [ms], the values packed in each operation's fetch type.
* MEM (4): zero memories; reads/writes of an unknown memory fail with a status byte.
* PARAM (2): TOC v1/v2, reads (v2 reply: id, status, value), writes (reply echoes id + stored value), misc
  set-by-name, extended type, default value, persistent-store queries (no parameter is persistent).
* SETPOINT_HL (8): SET_GROUP_MASK, TAKEOFF(_2), LAND(_2), STOP, GO_TO(_2); yaw in radians, durations in seconds.
* SUPERVISOR (9): ch 1 ARM_SYSTEM (reply 0x81, success, is_armed), RECOVER_SYSTEM, EMERGENCY_STOP,
  EMERGENCY_STOP_WATCHDOG; ch 0 GET_STATE_BITFIELD (reply 0x8C + uint16 little-endian).
* LOCALIZATION (6): ch 0 external position (3 floats, cflib's `send_extpos`); ch 1 EXT_POSE (8: position and
  quaternion, `send_extpose`), legacy EMERGENCY_STOP (3) / EMERGENCY_STOP_WATCHDOG (4); everything else ignored.
  External poses go to the vehicle's estimator (`Vehicle.external_pose`) and are counted (`extposes`).
* COMMANDER (3) / COMMANDER_GENERIC (7): a zero-thrust RPYT setpoint (cflib's `close_link` sends one) or a
  generic STOP setpoint stops the motors (`Vehicle.cut_motors`); other setpoints and CONSOLE (0) are ignored.
"""

from __future__ import annotations

import math
import struct
import threading
import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass, fields
from enum import IntEnum

from services.fleet.vehicle import Pose, Vehicle, VehicleState

PROTOCOL_VERSION = 12
FIRMWARE_VERSION = "2025.02+virtual"
MAX_PAYLOAD = 30
RESERVED_BITS = 0x0C
NULL_HEADER = 0xFF
EXT_POSE = 8
"""The localization generic channel's external-pose packet type (cflib's `Localization.EXT_POSE`)."""
SOURCE_MAGIC = b"Bitcraze Crazyflie"

# errno values as the firmware sends them (cflib decodes them with Python's errno, equal on Linux)
ENOENT, E2BIG, ENOEXEC, ENOMEM, EEXIST = 2, 7, 8, 12, 17


class Port(IntEnum):
    """CRTP ports (cflib.crtp.crtpstack.CRTPPort)."""

    CONSOLE = 0x0
    PARAM = 0x2
    COMMANDER = 0x3
    MEM = 0x4
    LOG = 0x5
    LOCALIZATION = 0x6
    COMMANDER_GENERIC = 0x7
    SETPOINT_HL = 0x8
    SUPERVISOR = 0x9
    PLATFORM = 0xD
    LINKCTRL = 0xF


class MalformedPacket(ValueError):
    """A packet too short, too long, or with values that do not decode."""


class UnknownPacket(LookupError):
    """A port, channel or command this firmware does not implement."""


def make_header(port: int, channel: int) -> int:
    """The CRTP header byte as cflib builds it (with the two legacy bits set)."""
    return (port & 0x0F) << 4 | RESERVED_BITS | (channel & 0x03)


def parse_header(header: int) -> tuple[int, int]:
    """(port, channel) of a header byte."""
    return (header & 0xF0) >> 4, header & 0x03


def datagram(port: int, channel: int, payload: bytes = b"") -> bytes:
    """One CRTP packet as one UDP datagram."""
    if len(payload) > MAX_PAYLOAD:
        raise ValueError(f"CRTP payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}")
    return bytes([make_header(port, channel)]) + bytes(payload)


# ---------------------------------------------------------------------------------------------- types and TOCs
LOG_TYPES: dict[int, str] = {0x01: "<B", 0x02: "<H", 0x03: "<I", 0x04: "<b", 0x05: "<h", 0x06: "<i",
                             0x07: "<f", 0x08: "<e"}
"""Log type id -> struct format (cflib.crazyflie.log.LogTocElement.types)."""
LOG_UINT8, LOG_UINT16, LOG_INT8, LOG_FLOAT = 0x01, 0x02, 0x04, 0x07

PARAM_TYPES: dict[int, str] = {0x08: "<B", 0x09: "<H", 0x0A: "<I", 0x0B: "<Q", 0x00: "<b", 0x01: "<h",
                               0x02: "<i", 0x03: "<q", 0x05: "<e", 0x06: "<f", 0x07: "<d"}
"""Param type id (low nibble of the TOC type byte) -> struct format (cflib ParamTocElement.types)."""
PARAM_UINT8, PARAM_FLOAT = 0x08, 0x06
PARAM_READ_ONLY = 0x40

LOG_MAX_PAYLOAD = 26
LOG_MAX_BLOCKS = 16
LOG_MAX_OPS = 128


def pack_value(fmt: str, value: float) -> bytes:
    """`value` packed as `fmt`; integers are rounded and clamped to the type's range, NaN to 0."""
    if fmt in ("<f", "<e", "<d"):
        v = float(value)
        if fmt == "<e" and math.isfinite(v):
            v = max(-65504.0, min(65504.0, v))
        return struct.pack(fmt, v)
    bits = struct.calcsize(fmt) * 8
    lo, hi = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if fmt[1].islower() else (0, (1 << bits) - 1)
    v = float(value)
    n = 0 if not math.isfinite(v) else round(v)
    return struct.pack(fmt, max(lo, min(hi, n)))


def unpack_value(fmt: str, raw: bytes) -> float:
    """The value of `raw`, which must be exactly the size of `fmt`."""
    if len(raw) != struct.calcsize(fmt):
        raise MalformedPacket(f"value of {len(raw)} bytes for type {fmt}")
    return struct.unpack(fmt, raw)[0]


def toc_item(type_byte: int, group: str, name: str) -> bytes:
    """The TOC item body: type byte, then `group\\0name\\0`."""
    return bytes([type_byte]) + group.encode("ascii") + b"\0" + name.encode("ascii") + b"\0"


def toc_crc(kind: str, items: list[bytes]) -> int:
    """A stable CRC32 of a TOC (cflib caches TOCs by this value, log and param in one folder, hence `kind`)."""
    return zlib.crc32(kind.encode("ascii") + b"".join(items)) & 0xFFFFFFFF


@dataclass(frozen=True)
class LogVariable:
    """One log TOC entry: its firmware type and how to read it from a vehicle snapshot."""

    group: str
    name: str
    type_id: int
    read: Callable[[VehicleState], float]

    @property
    def complete_name(self) -> str:
        """`group.name`."""
        return f"{self.group}.{self.name}"


@dataclass(frozen=True)
class ParamSpec:
    """One parameter TOC entry."""

    group: str
    name: str
    type_id: int
    default: float
    read_only: bool = False

    @property
    def complete_name(self) -> str:
        """`group.name`."""
        return f"{self.group}.{self.name}"

    @property
    def fmt(self) -> str:
        """The struct format of the value."""
        return PARAM_TYPES[self.type_id]


def supervisor_bitfield(s: VehicleState) -> int:
    """The supervisor state bits as cflib.crazyflie.supervisor decodes them (also the `supervisor.info` log)."""
    bits = {0: s.can_be_armed, 1: s.armed, 3: s.can_fly, 4: s.flying, 6: s.locked, 8: s.hl_active,
            9: s.hl_finished, 10: s.hl_disabled}
    return sum(1 << b for b, on in bits.items() if on)


LOG_VARIABLES: tuple[LogVariable, ...] = (
    LogVariable("stateEstimate", "x", LOG_FLOAT, lambda s: s.pose.x_m),
    LogVariable("stateEstimate", "y", LOG_FLOAT, lambda s: s.pose.y_m),
    LogVariable("stateEstimate", "z", LOG_FLOAT, lambda s: s.pose.z_m),
    LogVariable("stateEstimate", "yaw", LOG_FLOAT, lambda s: s.pose.yaw_deg),
    LogVariable("stateEstimate", "roll", LOG_FLOAT, lambda s: 0.0),
    LogVariable("stateEstimate", "pitch", LOG_FLOAT, lambda s: 0.0),
    LogVariable("stateEstimate", "vx", LOG_FLOAT, lambda s: s.vx_m_s),
    LogVariable("stateEstimate", "vy", LOG_FLOAT, lambda s: s.vy_m_s),
    LogVariable("stateEstimate", "vz", LOG_FLOAT, lambda s: s.vz_m_s),
    LogVariable("pm", "vbat", LOG_FLOAT, lambda s: s.vbat_v),
    LogVariable("pm", "state", LOG_INT8, lambda s: 3 if s.low_power else 0),  # 0 battery, 3 low power
    LogVariable("pm", "batteryLevel", LOG_UINT8, lambda s: s.battery_level_pct),
    LogVariable("supervisor", "info", LOG_UINT16, supervisor_bitfield),
)
"""The log TOC, in TOC order (yaw in degrees, vbat in volts, like the firmware)."""


def default_params(initial: Pose) -> tuple[ParamSpec, ...]:
    """The parameter TOC (as in firmware 2024-25, plus the deprecated `commander.enHighLevel` that older firmware
    still has); the Kalman initial pose defaults to the vehicle's initial pose (initialYaw in rad) and is stored
    only."""
    return (
        ParamSpec("commander", "enHighLevel", PARAM_UINT8, 0),
        ParamSpec("stabilizer", "estimator", PARAM_UINT8, 2),
        ParamSpec("stabilizer", "controller", PARAM_UINT8, 1),
        ParamSpec("kalman", "resetEstimation", PARAM_UINT8, 0),
        ParamSpec("kalman", "initialX", PARAM_FLOAT, initial.x_m),
        ParamSpec("kalman", "initialY", PARAM_FLOAT, initial.y_m),
        ParamSpec("kalman", "initialZ", PARAM_FLOAT, initial.z_m),
        ParamSpec("kalman", "initialYaw", PARAM_FLOAT, math.radians(initial.yaw_deg)),
        ParamSpec("supervisor", "tmblChckEn", PARAM_UINT8, 1),
        ParamSpec("firmware", "revision0", 0x0A, 0x0000_5EED, read_only=True),
    )


# ---------------------------------------------------------------------------------------------- HL commands
@dataclass(frozen=True)
class HlCommand:
    """A decoded high-level-commander packet (yaw in radians as on the wire; None = keep the current yaw)."""

    kind: str
    group_mask: int = 0
    x_m: float = 0.0
    y_m: float = 0.0
    z_m: float = 0.0
    yaw_rad: float | None = 0.0
    duration_s: float = 0.0
    relative: bool = False
    linear: bool = False


_HL_FORMATS: dict[int, tuple[str, str]] = {
    0: ("group_mask", "<BB"),
    1: ("takeoff", "<BBff"),        # legacy: mask, height, duration
    2: ("land", "<BBff"),
    3: ("stop", "<BB"),
    4: ("go_to", "<BBBfffff"),      # legacy: mask, relative, x, y, z, yaw, duration
    7: ("takeoff", "<BBff?f"),      # TAKEOFF_2: mask, height, yaw, use current yaw, duration
    8: ("land", "<BBff?f"),         # LAND_2
    12: ("go_to", "<BBBBfffff"),    # GO_TO_2: mask, relative, linear, x, y, z, yaw, duration
}


def decode_hl(payload: bytes) -> HlCommand:
    """Decode one SETPOINT_HL payload (trailing bytes are tolerated, like the firmware).

    Raises:
        MalformedPacket: too short, or a non-finite number.
        UnknownPacket: a command id not implemented here (trajectories, spiral, ...).
    """
    if not payload:
        raise MalformedPacket("empty high-level command")
    cmd = payload[0]
    if cmd not in _HL_FORMATS:
        raise UnknownPacket(f"high-level command {cmd}")
    kind, fmt = _HL_FORMATS[cmd]
    size = struct.calcsize(fmt)
    if len(payload) < size:
        raise MalformedPacket(f"high-level command {cmd}: {len(payload)} < {size} bytes")
    v = struct.unpack(fmt, bytes(payload[:size]))
    if not all(math.isfinite(x) for x in v if isinstance(x, float)):
        raise MalformedPacket(f"high-level command {cmd}: non-finite value")
    if cmd in (0, 3):
        return HlCommand(kind, v[1])
    if cmd in (1, 2):
        return HlCommand(kind, v[1], z_m=v[2], yaw_rad=None, duration_s=v[3])
    if cmd in (7, 8):
        return HlCommand(kind, v[1], z_m=v[2], yaw_rad=None if v[4] else v[3], duration_s=v[5])
    if cmd == 4:
        return HlCommand(kind, v[1], v[3], v[4], v[5], v[6], v[7], relative=bool(v[2]))
    return HlCommand(kind, v[1], v[4], v[5], v[6], v[7], v[8], relative=bool(v[2]), linear=bool(v[3]))


# ---------------------------------------------------------------------------------------------- counters
@dataclass(frozen=True)
class Counters:
    """Packet accounting of one virtual Crazyflie.

    Attributes:
        rx: datagrams handled; tx: datagrams produced (replies and log data).
        malformed: bad length or undecodable values; unknown: port/channel/command not implemented.
        invalid: well-formed but naming something absent (TOC index, param id, log block, memory).
        ignored: recognised and deliberately ignored (low-level setpoints, console).
        extposes: external positions and poses received (motion capture, `locSrv`).
        rejected: commands the vehicle refused (HL before arming, after an e-stop, ...).
        errors: unexpected exceptions while handling (a bug; the packet is dropped, the server lives on).
        dropped_rx / dropped_tx: datagrams discarded by the drop-link fault (filled in by the server).
    """

    rx: int = 0
    tx: int = 0
    malformed: int = 0
    unknown: int = 0
    invalid: int = 0
    ignored: int = 0
    rejected: int = 0
    errors: int = 0
    dropped_rx: int = 0
    dropped_tx: int = 0
    extposes: int = 0


@dataclass
class _LogBlock:
    block_id: int
    ops: list[tuple[LogVariable, str]]
    period_s: float = 0.0
    started: bool = False
    next_due_s: float = 0.0

    def size(self) -> int:
        return sum(struct.calcsize(fmt) for _, fmt in self.ops)


def _u16(payload: bytes, at: int) -> int:
    if len(payload) < at + 2:
        raise MalformedPacket("missing 16-bit id")
    return payload[at] | payload[at + 1] << 8


# ---------------------------------------------------------------------------------------------- firmware
class CrtpFirmware:
    """The CRTP services of one virtual Crazyflie (thread-safe).

    Args:
        vehicle: The flight model commands go to and log values come from.
        clock: Seconds, monotonic; log timestamps are milliseconds since this object was created.
        log_variables: The log TOC.
        params: The parameter TOC (default: `default_params` of the vehicle's initial pose).
    """

    def __init__(self, vehicle: Vehicle, clock: Callable[[], float] = time.monotonic,
                 log_variables: tuple[LogVariable, ...] = LOG_VARIABLES,
                 params: tuple[ParamSpec, ...] | None = None) -> None:
        self.vehicle = vehicle
        self._clock = clock
        self._boot_s = clock()
        self._lock = threading.RLock()
        s = vehicle.settings
        self.log_variables = log_variables
        self.params = params if params is not None else default_params(Pose(s.x_m, s.y_m, s.z_m, s.yaw_deg))
        self._log_items = [toc_item(v.type_id, v.group, v.name) for v in log_variables]
        self._param_items = [toc_item(p.type_id | (PARAM_READ_ONLY if p.read_only else 0), p.group, p.name)
                             for p in self.params]
        self.log_crc = toc_crc("log", self._log_items)
        self.param_crc = toc_crc("param", self._param_items)
        self._values = [float(p.default) for p in self.params]
        self._param_index = {p.complete_name: i for i, p in enumerate(self.params)}
        self._blocks: dict[int, _LogBlock] = {}
        self._n = {f.name: 0 for f in fields(Counters)}
        self._handlers: dict[tuple[int, int], Callable[[bytes], list[bytes]]] = {
            (Port.LINKCTRL, 0): self._link_echo, (Port.LINKCTRL, 1): self._link_source,
            (Port.LINKCTRL, 2): self._ignore, (Port.LINKCTRL, 3): self._link_null,
            (Port.PLATFORM, 0): self._platform_command, (Port.PLATFORM, 1): self._platform_version,
            (Port.LOG, 0): lambda p: self._toc(Port.LOG, p), (Port.LOG, 1): self._log_control,
            (Port.MEM, 0): self._mem_info, (Port.MEM, 1): lambda p: self._mem_rw(1, p),
            (Port.MEM, 2): lambda p: self._mem_rw(2, p),
            (Port.PARAM, 0): lambda p: self._toc(Port.PARAM, p), (Port.PARAM, 1): self._param_read,
            (Port.PARAM, 2): self._param_write, (Port.PARAM, 3): self._param_misc,
            (Port.SETPOINT_HL, 0): self._hl,
            (Port.SUPERVISOR, 0): self._supervisor_info, (Port.SUPERVISOR, 1): self._supervisor_command,
            (Port.LOCALIZATION, 0): self._extpos, (Port.LOCALIZATION, 1): self._localization_generic,
        }
        for ch in range(4):
            for port in (Port.CONSOLE, Port.COMMANDER, Port.COMMANDER_GENERIC):
                self._handlers[(port, ch)] = self._ignore
        self._handlers[(Port.COMMANDER, 0)] = self._setpoint
        self._handlers[(Port.COMMANDER_GENERIC, 0)] = self._generic_setpoint

    # ------------------------------------------------------------------ entry points
    def handle(self, data: bytes) -> list[bytes]:
        """The datagrams answering one received datagram (possibly none). Never raises."""
        with self._lock:
            self._n["rx"] += 1
            try:
                if not data:
                    raise MalformedPacket("empty datagram")
                if len(data) > MAX_PAYLOAD + 1:
                    raise MalformedPacket(f"datagram of {len(data)} bytes")
                if data[0] == NULL_HEADER and len(data) == 1:
                    replies = [bytes([NULL_HEADER])]
                else:
                    port, channel = parse_header(data[0])
                    handler = self._handlers.get((port, channel))
                    if handler is None:
                        raise UnknownPacket(f"port {port} channel {channel}")
                    replies = handler(bytes(data[1:]))
            except (MalformedPacket, struct.error, IndexError, UnicodeError, OverflowError):
                self._n["malformed"] += 1
                return []
            except UnknownPacket:
                self._n["unknown"] += 1
                return []
            except Exception:  # noqa: BLE001 - a bug must not kill the server thread; it is counted
                self._n["errors"] += 1
                return []
            self._n["tx"] += len(replies)
            return replies

    def due_log_packets(self, emit: bool = True) -> list[bytes]:
        """Log-data datagrams of the started blocks whose period has come (`emit` False: skip them, as frozen)."""
        with self._lock:
            now = self._clock()
            due = [b for b in self._blocks.values() if b.started and now >= b.next_due_s]
            if not due:
                return []
            state = self.vehicle.state()
            out = []
            for b in due:
                b.next_due_s += b.period_s
                if b.next_due_s <= now:  # fell behind (a stall): resynchronise instead of bursting
                    b.next_due_s = now + b.period_s
                if emit:
                    out.append(self._log_data(b, state, now))
            self._n["tx"] += len(out)
            return out

    def counters(self) -> Counters:
        """A snapshot of the packet counters (`rejected` comes from the vehicle)."""
        with self._lock:
            return Counters(**{**self._n, "rejected": self.vehicle.rejected_commands})

    def param_value(self, complete_name: str) -> float:
        """The stored value of a parameter (KeyError if absent)."""
        with self._lock:
            return self._values[self._param_index[complete_name]]

    def timestamp_ms(self) -> int:
        """The firmware clock [ms] as it appears in log data (24 bits)."""
        return int((self._clock() - self._boot_s) * 1000.0) & 0xFFFFFF

    # ------------------------------------------------------------------ helpers
    def _ignore(self, payload: bytes) -> list[bytes]:
        self._n["ignored"] += 1
        return []

    def _invalid(self) -> list[bytes]:
        self._n["invalid"] += 1
        return []

    def _log_data(self, block: _LogBlock, state: VehicleState, now_s: float) -> bytes:
        ts = int((now_s - self._boot_s) * 1000.0) & 0xFFFFFF
        body = bytes([block.block_id]) + ts.to_bytes(3, "little")
        for var, fmt in block.ops:
            body += pack_value(fmt, var.read(state))
        return datagram(Port.LOG, 2, body)

    # ------------------------------------------------------------------ link control, platform
    def _link_echo(self, payload: bytes) -> list[bytes]:
        return [datagram(Port.LINKCTRL, 0, payload)]

    def _link_source(self, payload: bytes) -> list[bytes]:
        return [datagram(Port.LINKCTRL, 1, SOURCE_MAGIC.ljust(MAX_PAYLOAD, b"\0"))]

    def _link_null(self, payload: bytes) -> list[bytes]:
        if payload:
            raise UnknownPacket("link control channel 3 with a payload")
        return [bytes([NULL_HEADER])]

    def _platform_command(self, payload: bytes) -> list[bytes]:
        if not payload:
            raise MalformedPacket("empty platform command")
        if payload[0] == 1:  # legacy PLATFORM_REQUEST_ARMING
            if len(payload) < 2:
                raise MalformedPacket("arming request without a flag")
            self.vehicle.arm(bool(payload[1]))
            return []
        if payload[0] == 2:  # legacy PLATFORM_REQUEST_CRASH_RECOVERY
            self.vehicle.recover()
            return []
        if payload[0] in (0, 3):  # continuous wave, user notification
            return self._ignore(payload)
        raise UnknownPacket(f"platform command {payload[0]}")

    def _platform_version(self, payload: bytes) -> list[bytes]:
        if not payload:
            raise MalformedPacket("empty version request")
        if payload[0] == 0:
            return [datagram(Port.PLATFORM, 1, bytes([0, PROTOCOL_VERSION]))]
        if payload[0] == 1:
            return [datagram(Port.PLATFORM, 1, b"\x01" + FIRMWARE_VERSION.encode("ascii")[:MAX_PAYLOAD - 1])]
        raise UnknownPacket(f"version command {payload[0]}")

    # ------------------------------------------------------------------ TOCs (log and param)
    def _toc(self, port: Port, payload: bytes) -> list[bytes]:
        items, crc = (self._log_items, self.log_crc) if port == Port.LOG else (self._param_items, self.param_crc)
        if not payload:
            raise MalformedPacket("empty TOC request")
        cmd = payload[0]
        if cmd == 3:  # TOC info v2: count (u16), crc (u32) [+ log: max blocks, max ops]
            extra = bytes([LOG_MAX_BLOCKS, LOG_MAX_OPS]) if port == Port.LOG else b""
            return [datagram(port, 0, struct.pack("<BHI", 3, len(items), crc) + extra)]
        if cmd == 2:  # TOC item v2: index (u16) -> index (u16), item
            index = _u16(payload, 1)
            if index >= len(items):
                return self._invalid()
            return [datagram(port, 0, struct.pack("<BH", 2, index) + items[index])]
        if cmd == 1:  # TOC info v1: count (u8), crc
            extra = bytes([LOG_MAX_BLOCKS, LOG_MAX_OPS]) if port == Port.LOG else b""
            return [datagram(port, 0, struct.pack("<BBI", 1, min(255, len(items)), crc) + extra)]
        if cmd == 0:  # TOC element v1: index (u8)
            if len(payload) < 2:
                raise MalformedPacket("TOC element request without an index")
            if payload[1] >= len(items):
                return self._invalid()
            return [datagram(port, 0, bytes([0, payload[1]]) + items[payload[1]])]
        raise UnknownPacket(f"TOC command {cmd}")

    # ------------------------------------------------------------------ log control
    def _log_reply(self, cmd: int, block_id: int, status: int) -> list[bytes]:
        return [datagram(Port.LOG, 1, bytes([cmd, block_id, status]))]

    def _log_ops(self, raw: bytes, v2: bool) -> list[tuple[LogVariable, str]] | None:
        step = 3 if v2 else 2
        if len(raw) % step:
            raise MalformedPacket("log block operations of a wrong length")
        ops = []
        for i in range(0, len(raw), step):
            fetch = raw[i] & 0x0F
            ident = raw[i + 1] | (raw[i + 2] << 8 if v2 else 0)
            if fetch not in LOG_TYPES or ident >= len(self.log_variables):
                return None
            ops.append((self.log_variables[ident], LOG_TYPES[fetch]))
        return ops

    def _log_control(self, payload: bytes) -> list[bytes]:
        if not payload:
            raise MalformedPacket("empty log control")
        cmd = payload[0]
        if cmd == 5:  # RESET: delete every block
            self._blocks.clear()
            return self._log_reply(5, 0, 0)
        if len(payload) < 2:
            raise MalformedPacket(f"log control {cmd} without a block id")
        block_id = payload[1]
        block = self._blocks.get(block_id)
        if cmd in (0, 6, 1, 7):  # CREATE, CREATE_V2, APPEND, APPEND_V2
            ops = self._log_ops(payload[2:], v2=cmd in (6, 7))
            if ops is None:
                self._n["invalid"] += 1
                return self._log_reply(cmd, block_id, ENOENT)
            creating = cmd in (0, 6)
            if creating and block is not None:
                return self._log_reply(cmd, block_id, EEXIST)
            if not creating and block is None:
                self._n["invalid"] += 1
                return self._log_reply(cmd, block_id, ENOENT)
            if creating and len(self._blocks) >= LOG_MAX_BLOCKS:
                return self._log_reply(cmd, block_id, ENOMEM)
            total_ops = sum(len(b.ops) for b in self._blocks.values()) + len(ops)
            if total_ops > LOG_MAX_OPS:
                return self._log_reply(cmd, block_id, ENOMEM)
            candidate = _LogBlock(block_id, (block.ops if block else []) + ops)
            if candidate.size() > LOG_MAX_PAYLOAD:
                return self._log_reply(cmd, block_id, E2BIG)
            if block is None:
                self._blocks[block_id] = candidate
            else:
                block.ops = candidate.ops
            return self._log_reply(cmd, block_id, 0)
        if cmd == 3:  # START: period in 10 ms units
            if len(payload) < 3:
                raise MalformedPacket("log start without a period")
            if block is None:
                self._n["invalid"] += 1
                return self._log_reply(cmd, block_id, ENOENT)
            block.period_s = max(1, payload[2]) * 0.010
            block.started = True
            block.next_due_s = self._clock() + block.period_s
            return self._log_reply(cmd, block_id, 0)
        if cmd in (4, 2):  # STOP, DELETE
            if block is None:
                self._n["invalid"] += 1
                return self._log_reply(cmd, block_id, ENOENT)
            if cmd == 4:
                block.started = False
            else:
                del self._blocks[block_id]
            return self._log_reply(cmd, block_id, 0)
        self._n["unknown"] += 1
        return self._log_reply(cmd, block_id, ENOEXEC)

    # ------------------------------------------------------------------ memory (no memories)
    def _mem_info(self, payload: bytes) -> list[bytes]:
        if not payload:
            raise MalformedPacket("empty memory info request")
        if payload[0] == 1:  # CMD_INFO_NBR
            return [datagram(Port.MEM, 0, bytes([1, 0]))]
        if payload[0] == 0:  # CMD_INFO_VER
            return [datagram(Port.MEM, 0, bytes([0, 1]))]
        if payload[0] == 2:  # CMD_INFO_DETAILS of a memory that does not exist
            return self._invalid()
        raise UnknownPacket(f"memory info command {payload[0]}")

    def _mem_rw(self, channel: int, payload: bytes) -> list[bytes]:
        if len(payload) < 5:
            raise MalformedPacket("memory read/write without id and address")
        self._n["invalid"] += 1
        # read (ch 1) and write (ch 2) replies: mem id, address (u32), status != 0 -> cflib reports the failure
        return [datagram(Port.MEM, channel, bytes(payload[:5]) + bytes([ENOENT]))]

    # ------------------------------------------------------------------ parameters
    def _param_by_id(self, ident: int) -> ParamSpec | None:
        return self.params[ident] if ident < len(self.params) else None

    def _param_read(self, payload: bytes) -> list[bytes]:
        ident = _u16(payload, 0)
        spec = self._param_by_id(ident)
        if spec is None:
            self._n["invalid"] += 1
            return [datagram(Port.PARAM, 1, struct.pack("<HB", ident, ENOENT))]
        value = pack_value(spec.fmt, self._values[ident])
        return [datagram(Port.PARAM, 1, struct.pack("<HB", ident, 0) + value)]

    def _param_write(self, payload: bytes) -> list[bytes]:
        ident = _u16(payload, 0)
        spec = self._param_by_id(ident)
        if spec is None:
            return self._invalid()
        if not spec.read_only:  # a read-only write (cflib refuses those itself) just echoes the stored value
            self._set_param(ident, unpack_value(spec.fmt, payload[2:]))
        reply = struct.pack("<H", ident) + pack_value(spec.fmt, self._values[ident])
        self._after_param_write(spec)
        return [datagram(Port.PARAM, 2, reply)]

    def _set_param(self, ident: int, value: float) -> None:
        spec = self.params[ident]
        self._values[ident] = struct.unpack(spec.fmt, pack_value(spec.fmt, value))[0]

    def _after_param_write(self, spec: ParamSpec) -> None:
        """Firmware side effects of a write (after the echo, which carries the written value)."""
        if spec.complete_name == "kalman.resetEstimation" and self.param_value("kalman.resetEstimation"):
            self.vehicle.reset_estimation()  # the firmware clears the flag once the filter is reset
            self._values[self._param_index["kalman.resetEstimation"]] = 0.0

    def _param_misc(self, payload: bytes) -> list[bytes]:
        if not payload:
            raise MalformedPacket("empty param misc command")
        cmd = payload[0]
        if cmd == 0:  # SETBYNAME: group\0name\0 type value -> group\0name\0 status
            parts = payload[1:].split(b"\0", 2)
            if len(parts) < 3 or not parts[2]:
                raise MalformedPacket("set-by-name without group, name and type")
            names = payload[1:len(parts[0]) + len(parts[1]) + 3]
            complete = f"{parts[0].decode('ascii')}.{parts[1].decode('ascii')}"
            ident = self._param_index.get(complete)
            type_id, raw = parts[2][0], parts[2][1:]
            if ident is None:
                self._n["invalid"] += 1
                return [datagram(Port.PARAM, 3, b"\0" + names + bytes([ENOENT]))]
            named = self.params[ident]
            if named.read_only or type_id != named.type_id:
                return [datagram(Port.PARAM, 3, b"\0" + names + bytes([1 if named.read_only else 22]))]
            self._set_param(ident, unpack_value(named.fmt, raw))
            self._after_param_write(named)
            return [datagram(Port.PARAM, 3, b"\0" + names + b"\0")]
        ident = _u16(payload, 1)
        spec = self._param_by_id(ident)
        head = struct.pack("<BH", cmd, ident)
        if spec is None:
            self._n["invalid"] += 1
            return [datagram(Port.PARAM, 3, head + bytes([ENOENT]))]
        if cmd == 2:  # extended type v1: value only
            return [datagram(Port.PARAM, 3, head + b"\0")]
        if cmd == 7:  # extended type v2: status, value (0: not persistent)
            return [datagram(Port.PARAM, 3, head + b"\0\0")]
        if cmd == 6:  # default value v1
            return [datagram(Port.PARAM, 3, head + pack_value(spec.fmt, spec.default))]
        if cmd == 8:  # default value v2: status, value
            return [datagram(Port.PARAM, 3, head + b"\0" + pack_value(spec.fmt, spec.default))]
        if cmd in (3, 4, 5):  # persistent store / get state / clear: nothing is persistent
            return [datagram(Port.PARAM, 3, head + bytes([ENOENT]))]
        raise UnknownPacket(f"param misc command {cmd}")

    # ------------------------------------------------------------------ high-level commander
    def _hl(self, payload: bytes) -> list[bytes]:
        c = decode_hl(payload)
        v = self.vehicle
        yaw_deg = None if c.yaw_rad is None else math.degrees(c.yaw_rad)
        if c.kind == "group_mask":
            v.set_group_mask(c.group_mask)
        elif c.kind == "takeoff":
            v.takeoff(c.z_m, c.duration_s, yaw_deg, c.group_mask)
        elif c.kind == "land":
            v.land(c.z_m, c.duration_s, yaw_deg, c.group_mask)
        elif c.kind == "stop":
            v.stop(c.group_mask)
        else:
            v.go_to(c.x_m, c.y_m, c.z_m, yaw_deg or 0.0, c.duration_s, c.relative, c.group_mask)
        return []

    # ------------------------------------------------------------------ low-level setpoints
    def _setpoint(self, payload: bytes) -> list[bytes]:
        """Legacy RPYT setpoint `<fffH` (roll, pitch, yaw rate, thrust): zero thrust stops the motors."""
        if len(payload) < 14:
            raise MalformedPacket("RPYT setpoint shorter than 14 bytes")
        if struct.unpack("<fffH", payload[:14])[3] == 0:
            self.vehicle.cut_motors("setpoint")
            return []
        return self._ignore(payload)

    def _generic_setpoint(self, payload: bytes) -> list[bytes]:
        """Generic setpoints: TYPE_STOP (0) stops the motors; the others are ignored."""
        if not payload:
            raise MalformedPacket("empty generic setpoint")
        if payload[0] == 0:
            self.vehicle.cut_motors("stop_setpoint")
            return []
        return self._ignore(payload)

    # ------------------------------------------------------------------ supervisor, localization
    def _supervisor_info(self, payload: bytes) -> list[bytes]:
        if not payload:
            raise MalformedPacket("empty supervisor info request")
        if payload[0] != 0x0C:  # CMD_GET_STATE_BITFIELD
            raise UnknownPacket(f"supervisor info command {payload[0]}")
        bits = supervisor_bitfield(self.vehicle.state())
        return [datagram(Port.SUPERVISOR, 0, struct.pack("<BH", 0x8C, bits))]

    def _supervisor_command(self, payload: bytes) -> list[bytes]:
        if not payload:
            raise MalformedPacket("empty supervisor command")
        cmd = payload[0]
        if cmd == 0x01:  # ARM_SYSTEM: do_arm -> 0x81, success, is_armed
            if len(payload) < 2:
                raise MalformedPacket("arming request without a flag")
            ok = self.vehicle.arm(bool(payload[1]))
            return [datagram(Port.SUPERVISOR, 1, bytes([0x81, int(ok), int(self.vehicle.state().armed)]))]
        if cmd == 0x02:  # RECOVER_SYSTEM -> 0x82, success, recovered
            ok = self.vehicle.recover()
            return [datagram(Port.SUPERVISOR, 1, bytes([0x82, int(ok), int(ok)]))]
        if cmd == 0x03:
            self.vehicle.emergency_stop("supervisor")
            return []
        if cmd == 0x04:
            self.vehicle.watchdog()
            return []
        raise UnknownPacket(f"supervisor command {cmd}")

    def _extpos(self, payload: bytes) -> list[bytes]:
        x, y, z = struct.unpack_from("<3f", payload)
        self._n["extposes"] += 1
        self.vehicle.external_pose(x, y, z)
        return []

    def _localization_generic(self, payload: bytes) -> list[bytes]:
        if not payload:
            raise MalformedPacket("empty localization packet")
        if payload[0] == EXT_POSE:
            x, y, z, qx, qy, qz, qw = struct.unpack_from("<7f", payload, 1)
            self._n["extposes"] += 1
            self.vehicle.external_pose(x, y, z, (qx, qy, qz, qw))
            return []
        if payload[0] == 3:  # legacy EMERGENCY_STOP
            self.vehicle.emergency_stop("localization")
            return []
        if payload[0] == 4:  # legacy EMERGENCY_STOP_WATCHDOG
            self.vehicle.watchdog()
            return []
        return self._ignore(payload)
