"""planner: one per drone. Follows the map deltas and the team's states, keeps its own viewpoint graph, and
publishes the drone's next viewpoint (an intent) each time the drone reaches its current one: asynchronous, each
drone on its own clock, never lockstep.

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

from services.planner.drone import DronePlanner
from services.planner.settings import PlannerSettings
from services.planner.standby import wait_for_orphan
from services.runtime import TeamWatch, service_runtime
from shared.bus.streams import Streams
from shared.bus.zenoh_bus import BusSettings
from shared.msgs.cells import pack_cells, pack_values
from shared.msgs.models import AgentState, Goal, Intent, MapDelta, MapDeltaNack, Mission, Observation
from shared.options import add_options, from_options
from shared.planning.registry import make_planner

log = logging.getLogger("marvel.planner")


def main(settings: PlannerSettings, bus_settings: BusSettings, stop: threading.Event | None = None) -> int:
    """Plan for one drone until stopped (a standby first waits for a drone whose planner is lost)."""
    planner = make_planner(settings.planner)
    took_over = settings.standby
    if settings.standby:
        agent = wait_for_orphan(settings, bus_settings, stop)
        if agent is None:
            return 0
        settings = replace(settings, agent=agent, standby=False)
    with service_runtime(bus_settings, "planner", settings.agent, stop) as rt:
        bus = rt.bus
        rt.announce()
        info = None
        while info is None and not rt.stop.is_set():
            info = bus.query(Streams.MAP_INFO, timeout_s=1.0)
            rt.heartbeat()
        if info is None:
            return 0
        settings = settings.for_mission(info)
        core = DronePlanner(settings, info, planner)
        core.scan_wait_over = took_over  # the drone's surroundings are in the map already: decide at once
        team = TeamWatch(settings.team, me=f"planner/{settings.agent}")
        team.attach(rt)
        for stream in (Streams.MAP_DELTA, Streams.GOAL, Streams.INTENT, Streams.MISSION):
            rt.subscribe(stream)
        rt.subscribe(Streams.STATE, agent=settings.agent)  # our drone at the full rate: its arrivals start a decision
        me = settings.agent  # the teammates at the rate planning needs (`Streams.TEAM_STATE`)
        bus.subscribe(Streams.TEAM_STATE, lambda m, _k: None if m.agent == me else rt.post(m))
        while not rt.stop.is_set():
            if core.sync.need_snapshot:
                snap = bus.query(Streams.MAP_SNAPSHOT, timeout_s=1.0)
                if snap is not None:
                    cells, values = core.sync.load_snapshot(snap)
                    if cells.size:  # the server lost these (restart): give them back
                        bus.publish(Streams.OBSERVATION, Observation(
                            hdr=bus.stamp(), agent=settings.agent, cells=pack_cells(cells),
                            values=pack_values(values)), agent=settings.agent)
                        log.info("%s: sent %d cells the map server had lost", settings.agent, cells.size)
            for item in rt.drain(0.02):
                if team.on_item(item.msg, item.t_s):
                    continue
                match item.msg:
                    case MapDelta() as delta:
                        try:
                            core.sync.on_delta(delta)
                        except ValueError as e:
                            bus.rejections.add("content")
                            log.warning("%s: bad map delta refused: %s", settings.agent, e)
                    case AgentState() as st if not core.on_state(st, item.t_s):
                        bus.rejections.add("content")
                    case Goal() as g if not core.on_goal(g, item.t_s):
                        bus.rejections.add("content")
                    case Intent() as it if it.agent != settings.agent and not core.on_intent(it):
                        bus.rejections.add("content")
                    case Mission() as ms:
                        core.sync.on_mission_rev(ms.rev)
            core.map.track_frontiers()  # once per batch of deltas
            now = time.monotonic()
            revs = core.sync.missing_revs(now)
            if revs and core.sync.epoch is not None:
                nack = MapDeltaNack(hdr=bus.stamp(), agent=settings.agent, epoch=core.sync.epoch, revs=revs)
                bus.publish(Streams.MAP_DELTA_NACK, nack, agent=settings.agent)
            before = set(core.orphans)
            gone = team.lost(now)
            for agent in core.set_orphans(set(gone) - {settings.agent}):
                log.warning("%s: the planner of %s is lost (%s): its area is free to re-plan", settings.agent, agent,
                            gone[agent])
            for agent in before - core.orphans:
                log.info("%s: the planner of %s is back", settings.agent, agent)
            if core.ready(now):
                intent = core.decide(bus.stamp, now)
                if intent is not None:
                    bus.publish(Streams.INTENT, intent, agent=settings.agent)
                rt.errors, rt.decisions = core.errors, core.n_decisions  # in the next heartbeat
        log.info("%s: map deltas: %d revisions asked for again, %d snapshot re-syncs after a gap", settings.agent,
                 core.sync.revs_asked, core.sync.resyncs)
    return 0


def add_arguments(p: argparse.ArgumentParser) -> None:
    """CLI options of a drone's planner (from `PlannerSettings`)."""
    add_options(p, PlannerSettings)


def settings_from(args: argparse.Namespace) -> PlannerSettings:
    """Settings from parsed CLI options."""
    return from_options(PlannerSettings, args)
