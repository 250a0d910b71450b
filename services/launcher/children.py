"""The service processes of a one-machine mission: start (as `python -m services.cli service ...`, niced where
asked, logging to a file each), restart after an exit, wait for their liveliness, stop.

Decisions (priorities):
* The children on the decision loop's and the safety path's critical chain (`LATENCY_CRITICAL`: the router when
  it is a child, map server, sensor, arbiter, bridge) start `URGENT_NICE` (10) steps above this process where
  that is permitted (root or CAP_SYS_NICE, or an RLIMIT_NICE that allows it); the planners, the CPU-heavy ones,
  run niced below it as asked. Not permitted: they keep this process's priority and the launcher says so once.
  MARVEL_PRIORITY=0 in the environment turns this off (and the bridges' SCHED_RR: they inherit it).
  The bridges also put themselves under SCHED_RR (`services.runtime.raise_priority`); nothing else gets a
  real-time policy: a busy map server at real-time priority could delay the e-stop callback on its core.
* Nice only orders processes of one scheduling group: under the kernel's autogroup scheduling a CPU hog started
  from another terminal is in a group of its own with a fair share, whatever the nice here (hence
  `marvel train --idle`, which lowers its own session's group).
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from shared.bus.zenoh_bus import Bus
from shared.errors import SwarmError

LATENCY_CRITICAL = ("router", "map-server", "sensor-sim", "arbiter", "bridge-sim", "bridge-crazyflie")
"""Children started above this process's priority (by the names the launcher gives them)."""
URGENT_NICE = 10
"""How many nice steps above this process the `LATENCY_CRITICAL` children start, where permitted."""
log = logging.getLogger("marvel.launcher")


class Children:
    """The launched service processes."""

    def __init__(self, log_dir: Path) -> None:
        self.log_dir = log_dir
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.specs: dict[str, tuple[list[str], int, str]] = {}
        self.restarts: dict[str, int] = {}
        self.gone: dict[str, int | None] = {}
        """Children that exited for good and are no longer supervised, with their exit codes."""
        self._died_at: dict[str, float] = {}
        self.priorities: dict[str, int] = {}
        """The nice each child was started at."""
        self._warned = False

    def supervise(self, now: float, max_restarts: int, delay_s: float) -> list[str]:
        """Restart children that exited, `delay_s` after they did, at most `max_restarts` times each; returns the
        names of those that exited for good."""
        gone = []
        for name, p in list(self.procs.items()):
            if p.poll() is None:
                continue
            if self.restarts.get(name, 0) >= max_restarts:
                gone.append(name)
                continue
            died = self._died_at.setdefault(name, now)
            if now - died >= delay_s:
                args, nice, command = self.specs[name]
                self.restarts[name] = self.restarts.get(name, 0) + 1
                del self._died_at[name]
                self.start(name, args, nice, command)
        return gone

    def start(self, name: str, args: list[str], nice: int = 0, command: str = "service") -> None:
        """Start `marvel service ...` (or another `command`, such as `router ARGS`) as a child process logging to
        `log_dir/name.log`, `nice` steps below this process's priority."""
        self.log_dir.mkdir(parents=True, exist_ok=True)
        log = (self.log_dir / f"{name}.log").open("ab")
        self.specs[name] = (args, nice, command)
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        extra = ["--nice", str(nice)] if nice > 0 else []
        argv = ["service", *args[:1], *extra, *args[1:]] if command == "service" else [command, *args]
        self.procs[name] = subprocess.Popen([sys.executable, "-m", "services.cli", *argv], stdout=log,
                                            stderr=subprocess.STDOUT,
                                            stdin=subprocess.DEVNULL, env=env)
        log.close()
        base = os.getpriority(os.PRIO_PROCESS, 0)
        self.priorities[name] = min(19, base + max(nice, 0))
        if nice <= 0 and name in LATENCY_CRITICAL and os.environ.get("MARVEL_PRIORITY", "1") != "0":
            self._raise(name, max(-20, base - URGENT_NICE))

    def _raise(self, name: str, nice: int) -> None:
        """Set a just-started child's nice (before it starts threads: they inherit it), or say once why not."""
        try:
            os.setpriority(os.PRIO_PROCESS, self.procs[name].pid, nice)
            self.priorities[name] = nice
        except OSError as e:
            if not self._warned:
                self._warned = True
                log.warning("launcher: router, map server, sensor, arbiter and bridge keep normal priority (nice %d "
                            "needs root or CAP_SYS_NICE: %s); CPU hogs at normal priority will slow the mission",
                            nice, e)

    def forget(self, name: str) -> int | None:
        """Stop supervising an exited child; its exit code."""
        p = self.procs.pop(name)
        self.specs.pop(name, None)
        self._died_at.pop(name, None)
        self.gone[name] = p.returncode
        return p.returncode

    def dead(self) -> list[str]:
        """Children that exited."""
        return [n for n, p in self.procs.items() if p.poll() is not None]

    def stop(self, grace_s: float, settle_s: float = 0.0) -> dict[str, int | None]:
        """Give the children `settle_s` to exit by themselves (they heard the mission end), then SIGINT those
        still running and SIGKILL those still running after `grace_s`; exit codes by name."""
        settle = time.monotonic() + settle_s
        for p in self.procs.values():
            try:
                p.wait(max(0.0, settle - time.monotonic()))
            except subprocess.TimeoutExpired:
                break
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        deadline = time.monotonic() + grace_s
        for p in self.procs.values():
            try:
                p.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(2.0)
        return {**self.gone, **{n: p.returncode for n, p in self.procs.items()}}


def wait_alive(bus: Bus, role: str, instance: str, timeout_s: float, children: Children,
               stop: threading.Event | None = None) -> None:
    """Wait until `role`/`instance` (`*`: any instance) holds a liveliness token.

    Raises:
        SwarmError: it did not come up within `timeout_s`, a child exited meanwhile, or `stop` was set.
    """
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if stop is not None and stop.is_set():
            raise SwarmError(f"interrupted while waiting for {role}")
        if bus.live_instances(role, instance, timeout_s=0.5):
            return
        if children.dead():
            break
        time.sleep(0.1)
    raise SwarmError(f"{role} {instance} did not come up (logs: {children.log_dir}); exited: {children.dead()}")
