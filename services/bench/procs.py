"""The process table as benches and tests read it, from /proc: a process's parent, group, state, command line and
CPU time, and the processes of a group or the children of a parent. A process that ends while it is read is left
out (its files are gone), never an error."""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class Proc:
    """One process as /proc/PID/stat shows it.

    Attributes:
        pid, ppid, pgid: Its id, its parent's and its process group's.
        state: The kernel's one-letter state (`R`, `S`, `Z` for a zombie, ...).
        cpu_s: User + system CPU time so far [s].
    """

    pid: int
    ppid: int
    pgid: int
    state: str
    cpu_s: float


def read_proc(pid: int) -> Proc | None:
    """The process `pid` (None once it is gone)."""
    try:
        f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return Proc(pid, int(f[1]), int(f[2]), f[0], (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK"))


def processes() -> Iterator[Proc]:
    """Every process alive now."""
    for d in Path("/proc").iterdir():
        if d.name.isdigit() and (p := read_proc(int(d.name))) is not None:
            yield p


def cmdline(pid: int) -> str:
    """A process's command line, arguments joined by spaces ("" once it is gone)."""
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def group_pids(pgid: int) -> list[int]:
    """The live (not zombie) processes of process group `pgid`."""
    return [p.pid for p in processes() if p.pgid == pgid and p.state != "Z"]


def children(ppid: int) -> list[int]:
    """The processes whose parent is `ppid`."""
    return [p.pid for p in processes() if p.ppid == ppid]


def child_with(ppid: int, needle: str) -> int | None:
    """The child of `ppid` whose command line holds `needle` (None: none)."""
    return next((pid for pid in children(ppid) if needle in cmdline(pid)), None)


def group_member_with(pgid: int, needle: str) -> int | None:
    """The first live process of group `pgid` whose command line holds `needle` (None: none)."""
    return next((pid for pid in group_pids(pgid) if needle in cmdline(pid)), None)


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process so far [s] (0 once it is gone)."""
    p = read_proc(pid)
    return 0.0 if p is None else p.cpu_s
