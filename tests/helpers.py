"""Helpers of the system tests: waiting with a deadline, `marvel` child processes in their own sessions, a test
client on the bus, the processes of a session."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

from shared.bus.zenoh_bus import Bus, BusSettings, free_tcp_endpoint

__all__ = [
    "await_for",
    "client",
    "free_tcp_endpoint",
    "queryable_ready",
    "run_mission",
    "sentinel_round_trip",
    "spawn",
    "start_up",
    "stop",
    "wait_until",
]


def wait_until(predicate: Callable[[], bool], timeout_s: float, poll_s: float = 0.02) -> bool:
    """Poll `predicate` until it holds or `timeout_s` passed; its last value."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(poll_s)
    return bool(predicate())


def await_for(cond: Callable[[], bool], timeout: float, what: str) -> None:
    """`wait_until` that fails the test, naming `what`, when the deadline passes."""
    if not wait_until(cond, timeout, 0.05):
        raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def spawn(*args: str, log: Path, cwd: Path | None = None) -> subprocess.Popen[bytes]:
    """`marvel ARGS` in a new session (its own process group), stdout and stderr to `log`."""
    f = log.open("wb")
    p = subprocess.Popen([sys.executable, "-m", "services.cli", *args], stdout=f, stderr=subprocess.STDOUT,
                         start_new_session=True, cwd=cwd)
    f.close()
    return p


def stop(procs: list[subprocess.Popen[bytes]], grace: float = 5.0) -> None:
    """SIGINT each process group this test started, then SIGKILL what is left after `grace` seconds."""
    for p in procs:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGINT)
    deadline = time.monotonic() + grace
    for p in procs:
        try:
            p.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(5)


def client(endpoint: str, mission: str, timeout: float = 30.0) -> Bus:
    """A test's client session on `endpoint`, retried until the router is up or `timeout` seconds passed."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            return Bus(BusSettings(mission=mission, connect=(endpoint,), mode="client", connect_timeout_ms=1000),
                       "tester", "main")
        except Exception:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.3)


def start_up(tmp: Path, mission: str, agents: int, map_spec: str, *extra: str) -> tuple[subprocess.Popen[bytes], str]:
    """`marvel up` as a subprocess on a fresh loopback endpoint (no monitor drawing)."""
    ep = free_tcp_endpoint()
    proc = spawn("up", "--agents", str(agents), "--map", map_spec, "--listen", ep, "--mission", mission,
                 "--no-monitor", "--out", str(tmp), *extra, log=tmp / "up.log")
    return proc, ep


def sentinel_round_trip(sub: Bus, pub: Bus, timeout_s: float = 10.0) -> None:
    """Return once `pub`'s puts reach `sub`: `sub` declares a subscriber on a sentinel key after the test's own
    subscriptions and `pub` puts on it every 50 ms until one arrives. A session's declarations and puts travel in
    order, so the subscriptions declared before are in place end to end, and `pub`'s puts made before have arrived.
    `sub` and `pub` may be the same session (a peer's own puts reach its own subscribers)."""
    key = f"{sub.keys.root}/test-sentinel/{uuid.uuid4().hex}"
    seen = threading.Event()
    decl = sub.session.declare_subscriber(key, lambda _sample: seen.set())
    try:
        deadline = time.monotonic() + timeout_s
        while not seen.is_set():
            if time.monotonic() > deadline:
                raise AssertionError(f"no sentinel from {pub.role}/{pub.instance} reached {sub.role}/{sub.instance} in "
                                     f"{timeout_s} s")
            pub.put_raw(key, b"sentinel")
            seen.wait(0.05)
    finally:
        decl.undeclare()


def queryable_ready(bus: Bus, key: str, timeout_s: float = 10.0) -> None:
    """Return once a query on `key` from `bus` gets a reply (the queryables are declared end to end)."""
    deadline = time.monotonic() + timeout_s
    while not any(True for _ in bus.session.get(key, timeout=0.5)):
        if time.monotonic() > deadline:
            raise AssertionError(f"no reply to a query on {key} in {timeout_s} s")


def run_mission(tmp: Path, mission: str, agents: int, map_spec: str, *extra: str, wait_s: float = 360.0
                ) -> tuple[int, dict[str, Any]]:
    """`start_up` to its end (stopped after `wait_s` seconds): its exit code and its run's report.json."""
    proc, _ = start_up(tmp, mission, agents, map_spec, *extra)
    try:
        rc = proc.wait(wait_s)
    finally:
        stop([proc])
    return rc, json.loads((tmp / "latest" / "report.json").read_text())
