"""The one decode boundary of the swarm: size check, msgpack, strict pydantic validation, expected kind.

Bad input never raises out of `decode`: it returns None and counts the reason (`oversize`, `msgpack`, `schema`,
`unexpected`), so a subscriber callback can drop it and go on. Encoding is `msgpack(model_dump())` with binary
fields kept as bytes.
"""

from __future__ import annotations

import threading
import time
from collections import Counter
from collections.abc import Callable
from typing import TypeVar, overload

import msgpack
from pydantic import BaseModel, TypeAdapter, ValidationError

from shared.msgs.models import Header, Message

MAX_PAYLOAD = 4 * 1024 * 1024
"""Largest accepted payload [bytes] (a compressed 250 x 250 snapshot is a few KB)."""

_ADAPTER: TypeAdapter[Message] = TypeAdapter(Message)
T = TypeVar("T", bound=BaseModel)


class Rejections:
    """Thread-safe counters of refused messages by reason."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._counts: Counter[str] = Counter()

    def add(self, reason: str) -> None:
        """Count one refused message."""
        with self._lock:
            self._counts[reason] += 1

    @property
    def total(self) -> int:
        """All refused messages."""
        with self._lock:
            return sum(self._counts.values())

    def snapshot(self) -> dict[str, int]:
        """Counts by reason."""
        with self._lock:
            return dict(self._counts)


def encode(msg: BaseModel) -> bytes:
    """msgpack bytes of a message."""
    packed: bytes = msgpack.packb(msg.model_dump(mode="python"), use_bin_type=True)  # msgpack has no type hints
    return packed


@overload
def decode(payload: bytes, expect: type[T], rejections: Rejections | None = None,
           max_bytes: int = MAX_PAYLOAD) -> T | None: ...
@overload
def decode(payload: bytes, expect: tuple[type[BaseModel], ...] | None = None, rejections: Rejections | None = None,
           max_bytes: int = MAX_PAYLOAD) -> Message | None: ...
def decode(payload: bytes, expect: type[BaseModel] | tuple[type[BaseModel], ...] | None = None,
           rejections: Rejections | None = None, max_bytes: int = MAX_PAYLOAD) -> BaseModel | None:
    """Validate a payload into a message, or return None and count why not.

    Args:
        payload: Raw bytes from the wire.
        expect: Message class (or classes) this stream carries; others count as `unexpected`.
        rejections: Counters to update.
        max_bytes: Size limit.
    """
    reason: str | None = None
    msg: Message | None = None
    if len(payload) > max_bytes:
        reason = "oversize"
    else:
        try:
            raw = msgpack.unpackb(payload, raw=False, strict_map_key=True)
            msg = _ADAPTER.validate_python(raw, strict=True)
        except ValidationError:
            reason = "schema"
        except (ValueError, TypeError, msgpack.UnpackException):
            reason = "msgpack"
        if msg is not None and expect is not None and not isinstance(msg, expect):
            reason, msg = "unexpected", None
    if reason is not None:
        if rejections is not None:
            rejections.add(reason)
        return None
    return msg


class HeaderStamper:
    """Builds headers for one sender: increasing sequence numbers and both clocks (time injected)."""

    def __init__(self, sender: str, mono_ns: Callable[[], int] = time.monotonic_ns,
                 wall_ns: Callable[[], int] = time.time_ns) -> None:
        self.sender = sender
        self._seq = 0
        self._mono, self._wall = mono_ns, wall_ns
        self._lock = threading.Lock()

    def __call__(self) -> Header:
        """The next header."""
        with self._lock:
            self._seq += 1
            seq = self._seq
        return Header(sender=self.sender, seq=seq, t_mono_ns=int(self._mono()), t_wall_ns=int(self._wall()))
