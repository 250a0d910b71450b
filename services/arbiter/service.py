"""arbiter: turns planner intents into approved goals (reservations, separation, crossings, geofence) and relays
emergency stop and land-all.

In: `agent/*/intent`, `agent/*/state`, `estop`, `land_all`. Out: `agent/<id>/goal` (one per intent: the intent
itself or a hold at the drone's pose, with the reason), and, once latched, the e-stop or land-all again every
second so a bridge that missed it still stops. The decisions are `shared.coord.arbiter.Arbiter`'s.
"""

from __future__ import annotations

import argparse
import threading
import time
from dataclasses import dataclass, field

from services.runtime import Runtime
from shared.bus.zenoh_bus import Bus, BusSettings
from shared.coord.arbiter import Arbiter, ArbiterSettings
from shared.msgs.models import AgentState, EStop, Goal, Intent, LandAll

FLYING = ("flying", "hovering")


@dataclass(frozen=True)
class ArbiterServiceSettings:
    """Settings of the arbiter service (rules in `rules`)."""

    rules: ArbiterSettings = field(default_factory=ArbiterSettings)
    relay_every_s: float = 1.0


def main(settings: ArbiterServiceSettings, bus_settings: BusSettings, stop: threading.Event | None = None) -> int:
    """Run the arbiter until stopped."""
    bus = Bus(bus_settings, "arbiter", "main")
    rt = Runtime(bus, stop)
    rt.install_signals()
    core = Arbiter(settings.rules)
    try:
        bus.claim()
        k = bus.keys
        bus.subscribe(k.intent(), Intent, rt.handler("intent"))
        bus.subscribe(k.state(), AgentState, rt.handler("state"))
        bus.subscribe(k.estop(), EStop, rt.handler("estop"))
        bus.subscribe(k.land_all(), LandAll, rt.handler("land"))
        latched_msg: EStop | LandAll | None = None
        next_relay = 0.0
        while not rt.stop.is_set():
            item = rt.next(0.2)
            if item is not None:
                what, msg, _ = item
                if what == "state":
                    core.update_pose(msg.agent, msg.x_m, msg.y_m, msg.yaw_rad, msg.mode in FLYING,
                                     msg.goal_id if msg.at_goal else None, lost=msg.mode == "lost")
                elif what == "intent":
                    v = core.decide(msg.agent, msg.x_m, msg.y_m, msg.yaw_rad)
                    bus.publish("goal", k.goal(msg.agent), Goal(
                        hdr=bus.stamp(), agent=msg.agent, goal_id=v.goal_id, x_m=v.x_m, y_m=v.y_m,
                        z_m=settings.rules.flight_height_m, yaw_rad=v.yaw_rad, intent_seq=msg.hdr.seq,
                        hold=not v.approved, reason=v.reason))
                elif what in ("estop", "land"):
                    if msg.hdr.sender != bus.stamp.sender:  # not our own relay
                        core.latch("estop" if what == "estop" else "landing")
                        if what == "estop" or not isinstance(latched_msg, EStop):
                            latched_msg = msg
            now = time.monotonic()
            if latched_msg is not None and now >= next_relay:
                next_relay = now + settings.relay_every_s
                if isinstance(latched_msg, EStop):
                    bus.publish("estop", k.estop(), EStop(hdr=bus.stamp(), reason=f"relay: {latched_msg.reason}"))
                else:
                    bus.publish("land_all", k.land_all(), LandAll(hdr=bus.stamp(),
                                                                   reason=f"relay: {latched_msg.reason}"))
        return 0
    finally:
        bus.close()


def add_arguments(p: argparse.ArgumentParser) -> None:
    """CLI options of the arbiter."""
    p.add_argument("--min-separation", type=float, default=1.0, help="minimum separation [m]")
    p.add_argument("--fence", default=None, help="geofence x_min,y_min,x_max,y_max [m, map frame]")
    p.add_argument("--height", type=float, default=1.0, help="flight height of goals [m]")


def settings_from(args: argparse.Namespace) -> ArbiterServiceSettings:
    """Settings from parsed CLI options."""
    fence = tuple(float(v) for v in args.fence.split(",")) if args.fence else None
    if fence is not None and len(fence) != 4:
        raise SystemExit("--fence needs x_min,y_min,x_max,y_max")
    return ArbiterServiceSettings(rules=ArbiterSettings(min_separation_m=args.min_separation, fence_m=fence,
                                                        flight_height_m=args.height))
