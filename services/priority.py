"""Process priorities: which processes of a mission run under real-time scheduling, and the switches.

* The bridges put themselves under SCHED_RR `RT_PRIORITY` (the e-stop path). The decision loop's light services
  (`REALTIME_ROLES`) and the router, `LOOP_RT_PRIORITY`, one step below: they sleep between messages of about 2 ms
  each, so they take the CPU from the planners and a training run only for that long, and an e-stop still
  preempts them. The planners stay at normal priority (niced by the launcher): they are the compute.
* Real-time priority for the whole process, not only a callback thread: with the GIL, a callback thread at
  real-time priority still waits for a loop thread that a busy process has pushed off the CPU. Threads started
  later (Zenoh's, cflib's) inherit it; the reset-on-fork flag would reset those too, so it is not set. Instead
  every `marvel` command starts with `reset_inherited_priority()`: a service started by a real-time launcher does
  not keep the launcher's policy unless it asks for its own.
* The kernel's real-time throttling (95 % of a second by default) bounds a runaway. Not permitted (no root,
  CAP_SYS_NICE or rtprio limit): the process keeps its priority and says so in its log. `MARVEL_PRIORITY=0` in
  the environment keeps every process of a mission at normal priority (to measure the levers).

Only the standard library here: `marvel` imports it before anything else.
"""

from __future__ import annotations

import os
import resource

RT_PRIORITY = 10
"""SCHED_RR priority of `raise_priority` (1..99; the kernel's own interrupt threads run at 50)."""
LOOP_RT_PRIORITY = 5
"""SCHED_RR priority of the light services on the decision loop (the router, sensor, map server and arbiter;
`--realtime`): above every normal process, below the bridges' `RT_PRIORITY`, so an e-stop preempts them too."""
REALTIME_ROLES = ("sensor-sim", "map-server", "arbiter")
"""The services `marvel up` starts with `--realtime` (with its own router): each handles a message in about 2 ms
and sleeps in between, and each stands on the path from a drone's arrival to its next goal. At normal priority
they wait behind the planners' and any other compute: beside a training run on the same two cores the loop's p99
went from 29.2 to 20.4 ms (nice 15) and from 26.9 to 14.7 ms (SCHED_IDLE) with them under SCHED_RR
(`services.bench.load_bench loop`, deploy/results/load/README.md)."""


def priority_levers_on() -> bool:
    """Whether this process may take real-time priority: yes unless `MARVEL_PRIORITY=0` is in its environment
    (inherited from the launcher, so one setting turns the levers off for a whole mission, as to measure them)."""
    return os.environ.get("MARVEL_PRIORITY", "1") != "0"


def raise_loop_priority(wanted: bool) -> str:
    """`raise_priority(LOOP_RT_PRIORITY)` for a decision-loop service started with `--realtime` (unless the levers
    are off); returns the line to log."""
    if not wanted:
        return "normal priority"
    if not priority_levers_on():
        return "real-time priority off (MARVEL_PRIORITY=0)"
    return raise_priority(LOOP_RT_PRIORITY)


def raise_priority(rt_priority: int = RT_PRIORITY) -> str:
    """Put every thread of this process under SCHED_RR at `rt_priority` (threads and processes started later
    inherit it); returns the line to log. Where real-time scheduling is not permitted, uses the rtprio limit
    if it allows any, else keeps the priority (no privilege needed to call this).

    Call it before `service_runtime`, so the bus's threads start with it.
    """
    limit = resource.getrlimit(resource.RLIMIT_RTPRIO)[0]
    tries = [rt_priority] + ([min(rt_priority, int(limit))] if 0 < limit < rt_priority else [])
    error = ""
    for prio in tries:
        done = 0
        for task in sorted(os.listdir("/proc/self/task"), key=int):
            try:
                os.sched_setscheduler(int(task), os.SCHED_RR, os.sched_param(prio))
                done += 1
            except ProcessLookupError:
                continue
            except OSError as e:
                error = e.strerror or str(e)
                break
        else:
            return f"real-time priority: SCHED_RR {prio} on {done} threads"
    return (f"real-time priority not permitted ({error}; needs root, CAP_SYS_NICE or an rtprio limit): normal "
            "priority, so busy processes on the same cores can delay the e-stop")


def reset_inherited_priority() -> None:
    """Back to normal scheduling (nice kept) if this process inherited a real-time policy (SCHED_RR or SCHED_FIFO)
    from its parent (a launcher that routes the mission runs under SCHED_RR); call first thing, before the imports
    that take CPU."""
    if not hasattr(os, "sched_getscheduler") or os.sched_getscheduler(0) not in (os.SCHED_RR, os.SCHED_FIFO):
        return  # normal, or a batch/idle policy the user chose (`chrt -i 0 marvel train`): kept
    for task in os.listdir("/proc/self/task"):
        try:
            os.sched_setscheduler(int(task), os.SCHED_OTHER, os.sched_param(0))
        except OSError:  # a thread that ended meanwhile
            continue
