"""Message faults for tests, and the order every subscriber restores.

The fault layer (off unless `BusSettings.faults` is set; never in production) sits on the receive side of every
stream subscription of a session: each arriving sample is dropped, duplicated, delayed, or delayed a little more so
that later samples overtake it (reordered), with seeded randomness per subscription:

    >>> f = FaultInjector(FaultSettings.parse("drop=0.5,seed=1"), "state")
    >>> [len(f.deliveries(b"x")) for _ in range(6)]   # each sample: [] (dropped) or [(delay_s, payload)]
    [0, 0, 1, 1, 0, 0]

What every subscriber does with what arrives (`Arrivals`), faults or not: on streams whose `Stream.order` is
`latest` (states, intents, goals, mission, heartbeats) a message older than the newest one from the same sender on
the same key is dropped as stale (counted), so a late goal is never flown and a late state never moves a drone back;
on the other streams an exact copy (same key, sender, seq and send time) is dropped as a duplicate. A sender whose
monotonic send time jumps back by more than `RESTART_WINDOW_S` while its wall-clock send time does not is taken for
a restart (another process, maybe another host's clock), not for a reorder; a message old by both clocks (a replay
of a recorded one) stays stale.
"""

from __future__ import annotations

import random
from collections import OrderedDict
from dataclasses import dataclass, fields

from shared.errors import ConfigError
from shared.msgs.models import Header

RESTART_WINDOW_S = 1.0
"""A message this much older than a sender's newest is from a restarted sender (or its stand-in on another host,
whose clock differs), not a late one [s]; messages later than that are refused by their lifespan instead."""


@dataclass(frozen=True)
class FaultSettings:
    """Faults injected on receive (tests only).

    Attributes:
        drop: Probability that a sample is lost.
        duplicate: Probability that a sample arrives twice.
        reorder: Probability that a sample is held back `reorder_ms` so the next ones overtake it.
        delay_ms: Every sample is delayed uniformly in [0, delay_ms] [ms].
        reorder_ms: How long a reordered sample is held back [ms].
        seed: Seed of the randomness (each subscription mixes in its service and stream).
        streams: Stream names the faults apply to (empty: all).
    """

    drop: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    delay_ms: float = 0.0
    reorder_ms: float = 30.0
    seed: int = 0
    streams: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        for name in ("drop", "duplicate", "reorder"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ConfigError(f"faults: {name} must be a probability in [0, 1], got {getattr(self, name)}")
        if self.delay_ms < 0 or self.reorder_ms < 0:
            raise ConfigError("faults: delays must be >= 0 ms")

    @classmethod
    def parse(cls, spec: str) -> FaultSettings:
        """From `drop=0.05,duplicate=0.05,reorder=0.1,delay_ms=5,seed=3,streams=state+goal`.

        Raises:
            ConfigError: an unknown key or a bad value, named.
        """
        known = {f.name for f in fields(cls)}
        floats: dict[str, float] = {}
        seed = 0
        streams: tuple[str, ...] = ()
        for part in (p.strip() for p in spec.split(",") if p.strip()):
            key, sep, value = part.partition("=")
            if not sep or key not in known:
                raise ConfigError(f"faults: {part!r} is not KEY=VALUE with KEY one of {', '.join(sorted(known))}")
            try:
                if key == "streams":
                    streams = tuple(v for v in value.split("+") if v)
                elif key == "seed":
                    seed = int(value)
                else:
                    floats[key] = float(value)
            except ValueError:
                raise ConfigError(f"faults: bad value in {part!r}") from None
        d = cls()
        return cls(drop=floats.get("drop", d.drop), duplicate=floats.get("duplicate", d.duplicate),
                   reorder=floats.get("reorder", d.reorder), delay_ms=floats.get("delay_ms", d.delay_ms),
                   reorder_ms=floats.get("reorder_ms", d.reorder_ms), seed=seed, streams=streams)

    def applies_to(self, stream: str) -> bool:
        """Whether `stream` gets faults."""
        return not self.streams or stream in self.streams


class FaultInjector:
    """The faults of one subscription: what becomes of each arriving sample."""

    def __init__(self, settings: FaultSettings, stream: str) -> None:
        """`stream` names the subscription (the bus uses `role/instance/stream`, so every subscriber of a stream
        gets faults of its own)."""
        self.s = settings
        self.rng = random.Random(f"{settings.seed}/{stream}")
        self.counts = {"dropped": 0, "duplicated": 0, "reordered": 0}

    def deliveries(self, payload: bytes) -> list[tuple[float, bytes]]:
        """The (delay [s], payload) deliveries of one arriving sample: none (dropped), one, or two (duplicated)."""
        r = self.rng
        if r.random() < self.s.drop:
            self.counts["dropped"] += 1
            return []
        delay = r.uniform(0.0, self.s.delay_ms) / 1e3 if self.s.delay_ms > 0 else 0.0
        if r.random() < self.s.reorder:
            self.counts["reordered"] += 1
            delay += self.s.reorder_ms / 1e3
        out = [(delay, payload)]
        if r.random() < self.s.duplicate:
            self.counts["duplicated"] += 1
            out.append((delay + r.uniform(0.0, 0.01), payload))
        return out


class Arrivals:
    """Restores order on one subscription: drops stale messages of `latest` streams and exact duplicates.

    Args:
        latest: The stream keeps only its newest value per sender and key.
        memory: How many recent message ids are remembered for duplicate detection.
    """

    def __init__(self, latest: bool, memory: int = 4096) -> None:
        self.latest = latest
        self.memory = memory
        self._newest: dict[tuple[str, str], tuple[int, int, int]] = {}
        self._seen: OrderedDict[tuple[str, str, int, int], None] = OrderedDict()

    def accept(self, hdr: Header, key: str) -> str | None:
        """None to deliver the message, else why not (`stale` or `duplicate`)."""
        ident = (key, hdr.sender, hdr.seq, hdr.t_mono_ns)
        if ident in self._seen:
            return "duplicate"
        self._seen[ident] = None
        if len(self._seen) > self.memory:
            self._seen.popitem(last=False)
        if self.latest:
            slot = (hdr.sender, key)
            newest = self._newest.get(slot)
            if newest is not None:
                t, seq, wall = newest
                window_ns = RESTART_WINDOW_S * 1e9
                # a restarted sender's clocks: its monotonic one starts anew, its wall clock goes on; a replayed
                # old message has both in the past
                restarted = hdr.t_mono_ns < t - window_ns and hdr.t_wall_ns >= wall - window_ns
                if not restarted and (hdr.t_mono_ns, hdr.seq) < (t, seq):
                    return "stale"
            self._newest[slot] = (hdr.t_mono_ns, hdr.seq, hdr.t_wall_ns)
        return None
