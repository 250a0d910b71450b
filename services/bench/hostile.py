"""A hostile insider and a witness, for the secure profile's tests: a connected service that writes as someone else,
and a subscriber that counts what of it arrives.

    python -m services.bench.hostile forge --connect tls/10.0.0.1:7447 --security DIR --identity planner/cf1 \\
        --victim cf2 --count 1000          # 1000 intents and goals as cf2, 1000 e-stops
    python -m services.bench.hostile count --connect ... --security DIR --identity monitor/main --seconds 30

Every forged message is marked (`planner` / `reason` = `forged`), so the witness counts only forged ones, whatever
else the mission sends on the same keys. The witness writes its counts as one JSON line on stdout when it ends.
"""

from __future__ import annotations

import argparse
import json
import threading
import time

from shared.bus.streams import Streams
from shared.bus.zenoh_bus import Bus, BusSettings
from shared.msgs.models import EStop, Goal, Intent

MARK = "forged"


def forge(bus: Bus, victim: str, count: int, period_s: float = 0.001) -> dict[str, int]:
    """Publish `count` intents and goals as `victim`'s and `count` e-stops, marked; returns what was sent."""
    for i in range(count):
        hdr = bus.stamp()
        bus.publish(Streams.INTENT, Intent(hdr=hdr, agent=victim, x_m=0.0, y_m=0.0, yaw_rad=0.0, planner=MARK),
                    agent=victim)
        bus.publish(Streams.GOAL, Goal(hdr=hdr, agent=victim, goal_id=10**6 + i, x_m=0.0, y_m=0.0, z_m=1.0,
                                       yaw_rad=0.0, intent_seq=hdr.seq, reason=MARK), agent=victim)
        bus.publish(Streams.ESTOP, EStop(hdr=hdr, reason=MARK))
        time.sleep(period_s)
    return {"intent": count, "goal": count, "estop": count}


class Witness:
    """Counts the marked messages that reach a subscriber."""

    def __init__(self, bus: Bus) -> None:
        self.counts = {"intent": 0, "goal": 0, "estop": 0}
        self._lock = threading.Lock()
        bus.subscribe(Streams.INTENT, lambda m, _k: self._add("intent", m.planner == MARK))
        bus.subscribe(Streams.GOAL, lambda m, _k: self._add("goal", m.reason == MARK))
        bus.subscribe(Streams.ESTOP, lambda m, _k: self._add("estop", m.reason == MARK))

    def _add(self, what: str, marked: bool) -> None:
        if marked:
            with self._lock:
                self.counts[what] += 1


def main(argv: list[str] | None = None) -> int:
    """`forge` or `count` (see the module docstring)."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("what", choices=("forge", "count"))
    p.add_argument("--connect", required=True)
    p.add_argument("--mission", default="up")
    p.add_argument("--security", default=None)
    p.add_argument("--identity", default="planner/cf1", help="ROLE/INSTANCE whose credential to use")
    p.add_argument("--victim", default="cf2")
    p.add_argument("--count", type=int, default=1000)
    p.add_argument("--seconds", type=float, default=30.0, help="count: how long to listen [s]")
    a = p.parse_args(argv)
    role, _, inst = a.identity.partition("/")
    bus = Bus(BusSettings(mission=a.mission, connect=(a.connect,), security=a.security), role, inst)
    try:
        if a.what == "forge":
            sent = forge(bus, a.victim, a.count)
            time.sleep(1.0)  # let the last ones leave
            print(json.dumps({"sent": sent}), flush=True)
        else:
            w = Witness(bus)
            bus.claim(unique=False)
            print("witness listening", flush=True)
            time.sleep(a.seconds)
            print(json.dumps({"received": w.counts}), flush=True)
    finally:
        bus.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
