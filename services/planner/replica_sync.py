"""A planner's map replica kept in step with the map server: the first snapshot, deltas applied in revision order
(early ones held until the missing ones arrive), missing revisions asked for again, and a re-sync from a snapshot
when a gap stays open or the server restarts. No I/O: messages and time are passed in; what to send back
(`missing_revs`, the cells `load_snapshot` returns) is returned."""

from __future__ import annotations

import logging
import math

import numpy as np

from shared.bus.recovery import RecoverySettings
from shared.msgs.cells import unpack_change
from shared.msgs.models import MapDelta, MapInfo, MapSnapshot
from shared.world.config import WorldConfig
from shared.world.replica import PlanningMap

log = logging.getLogger("marvel.planner")
REORDER_WINDOW = 256
"""Most deltas held while they wait for a missing earlier one (asked for again from the map server); beyond
that, or once a gap stays open for `RecoverySettings.give_up_s`, the replica re-syncs from a snapshot."""


class ReplicaSync:
    """One planner process's replica of the mission map, shared by the drones it plans for, and where it stands
    against the map server's."""

    def __init__(self, info: MapInfo, cfg: WorldConfig, agents: tuple[str, ...], recovery: RecoverySettings) -> None:
        self.map = PlanningMap(info.height, info.width, (info.start_col, info.start_row), cfg)
        self.agents = agents
        """The drones whose scans `scanned` and `arrivals` follow (those the planner process plans for)."""
        self.name = ",".join(agents)
        self.recovery = recovery
        self.synced = False
        self.need_snapshot = True
        self.early: dict[int, MapDelta] = {}
        """Deltas that arrived before their base revision, by base revision."""
        self.epoch: int | None = None
        """The map server epoch our replica follows (None before the first snapshot)."""
        self.server_rev = 0
        """The newest map revision known to exist (from a delta or the mission's progress)."""
        self.gap: tuple[int, float, float] | None = None
        """While revisions are missing: (our revision, when it last advanced, when the gap was noticed)."""
        self.gap_asked = -math.inf
        self.revs_asked = 0
        """Revisions asked for again (`MapDeltaNack`), over the run."""
        self.resyncs = 0
        """Snapshot re-syncs after a gap (not the first load, not a map-server restart)."""
        self.scanned: set[str] = set()
        """Drones of `agents` with a scan in the replica."""
        self.arrivals: dict[str, set[int]] = {a: set() for a in agents}
        """Per drone of `agents`: goal ids whose arrival scan is in the replica."""

    def load_snapshot(self, snap: MapSnapshot) -> tuple[np.ndarray, np.ndarray]:
        """Start from a snapshot, or re-sync after a gap or a map-server restart: the first load takes the snapshot
        as is; later ones merge it (our knowledge is kept). Returns cells (and values) we know that the server
        does not, to send back to it."""
        if self.epoch is None:
            self.map.load_snapshot(snap.data, snap.passes, snap.rev)
            lost = (np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.uint8))
        else:
            lost = self.map.merge_snapshot(snap.data, snap.rev)
        if snap.epoch != self.epoch:
            self.server_rev = 0
        self.epoch = snap.epoch
        while self.map.rev in self.early:  # deltas that came after the snapshot's revision
            self._apply(self.early.pop(self.map.rev))
        self.early.clear()
        self.map.track_frontiers()
        self.synced, self.need_snapshot = True, False
        self.server_rev, self.gap = max(self.server_rev, self.map.rev), None
        return lost

    def on_delta(self, d: MapDelta) -> None:
        """Apply a delta in revision order: one that arrives early (its base revision not reached yet) waits for
        the missing ones (`missing_revs` asks for them), up to `REORDER_WINDOW` deltas."""
        m = self.map
        if self.epoch is not None and d.epoch != self.epoch:
            log.warning("%s: the map server restarted (new epoch); re-syncing", self.name)
            self.synced, self.need_snapshot = False, True
            self.early.clear()
            return
        if not self.synced or d.rev <= m.rev:
            return
        self.server_rev = max(self.server_rev, d.rev)
        if d.base_rev != m.rev:
            self.early[d.base_rev] = d
            if len(self.early) > REORDER_WINDOW:
                self._resync(f"{len(self.early)} deltas wait for revision {m.rev + 1}")
            return
        self._apply(d)
        while m.rev in self.early:
            self._apply(self.early.pop(m.rev))
        for stale in [r for r in self.early if r < m.rev]:
            del self.early[stale]

    def on_mission_rev(self, rev: int) -> None:
        """The map server's revision from its mission progress: shows a lost delta that no later one follows."""
        if self.synced:
            self.server_rev = max(self.server_rev, rev)

    def missing_revs(self, now: float) -> list[int]:
        """The revisions to ask the map server for now (`MapDeltaNack`): those after our replica's, up to the
        newest known, that have not arrived `wait_s` after the gap was noticed (a reordered delta may still come),
        asked again every `retry_s`; a gap open for `give_up_s` re-syncs from a snapshot instead."""
        m, r = self.map, self.recovery
        if not self.synced or self.server_rev <= m.rev:
            self.gap = None
            return []
        if self.gap is None:
            self.gap = (m.rev, now, now)
        elif self.gap[0] != m.rev:  # partly filled: the give-up clock starts again, the rest was noticed already
            self.gap = (m.rev, now, self.gap[2])
        _, progress_at, noticed_at = self.gap
        if now - progress_at > r.give_up_s:
            self._resync(f"revision {m.rev + 1} missing for {now - progress_at:.1f} s")
            return []
        if now - noticed_at < r.wait_s or now - self.gap_asked < r.retry_s:
            return []
        self.gap_asked = now
        revs = [v for v in range(m.rev + 1, self.server_rev + 1) if v - 1 not in self.early][:r.max_ask]
        self.revs_asked += len(revs)
        return revs

    def _resync(self, why: str) -> None:
        log.warning("%s: map delta gap (%s); re-syncing from a snapshot", self.name, why)
        self.synced, self.need_snapshot = False, True
        self.early.clear()
        self.gap = None
        self.resyncs += 1

    def _apply(self, d: MapDelta) -> None:
        m = self.map
        m.apply(*unpack_change(d.cells, d.values, d.passed, m.n_cells))
        m.rev = d.rev
        seen = self.arrivals.get(d.source)
        if seen is not None:
            self.scanned.add(d.source)
            if d.arrival_goal_id >= 0:
                seen.add(d.arrival_goal_id)
