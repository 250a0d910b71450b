"""map-server: owns the team's belief, merges sensor observations, publishes map deltas and mission progress.

A restarted map server resumes from its last snapshot file under a new `epoch`; planners that see the epoch
change re-sync from its snapshot, keep what they knew (the map never regresses) and send back, as an
observation, the cells the server lost, so the server is whole again within a second.

Streams: in `agent/*/observation`; out `map/delta` (one per observation that changed anything), `mission` (2 Hz
and on completion); queryables `map/info` and `map/snapshot` (late joiners and restarts). The belief and pass
counts are written to `snapshot_path` every `snapshot_every_s`, so a restarted map server resumes its revision.
"""

from __future__ import annotations

import argparse
import logging
import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from services.runtime import Runtime
from shared.bus.zenoh_bus import Bus, BusSettings
from shared.msgs.cells import pack_cells, pack_values, unpack_cells, unpack_values
from shared.msgs.codec import decode, encode
from shared.msgs.models import MapDelta, MapInfo, MapSnapshot, Mission, Observation
from shared.world.config import WorldConfig
from shared.world.maps import load_one
from shared.world.replica import MapReplica

log = logging.getLogger("marvel.map-server")


@dataclass(frozen=True)
class MapServerSettings:
    """Settings of the map server.

    Attributes:
        map: Map spec (file, folder's first map, or `generated:SEED`) of the mission.
        snapshot_path: File for periodic snapshots (resumed on start when it matches the map); None: off.
        snapshot_every_s: Snapshot period [s].
        mission_hz: Rate of mission-progress messages [Hz].
        done_coverage: Coverage above which the mission is complete (the protocol's 0.99).
    """

    map: str = "generated:0"
    snapshot_path: str | None = None
    snapshot_every_s: float = 2.0
    mission_hz: float = 2.0
    done_coverage: float = 0.99


