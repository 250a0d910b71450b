"""The service processes of a one-machine mission: start (as `python -m services.cli service ...`, niced where
asked, logging to a file each), restart after an exit, wait for their liveliness, stop."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from shared.bus.zenoh_bus import Bus
from shared.errors import SwarmError


@dataclass(frozen=True)
class ChildExit:
    """An exit of a child while it was supervised.

    Attributes:
        name: The child (`planner-cf2`, `map-server`, ...).
        t_s: When the supervisor saw it exited (monotonic [s]).
        code: Its exit code (negative: the signal that ended it).
        restart_t_s: When it was started again (monotonic [s]); None: it exited for good.
        restarts: Its restarts so far, this one included.
    """

    name: str
    t_s: float
    code: int | None
    restart_t_s: float | None
    restarts: int


class Children:
    """The launched service processes."""

    def __init__(self, log_dir: Path) -> None:
        self.log_dir = log_dir
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.specs: dict[str, tuple[list[str], int, str]] = {}
        self.envs: dict[str, dict[str, str]] = {}
        self.restarts: dict[str, int] = {}
        self.gone: dict[str, int | None] = {}
        """Children that exited for good and are no longer supervised, with their exit codes."""
        self.exits: list[ChildExit] = []
        """Every exit seen while supervising, in order: those restarted and those that exited for good."""
        self._died_at: dict[str, float] = {}
        self._logged_gone: set[str] = set()

    def supervise(self, now: float, max_restarts: int, delay_s: float) -> list[str]:
        """Restart children that exited, `delay_s` after they did, at most `max_restarts` times each; returns the
        names of those that exited for good."""
        gone = []
        for name, p in list(self.procs.items()):
            if p.poll() is None:
                continue
            died = self._died_at.setdefault(name, now)
            if self.restarts.get(name, 0) >= max_restarts:
                gone.append(name)
                if name not in self._logged_gone:
                    self._logged_gone.add(name)
                    self.exits.append(ChildExit(name, died, p.returncode, None, self.restarts.get(name, 0)))
                continue
            if now - died >= delay_s:
                args, nice, command = self.specs[name]
                self.restarts[name] = self.restarts.get(name, 0) + 1
                self.exits.append(ChildExit(name, died, p.returncode, now, self.restarts[name]))
                del self._died_at[name]
                self.start(name, args, nice, command, self.envs.get(name))
        return gone

    def start(self, name: str, args: list[str], nice: int = 0, command: str = "service",
              env: dict[str, str] | None = None) -> None:
        """Start `marvel service ...` (or another `command`, such as `router ARGS`) as a child process logging to
        `log_dir/name.log`, `nice` steps below this process's priority, with `env` added to its environment (for
        secrets: unlike argv, another user cannot read a process's environment)."""
        self.log_dir.mkdir(parents=True, exist_ok=True)
        log = (self.log_dir / f"{name}.log").open("ab")
        self.specs[name] = (args, nice, command)
        self.envs[name] = dict(env or {})
        env = dict(os.environ, PYTHONUNBUFFERED="1", **self.envs[name])
        extra = ["--nice", str(nice)] if nice > 0 else []
        argv = ["service", *args[:1], *extra, *args[1:]] if command == "service" else [command, *args]
        self.procs[name] = subprocess.Popen([sys.executable, "-m", "services.cli", *argv], stdout=log,
                                            stderr=subprocess.STDOUT,
                                            stdin=subprocess.DEVNULL, env=env)
        log.close()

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
