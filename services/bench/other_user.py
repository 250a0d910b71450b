"""Another local user attacking a mission's bus: `python -m services.bench.other_user ENDPOINT MISSION [UID]`.

Loads zenoh and the swarm's message code as the caller (root) (the interpreter lives where only that user can read
it), then drops to `UID` (default: nobody) for good, and tries what the attacker of the one-host bus would: an
e-stop, a forged goal that flies cf2 across the map, a forged land goal for cf3, and forged liveliness tokens of
the map server and the arbiter. Prints one JSON line: each attempt and whether it was sent (a session joined the
bus and published), or the error that refused it.
"""

from __future__ import annotations

import json
import os
import sys
import time


def main() -> int:
    endpoint, mission = sys.argv[1], sys.argv[2]
    uid = int(sys.argv[3]) if len(sys.argv) > 3 else 65534
    from shared.bus.streams import Streams
    from shared.bus.zenoh_bus import Bus, BusSettings
    from shared.errors import SwarmError
    from shared.msgs.models import EStop, Goal

    os.setgroups([])
    os.setgid(uid)
    os.setuid(uid)
    settings = BusSettings(mission=mission, connect=(endpoint,), connect_timeout_ms=1500)

    def estop(bus: Bus) -> None:
        bus.publish(Streams.ESTOP, EStop(hdr=bus.stamp(), reason="attack"))

    def fly(bus: Bus) -> None:
        bus.publish(Streams.GOAL, Goal(hdr=bus.stamp(), agent="cf2", goal_id=900, x_m=30.0, y_m=30.0, z_m=1.0,
                                       yaw_rad=0.0, intent_seq=0, lifespan_s=30.0, reason="attack"), agent="cf2")

    def land(bus: Bus) -> None:
        bus.publish(Streams.GOAL, Goal(hdr=bus.stamp(), agent="cf3", goal_id=901, x_m=0.0, y_m=0.0, z_m=0.0,
                                       yaw_rad=0.0, intent_seq=0, land=True, reason="attack"), agent="cf3")

    def tokens(bus: Bus) -> None:
        bus.declare_alive("map-server", "main")
        bus.declare_alive("arbiter", "main")

    results = {}
    for name, attack in (("estop", estop), ("goal", fly), ("land_goal", land), ("tokens", tokens)):
        try:
            bus = Bus(settings, "operator", "attacker")
        except SwarmError as e:
            results[name] = {"sent": False, "error": str(e)[:300]}
            continue
        try:
            attack(bus)
            time.sleep(0.3)
            results[name] = {"sent": True, "error": None}
        finally:
            bus.close()
    print(json.dumps({"uid": os.getuid(), "results": results}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
