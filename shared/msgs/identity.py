"""Mission identities and the one rule for resuming a stored belief.

A map server writes its belief to a snapshot file so that, crashed and restarted within the same mission (by the
launcher, or by hand on another host), it picks up where it was. A snapshot is never the starting point of a
different mission: that is what the identity, stored in the snapshot, is for. The rule (`resume_choice`):

* same identity (mission, run, map content, sensor settings, team): resume;
* same mission, map and settings but another run: a new mission starts from an empty belief, unless the user
  asked to resume (`--resume`), and the old file is kept aside;
* another map, mission or sensor setting, or a snapshot without an identity: refused, with an error naming both.
"""

from __future__ import annotations

import secrets
import time
from dataclasses import dataclass
from enum import Enum

from shared.errors import SwarmError
from shared.msgs.models import MissionIdentity


def new_run_id(wall_s: float | None = None, token: str | None = None) -> str:
    """A unique run id: local start time and 6 random hex digits, e.g. `20261216-154500-3fa2c1`."""
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(time.time() if wall_s is None else wall_s))
    return f"{stamp}-{token if token is not None else secrets.token_hex(3)}"


def describe(ident: MissionIdentity) -> str:
    """One line naming an identity, for logs and errors."""
    team = ",".join(ident.team) or "-"
    return (f"mission {ident.mission} run {ident.run_id}, map {ident.map_name} (sha256 {ident.map_sha256[:12]}), "
            f"FoV {ident.fov_deg:g} deg, range {ident.range_m:g} m, cell {ident.cell_m:g} m, team {team}")


def differences(stored: MissionIdentity, current: MissionIdentity) -> list[str]:
    """What differs between two identities other than the run, as `field: stored -> current` lines."""
    out = []
    if stored.mission != current.mission:
        out.append(f"mission: {stored.mission} -> {current.mission}")
    if stored.map_sha256 != current.map_sha256:
        out.append(f"map: {stored.map_name} (sha256 {stored.map_sha256[:12]}) -> {current.map_name} "
                   f"(sha256 {current.map_sha256[:12]})")
    for name, unit in (("fov_deg", " deg"), ("range_m", " m"), ("cell_m", " m")):
        a, b = getattr(stored, name), getattr(current, name)
        if abs(a - b) > 1e-9:
            out.append(f"{name}: {a:g}{unit} -> {b:g}{unit}")
    if stored.team and current.team and stored.team != current.team:
        out.append(f"team: {','.join(stored.team)} -> {','.join(current.team)}")
    return out


class Resume(Enum):
    """What a map server does with the snapshot file it finds."""

    RESUME = "resume"
    """Load it: it is this mission's own belief."""
    FRESH = "fresh"
    """Start from an empty belief (a new run of the same mission); keep the old file aside."""
    REFUSE = "refuse"
    """Do not start: the file belongs to another map or mission (or cannot be told)."""


@dataclass(frozen=True)
class ResumeDecision:
    """A `Resume` choice and the log line that explains it."""

    choice: Resume
    reason: str


def resume_choice(stored: MissionIdentity | None, current: MissionIdentity, resume_asked: bool,
                  path: str = "the snapshot") -> ResumeDecision:
    """Decide what to do with a snapshot of identity `stored` for a map server of identity `current`.

    Args:
        stored: Identity recorded in the snapshot (None: an old snapshot without one).
        current: This map server's identity.
        resume_asked: The user asked to continue an earlier run's belief (`--resume`).
        path: The snapshot's file name, for the message.
    """
    if stored is None:
        return ResumeDecision(Resume.REFUSE, f"{path} has no mission identity (written by an older version), so "
                              f"it cannot be told to belong to {describe(current)}; remove it or use another path")
    diff = differences(stored, current)
    if diff:
        return ResumeDecision(Resume.REFUSE, f"{path} belongs to another mission: it is {describe(stored)}; this "
                              f"is {describe(current)} ({'; '.join(diff)}); remove it or use another path")
    if stored.run_id == current.run_id:
        return ResumeDecision(Resume.RESUME, f"resuming this mission's own snapshot {path} (run {current.run_id})")
    if resume_asked:
        return ResumeDecision(Resume.RESUME, f"resuming run {stored.run_id}'s belief from {path} as asked "
                              f"(--resume); this run is {current.run_id}")
    return ResumeDecision(Resume.FRESH, f"new mission run {current.run_id}: starting from an empty belief; {path} "
                          f"of run {stored.run_id} is kept aside, not resumed (--resume continues it)")


def mission_sensor(ident: MissionIdentity | None, fov_deg: float | None, range_m: float | None,
                   who: str) -> tuple[float, float]:
    """The sensor (FoV [deg], range [m]) a service runs with: the mission's, as the map server publishes it in
    `MapInfo`. A value the service was also given must agree with it.

    Raises:
        SwarmError: a given value differs from the mission's (both named), or neither is known.
    """
    if ident is None:
        if fov_deg is None or range_m is None:
            raise SwarmError(f"{who}: the map server publishes no sensor settings; give --fov and --range")
        return fov_deg, range_m
    for name, mine, theirs, unit in (("field of view", fov_deg, ident.fov_deg, "deg"),
                                     ("sensor range", range_m, ident.range_m, "m")):
        if mine is not None and abs(mine - theirs) > 1e-9:
            raise SwarmError(f"{who}: {name} {mine:g} {unit} differs from the mission's {theirs:g} {unit} (map "
                             f"server of mission {ident.mission} run {ident.run_id}); drop the option or use "
                             f"{theirs:g}")
    return ident.fov_deg, ident.range_m
