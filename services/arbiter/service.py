"""arbiter: turns planner intents into approved goals (reservations, separation, crossings, geofence) and relays
emergency stop and land-all.

In: `Streams.INTENT`, `STATE`, `ESTOP`, `LAND_ALL`. Out: `GOAL` (one per intent: the intent
itself or a hold at the drone's pose, with the reason), and, once latched, the e-stop or land-all again every
second so a bridge that missed it still stops. The decisions are `shared.coord.arbiter.Arbiter`'s.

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
from shared.bus.zenoh_bus import BusSettings
from shared.coord.arbiter import Arbiter, ArbiterSettings, StartupGate
from shared.coord.orphans import OrphanPolicy
from shared.msgs.models import AgentState, EStop, Goal, Intent, LandAll, Mission

OBSTACLE = ("takeoff", "flying", "hovering")
"""Modes of a drone the arbiter treats as in the air at its position (one taking off, first or again, included:
nobody is sent over it; it takes goals once its planner sees it flying)."""
AIRBORNE = ("takeoff", "flying", "hovering", "landing")
log = logging.getLogger("marvel.arbiter")


@dataclass(frozen=True)
class ArbiterServiceSettings:
    """Settings of the arbiter service (rules in `rules`)."""

    rules: ArbiterSettings = field(default_factory=ArbiterSettings)
    relay_every_s: float = 1.0
    orphan_land_s: float = 2.0
    """A drone whose planner has been lost this long (and no standby took it over) is landed where it is [s]; 2 s as
    RL-01 asks (docs/reliability.md §1; the PX4 / Crazyflie hold-then-land pattern): a hovering orphan is an obstacle
    its teammates must fly round (at 20 s the kill missions flew 1.57x the baseline on val 3801)."""
    orphan_steady_s: float = 1.5
    """A landed orphan takes off again once its planner has been heard again this long without a loss [s]
    (`shared.coord.orphans.OrphanPolicy`)."""


def main(settings: ArbiterServiceSettings, bus_settings: BusSettings, stop: threading.Event | None = None) -> int:
    """Run the arbiter until stopped."""
    core = Arbiter(settings.rules)
    with service_runtime(bus_settings, "arbiter", "main", stop) as rt:
        bus = rt.bus
        for stream in (Streams.INTENT, Streams.STATE, Streams.ESTOP, Streams.LAND_ALL, Streams.MISSION):
            rt.subscribe(stream)
        rt.announce()
        latched_msg: EStop | LandAll | None = None
        next_relay = 0.0
        gate = StartupGate()
        gate_open = False
        waiting: dict[str, Intent] = {}  # intents that came before the gate opened, newest per drone
        team = TeamWatch((), me="arbiter/main")
        team.attach(rt)
        orphans = OrphanPolicy(land_after_s=settings.orphan_land_s, steady_s=settings.orphan_steady_s,
                               clear_m=settings.rules.min_separation_m)
        modes: dict[str, str] = {}
        complete = False

        def answer(it: Intent) -> None:
            v = core.decide(it.agent, it.x_m, it.y_m, it.yaw_rad)
            bus.publish(Streams.GOAL, Goal(
                hdr=bus.stamp(), agent=it.agent, goal_id=v.goal_id, x_m=v.x_m, y_m=v.y_m,
                z_m=settings.rules.flight_height_m, yaw_rad=v.yaw_rad, intent_seq=it.hdr.seq,
                hold=not v.approved, reason=v.reason), agent=it.agent)

        while not rt.stop.is_set():
            item = rt.next(0.2)
            if item is not None and team.on_item(item.msg, item.t_s):
                continue
            match item.msg if item is not None else None:
                case AgentState() as st:
                    core.update_pose(st.agent, st.x_m, st.y_m, st.yaw_rad, st.mode in OBSTACLE,
                                     st.goal_id if st.at_goal else None, lost=st.mode == "lost", goal_id=st.goal_id)
                    core.seen_goal(st.agent, st.goal_id)
                    if st.agent not in modes:
                        orphans.on_first_state(st.agent, st.mode, time.monotonic())
                    modes[st.agent] = st.mode
                    gate.on_state(st.agent, st.mode in AIRBORNE, st.at_goal, item.t_s if item else 0.0,
                                  goal_id=st.goal_id)
                case Mission(state="complete"):
                    complete = True
                case Intent() as it if not gate.check(time.monotonic()):
                    waiting[it.agent] = it
                case Intent() as it:
                    answer(it)
                case EStop() | LandAll() as cmd if cmd.hdr.sender != bus.stamp.sender:  # not our own relay
                    core.latch("estop" if isinstance(cmd, EStop) else "landing")
                    if isinstance(cmd, EStop) or not isinstance(latched_msg, EStop):
                        latched_msg = cmd
            if not gate_open and gate.check(time.monotonic()):
                gate_open = True
                log.info("knows where every drone will be (%.1f s after the first state): deciding %d waiting "
                         "intents", time.monotonic() - (gate.started_s or 0.0), len(waiting))
            if waiting and gate_open:
                for it in waiting.values():
                    answer(it)
                waiting.clear()
            now = time.monotonic()
            lost = team.lost(now)
            any_planner = bool(team.watch.alive(now, "planner/", team.me))
            if lost and not any_planner and orphans.orphaned:
                # No planner heard at all: the planning host is cut off (a partition looks like this, and heals),
                # or every planner is gone. The drones hold by themselves (no goal comes); nobody is landed.
                log.warning("no planner heard: every drone holds; none is landed while no planner is heard")
            for agent, why in lost.items():
                if any_planner and agent not in orphans.orphaned:
                    log.warning("%s: its planner is lost (%s): it holds; landing in %.0f s unless a planner "
                                "takes it over", agent, why, settings.orphan_land_s)
            positions = {a: (p.x_m, p.y_m) for a, p in core.poses.items()}
            for act in orphans.step(now, lost, any_planner, modes, positions, dict(core.targets), core.latched,
                                    complete):
                p = core.poses.get(act.agent)
                x, y, yaw = (p.x_m, p.y_m, p.yaw_rad) if p else (0.0, 0.0, 0.0)
                bus.publish(Streams.GOAL, Goal(hdr=bus.stamp(), agent=act.agent, goal_id=0, x_m=x, y_m=y,
                                               z_m=0.0 if act.kind == "land" else settings.rules.flight_height_m,
                                               yaw_rad=yaw, intent_seq=0, hold=True, land=act.kind == "land",
                                               takeoff=act.kind == "takeoff", reason=act.reason), agent=act.agent)
                log.warning("%s: %s (%s)", act.agent, "landing it" if act.kind == "land" else "taking it off again",
                            act.reason)
            now = time.monotonic()
            if latched_msg is not None and now >= next_relay:
                next_relay = now + settings.relay_every_s
                if isinstance(latched_msg, EStop):
                    bus.publish(Streams.ESTOP, EStop(hdr=bus.stamp(), reason=f"relay: {latched_msg.reason}"))
                else:
                    bus.publish(Streams.LAND_ALL, LandAll(hdr=bus.stamp(), reason=f"relay: {latched_msg.reason}"))
    return 0


def add_arguments(p: argparse.ArgumentParser) -> None:
    """CLI options of the arbiter."""
    p.add_argument("--min-separation", type=float, default=1.0, help="minimum separation [m]")
    p.add_argument("--fence", default=None, help="geofence x_min,y_min,x_max,y_max [m, map frame]")
    p.add_argument("--height", type=float, default=1.0, help="flight height of goals [m]")
    p.add_argument("--orphan-land", type=float, default=2.0,
                   help="land a drone whose planner has been lost this long [s]")
    p.add_argument("--orphan-steady", type=float, default=ArbiterServiceSettings.orphan_steady_s,
                   help="take a landed orphan off again once its planner has been heard again this long [s]")


def settings_from(args: argparse.Namespace) -> ArbiterServiceSettings:
    """Settings from parsed CLI options."""
    fence = tuple(float(v) for v in args.fence.split(",")) if args.fence else None
    if fence is not None and len(fence) != 4:
        raise SystemExit("--fence needs x_min,y_min,x_max,y_max")
    return ArbiterServiceSettings(rules=ArbiterSettings(min_separation_m=args.min_separation, fence_m=fence,
                                                        flight_height_m=args.height),
                                  orphan_land_s=args.orphan_land, orphan_steady_s=args.orphan_steady)
