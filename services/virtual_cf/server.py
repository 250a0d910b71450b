"""CLI entry of the virtual Crazyflies: serve the `udp://` crazyflies of a fleet file.

    python -m services.virtual_cf.server --crazyflies deploy/crazyflies.yaml [--speedup X] [--control-port P]

serves every crazyflie of the fleet file whose uri starts with `udp://` (on that host:port, from its
`initial_position` / `initial_yaw_deg`), prints `virtual-cf NAME URI` per vehicle, and runs until SIGINT or
SIGTERM (exit code 0). With `--control-port P` it also accepts JSON datagrams on 127.0.0.1:P, answered with JSON
(the messages: `services.virtual_cf.control`).
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

from services.virtual_cf.control import ControlServer
from services.virtual_cf.fleet import VirtualFleet, fleet_settings


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m services.virtual_cf.server",
                                description="Serve the udp:// crazyflies of a fleet file as virtual Crazyflies.")
    p.add_argument("--crazyflies", required=True, type=Path, help="fleet file (deploy/crazyflies.yaml format)")
    p.add_argument("--speedup", type=float, default=1.0, help="divide commanded durations by X (default 1)")
    p.add_argument("--drain-v-per-s", type=float, default=0.0, help="battery drain [V/s] (default 0)")
    p.add_argument("--control-port", type=int, default=None, help="JSON fault/query port on 127.0.0.1")
    return p


def main(argv: list[str] | None = None,
         with_fleet: Callable[[VirtualFleet], Callable[[], None]] | None = None) -> int:
    """Run the fleet until SIGINT/SIGTERM; 0 on a clean stop, 2 on a bad fleet file or a taken port. `with_fleet`
    starts something beside the started fleet (the virtual mocap of its bodies) and returns how to stop it; a
    `SwarmError` it raises is a bad start (2)."""
    from shared.errors import SwarmError

    args = _parser().parse_args(argv)
    if not args.speedup > 0:
        print("virtual-cf: --speedup must be > 0", file=sys.stderr)
        return 2
    try:
        settings = fleet_settings(args.crazyflies, args.speedup, args.drain_v_per_s)
        if not settings:
            raise SwarmError(f"{args.crazyflies}: no crazyflie with a udp:// uri")
        fleet = VirtualFleet(settings)
    except (SwarmError, OSError, ValueError) as e:
        print(f"virtual-cf: {e}", file=sys.stderr)
        return 2
    stop = threading.Event()
    previous: dict[signal.Signals, Any] = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *_: stop.set())
    ctl: ControlServer | None = None
    beside: Callable[[], None] | None = None
    try:
        fleet.start()
        if with_fleet is not None:
            try:
                beside = with_fleet(fleet)
            except SwarmError as e:
                print(f"virtual-cf: {e}", file=sys.stderr)
                return 2
        if args.control_port is not None:
            ctl = ControlServer(fleet, port=args.control_port).start()
        for v in fleet:
            print(f"virtual-cf {v.name} {v.uri}", flush=True)
        if ctl is not None:
            print(f"virtual-cf-control udp://127.0.0.1:{ctl.port}", flush=True)
        while not stop.wait(0.2):
            pass
    except KeyboardInterrupt:
        pass
    except OSError as e:
        print(f"virtual-cf: {e}", file=sys.stderr)
        return 2
    finally:
        if ctl is not None:
            ctl.stop()
        if beside is not None:
            beside()
        fleet.stop()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0


if __name__ == "__main__":
    sys.exit(main())
