"""The VRPN wire format a tracker server speaks, as far as a motion-capture stream needs it (pure: bytes in and out).

VRPN frames every message after the handshake the same way, big-endian: a 24-byte header (`u32` length = 24 + the
body's unpadded length, `u32` seconds and `u32` microseconds of its time stamp, `i32` sender id, `i32` type id,
`u32` sequence number), then the body padded with zeros to a multiple of 8 bytes. Ids are per connection: each
side names its senders and message types once (`SENDER_DESCRIPTION`, `TYPE_DESCRIPTION`: a `u32` length that
counts the closing NUL, then the name and the NUL) and the other side matches them by name. A tracker's pose is
`vrpn_Tracker Pos_Quat`: `i32` sensor, 4 bytes of padding, position `f64 x, y, z`, orientation `f64 x, y, z, w`.

The handshake is a 24-byte magic cookie each way (`vrpn: ver. 07.38  0`, NUL-padded; only the major version must
agree, the last digit asks for remote logging: none here). A client either connects over TCP itself, or sends
one UDP datagram `"IP PORT\\0"` to the server's port asking it to connect back to that TCP port.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

COOKIE_LEN = 24
COOKIE = b"vrpn: ver. 07.38  0".ljust(COOKIE_LEN, b"\0")
"""This server's magic cookie: version 07.38 (the client library's), no remote logging."""
COOKIE_PREFIX = b"vrpn: ver. 07."
"""What a compatible peer's cookie starts with (major version 07)."""
HEADER = struct.Struct(">IIIiiI")
ALIGN = 8
SENDER_DESCRIPTION, TYPE_DESCRIPTION, UDP_DESCRIPTION, LOG_DESCRIPTION = -1, -2, -3, -4
"""The system message types (negative ids) of a connection."""
POS_QUAT = "vrpn_Tracker Pos_Quat"
_POSE = struct.Struct(">ii3d4d")
DEFAULT_PORT = 3883
"""VRPN's port (TCP and UDP)."""


def _padded(n: int) -> int:
    return (n + ALIGN - 1) // ALIGN * ALIGN


def frame(t_s: float, sender: int, kind: int, body: bytes, seq: int = 0) -> bytes:
    """One framed message [t_s: its time stamp, seconds since the epoch]."""
    sec = int(t_s)
    usec = min(999_999, round((t_s - sec) * 1e6))
    head = HEADER.pack(HEADER.size + len(body), sec, usec, sender, kind, seq & 0xFFFFFFFF)
    return head + body + b"\0" * (_padded(len(body)) - len(body))


def description(t_s: float, kind: int, ident: int, name: str) -> bytes:
    """A sender (`SENDER_DESCRIPTION`) or message type (`TYPE_DESCRIPTION`) description: `ident` is named `name`."""
    raw = name.encode() + b"\0"
    return frame(t_s, ident, kind, struct.pack(">I", len(raw)) + raw)


def pos_quat(t_s: float, sender: int, kind: int, xyz_m: tuple[float, float, float],
             quat_xyzw: tuple[float, float, float, float], sensor: int = 0) -> bytes:
    """A `vrpn_Tracker Pos_Quat` message of one rigid body (tracker `sender`, sensor 0) [m; unit quaternion]."""
    return frame(t_s, sender, kind, _POSE.pack(sensor, 0, *xyz_m, *quat_xyzw))


@dataclass(frozen=True)
class Message:
    """One framed message read back (tests, and what a client sends the server)."""

    t_s: float
    sender: int
    kind: int
    body: bytes

    def name(self) -> str:
        """The name a description message carries."""
        (n,) = struct.unpack_from(">I", self.body)
        return self.body[4:4 + n].rstrip(b"\0").decode(errors="replace")

    def pose(self) -> tuple[int, tuple[float, float, float], tuple[float, float, float, float]]:
        """(sensor, position [m], quaternion x, y, z, w) of a `Pos_Quat` body."""
        sensor, _pad, *v = _POSE.unpack_from(self.body)
        return sensor, (v[0], v[1], v[2]), (v[3], v[4], v[5], v[6])


def read_messages(buf: bytearray) -> list[Message]:
    """Take every whole framed message off the front of `buf` (what is left is the start of the next one).

    Raises:
        ValueError: a length field shorter than the header (the stream is not VRPN framing).
    """
    out = []
    while len(buf) >= HEADER.size:
        length, sec, usec, sender, kind, _seq = HEADER.unpack_from(buf)
        if length < HEADER.size:
            raise ValueError(f"VRPN message length {length} is shorter than its header")
        whole = HEADER.size + _padded(length - HEADER.size)
        if len(buf) < whole:
            break
        out.append(Message(sec + usec / 1e6, sender, kind, bytes(buf[HEADER.size:length])))
        del buf[:whole]
    return out


def connect_back_request(datagram: bytes) -> tuple[str, int] | None:
    """The (address, TCP port) of a client's UDP request to be connected to, None if `datagram` is not one."""
    text = datagram.split(b"\0", 1)[0].decode("ascii", errors="replace").split()
    if len(text) != 2 or not text[1].isdigit():
        return None
    port = int(text[1])
    return (text[0], port) if 0 < port < 65536 else None


def cookie_ok(cookie: bytes) -> bool:
    """Whether a peer's magic cookie is a compatible VRPN version."""
    return len(cookie) == COOKIE_LEN and cookie.startswith(COOKIE_PREFIX)
