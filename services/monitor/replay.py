"""Replay: publish a recording back into Zenoh with its original timing (scaled by a speed), so the dashboard and
the monitor show a past mission as if it were live.

Every message goes out on its recorded key (the mission part swapped for the target mission's id) with its
recorded bytes, from one session at one priority with blocking congestion control, so subscribers get the
messages in the recorded order. Timing follows the recorder's monotonic clock (`publish_time` of the MCAP file).
The Foxglove views are not published (they are not the mission's messages).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from services.monitor.recording import Problem, RecordingReader
from shared.bus.zenoh_bus import Bus, BusSettings
from shared.errors import SwarmError


@dataclass
class ReplayStats:
    """What a replay sent: messages, span of the recording and of the replay [s], and the damage skipped."""

    messages: int = 0
    recorded_s: float = 0.0
    replayed_s: float = 0.0
    late_s_max: float = 0.0
    """Largest delay of a message behind its scheduled time [s]."""
    problems: list[Problem] = field(default_factory=list)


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
    with Bus(bus_settings, "replay", "main") as bus:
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
            stats.messages += 1
            last_rec = s.t_mono_ns
        stats.recorded_s = (last_rec - t0_rec) / 1e9 if t0_rec is not None else 0.0
        stats.replayed_s = clock() - t0
        time.sleep(0.3)  # let the last blocking puts leave before the session closes
    return stats
