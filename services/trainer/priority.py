"""Idle scheduling of a training run (`marvel train --idle`): the run gets the CPU only when nothing else wants
it, so a mission on the same cores keeps its latencies. Not a config field: it is how this run is started on this
machine, not part of what is trained (a resumed run may use it or not).

Decisions:
* SCHED_IDLE for every thread of the process; threads and rollout workers started later inherit it. Within one
  scheduling group this is stronger than nice 19 (weight 3 against nice 19's 15, and the kernel lets any normal
  task preempt an idle one on wake-up).
* Kernel autogroup scheduling (`/proc/sys/kernel/sched_autogroup_enabled`, on by default in many distributions):
  every session (a terminal, an ssh login) is a scheduling group with an equal share of the CPU, whatever the nice
  or policy of its processes; a training run in its own terminal would still take half the cores from a mission
  in another. So the run also sets its session's autogroup to nice 19 (allowed for any user: it only lowers the
  priority), but only when the session holds nothing but this process, its ancestors (the shell) and its
  descendants: it never lowers a mission started from the same terminal. Otherwise it says why it did not.
* Nothing here needs privileges; every step that the kernel refuses is reported, not raised: training still runs.
"""

from __future__ import annotations

import os
from pathlib import Path

AUTOGROUP_NICE = 19
AUTOGROUP_SYSCTL = Path("/proc/sys/kernel/sched_autogroup_enabled")


def _ppid(pid: int) -> int:
    """Parent pid of `pid` (0 when unknown)."""
    try:
        return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
    except (OSError, IndexError, ValueError):
        return 0


def _autogroup(pid: int | str) -> str:
    """The autogroup of a process (`/autogroup-N`), "" when unknown."""
    try:
        return Path(f"/proc/{pid}/autogroup").read_text().split()[0]
    except (OSError, IndexError):
        return ""


def _lineage(pid: int) -> list[int]:
    """`pid` and its ancestors up to init."""
    out = []
    while pid > 0 and pid not in out:
        out.append(pid)
        pid = _ppid(pid)
    return out


def session_strangers(pid: int | None = None) -> list[int]:
    """Processes in the autogroup of `pid` (default: this process) that are neither `pid`, its ancestors nor its
    descendants: what an autogroup nice would also slow down."""
    me = os.getpid() if pid is None else pid
    group = _autogroup(me)
    if not group:
        return []
    ancestors = set(_lineage(me))
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        other = int(entry.name)
        if other in ancestors or _autogroup(other) != group:
            continue
        if me not in _lineage(other):
            out.append(other)
    return sorted(out)


def set_idle_policy() -> str:
    """SCHED_IDLE for every thread of this process (later threads and children inherit it); a line saying what
    was done."""
    done, failed = 0, ""
    for task in sorted(Path("/proc/self/task").iterdir(), key=lambda p: int(p.name)):
        try:
            os.sched_setscheduler(int(task.name), os.SCHED_IDLE, os.sched_param(0))
            done += 1
        except ProcessLookupError:
            continue  # a thread that ended meanwhile
        except OSError as e:
            failed = str(e)
    if failed and not done:
        return f"SCHED_IDLE refused ({failed}): training keeps its priority"
    return f"SCHED_IDLE on {done} threads" + (f" (some refused: {failed})" if failed else "")


def set_idle_autogroup(nice: int = AUTOGROUP_NICE) -> str:
    """Lower this session's autogroup to `nice` where autogroup scheduling is on and the session holds only this
    process tree; a line saying what was done or why not."""
    try:
        enabled = AUTOGROUP_SYSCTL.read_text().strip() == "1"
    except OSError:
        enabled = False
    if not enabled:
        return "autogroup scheduling off: nothing to do"
    strangers = session_strangers()
    if strangers:
        shown = ", ".join(str(p) for p in strangers[:5]) + (" ..." if len(strangers) > 5 else "")
        return (f"autogroup left at its nice: {len(strangers)} other processes share this session ({shown}); "
                "start the training in a terminal of its own to shield missions in other sessions")
    try:
        Path("/proc/self/autogroup").write_text(str(nice))
    except OSError as e:
        return f"autogroup nice {nice} refused ({e})"
    return f"session autogroup {_autogroup(os.getpid())} at nice {nice}"


def apply_idle_scheduling() -> list[str]:
    """SCHED_IDLE for this process and, where it applies, its session's autogroup at nice 19; one line per step."""
    return [set_idle_policy(), set_idle_autogroup()]
