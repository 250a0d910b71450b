"""A viewer that joins a mission under way: the map and its belief so far from the map queries (a map server or a
replay answers them), for the dashboard and the live Foxglove view."""

from __future__ import annotations

import threading

from services.monitor.scene import MissionScene
from shared.bus.streams import Streams
from shared.bus.zenoh_bus import Bus


def join_map(bus: Bus, scene: MissionScene, lock: threading.Lock) -> bool:
    """Give `scene` the mission's map and current belief if it has none yet (True once it has a map); the queries
    wait at most 1 s (map info) and 2 s (snapshot). The loaded belief is not a change (`scene.changed` is
    emptied): a viewer that has just joined draws the whole map."""
    if scene.map is not None:
        return True
    info = bus.query(Streams.MAP_INFO, timeout_s=1.0)
    if info is None:
        return False
    snap = bus.query(Streams.MAP_SNAPSHOT, timeout_s=2.0)
    with lock:
        scene.set_info(info)
        if snap is not None:
            scene.load_snapshot(snap)
        scene.changed = []
    return True
