"""Replay: publish a recording back into Zenoh with its original timing (scaled by a speed), so the dashboard and
the monitor show a past mission as if it were live.

Every message goes out on its recorded key (the mission part swapped for the target mission's id) with its
recorded bytes, from one session at one priority with blocking congestion control, so subscribers get the
messages in the recorded order. Timing follows the recorder's monotonic clock (`publish_time` of the MCAP file).
The Foxglove views are not published (they are not the mission's messages). Like the map server, the replay
answers the map queries (`MAP_INFO`, `MAP_SNAPSHOT`) with the map as far as the replay has come (the recorded map
info and the belief built from the recorded deltas), so a dashboard or monitor that joins shows the map at once.
It holds a `replay` liveliness token, so a monitor measures the replayed latencies from the recorded stamps.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from services.monitor.recording import Problem, RecordingReader
from services.monitor.view import REPLAY_ROLE
from shared.bus.streams import Streams
from shared.bus.zenoh_bus import Bus, BusSettings
from shared.errors import SwarmError
from shared.msgs.cells import unpack_change
from shared.msgs.codec import decode
from shared.msgs.models import Header, MapDelta, MapInfo, MapSnapshot
from shared.world.config import WorldConfig
from shared.world.replica import MapReplica


@dataclass
class ReplayStats:
    """What a replay sent: messages, span of the recording and of the replay [s], and the damage skipped."""

    messages: int = 0
    recorded_s: float = 0.0
    replayed_s: float = 0.0
    late_s_max: float = 0.0
    """Largest delay of a message behind its scheduled time [s]."""
    problems: list[Problem] = field(default_factory=list)


class ReplayedMap:
    """The map as far as the replay has come: the recorded map info and the belief from the recorded deltas, for
    the map queries a map server would answer (thread-safe: the queries come on Zenoh's threads)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.info: MapInfo | None = None
        self.replica: MapReplica | None = None
        self.epoch = 0
        self.deltas = 0

    def feed(self, key: str, payload: bytes) -> None:
        """Take one replayed sample (only the map info and deltas matter here; a bad one is skipped)."""
        if key.endswith("/map/info"):
            info = decode(payload, MapInfo)
            if info is not None:
                with self.lock:
                    if self.replica is None or (self.info is not None
                                                and (info.height, info.width) != (self.info.height, self.info.width)):
                        self.replica = MapReplica(info.height, info.width, WorldConfig(cell_size_m=info.cell_m))
                    self.info = info
        elif key.endswith("/map/delta"):
            d = decode(payload, MapDelta)
            with self.lock:
                rep = self.replica
                if d is None or rep is None:
                    return
                try:
                    rep.apply(*unpack_change(d.cells, d.values, d.passed, rep.n_cells))
                except ValueError:
                    return
                rep.rev, self.epoch = max(rep.rev, d.rev), d.epoch
                self.deltas += 1

    def snapshot(self, hdr: Header) -> MapSnapshot | None:
        """The belief so far (None before the map info)."""
        with self.lock:
            rep, info = self.replica, self.info
            if rep is None or info is None:
                return None
            data, passes = rep.snapshot_bytes()
            return MapSnapshot(hdr=hdr, rev=rep.rev, height=rep.height, width=rep.width, data=data, passes=passes,
                               epoch=self.epoch, identity=info.identity)


def retarget(key: str, mission: str) -> str:
    """A recorded key (`marvel/<recorded mission>/...`) under mission `mission`."""
    parts = key.split("/", 2)
    if len(parts) < 3 or parts[0] != "marvel":
        raise SwarmError(f"recorded key {key!r} is not a mission key")
    return f"marvel/{mission}/{parts[2]}"


def replay(path: str | Path, bus_settings: BusSettings, speed: float = 1.0,
           clock: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] = time.sleep,
           stop: Callable[[], bool] = lambda: False) -> ReplayStats:
    """Publish the recording at `path` into `bus_settings.mission` at `speed` times its recorded pace.

    Raises:
        SwarmError: a speed that is not positive, or the network cannot be joined.
    """
    if not speed > 0:
        raise SwarmError(f"--speed must be positive, got {speed}")
    reader = RecordingReader(Path(path))
    stats = ReplayStats(problems=reader.problems)
    with Bus(bus_settings, REPLAY_ROLE, "main") as bus:
        bus.claim(unique=False)  # viewers see a replay: its messages carry the recorded mission's stamps
        shown = ReplayedMap()
        bus.serve(Streams.MAP_INFO, lambda _p: shown.info)
        bus.serve(Streams.MAP_SNAPSHOT, lambda _p: shown.snapshot(bus.stamp()))
        time.sleep(0.5)  # let the session's routes to the subscribers settle before the first message
        t0_rec: int | None = None
        t0 = clock()
        last_rec = 0
        for s in reader.samples():
            if stop():
                break
            if t0_rec is None:
                t0_rec, t0 = s.t_mono_ns, clock()
            due = t0 + (s.t_mono_ns - t0_rec) / 1e9 / speed
            wait = due - clock()
            if wait > 0:
                sleep(wait)
            else:
                stats.late_s_max = max(stats.late_s_max, -wait)
            bus.put_raw(retarget(s.key, bus_settings.mission), s.payload)
            shown.feed(s.key, s.payload)
            stats.messages += 1
            last_rec = s.t_mono_ns
        stats.recorded_s = (last_rec - t0_rec) / 1e9 if t0_rec is not None else 0.0
        stats.replayed_s = clock() - t0
        time.sleep(0.3)  # let the last blocking puts leave before the session closes
    return stats
