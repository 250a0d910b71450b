"""arbiter: turns planner intents into approved goals (reservations, separation, crossings, geofence) and relays
emergency stop and land-all. The decisions are `shared.coord.arbiter_loop.ArbiterLoop`'s; this module is its I/O.

In: `Streams.INTENT`, `STATE`, `ESTOP`, `LAND_ALL`. Out: `GOAL` (one per intent: the intent
itself or a hold at the drone's pose, with the reason), and, once latched, the e-stop or land-all again every
second so a bridge that missed it still stops.

Restart (RL-14, docs/reliability.md §2): while no arbiter runs, no goal is approved, so drones finish the goal in flight
and hold; a (re)started arbiter approves nothing until it knows where every drone will be (`StartupGate`: it hears their
states, and waits for drones still flying an earlier goal to arrive), continues their goal numbers, and then decides the
intents that waited (planners re-send unanswered ones).
Planner loss: the arbiter watches the planners (`TeamWatch`); a drone whose planner is lost holds, and is landed
after `orphan_land_s` unless a planner (a standby) takes it over; while no planner at all is heard (the planning
host cut off, which heals), nobody is landed. Once the planner of a landed orphan is back (resumed, restarted, or
a standby under its id) and steady, the spot above the drone clear, the arbiter takes it off again
(`shared.coord.orphans.OrphanPolicy` decides). Both are goals on `Streams.GOAL` (`land=True` with `reason`
"orphan landing: ...", `takeoff=True` with "re-take-off: ..."), and the drone's state shows
landing -> landed -> takeoff -> flying.
"""

from __future__ import annotations

import argparse
import logging
import threading
import time
from dataclasses import dataclass, field

from services.runtime import TeamWatch, service_runtime
from shared.bus.streams import Streams
from shared.bus.zenoh_bus import Bus, BusSettings
from shared.coord.arbiter import ArbiterSettings
from shared.coord.arbiter_loop import ArbiterLoop
from shared.msgs.models import AgentState, EStop, Goal, Intent, LandAll, Mission
from shared.options import add_options, from_options, option

log = logging.getLogger("marvel.arbiter")


@dataclass(frozen=True)
class ArbiterServiceSettings:
    """Settings of the arbiter service (rules in `rules`)."""

    rules: ArbiterSettings = field(default_factory=ArbiterSettings)
    relay_every_s: float = option(1.0, flag="--relay-every", unit="s",
                                  help="period at which a latched e-stop or land-all is sent again")
    orphan_land_s: float = option(2.0, flag="--orphan-land", unit="s",
                                  help="land a drone whose planner has been lost this long (no standby took it over)")
    """2 s as RL-01 asks (docs/reliability.md §1; the PX4 / Crazyflie hold-then-land pattern): a hovering orphan is
    an obstacle its teammates must fly round (at 20 s the kill missions flew 1.57x the baseline on val 3801)."""
    orphan_steady_s: float = option(1.5, flag="--orphan-steady", unit="s",
                                    help="take a landed orphan off again once its planner has been heard again "
                                    "this long without a loss")
    """`shared.coord.orphans.OrphanPolicy`."""


def main(settings: ArbiterServiceSettings, bus_settings: BusSettings, stop: threading.Event | None = None) -> int:
    """Run the arbiter until stopped: messages from the bus into `ArbiterLoop`, what it decides onto the bus."""
    with service_runtime(bus_settings, "arbiter", "main", stop) as rt:
        bus = rt.bus
        for stream in (Streams.INTENT, Streams.STATE, Streams.ESTOP, Streams.LAND_ALL, Streams.MISSION):
            rt.subscribe(stream)
        rt.announce()
        loop = ArbiterLoop(bus.stamp, bus.stamp.sender, settings.rules, settings.relay_every_s,
                           settings.orphan_land_s, settings.orphan_steady_s)
        team = TeamWatch((), me="arbiter/main")
        team.attach(rt)
        while not rt.stop.is_set():
            item = rt.next(0.2)
            if item is not None and team.on_item(item.msg, item.t_s):
                continue
            now = time.monotonic()
            match item.msg if item is not None else None:
                case AgentState() as st:
                    loop.on_state(st, item.t_s if item else now, now)
                case Mission(state="complete"):
                    loop.on_mission_complete()
                case Intent() as it:
                    publish(bus, loop.on_intent(it, now), [])
                case EStop() | LandAll() as cmd:
                    loop.on_command(cmd)
            out = loop.tick(now, team.lost(now), team.any_alive(now))
            for line in out.infos:
                log.info("%s", line)
            for line in out.warnings:
                log.warning("%s", line)
            publish(bus, out.goals, out.commands)
    return 0


def publish(bus: Bus, goals: list[Goal], commands: list[EStop | LandAll]) -> None:
    """Put the core's goals, each on its drone's key, and its relayed commands."""
    for g in goals:
        bus.publish(Streams.GOAL, g, agent=g.agent)
    for c in commands:
        if isinstance(c, EStop):
            bus.publish(Streams.ESTOP, c)
        else:
            bus.publish(Streams.LAND_ALL, c)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """CLI options of the arbiter (from `ArbiterServiceSettings`)."""
    add_options(p, ArbiterServiceSettings)


def settings_from(args: argparse.Namespace) -> ArbiterServiceSettings:
    """Settings from parsed CLI options."""
    return from_options(ArbiterServiceSettings, args)
