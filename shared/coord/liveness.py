"""Who is still there: liveliness tokens plus heartbeats, debounced, as a pure function of events and time.

A peer (`planner/cf1`) is lost when

* its liveliness token has been gone for `confirm_s` (a SIGKILLed or partitioned process: Zenoh drops the token
  when the link closes or its lease runs out), or
* its heartbeat is older than `heartbeat_timeout_s` (a connected process whose loop hangs, is stopped or starves:
  the heartbeat is sent from the service loop), or has not shown progress for that long,

but only while some other peer is still heard (the watcher's own token and heartbeat do not count): when every
token goes at once, or no heartbeat is fresh, the watcher itself is cut off (a router restart, our own link
down), and nobody is declared lost for that. Nor does the watcher's own stall count against anyone: when `lost()`
was not asked for longer than `stall_s` (the watcher was stopped, starved or busy), that time is added to every
peer's clock, so the heartbeats that queued up meanwhile can arrive before anyone is judged.

    >>> w = PeerWatch()
    >>> w.on_token("planner/cf1", True, now=0.0); w.on_token("map-server/main", True, now=0.0)
    >>> w.on_token("planner/cf1", False, now=1.0)
    >>> w.lost(now=1.1), w.lost(now=1.3)
    ({}, {'planner/cf1': 'liveliness token gone'})
"""

from __future__ import annotations

from dataclasses import dataclass, field

HEARTBEAT_TIMEOUT_S = 2.5
"""A service whose last heartbeat is older than this is stale (5 periods of the 2 Hz heartbeat) [s]."""


@dataclass
class _Peer:
    token: bool = False
    token_change_s: float = 0.0
    heartbeat_s: float | None = None
    progress: int = -1
    progress_s: float = 0.0


@dataclass
class PeerWatch:
    """Liveness of the peers a service depends on.

    Attributes:
        confirm_s: A token must stay gone this long before its peer counts as lost [s] (debounces a token that is
            re-declared at once, e.g. across a reconnect).
        heartbeat_timeout_s: A heartbeat older than this, or no progress in it for this long, is a lost peer [s]
            (5 periods of the 2 Hz heartbeat, within the 3 periods of a 1 Hz one of docs/reliability.md §1, RL-02).
        stall_s: A pause of the watcher's own checks longer than this is its own stall, not its peers' [s].
    """

    confirm_s: float = 0.2
    heartbeat_timeout_s: float = HEARTBEAT_TIMEOUT_S
    stall_s: float = 1.0
    peers: dict[str, _Peer] = field(default_factory=dict)
    last_check_s: float | None = None

    def on_token(self, peer: str, alive: bool, now: float) -> None:
        """A liveliness token of `peer` appeared (`alive`) or went."""
        p = self.peers.setdefault(peer, _Peer())
        if p.token != alive:
            p.token, p.token_change_s = alive, now

    def on_heartbeat(self, peer: str, progress: int, now: float) -> None:
        """A heartbeat of `peer` with its loop progress counter."""
        p = self.peers.setdefault(peer, _Peer())
        p.heartbeat_s = now
        if progress != p.progress:
            p.progress, p.progress_s = progress, now

    def _fresh(self, p: _Peer, now: float) -> bool:
        return p.heartbeat_s is not None and now - p.heartbeat_s <= self.heartbeat_timeout_s

    def lost(self, now: float, among: str = "", me: str = "") -> dict[str, str]:
        """The lost peers whose name starts with `among` (`planner/`), each with why; `me`, the watcher's own
        name, is no evidence that the network is there (a session always hears itself)."""
        if self.last_check_s is not None and now - self.last_check_s > self.stall_s:
            gap = now - self.last_check_s
            for p in self.peers.values():
                p.token_change_s += gap
                p.progress_s += gap
                if p.heartbeat_s is not None:
                    p.heartbeat_s += gap
        self.last_check_s = now
        others = [p for n, p in self.peers.items() if n != me]
        tokens_heard = any(p.token for p in others)
        heartbeats_heard = any(self._fresh(p, now) for p in others)
        out = {}
        for name, p in self.peers.items():
            if not name.startswith(among):
                continue
            if not p.token and now - p.token_change_s >= self.confirm_s and tokens_heard:
                out[name] = "liveliness token gone"
            elif p.heartbeat_s is not None and not self._fresh(p, now) and heartbeats_heard:
                out[name] = f"no heartbeat for {now - p.heartbeat_s:.1f} s"
            elif p.heartbeat_s is not None and now - p.progress_s > self.heartbeat_timeout_s and heartbeats_heard:
                out[name] = f"no progress for {now - p.progress_s:.1f} s"
        return out

    def alive(self, now: float, among: str = "", me: str = "") -> list[str]:
        """Peers starting with `among` that are not lost (and hold a token or sent a heartbeat)."""
        return self.present(self.lost(now, among, me), among)

    def present(self, gone: dict[str, str], among: str = "") -> list[str]:
        """Peers starting with `among` that hold a token or sent a heartbeat, other than those in `gone` (a
        judgement of `lost`)."""
        return sorted(n for n, p in self.peers.items() if n.startswith(among) and n not in gone
                      and (p.token or p.heartbeat_s is not None))
