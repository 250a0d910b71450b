"""The receive checks of `Bus.subscribe`, for consumers of raw samples on every key (the monitor's view, the
safety checker of a recording): a message counts only on its own stream's key, a drone's message only on that
drone's key, and per key the order rules of `shared.bus.faults.Arrivals` (stale and duplicate messages dropped).
Without them a replayed or misplaced message (the hostile flood's) would move a drone in the view or the check.
"""

from __future__ import annotations

import re

from pydantic import BaseModel

from shared.bus.faults import Arrivals
from shared.bus.streams import Stream, Streams
from shared.msgs.models import Header

_BY_MODEL: dict[type[BaseModel], Stream[BaseModel]] = {s.model: s for s in Streams.all() if not s.queryable}


def _pattern(stream: Stream[BaseModel]) -> re.Pattern[str]:
    return re.compile("^marvel/[^/]+/" + re.sub(r"\\\{[a-z_]+\\\}", "[^/]+", re.escape(stream.pattern)) + "$")


_KEY_RE = {s.name: _pattern(s) for s in _BY_MODEL.values()}


class Admission:
    """Decides, message by message, whether a raw sample would have reached a `Bus.subscribe` handler."""

    def __init__(self) -> None:
        self._arrivals: dict[str, Arrivals] = {}

    def check(self, key: str, msg: BaseModel) -> str | None:
        """None to take `msg` (decoded from a sample on `key`), else why not: `unexpected` (not this key's
        stream), `wrong_key` (a drone's message on another drone's key), `stale` or `duplicate`."""
        stream = _BY_MODEL.get(type(msg))
        if stream is None:
            return None
        if not _KEY_RE[stream.name].match(key):
            return "unexpected"
        if "agent" in stream.parts and getattr(msg, "agent", None) != stream.part_of(
                "/".join(key.split("/")[:2]), key, "agent"):
            return "wrong_key"
        hdr = getattr(msg, "hdr", None)
        if not isinstance(hdr, Header):
            return None
        arrivals = self._arrivals.get(stream.name)
        if arrivals is None:
            arrivals = self._arrivals[stream.name] = Arrivals(latest=stream.order == "latest")
        return arrivals.accept(hdr, key)