class MapServer:
    """The map server's state and message handling (no threads of its own)."""

    def __init__(self, settings: MapServerSettings, bus: Bus) -> None:
        self.s, self.bus = settings, bus
        grid = load_one(settings.map)
        self.grid = grid
        h, w = grid.shape
        self.replica = MapReplica(h, w, WorldConfig())
        self.n_free = grid.n_free
        self.lock = threading.Lock()
        self.info = MapInfo(hdr=bus.stamp(), name=grid.name, height=h, width=w, cell_m=WorldConfig().cell_size_m,
                            start_col=grid.start_cell[0], start_row=grid.start_cell[1], n_free=self.n_free)
        self.complete = False
        self.delta_bytes: list[int] = []
        self.epoch = time.time_ns()
        """This process's epoch: replicas that see it change re-sync (and send back what this one lost)."""
        if settings.snapshot_path and Path(settings.snapshot_path).exists():
            self._resume(Path(settings.snapshot_path))

    def _resume(self, path: Path) -> None:
        snap = decode(path.read_bytes(), MapSnapshot)
        if snap is None or (snap.height, snap.width) != (self.replica.height, self.replica.width):
            log.warning("ignoring snapshot %s: unreadable or for another map", path)
            return
        self.replica.load_snapshot(snap.data, snap.passes, snap.rev)
        log.info("resumed from %s at revision %d", path, snap.rev)

    def coverage(self) -> float:
        """Known free cells over the ground truth's free cells."""
        return min(1.0, self.replica.n_known_free() / max(self.n_free, 1))

    def on_observation(self, obs: Observation) -> MapDelta | None:
        """Merge one observation; the delta to publish, or None (nothing changed or bad content, counted)."""
        r = self.replica
        try:
            cells = unpack_cells(obs.cells, r.n_cells)
            values = unpack_values(obs.values, int(cells.size))
            passed = unpack_cells(obs.passed, r.n_cells)
            with self.lock:
                changed = r.apply(cells, values, passed)
                if changed.size == 0 and passed.size == 0 and obs.arrival_goal_id < 0:
                    return None
                base = r.rev
                r.rev += 1
                vals = r.values_at(changed)
        except ValueError as e:
            self.bus.rejections.add("content")
            log.warning("observation from %s refused: %s", obs.agent, e)
            return None
        return MapDelta(hdr=self.bus.stamp(), rev=base + 1, base_rev=base, cells=pack_cells(changed),
                        values=pack_values(vals), passed=obs.passed, source=obs.agent,
                        arrival_goal_id=obs.arrival_goal_id, epoch=self.epoch)

    def snapshot(self) -> MapSnapshot:
        """The whole belief now."""
        with self.lock:
            data, passes = self.replica.snapshot_bytes()
            rev = self.replica.rev
        return MapSnapshot(hdr=self.bus.stamp(), rev=rev, height=self.replica.height, width=self.replica.width,
                           data=data, passes=passes, epoch=self.epoch)

    def mission(self) -> Mission:
        """Mission progress now."""
        cov = self.coverage()
        if cov > self.s.done_coverage:
            self.complete = True
        return Mission(hdr=self.bus.stamp(), rev=self.replica.rev, coverage=cov,
                       state="complete" if self.complete else "running")

    def write_snapshot(self) -> None:
        """Write the snapshot file atomically."""
        if not self.s.snapshot_path:
            return
        path = Path(self.s.snapshot_path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        tmp.write_bytes(encode(self.snapshot()))
        os.replace(tmp, path)


def main(settings: MapServerSettings, bus_settings: BusSettings, stop: threading.Event | None = None) -> int:
    """Run the map server until `stop` is set (or SIGINT/SIGTERM)."""
    bus = Bus(bus_settings, "map-server", "main")
    rt = Runtime(bus, stop)
    rt.install_signals()
    try:
        bus.ensure_unique("map-server", "main")
        srv = MapServer(settings, bus)
        k = bus.keys
        bus.serve(k.map_info(), lambda _p: srv.info)
        bus.serve(k.map_snapshot(), lambda _p: srv.snapshot())
        bus.subscribe(k.observation(), Observation, rt.handler("obs"))
        bus.claim(unique=False)  # alive only once it listens: the sensor's first scan waits for this token
        period = 1.0 / settings.mission_hz
        next_mission = next_snap = time.monotonic()
        while not rt.stop.is_set():
            batch = rt.drain(min(period, max(0.0, next_mission - time.monotonic())))
            # arrival scans first: a planner waits for each of them before it decides
            for _, obs, _ in sorted(batch, key=lambda it: it[1].arrival_goal_id < 0):
                delta = srv.on_observation(obs)
                if delta is not None:
                    srv.delta_bytes.append(bus.publish("map_delta", k.map_delta(), delta))
            now = time.monotonic()
            if now >= next_mission or (not srv.complete and srv.coverage() > settings.done_coverage):
                was = srv.complete
                bus.publish("mission", k.mission_state(), srv.mission())
                if srv.complete and not was:
                    log.info("mission complete at coverage %.4f", srv.coverage())
                next_mission = now + period
            if settings.snapshot_path and now >= next_snap:
                srv.write_snapshot()
                next_snap = now + settings.snapshot_every_s
        srv.write_snapshot()
        return 0
    finally:
        bus.close()


def add_arguments(p: argparse.ArgumentParser) -> None:
    """CLI options of the map server."""
    p.add_argument("--map", default="generated:0", help="map file, folder (first map) or generated:SEED")
    p.add_argument("--snapshot", default=None, help="snapshot file (resumed on restart)")
    p.add_argument("--snapshot-every", type=float, default=2.0, help="snapshot period [s]")


def settings_from(args: argparse.Namespace) -> MapServerSettings:
    """Settings from parsed CLI options."""
    return MapServerSettings(map=args.map, snapshot_path=args.snapshot, snapshot_every_s=args.snapshot_every)
