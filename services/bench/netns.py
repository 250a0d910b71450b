"""Hosts made of Linux network namespaces, for multi-host tests and benchmarks (needs root and `ip`).

    with NetHosts(("base", "fleet", "planning")) as hosts:     # 10.77.x.1, .2, .3 on one switch
        p = hosts.popen("base", [sys.executable, "-m", "services.cli", "router", ...])
        hosts.cut("fleet")                                      # `ip link set down` on its switch port
        hosts.heal("fleet")

Each host is a namespace with its own loopback and one veth link to a bridge (the switch) that lives in a namespace
of its own, so cutting a host's port cuts it from every other host and nothing else. Names carry the creating
process id, and every address is inside the namespaces made here; `close()` ends the processes started through
`popen` (by their id) and deletes the namespaces, which removes their links.
"""

from __future__ import annotations

import os
import signal
import subprocess
import time
from collections.abc import Sequence
from pathlib import Path
from types import TracebackType
from typing import IO, Self

from shared.errors import SwarmError


def _ip(*args: str) -> None:
    """Run `ip ARGS`, raising with its stderr on failure."""
    r = subprocess.run(["ip", *args], capture_output=True, text=True, check=False)
    if r.returncode != 0:
        raise SwarmError(f"ip {' '.join(args)}: {r.stderr.strip()}")


def netns_available() -> str | None:
    """Why namespace hosts cannot be made here (not root, no `ip`), or None when they can."""
    if os.geteuid() != 0:
        return "needs root (network namespaces)"
    try:
        r = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True, check=False)
    except FileNotFoundError:
        return "needs iproute2 (`ip`)"
    return None if r.returncode == 0 else f"ip netns: {r.stderr.strip()}"


class NetHosts:
    """Namespaces joined by one switch; host `i` has address `10.77.<subnet>.<i + 1>/24`.

    Args:
        names: Host names (short key chunks).
        subnet: Third octet of the hosts' /24 (tests running at once use different ones).
    """

    def __init__(self, names: Sequence[str], subnet: int = 77) -> None:
        if why := netns_available():
            raise SwarmError(f"namespace hosts: {why}")
        self.tag = f"m{os.getpid() % 100000}"
        self.names = tuple(names)
        self.subnet = subnet
        self.switch = f"{self.tag}-sw"
        self.procs: list[subprocess.Popen[bytes]] = []
        self._made: list[str] = []
        try:
            self._build()
        except BaseException:
            self.close()
            raise

    def ns(self, host: str) -> str:
        """The namespace of `host`."""
        return f"{self.tag}-{host}"

    def addr(self, host: str) -> str:
        """The IPv4 address of `host`."""
        return f"10.77.{self.subnet}.{self.names.index(host) + 1}"

    def _port(self, host: str) -> str:
        return f"{self.tag}p{self.names.index(host)}"

    def _build(self) -> None:
        _ip("netns", "add", self.switch)
        self._made.append(self.switch)
        _ip("-n", self.switch, "link", "add", "br0", "type", "bridge")
        _ip("-n", self.switch, "link", "set", "br0", "up")
        for host in self.names:
            ns = self.ns(host)
            _ip("netns", "add", ns)
            self._made.append(ns)
            _ip("-n", ns, "link", "set", "lo", "up")
            _ip("-n", ns, "link", "add", "eth0", "type", "veth", "peer", "name", self._port(host),
                "netns", self.switch)
            _ip("-n", ns, "addr", "add", f"{self.addr(host)}/24", "dev", "eth0")
            _ip("-n", ns, "link", "set", "eth0", "up")
            _ip("-n", self.switch, "link", "set", self._port(host), "master", "br0")
            _ip("-n", self.switch, "link", "set", self._port(host), "up")

    def cut(self, host: str) -> None:
        """Cut `host` from the others (its switch port down)."""
        _ip("-n", self.switch, "link", "set", self._port(host), "down")

    def heal(self, host: str) -> None:
        """Reconnect `host` (its switch port up again)."""
        _ip("-n", self.switch, "link", "set", self._port(host), "up")

    def popen(self, host: str, argv: Sequence[str], log: Path | None = None,
              env: dict[str, str] | None = None) -> subprocess.Popen[bytes]:
        """Start `argv` inside `host`'s namespace (output to `log`, or discarded); ended by `close()`."""
        out: IO[bytes] | int = log.open("ab") if log is not None else subprocess.DEVNULL
        try:
            p = subprocess.Popen(["ip", "netns", "exec", self.ns(host), *argv], stdout=out,
                                 stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                 env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})})
        finally:
            if not isinstance(out, int):
                out.close()
        self.procs.append(p)
        return p

    def run(self, host: str, argv: Sequence[str], timeout_s: float = 30.0) -> subprocess.CompletedProcess[str]:
        """Run `argv` inside `host`'s namespace to completion."""
        return subprocess.run(["ip", "netns", "exec", self.ns(host), *argv], capture_output=True, text=True,
                              timeout=timeout_s, check=False)

    def stop_all(self, grace_s: float = 15.0) -> None:
        """SIGINT the processes started here, SIGKILL those still running after `grace_s`."""
        for p in self.procs:
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        deadline = time.monotonic() + grace_s
        for p in self.procs:
            try:
                p.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5.0)

    def close(self) -> None:
        """End the processes started here and delete the namespaces (their links go with them)."""
        self.stop_all()
        for ns in reversed(self._made):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, check=False)
        self._made.clear()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, et: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None) -> None:
        self.close()
