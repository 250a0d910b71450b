"""Recovering lost messages of a numbered stream: the receiver notices gaps in the sender's numbers and asks for
them again, the sender keeps its recent messages to answer. Pure (time passed in); used for the sensor's scans,
whose loss would leave cells unknown that the drones then fly back to see again.

    >>> gaps = GapTracker(RecoverySettings(wait_s=0.1))
    >>> [gaps.on_seq("s", 7, n, 0.0) for n in (0, 1, 3)]    # 2 is missing
    [True, True, True]
    >>> gaps.due(0.05), gaps.due(0.2)                        # asked for once it had time to arrive late
    ({}, {('s', 7): [2]})
    >>> gaps.on_seq("s", 7, 2, 0.3), gaps.on_seq("s", 7, 2, 0.4)   # the answer, then a copy of it
    (True, False)
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Generic, TypeVar

T = TypeVar("T")


@dataclass(frozen=True)
class RecoverySettings:
    """When to ask again for a missing number.

    Attributes:
        wait_s: A gap is asked for only this long after it was noticed (a reordered message may still come) [s].
        retry_s: Ask again this often while it stays missing [s].
        give_up_s: Stop asking (and count it lost) this long after it was noticed [s].
        max_ask: Most numbers asked for in one request.
        max_gap: A jump forward larger than this is not a gap to fill (a sender that skipped on purpose or a
            corrupt number); only its last `max_gap` numbers are asked for, and at most `max_gap` numbers per
            sender are missing at once (the oldest are given up first).
    """

    wait_s: float = 0.1
    retry_s: float = 0.3
    give_up_s: float = 5.0
    max_ask: int = 64
    max_gap: int = 256


@dataclass
class _Sender:
    high: int = -1
    missing: dict[int, list[float]] = field(default_factory=dict)
    """seq -> [noticed_at, asked_at]."""


@dataclass
class GapTracker:
    """The numbers received per (sender, epoch), the missing ones, and which to ask for now."""

    settings: RecoverySettings = field(default_factory=RecoverySettings)
    recovered: int = 0
    lost: int = 0
    duplicates: int = 0
    _senders: dict[str, tuple[int, _Sender]] = field(default_factory=dict)

    def on_seq(self, sender: str, epoch: int, seq: int, now_s: float) -> bool:
        """Record number `seq` of `sender` (numbering `epoch`); False if it was already received (a duplicate:
        not to be merged again) or belongs to an older epoch."""
        cur = self._senders.get(sender)
        if cur is None or epoch > cur[0]:
            cur = (epoch, _Sender())
            self._senders[sender] = cur
        elif epoch < cur[0]:
            self.duplicates += 1
            return False
        st = cur[1]
        if seq > st.high:
            first = max(st.high + 1, seq - self.settings.max_gap)
            for s in range(first, seq):
                st.missing[s] = [now_s, -1e18]
            while len(st.missing) > self.settings.max_gap:  # the oldest go first: at most max_gap per sender
                del st.missing[min(st.missing)]
                self.lost += 1
            st.high = seq
            return True
        if st.missing.pop(seq, None) is not None:
            self.recovered += 1
            return True
        self.duplicates += 1
        return False

    def pending(self) -> int:
        """Numbers missing now, over every sender."""
        return sum(len(st.missing) for _, st in self._senders.values())

    def due(self, now_s: float) -> dict[tuple[str, int], list[int]]:
        """(sender, epoch) -> the missing numbers to ask for now (marked asked); gives up on old ones."""
        s = self.settings
        out: dict[tuple[str, int], list[int]] = {}
        for sender, (epoch, st) in self._senders.items():
            ask: list[int] = []
            for seq, times in sorted(st.missing.items()):
                if now_s - times[0] > s.give_up_s:
                    del st.missing[seq]
                    self.lost += 1
                elif now_s - times[0] >= s.wait_s and now_s - times[1] >= s.retry_s and len(ask) < s.max_ask:
                    times[1] = now_s
                    ask.append(seq)
            if ask:
                out[(sender, epoch)] = ask
        return out


class SentHistory(Generic[T]):
    """The last `capacity` messages a sender numbered, to send again when asked."""

    def __init__(self, capacity: int = 1024) -> None:
        self.capacity = capacity
        self._items: OrderedDict[int, T] = OrderedDict()
        self.resent = 0
        self.too_old = 0

    def add(self, seq: int, item: T) -> None:
        """Keep message number `seq`."""
        self._items[seq] = item
        while len(self._items) > self.capacity:
            self._items.popitem(last=False)

    def get(self, seqs: list[int]) -> list[T]:
        """The kept messages among `seqs` (those no longer kept are counted in `too_old`)."""
        out = [self._items[s] for s in seqs if s in self._items]
        self.resent += len(out)
        self.too_old += len(seqs) - len(out)
        return out
