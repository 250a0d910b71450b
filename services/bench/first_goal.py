"""How long a fresh mission's first goal takes: `marvel up` (4 drones, generated:3, speed 20) from a source tree,
timed on the bus from the launch to the planners' first intent and to the arbiter's first approved goal.

    python -m services.bench.first_goal [--tree DIR] [--runs N]

`--tree` runs another checkout's code (a `git worktree` of an older commit) with this virtual environment.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from shared.bus.streams import Streams
from shared.bus.zenoh_bus import Bus, BusSettings, free_tcp_endpoint
from shared.errors import SwarmError
from shared.msgs.models import Goal, Intent


def probe(tree: Path, out: Path, mission: str) -> tuple[float, float]:
    """(first intent, first approved goal) after the launch of one fresh mission [s]."""
    ep = free_tcp_endpoint()
    t0 = time.monotonic()
    with (out / f"{mission}.log").open("wb") as log:
        proc = subprocess.Popen([sys.executable, "-m", "services.cli", "up", "--agents", "4", "--map", "generated:3",
                                 "--speed", "20", "--listen", ep, "--mission", mission, "--no-monitor", "--out",
                                 str(out / mission), "--max-time", "60"], cwd=tree, stdout=log,
                                stderr=subprocess.STDOUT, start_new_session=True)
    first: dict[str, float] = {}
    done = threading.Event()

    def on_intent(_m: Intent, _k: str) -> None:
        first.setdefault("intent", time.monotonic() - t0)

    def on_goal(m: Goal, _k: str) -> None:
        if not m.hold and not m.land:
            first.setdefault("goal", time.monotonic() - t0)
            done.set()

    try:
        deadline = time.monotonic() + 30
        while True:
            try:
                bus = Bus(BusSettings(mission=mission, connect=(ep,), mode="client", connect_timeout_ms=1000),
                          "tester", "main")
                break
            except SwarmError:  # its router is not up yet
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
        bus.subscribe(Streams.INTENT, on_intent)
        bus.subscribe(Streams.GOAL, on_goal)
        done.wait(60)
        bus.close()
    finally:
        os.killpg(proc.pid, signal.SIGINT)
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
    return first["intent"], first["goal"]


def main() -> int:
    """Run the probe and print each mission's figures."""
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--tree", type=Path, default=Path(__file__).resolve().parents[2])
    p.add_argument("--runs", type=int, default=1)
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as d:
        for i in range(args.runs):
            intent, goal = probe(args.tree.resolve(), Path(d), f"fg{i}")
            print(f"{args.tree}: first intent {intent:.2f} s, first approved goal {goal:.2f} s after launch "
                  f"({goal - intent:.2f} s after the first intent)", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
