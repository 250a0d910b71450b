"""monitor: a live terminal view of a mission built on subscriptions only, and an optional recording of every
message (`--record FILE.mcap`, `services.monitor.recording`) for `marvel replay` and `marvel render`.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from services.monitor.foxglove import FoxgloveViews
from services.monitor.recording import Recorder
from services.monitor.view import MissionView
from services.runtime import service_runtime
from shared.bus.streams import Streams
from shared.bus.zenoh_bus import Bus, BusSettings
from shared.msgs.codec import encode
from shared.msgs.models import MapInfo
from shared.options import add_options, from_options, option


@dataclass(frozen=True)
class MonitorSettings:
    """Settings of the monitor.

    Attributes:
        record: File to record every message to (None: no recording).
        refresh_s: Redraw period [s].
        instance: Instance id (several monitors may watch one mission).
        linger_s: A recording monitor keeps recording this long after the mission's end [s].
    """

    record: str | None = option(None, flag="--record", help="record every message of the mission to this file")
    refresh_s: float = option(1.0, flag="--refresh", help="redraw period", unit="s")
    linger_s: float = option(2.0, flag="--linger", help="keep recording this long after the mission's end", unit="s")
    instance: str = option("main", flag="--instance", help="instance id of this monitor")


def attach(bus: Bus, view: MissionView, lock: threading.Lock, recorder: Recorder | None = None) -> None:
    """Feed a view (and a recorder) from every key of the bus's mission."""
    def on_sample(payload: bytes, key: str) -> None:
        t = time.monotonic_ns()
        if recorder is not None:
            recorder.write(t, time.time_ns(), key, payload)
        with lock:
            view.feed(key, payload, t)

    def on_alive(key: str, alive: bool) -> None:
        with lock:
            view.set_alive(key, alive)

    bus.subscribe_raw(bus.keys.everything(), on_sample)
    bus.watch_alive(on_alive)


def open_recording(path: str | Path, views: bool = True) -> Recorder:
    """A `mission.mcap` recorder with the Foxglove views (`services.monitor.foxglove`)."""
    return Recorder(path, FoxgloveViews if views else None)


def record_map_info(bus: Bus, recorder: Recorder, info: MapInfo | None = None) -> MapInfo | None:
    """Put the mission's map (a query answer, so no subscription sees it) into the recording, so that a replay,
    `marvel render` and the views can draw the map; queries the map server unless `info` is given."""
    if info is None:
        info = bus.query(Streams.MAP_INFO, timeout_s=1.0)
    if info is not None:
        recorder.write(time.monotonic_ns(), time.time_ns(), bus.keys.of(Streams.MAP_INFO), encode(info))
    return info


def main(settings: MonitorSettings, bus_settings: BusSettings, stop: threading.Event | None = None) -> int:
    """Show the mission until stopped."""
    view, lock = MissionView(), threading.Lock()
    tty = sys.stdout.isatty()
    with service_runtime(bus_settings, "monitor", settings.instance, stop) as rt:
        rec = open_recording(settings.record) if settings.record else None
        try:
            attach(rt.bus, view, lock, rec)
            rt.announce()
            info = None
            while not rt.stop.wait(settings.refresh_s):
                rt.heartbeat()
                if rec is not None and info is None:
                    info = record_map_info(rt.bus, rec)
                with lock:
                    text = view.render()
                sys.stdout.write(("\x1b[H\x1b[2J" if tty else "") + text + "\n")
                sys.stdout.flush()
            if rec is not None and rt.ended is not None:
                time.sleep(settings.linger_s)  # the landing states and the last figures come after the end
        finally:
            if rec is not None:
                rec.close()
    return 0


def add_arguments(p: argparse.ArgumentParser) -> None:
    """CLI options of the monitor (from `MonitorSettings`)."""
    add_options(p, MonitorSettings)


def settings_from(args: argparse.Namespace) -> MonitorSettings:
    """Settings from parsed CLI options."""
    return from_options(MonitorSettings, args)
