"""The receive checks of `Bus.subscribe`, for consumers of raw samples on every key (the monitor's view, the
safety checker of a recording): a message counts only on its own stream's key, a drone's message only on that
drone's key, and per key the order rules of `shared.bus.faults.Arrivals` (stale and duplicate messages dropped).
Without them a replayed or misplaced message (the hostile flood's) would move a drone in the view or the check.
"""

from __future__ import annotations

from pydantic import BaseModel

from shared.bus.faults import Arrivals
from shared.bus.streams import Streams
from shared.msgs.models import Header

_MODELS = frozenset(s.model for s in Streams.all() if not s.queryable)
"""Models that travel on published streams (one model may have several: a drone's state and its team state)."""


class Admission:
    """Decides, message by message, whether a raw sample would have reached a `Bus.subscribe` handler."""

    def __init__(self) -> None:
        self._arrivals: dict[str, Arrivals] = {}

    def check(self, key: str, msg: BaseModel) -> str | None:
        """None to take `msg` (decoded from a sample on `key`), else why not: `unexpected` (not this key's
        stream), `wrong_key` (a drone's message on another drone's key), `stale` or `duplicate`."""
        if type(msg) not in _MODELS:
            return None
        stream = Streams.for_key(key)
        if stream is None or stream.queryable or type(msg) is not stream.model:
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
