"""arbiter: turns planner intents into approved goals (reservations, separation, crossings, geofence) and relays
emergency stop and land-all.

In: `Streams.INTENT`, `STATE`, `ESTOP`, `LAND_ALL`. Out: `GOAL` (one per intent: the intent
itself or a hold at the drone's pose, with the reason), and, once latched, the e-stop or land-all again every
second so a bridge that missed it still stops. The decisions are `shared.coord.arbiter.Arbiter`'s.
"""

from __future__ import annotations

import argparse
import threading
import time
from dataclasses import dataclass, field

from services.runtime import service_runtime
from shared.bus.streams import Streams
from shared.bus.zenoh_bus import BusSettings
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
    core = Arbiter(settings.rules)
    with service_runtime(bus_settings, "arbiter", "main", stop) as rt:
        bus = rt.bus
        for stream in (Streams.INTENT, Streams.STATE, Streams.ESTOP, Streams.LAND_ALL):
            rt.subscribe(stream)
        rt.announce()
        latched_msg: EStop | LandAll | None = None
        next_relay = 0.0
        while not rt.stop.is_set():
            item = rt.next(0.2)
            match item.msg if item is not None else None:
                case AgentState() as st:
                    core.update_pose(st.agent, st.x_m, st.y_m, st.yaw_rad, st.mode in FLYING,
                                     st.goal_id if st.at_goal else None, lost=st.mode == "lost")
                case Intent() as it:
                    v = core.decide(it.agent, it.x_m, it.y_m, it.yaw_rad)
                    bus.publish(Streams.GOAL, Goal(
                        hdr=bus.stamp(), agent=it.agent, goal_id=v.goal_id, x_m=v.x_m, y_m=v.y_m,
                        z_m=settings.rules.flight_height_m, yaw_rad=v.yaw_rad, intent_seq=it.hdr.seq,
                        hold=not v.approved, reason=v.reason), agent=it.agent)
                case EStop() | LandAll() as cmd if cmd.hdr.sender != bus.stamp.sender:  # not our own relay
                    core.latch("estop" if isinstance(cmd, EStop) else "landing")
                    if isinstance(cmd, EStop) or not isinstance(latched_msg, EStop):
                        latched_msg = cmd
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


def settings_from(args: argparse.Namespace) -> ArbiterServiceSettings:
    """Settings from parsed CLI options."""
    fence = tuple(float(v) for v in args.fence.split(",")) if args.fence else None
    if fence is not None and len(fence) != 4:
        raise SystemExit("--fence needs x_min,y_min,x_max,y_max")
    return ArbiterServiceSettings(rules=ArbiterSettings(min_separation_m=args.min_separation, fence_m=fence,
                                                        flight_height_m=args.height))
