"""A hostile insider and a witness, for the secure profile's tests: a connected service that writes as someone else,
and a subscriber that counts what of it arrives; and a flood of bad input on every key of a mission
(RL-07, docs/reliability.md §6).

    python -m services.bench.hostile forge --connect tls/10.0.0.1:7447 --security DIR --identity planner/cf1 \\
        --victim cf2 --count 1000          # 1000 intents and goals as cf2, 1000 e-stops
    python -m services.bench.hostile count --connect ... --security DIR --identity monitor/main --seconds 30

    python -m services.bench.hostile flood --connect tcp/127.0.0.1:7447 --mission up --rate 1000 --seconds 30

Every forged message is marked (`planner` / `reason` = `forged`), so the witness counts only forged ones, whatever
else the mission sends on the same keys. The witness writes its counts as one JSON line on stdout when it ends.
"""

from __future__ import annotations

import argparse
import json
import random
import threading
import time

import msgpack

from shared.bus.streams import Streams
from shared.bus.zenoh_bus import Bus, BusSettings
from shared.msgs.codec import MAX_PAYLOAD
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


OVERSIZE = b"\x00" * (MAX_PAYLOAD + 1)


def bad_payloads(rng: random.Random, replay: list[bytes]) -> list[bytes]:
    """One of each kind of bad input: random bytes, msgpack of the wrong shape, deep nesting, oversized,
    out-of-range numbers, an unknown kind, and (once some were heard) a replayed real message."""
    hdr = {"sender": "bridge-sim", "seq": rng.randrange(1, 10**6), "t_mono_ns": 1, "t_wall_ns": 1}
    state: dict[str, object] = {"kind": "agent_state_v1", "hdr": hdr, "agent": "cf1", "x_m": float("nan"),
                                "y_m": 1e308 * 10, "z_m": 1.0, "yaw_rad": 0.0}
    out = [rng.randbytes(rng.randrange(1, 300)),
           msgpack.packb([1, 2, {"x": "y"}]),
           b"\x91" * 2000 + b"\x90",  # arrays nested 2000 deep
           OVERSIZE,
           msgpack.packb(state),
           msgpack.packb({**state, "kind": "agent_state_v9", "x_m": 0.0, "y_m": 0.0}),
           msgpack.packb({**state, "x_m": 0.0, "y_m": 0.0, "hdr": {**hdr, "seq": -5}})]
    if replay:
        out.append(rng.choice(replay))
    return [bytes(p) for p in out]


def flood(bus: Bus, rate_hz: float, seconds: float, seed: int = 0) -> dict[str, int]:
    """Send bad input on every key of the mission (every stream, every drone of cf1..cf4) at `rate_hz` for
    `seconds`, replaying real messages heard in the first second too; returns what was sent, by kind."""
    rng = random.Random(seed)
    heard: list[bytes] = []
    bus.subscribe_raw(bus.keys.everything(), lambda payload, _k: heard.append(payload) if len(heard) < 500
                      else None)
    time.sleep(1.0)
    keys = sorted({bus.keys.of(st, **dict.fromkeys(st.parts, a)) for st in Streams.all()
                   for a in ("cf1", "cf2", "cf3", "cf4")})
    sent: dict[str, int] = {}
    t_end = time.monotonic() + seconds
    period = 1.0 / rate_hz
    i = 0
    next_t = time.monotonic()
    while time.monotonic() < t_end:
        payloads = bad_payloads(rng, heard)
        k = i % len(payloads)
        big = k == 3
        if not big or (i // len(payloads)) % 50 == 0:  # oversized ones 1 round in 50: 4 MiB each
            bus.put_raw(keys[i % len(keys)], payloads[k])
            name = ("random", "shape", "nested", "oversize", "range", "kind", "negative_seq", "replay")[k]
            sent[name] = sent.get(name, 0) + 1
        i += 1
        next_t += period
        time.sleep(max(0.0, next_t - time.monotonic()))
    return sent


def main(argv: list[str] | None = None) -> int:
    """`forge`, `count` or `flood` (see the module docstring)."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("what", choices=("forge", "count", "flood"))
    p.add_argument("--connect", required=True)
    p.add_argument("--mission", default="up")
    p.add_argument("--security", default=None)
    p.add_argument("--identity", default="planner/cf1", help="ROLE/INSTANCE whose credential to use")
    p.add_argument("--victim", default="cf2")
    p.add_argument("--count", type=int, default=1000)
    p.add_argument("--seconds", type=float, default=30.0, help="count, flood: how long [s]")
    p.add_argument("--rate", type=float, default=1000.0, help="flood: messages per second")
    a = p.parse_args(argv)
    role, _, inst = a.identity.partition("/")
    bus = Bus(BusSettings(mission=a.mission, connect=(a.connect,), security=a.security), role, inst)
    try:
        if a.what == "flood":
            print(json.dumps({"sent": flood(bus, a.rate, a.seconds)}), flush=True)
        elif a.what == "forge":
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
