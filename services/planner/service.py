"""planner: for one drone, or several (`--agents`) on one map replica, viewpoint graph and planner object. Follows the
map deltas and the team's states (`team_state`, its own drones' too), keeps its own viewpoint graph, and publishes
each served drone's next viewpoint (an intent) each time that drone reaches its current one: asynchronous, each
drone on its own clock, never lockstep, also within one process (a drone's decision starts on its own arrival;
drones that arrive together are decided one after the other in the process's loop).

Cycle: decide -> intent -> the arbiter's goal (approved, or a hold at the drone's pose) -> the drone flies it ->
`at_goal` -> wait until the map holds the arrival scan (`MapDelta.arrival_goal_id`, at most `arrival_wait_s`)
-> decide again. After a hold, the planner waits `hold_backoff_s` before deciding, so a crossing teammate can
pass. A drone that flies again after a landing (the arbiter lands a drone whose planner is lost, and takes it off
again once the planner is back) starts the cycle afresh from where it is: whatever was pending is forgotten.
Any registered planner works (`nearest`, `explorer`, `marvel`, ...): they all see the same `AgentView`
contract as in the lockstep benchmark, with the teammates' approved targets as their nodes and claims.
"""

from __future__ import annotations

import argparse
import logging
import threading
import time
from dataclasses import replace

from services.planner.drone import DronePlanner, TeammateViews
from services.planner.replica_sync import ReplicaSync
from services.planner.settings import PlannerSettings
from services.planner.standby import wait_for_orphans
from services.runtime import TeamWatch, service_runtime
from shared.bus.streams import Streams
from shared.bus.zenoh_bus import BusSettings
from shared.msgs.cells import pack_cells, pack_values
from shared.msgs.models import AgentState, Goal, Intent, MapDelta, MapDeltaNack, Mission, Observation
from shared.options import add_options, from_options
from shared.planning.registry import make_planner

log = logging.getLogger("marvel.planner")


def main(settings: PlannerSettings, bus_settings: BusSettings, stop: threading.Event | None = None) -> int:
    """Plan for the served drones until stopped (a standby first waits for drones whose planner is lost)."""
    took_over = settings.standby
    if settings.standby:
        taken = wait_for_orphans(settings, bus_settings, stop)
        if not taken:
            return 0
        one = {"agent": taken[0]} if len(taken) == 1 else {"agents": taken}
        settings = replace(settings, standby=False, **one)
    served = settings.served
    lead = served[0]
    with service_runtime(bus_settings, "planner", lead, stop, unique=tuple(("planner", a) for a in served[1:])) as rt:
        bus = rt.bus
        stamps = {lead: bus.stamp, **{a: rt.serve_also(a) for a in served[1:]}}
        rt.announce()
        info = None
        while info is None and not rt.stop.is_set():
            info = bus.query(Streams.MAP_INFO, timeout_s=1.0)
            rt.heartbeat()
        if info is None:
            return 0
        settings = settings.for_mission(info)
        sync = ReplicaSync(info, settings.world_config(), served, settings.delta_recovery)
        views = TeammateViews()
        planner = make_planner(settings.planner)  # one for the process: one copy of the team's plan
        cores = {a: DronePlanner(settings.for_drone(a), info, planner, sync, views) for a in served}
        for core in cores.values():
            core.scan_wait_over = took_over  # the drone's surroundings are in the map already: decide at once
        team = TeamWatch(settings.team, me=f"planner/{lead}")
        team.attach(rt)
        for stream in (Streams.MAP_DELTA, Streams.GOAL, Streams.INTENT, Streams.MISSION):
            rt.subscribe(stream)
        # every drone, ours too, at the rate planning needs (`Streams.TEAM_STATE`: 2 Hz, and at once when a drone
        # arrives, changes goal or mode): an arrival starts its decision as soon as the 20 Hz stream would have
        rt.subscribe(Streams.TEAM_STATE)
        name = sync.name
        while not rt.stop.is_set():
            if sync.need_snapshot:
                snap = bus.query(Streams.MAP_SNAPSHOT, timeout_s=1.0)
                if snap is not None:
                    cells, values = sync.load_snapshot(snap)
                    if cells.size:  # the server lost these (restart): give them back
                        bus.publish(Streams.OBSERVATION, Observation(
                            hdr=bus.stamp(), agent=lead, cells=pack_cells(cells), values=pack_values(values)),
                            agent=lead)
                        log.info("%s: sent %d cells the map server had lost", name, cells.size)
            for item in rt.drain(0.02):
                if team.on_item(item.msg, item.t_s) or _take(item.msg, item.t_s, cores, sync):
                    continue
                bus.rejections.add("content")
            sync.map.track_frontiers()  # once per batch of deltas
            now = time.monotonic()
            revs = sync.missing_revs(now)
            if revs and sync.epoch is not None:
                bus.publish(Streams.MAP_DELTA_NACK, MapDeltaNack(hdr=bus.stamp(), agent=lead, epoch=sync.epoch,
                                                                 revs=revs), agent=lead)
            _follow_team(team.lost(now), cores, name)
            for a, core in cores.items():
                now = time.monotonic()  # the decisions before this one took time
                if core.ready(now):
                    intent = core.decide(stamps[a], now)
                    if intent is not None:
                        bus.publish(Streams.INTENT, intent, agent=a)
                    rt.errors, rt.decisions = cores[lead].errors, cores[lead].n_decisions  # in the next heartbeats
                    rt.counts = {b: (c.errors, c.n_decisions) for b, c in cores.items() if b != lead}
                    rt.tick()  # decisions one after the other must not starve the heartbeats
        log.info("%s: map deltas: %d revisions asked for again, %d snapshot re-syncs after a gap", name,
                 sync.revs_asked, sync.resyncs)
    return 0


def _take(msg: object, t_s: float, cores: dict[str, DronePlanner], sync: ReplicaSync) -> bool:
    """Hand one message to the replica or to every drone's cycle; False for one refused (bad content: the cycles'
    checks are the same, so the first refusal stands for all)."""
    match msg:
        case MapDelta() as delta:
            try:
                sync.on_delta(delta)
            except ValueError as e:
                log.warning("%s: bad map delta refused: %s", sync.name, e)
                return False
        case AgentState() as st:
            return all(c.on_state(st, t_s) for c in cores.values())
        case Goal() as g:
            return all(c.on_goal(g, t_s) for c in cores.values())
        case Intent() as it:  # a drone's own intent is its cycle's already
            return all(c.on_intent(it) for a, c in cores.items() if a != it.agent)
        case Mission() as ms:
            sync.on_mission_rev(ms.rev)
    return True


def _follow_team(gone: dict[str, str], cores: dict[str, DronePlanner], name: str) -> None:
    """Tell every drone's cycle which teammates' planners are lost (their areas are free to re-plan), logged
    once per process."""
    lost = set(gone) - set(cores)
    first = next(iter(cores.values()))
    before = set(first.orphans)
    for core in cores.values():
        core.set_orphans(lost)
    for agent in sorted(lost - before):
        log.warning("%s: the planner of %s is lost (%s): its area is free to re-plan", name, agent, gone[agent])
    for agent in sorted(before - lost):
        log.info("%s: the planner of %s is back", name, agent)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """CLI options of a drone's planner (from `PlannerSettings`)."""
    add_options(p, PlannerSettings)


def settings_from(args: argparse.Namespace) -> PlannerSettings:
    """Settings from parsed CLI options."""
    return from_options(PlannerSettings, args)
