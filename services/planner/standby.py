"""A standby planner: it watches the team, and takes over a drone whose planner is lost (or was never heard of)."""

from __future__ import annotations

import logging
import os
import threading
import time

from services.planner.drone import FLYING
from services.planner.settings import PlannerSettings
from services.runtime import TeamWatch, service_runtime
from shared.bus.streams import Streams
from shared.bus.zenoh_bus import BusSettings
from shared.msgs.models import AgentState, Mission

log = logging.getLogger("marvel.planner")


NO_PLANNER_GRACE_S = 2.0
"""A standby takes over a flying team drone that has flown approved goals and of whose planner it has heard
nothing after watching this long [s]: a standby that starts after a planner died never sees that planner's token
go, so "lost" alone would never name it (a drone that has had no goal yet is left alone: its planner may still be
starting). With the arbiter's default `--orphan-land` of 2 s, a standby started by hand after a planner was lost
finds the drone landed; raise `--orphan-land` to leave time for that."""
ORPHAN_GATHER_S = 0.5
"""After the first orphan, a standby watches this much longer for others [s]: the drones of one planner process
that plans for several lose their planner together, and the standby takes them over together."""
FLYING_RECENT_S = 1.0
"""A drone counts as flying if a state in a flying mode came in this recently [s] (a landed one is left alone)."""


def orphans(lost: dict[str, str], flying_s: dict[str, float], known: set[str], team: tuple[str, ...], now: float,
            watching_since: float, planned: set[str] | frozenset[str] = frozenset()) -> dict[str, str]:
    """Drones a standby may take over, with why: wanting a planner (`flying_s`: a state for which `wants_a_planner`
    holds, flying or orphan-landed, within `FLYING_RECENT_S`), of the
    team (any drone with an empty team), and either `lost` (their planner was seen and went) or, once the standby
    has watched for `NO_PLANNER_GRACE_S`, without a planner the watch ever heard of (`known`: drone ids) although
    one planned for them before (`planned`: drones whose state names an approved goal). The last condition keeps a
    standby started with the mission off the drones whose planners are still starting."""
    out = {}
    for agent, t in flying_s.items():
        if now - t >= FLYING_RECENT_S or (team and agent not in team):
            continue
        if agent in lost:
            out[agent] = lost[agent]
        elif agent not in known and agent in planned and now - watching_since >= NO_PLANNER_GRACE_S:
            out[agent] = f"none heard of in {now - watching_since:.1f} s of watching"
    return out


def wants_a_planner(st: AgentState, complete: bool) -> bool:
    """Whether a drone in this state is one a standby may plan for: flying, or `landed` while the mission is not
    complete (mid-mission only the arbiter lands a drone, as an orphan, and it takes the drone off again once a
    planner plans for it; a battery landing is refused that take-off by its bridge)."""
    return st.mode in FLYING or (st.mode == "landed" and not complete)


def wait_for_orphans(settings: PlannerSettings, bus_settings: BusSettings, stop: threading.Event | None
                     ) -> tuple[str, ...]:
    """A standby planner: wait until drones of the team fly without a planner (`orphans`), or stand where the
    arbiter landed them as orphans (the arbiter takes them off again once the standby plans for them), gather
    those that go within `ORPHAN_GATHER_S` of the first (one planner process's drones), confirm with a liveliness
    query that no planner is there, and return their ids in team order (none if stopped first; one only in the
    secure profile, where a planner's credential writes for one drone)."""
    with service_runtime(bus_settings, "planner", f"standby-{os.getpid() % 1_000_000}", stop) as rt:
        watch = TeamWatch(settings.team, me=f"planner/{rt.bus.instance}")
        watch.attach(rt)
        rt.subscribe(Streams.TEAM_STATE)  # 2 Hz and every change: within FLYING_RECENT_S of a flying drone
        rt.subscribe(Streams.MISSION)
        rt.announce()
        flying: dict[str, float] = {}
        planned: set[str] = set()
        complete = False
        since = time.monotonic()
        found: dict[str, str] = {}
        first_at = 0.0
        while not rt.stop.is_set():
            for item in rt.drain(0.1):
                msg = item.msg
                if watch.on_item(msg, item.t_s):
                    continue
                if isinstance(msg, Mission):
                    complete = complete or msg.state == "complete"
                elif isinstance(msg, AgentState) and wants_a_planner(msg, complete):
                    flying[msg.agent] = item.t_s
                    if msg.goal_id >= 0:
                        planned.add(msg.agent)
            now = time.monotonic()
            for agent, why in orphans(watch.lost(now), flying, watch.known(), settings.team, now, since,
                                      planned).items():
                if agent not in found and not rt.bus.live_instances("planner", agent, 0.3):
                    first_at = first_at or now
                    found[agent] = why
            if found and now - first_at >= ORPHAN_GATHER_S:
                taken = tuple(a for a in (settings.team or sorted(found))  # still free: not taken meanwhile
                              if a in found and not rt.bus.live_instances("planner", a, 0.3))
                if not taken:
                    found, first_at = {}, 0.0
                    continue
                if bus_settings.security is not None:  # a credential writes for one drone: take the first only
                    taken = taken[:1]
                for agent in taken:
                    log.warning("standby: taking over %s (its planner: %s)", agent, found[agent])
                return taken
    return ()
