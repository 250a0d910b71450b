"""map-server: owns the team's belief, merges sensor observations, publishes map deltas and mission progress.

A restarted map server resumes from its last snapshot file under a new `epoch`; planners that see the epoch
change re-sync from its snapshot, keep what they knew (the map never regresses) and send back, as an
observation, the cells the server lost, so the server is whole again within a second.

Streams: in `Streams.OBSERVATION` and `MAP_DELTA_NACK` (revisions a planner missed: published again from the
last `DELTA_HISTORY` deltas); out `MAP_DELTA` (one per observation that changed anything), `MISSION` (2 Hz
and on completion); queryables `MAP_INFO` and `MAP_SNAPSHOT` (late joiners and restarts). The belief and pass
counts are written to `snapshot_path` every `snapshot_every_s`, so a restarted map server resumes its revision.
The snapshot carries the mission identity (mission, run, map hash, sensor settings, team); a map server resumes
only its own run's snapshot, or another run's of the same mission and map with `resume`, and refuses any other
(`shared.msgs.identity`). `MapInfo` publishes the identity.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import logging
import math
import os
import re
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

from services.runtime import service_runtime
from shared.bus.keys import check_id
from shared.bus.recovery import GapTracker, RecoverySettings, SentHistory
from shared.bus.streams import Streams
from shared.bus.zenoh_bus import Bus, BusSettings
from shared.errors import ConfigError, SwarmError
from shared.msgs.cells import pack_cells, pack_values, unpack_change
from shared.msgs.codec import decode, encode
from shared.msgs.identity import Resume, describe, new_run_id, resume_choice
from shared.msgs.models import (
    MapDelta,
    MapDeltaNack,
    MapInfo,
    MapSnapshot,
    Mission,
    MissionIdentity,
    Observation,
    ObservationNack,
)
from shared.options import add_options, from_options, option
from shared.world.config import WorldConfig
from shared.world.mapspec import load_one
from shared.world.replica import MapReplica

log = logging.getLogger("marvel.map-server")
DELTA_HISTORY = 2048
"""Recent deltas kept to publish again when a planner asks (a few minutes of a mission at its busiest)."""
NACK_INTERVAL_S = 0.05
"""At most one delta nack per drone is answered in this time (a planner asks every 0.2 s at most); the rest are
refused and counted, so a flood of nacks cannot make the map server flood the network [s]."""


@dataclass(frozen=True)
class MapServerSettings:
    """Settings of the map server.

    Attributes:
        map: Map spec (file, folder's first map, or `generated:SEED`) of the mission.
        snapshot_path: File for periodic snapshots (resumed on start when it is this run's); None: off.
        snapshot_every_s: Snapshot period [s].
        mission_hz: Rate of mission-progress messages [Hz].
        done_coverage: Coverage above which the mission is complete (the protocol's 0.99).
        run_id: This mission run's id (the launcher's; a restart with the same id resumes its snapshot). Empty:
            a new id is made at start.
        resume: Continue the belief of another run of the same mission and map found at `snapshot_path`.
        fov_deg, range_m: The mission's sensor (part of its identity, published in `MapInfo`).
        team: The mission's drone ids (part of its identity).
        recovery: When to ask a sensor again for scans it numbered that never arrived.
    """

    map: str = option("generated:0", flag="--map", help="map file, folder (first map) or generated:SEED")
    snapshot_path: str | None = option(None, flag="--snapshot", help="snapshot file (this run's is resumed on restart)")
    snapshot_every_s: float = option(2.0, flag="--snapshot-every", help="snapshot period", unit="s")
    mission_hz: float = option(2.0, flag="--mission-hz", help="rate of mission-progress messages", unit="Hz")
    done_coverage: float = option(0.99, flag="--done-coverage", help="coverage above which the mission is complete")
    run_id: str = ""
    resume: bool = option(False, flag="--resume",
                          help="continue the belief of another run of the same mission and map found at --snapshot")
    fov_deg: float = option(WorldConfig.fov_deg, flag="--fov", help="the mission's field of view", unit="deg")
    range_m: float = option(WorldConfig.range_m, flag="--range", help="the mission's sensor range", unit="m")
    team: tuple[str, ...] = option((), flag="--team", help="the mission's drone ids, comma-separated")
    recovery: RecoverySettings = field(default_factory=RecoverySettings)

    def __post_init__(self) -> None:
        WorldConfig(fov_deg=self.fov_deg, range_m=self.range_m)  # checks the sensor
        for a in self.team:
            check_id(a, "drone id")
        if self.run_id and not re.fullmatch(r"[A-Za-z0-9_.-]{1,64}", self.run_id):
            raise ConfigError(f"invalid run id {self.run_id!r}: use 1-64 characters of A-Z, a-z, 0-9, '_', '.', '-'")
        if not (self.snapshot_every_s > 0 and self.mission_hz > 0):
            raise ConfigError("snapshot period and mission rate must be positive")


class MapServer:
    """The map server's state and message handling (no threads of its own)."""

    def __init__(self, settings: MapServerSettings, bus: Bus) -> None:
        self.s, self.bus = settings, bus
        grid = load_one(settings.map)
        self.grid = grid
        h, w = grid.shape
        cfg = WorldConfig(fov_deg=settings.fov_deg, range_m=settings.range_m)
        self.replica = MapReplica(h, w, cfg)
        self.n_free = grid.n_free
        self.lock = threading.Lock()
        self.identity = MissionIdentity(mission=bus.keys.mission, run_id=settings.run_id or new_run_id(),
                                        map_name=grid.name, map_sha256=grid.sha256(), cell_m=cfg.cell_size_m,
                                        fov_deg=cfg.fov_deg, range_m=cfg.range_m, team=list(settings.team))
        self.info = MapInfo(hdr=bus.stamp(), name=grid.name, height=h, width=w, cell_m=cfg.cell_size_m,
                            start_col=grid.start_cell[0], start_row=grid.start_cell[1], n_free=self.n_free,
                            identity=self.identity)
        self.complete = False
        self.delta_bytes: list[int] = []
        self.history: SentHistory[MapDelta] = SentHistory(DELTA_HISTORY)
        """The recent deltas by revision, to publish again when a planner missed one."""
        self.nacked_at: dict[str, float] = {}
        """When each drone's last delta nack was answered [s, monotonic]."""
        self.epoch = time.time_ns()
        """This process's epoch: replicas that see it change re-sync (and send back what this one lost)."""
        self.resumed = False
        """Whether the belief was loaded from the snapshot file at start."""
        self.snapshots_written = 0
        self.snapshot_failures = 0
        """Snapshot writes that failed (the heartbeat's `errors`; `snapshots_written` is its `decisions`)."""
        self.snapshot_errors: dict[str, int] = {}
        """Failed snapshot writes by error (`No space left on device (ENOSPC)`: 12)."""
        self.open_snapshot: Callable[[Path], BinaryIO] = _open_new
        """Opens the snapshot's temporary file for writing (tests: one that fails)."""
        self._failing = False
        log.info("serving %s", describe(self.identity))
        if settings.snapshot_path and Path(settings.snapshot_path).exists():
            self._resume(Path(settings.snapshot_path))
        else:
            log.info("starting from an empty belief (%s)", "no snapshot file yet" if settings.snapshot_path
                     else "snapshots off")

    def _resume(self, path: Path) -> None:
        """Load the snapshot at `path` if it is this mission's; keep another run's aside; refuse another map's.

        Raises:
            SwarmError: the snapshot belongs to another map or mission (the message names both).
        """
        snap = decode(path.read_bytes(), MapSnapshot)
        if snap is None:
            aside = self._keep_aside(path, "unreadable")
            log.warning("snapshot %s is unreadable: starting from an empty belief (kept as %s)", path, aside)
            return
        decision = resume_choice(snap.identity, self.identity, self.s.resume, str(path))
        if decision.choice is Resume.REFUSE:
            log.error("refusing snapshot: %s", decision.reason)
            raise SwarmError(f"map server: refusing snapshot: {decision.reason}")
        if decision.choice is Resume.FRESH:
            assert snap.identity is not None
            aside = self._keep_aside(path, f"run-{snap.identity.run_id}")
            log.info("%s (kept as %s)", decision.reason, aside)
            return
        self.replica.load_snapshot(snap.data, snap.passes, snap.rev)
        self.resumed = True
        log.info("%s at revision %d", decision.reason, snap.rev)

    @staticmethod
    def _keep_aside(path: Path, tag: str) -> Path:
        """Rename a snapshot file that will not be resumed, so the new run never overwrites it."""
        aside = path.with_name(f"{path.name}.{tag}")
        os.replace(path, aside)
        return aside

    def coverage(self) -> float:
        """Known free cells over the ground truth's free cells."""
        return min(1.0, self.replica.n_known_free() / max(self.n_free, 1))

    def on_observation(self, obs: Observation) -> MapDelta | None:
        """Merge one observation; the delta to publish (kept in `history`), or None (nothing changed or bad content,
        counted)."""
        r = self.replica
        try:
            cells, values, passed = unpack_change(obs.cells, obs.values, obs.passed, r.n_cells)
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
        delta = MapDelta(hdr=self.bus.stamp(), rev=base + 1, base_rev=base, cells=pack_cells(changed),
                         values=pack_values(vals), passed=obs.passed, source=obs.agent,
                         arrival_goal_id=obs.arrival_goal_id, epoch=self.epoch)
        self.history.add(delta.rev, delta)
        return delta

    def resend(self, nack: MapDeltaNack, now_s: float) -> list[MapDelta]:
        """The kept deltas a planner asks for, stamped anew (so the receivers that had them drop them by their
        revision, not count them as duplicates); none for another epoch's nack, or for a drone whose last nack was
        answered less than `NACK_INTERVAL_S` ago (counted as a rejection)."""
        if nack.epoch != self.epoch:
            return []
        if now_s - self.nacked_at.get(nack.agent, -math.inf) < NACK_INTERVAL_S:
            self.bus.rejections.add("rate")
            return []
        self.nacked_at[nack.agent] = now_s
        return [d.model_copy(update={"hdr": self.bus.stamp()}) for d in self.history.get(sorted(set(nack.revs)))]

    def snapshot(self) -> MapSnapshot:
        """The whole belief now."""
        with self.lock:
            data, passes = self.replica.snapshot_bytes()
            rev = self.replica.rev
        return MapSnapshot(hdr=self.bus.stamp(), rev=rev, height=self.replica.height, width=self.replica.width,
                           data=data, passes=passes, epoch=self.epoch, identity=self.identity)

    def mission(self) -> Mission:
        """Mission progress now."""
        cov = self.coverage()
        if cov > self.s.done_coverage:
            self.complete = True
        return Mission(hdr=self.bus.stamp(), rev=self.replica.rev, coverage=cov,
                       state="complete" if self.complete else "running")

    def write_snapshot(self) -> bool:
        """Write the snapshot file atomically (`write_atomically`); True if it was written (or snapshots are off).

        A failed write (disk full, read-only, I/O error) never stops the map server: the belief stays in memory and
        is served, the previous snapshot file is left whole, the failure is counted (`snapshot_failures`, sent as
        the heartbeat's `errors`), each distinct error is logged once, and the next period writes again."""
        if not self.s.snapshot_path:
            return True
        path = Path(self.s.snapshot_path)
        try:
            write_atomically(path, encode(self.snapshot()), self.open_snapshot)
        except OSError as e:
            self.snapshot_failures += 1
            why = f"{e.strerror or e} ({errno.errorcode.get(e.errno or 0, type(e).__name__)})"
            if why not in self.snapshot_errors:
                log.error("snapshot write to %s failed: %s; the belief stays in memory and is still served, the "
                          "previous snapshot file is kept, and the write is retried every %.1f s (further failures "
                          "of this kind are counted, not logged)", path, why, self.s.snapshot_every_s)
            self.snapshot_errors[why] = self.snapshot_errors.get(why, 0) + 1
            self._failing = True
            return False
        self.snapshots_written += 1
        if self._failing:
            self._failing = False
            log.info("snapshot written to %s again, after %d failed writes", path, self.snapshot_failures)
        return True


def _open_new(path: Path) -> BinaryIO:
    """Open `path` for writing, truncated."""
    return path.open("wb")


def write_atomically(path: Path, data: bytes, open_file: Callable[[Path], BinaryIO] = _open_new) -> None:
    """Replace `path` by a file holding `data`, atomically: written to `path.tmp` first, then renamed over it, so a
    reader (or a restarted map server) sees the previous file or the new one, never a part; a failed write removes
    the partial `.tmp` (freeing its space) and leaves `path` as it was.

    Raises:
        OSError: the folder cannot be made, or the write, flush or rename failed.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open_file(tmp) as f:
            f.write(data)
        os.replace(tmp, path)
    except OSError:
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)
        raise


def main(settings: MapServerSettings, bus_settings: BusSettings, stop: threading.Event | None = None) -> int:
    """Run the map server until `stop` is set (or SIGINT/SIGTERM)."""
    with service_runtime(bus_settings, "map-server", "main", stop) as rt:
        bus = rt.bus
        srv = MapServer(settings, bus)
        bus.serve(Streams.MAP_INFO, lambda _p: srv.info)
        bus.serve(Streams.MAP_SNAPSHOT, lambda _p: srv.snapshot())
        rt.subscribe(Streams.OBSERVATION)
        rt.subscribe(Streams.MAP_DELTA_NACK)
        rt.announce()  # alive only once it listens: the sensor's first scan waits for this token
        period = 1.0 / settings.mission_hz
        next_mission = next_snap = time.monotonic()
        gaps = GapTracker(settings.recovery)
        while not rt.stop.is_set():
            wait = min(period, max(0.0, next_mission - time.monotonic()))
            batch = [it.msg for it in rt.drain(min(wait, settings.recovery.wait_s) if gaps.pending() else wait)]
            now = time.monotonic()
            for nack in (m for m in batch if isinstance(m, MapDeltaNack)):
                for again in srv.resend(nack, now):
                    bus.publish(Streams.MAP_DELTA, again)
            scans = [m for m in batch if isinstance(m, Observation)]
            # arrival scans first: a planner waits for each of them before it decides
            for obs in sorted(scans, key=lambda o: o.arrival_goal_id < 0):
                if obs.scan_seq >= 0 and not gaps.on_seq(obs.hdr.sender, obs.scan_epoch, obs.scan_seq, now):
                    continue  # merged already (a copy, or asked for twice and both came)
                delta = srv.on_observation(obs)
                if delta is not None:
                    srv.delta_bytes.append(bus.publish(Streams.MAP_DELTA, delta))
            for (sensor, epoch), seqs in gaps.due(now).items():
                bus.publish(Streams.OBSERVATION_NACK, ObservationNack(hdr=bus.stamp(), sensor=sensor,
                                                                      scan_epoch=epoch, seqs=seqs))
            if now >= next_mission or (not srv.complete and srv.coverage() > settings.done_coverage):
                was = srv.complete
                bus.publish(Streams.MISSION, srv.mission())
                if srv.complete and not was:
                    log.info("mission complete at coverage %.4f", srv.coverage())
                next_mission = now + period
            if settings.snapshot_path and now >= next_snap:
                srv.write_snapshot()  # a failure is counted and logged; the next period tries again
                rt.errors, rt.decisions = srv.snapshot_failures, srv.snapshots_written  # in the next heartbeat
                next_snap = now + settings.snapshot_every_s
        if not srv.write_snapshot():
            log.error("the last snapshot could not be written: %s stays at an earlier revision",
                      settings.snapshot_path)
        if srv.snapshot_failures:
            log.info("snapshots: %d written, %d failed (%s)", srv.snapshots_written, srv.snapshot_failures,
                     ", ".join(f"{why}: {n}" for why, n in srv.snapshot_errors.items()))
        log.info("scans: %d asked for again and merged, %d given up, %d copies ignored", gaps.recovered, gaps.lost,
                 gaps.duplicates)
        log.info("deltas: %d published again when a planner asked, %d asked for that were no longer kept",
                 srv.history.resent, srv.history.too_old)
    return 0


def add_arguments(p: argparse.ArgumentParser) -> None:
    """CLI options of the map server (from `MapServerSettings`)."""
    add_options(p, MapServerSettings)


def settings_from(args: argparse.Namespace) -> MapServerSettings:
    """Settings from parsed CLI options (the run id is the bus option's)."""
    return from_options(MapServerSettings, args, run_id=args.run_id or "")
