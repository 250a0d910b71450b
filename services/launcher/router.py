"""`marvel router`: the base station's Zenoh router as a process of its own, with the exposure check and, on the
secure profile, zenoh's access-control log kept to its denials."""

from __future__ import annotations

import argparse
import json
import os
import sys
from dataclasses import replace


def run_router(args: argparse.Namespace) -> int:
    """Run a Zenoh router (the base station's) until Ctrl-C."""
    import signal
    import threading

    from shared.bus.exposure import check_exposure
    from shared.bus.zenoh_bus import Bus, BusSettings, zenoh_config
    from shared.options import from_options

    settings = from_options(BusSettings, args, mode="router")
    if not settings.listen and not settings.config_file:
        settings = replace(settings, listen=("tls/127.0.0.1:7447" if settings.security else "tcp/127.0.0.1:7447",))
    listen = json.loads(zenoh_config(settings, ("router", args.name)).get_json("listen/endpoints"))
    exposed = check_exposure(listen, args.insecure, secured=args.security is not None)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    if args.security and "RUST_LOG" not in os.environ:
        keep_acl_denials_only()
    if args.realtime:
        from services.priority import raise_loop_priority

        print(raise_loop_priority(True), flush=True)
    with Bus(settings, "router", args.name):
        print(f"zenoh router listening on {', '.join(listen)} (multicast scouting off); Ctrl-C to stop", flush=True)
        if exposed:
            print(f"INSECURE: {', '.join(exposed)} is reachable from other hosts with no TLS, authentication or "
                  "access control", flush=True)
        elif not args.security:
            print("INSECURE: no TLS, authentication or access control: any user of this host can join "
                  f"{', '.join(listen)}; --security DIR for the secure profile", flush=True)
        if args.security:
            print(f"secure profile {args.security}: mutual TLS, credentials and the access-control list of "
                  f"router/{args.name}; access-control denials go to the log (RUST_LOG=... for more)", flush=True)
        stop.wait()
    return 0


def keep_acl_denials_only() -> None:
    """Filter this process's stdout (where zenoh's log goes): zenoh logs every access-control decision at TRACE,
    the allowed ones too (one line per message); keep the denials (and everything else), drop `is authorized`."""
    import threading

    sys.stdout.flush()
    read_fd, write_fd = os.pipe()
    original = os.dup(1)
    os.dup2(write_fd, 1)
    os.close(write_fd)

    def pump() -> None:
        with os.fdopen(read_fd, "rb") as src, os.fdopen(original, "wb", buffering=0) as dst:
            for line in src:
                if b" is authorized to " not in line:
                    dst.write(line)

    threading.Thread(target=pump, daemon=True, name="acl-log").start()
