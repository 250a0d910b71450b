"""A launcher's children never outlive it (stdlib only: it runs before anything else is imported).

`marvel up` starts every service as a child process with `MARVEL_LAUNCHER_PID` in its environment. The child, as
the first thing `marvel` does, binds its life to that process:

* the kernel sends it SIGTERM the moment the launcher dies, however it dies (`prctl(PR_SET_PDEATHSIG)`; the
  service's handler stops it as a Ctrl-C would: the bridges land or hold their drones and every session closes);
* a watchdog thread sees the launcher gone (the parent id changes when the kernel re-parents an orphan) and, if the
  service has not ended `MARVEL_ORPHAN_GRACE_S` after, exits the process outright;
* a child whose launcher died before it could ask for the signal exits at once.

So a `kill -9` of the launcher, a closed terminal or a crashed launcher leaves no service running on, and no old
service can join the next run's bus. The same holds on every host of a multi-host launch: each host's services are
children of that host's launcher.

    MARVEL_LAUNCHER_PID=<pid> MARVEL_ORPHAN_GRACE_S=2 marvel service map-server ...
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
import threading
import time
from collections.abc import MutableMapping

LAUNCHER_PID_ENV = "MARVEL_LAUNCHER_PID"
"""Environment entry naming the launcher whose child this process is."""
ORPHAN_GRACE_ENV = "MARVEL_ORPHAN_GRACE_S"
"""Environment entry: seconds an orphaned child may take to end by itself before it is ended [s]."""
DEFAULT_ORPHAN_GRACE_S = 1.5
"""An orphan's own stop takes well under a second; what outlasts it is a Zenoh session closing towards a router that
is gone (the sensor's, seen taking the whole grace) [s]."""
WATCH_PERIOD_S = 0.2
_PR_SET_PDEATHSIG = 1


def child_environment(launcher_pid: int, grace_s: float = DEFAULT_ORPHAN_GRACE_S) -> dict[str, str]:
    """The environment entries that bind a child to the launcher `launcher_pid`."""
    return {LAUNCHER_PID_ENV: str(launcher_pid), ORPHAN_GRACE_ENV: f"{grace_s:g}"}


def bind_to_launcher(environ: MutableMapping[str, str] = os.environ) -> bool:
    """If this process is a launcher's child (`MARVEL_LAUNCHER_PID`), end it when the launcher ends (see the module
    docstring); returns whether it is bound. Exits at once if the launcher is already gone. The entries are taken
    out of `environ`, so a process this one starts is not taken for the launcher's child."""
    text = environ.pop(LAUNCHER_PID_ENV, None)
    grace = environ.pop(ORPHAN_GRACE_ENV, None)
    if not text:
        return False
    try:
        launcher = int(text)
        grace_s = float(grace) if grace else DEFAULT_ORPHAN_GRACE_S
    except ValueError:
        print(f"marvel: ignoring a bad {LAUNCHER_PID_ENV}/{ORPHAN_GRACE_ENV} entry", file=sys.stderr)
        return False
    if sys.platform.startswith("linux"):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
    if os.getppid() != launcher:  # it died before the signal was asked for
        print(f"marvel: the launcher (pid {launcher}) is gone: not starting", file=sys.stderr, flush=True)
        os._exit(0)
    threading.Thread(target=_watch, args=(launcher, grace_s), daemon=True, name="launcher-watch").start()
    return True


def _watch(launcher: int, grace_s: float) -> None:
    """Wait for the launcher to go, ask this process to stop, and end it after `grace_s` if it has not."""
    while os.getppid() == launcher:
        time.sleep(WATCH_PERIOD_S)
    print(f"marvel: the launcher (pid {launcher}) is gone: stopping", file=sys.stderr, flush=True)
    os.kill(os.getpid(), signal.SIGTERM)  # where the death signal was not delivered (not Linux)
    time.sleep(grace_s)
    print(f"marvel: still running {grace_s:g} s after the launcher went: exiting now", file=sys.stderr, flush=True)
    os._exit(1)
