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

from services.lifetime import child_environment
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
        # the child ends when this process does (services/lifetime.py), however this process ends
        env = {**os.environ, "PYTHONUNBUFFERED": "1", **child_environment(os.getpid()), **self.envs[name]}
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

    def last_error(self, name: str, tail_bytes: int = 8192) -> str:
        """The line of a child's log that says why it failed: its last `marvel: error:` line, else the last line
        of its last traceback, else its last line (`(empty log)` if none)."""
        try:
            with (self.log_dir / f"{name}.log").open("rb") as f:
                f.seek(0, 2)
                f.seek(max(0, f.tell() - tail_bytes))
                lines = [x.strip() for x in f.read().decode(errors="replace").splitlines() if x.strip()]
        except OSError as e:
            return f"(no log: {e.strerror})"
        for prefix in ("marvel: error:", "Traceback"):
            hits = [i for i, x in enumerate(lines) if x.startswith(prefix)]
            if hits and prefix == "Traceback":
                after = [x for x in lines[hits[-1] + 1:] if not x.startswith(("File ", "^", "~"))]
                return after[-1] if after else lines[-1]
            if hits:
                return lines[hits[-1]]
        errors = [x.split(" ERROR ", 1)[-1].split(" CRITICAL ", 1)[-1] for x in lines
                  if " ERROR " in x or " CRITICAL " in x]  # less the logging prefix: time, service, level
        return (errors or lines or ["(empty log)"])[-1]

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
    dead = children.dead()
    if dead:
        causes = "; ".join(f"{n} exited (code {children.procs[n].returncode}): {children.last_error(n)}"
                           for n in dead)
        raise SwarmError(f"the mission did not start: {causes} (while waiting for {role}; logs: "
                         f"{children.log_dir})")
    raise SwarmError(f"{role} {instance} did not come up within {timeout_s:g} s (logs: {children.log_dir})")
