"""What went wrong at a mission's end that must not cost its report: the launcher runs each step after the main
loop (stopping the services, closing the bus, the final map query) through `RunFaults.attempt`, so a step that
fails is one line in the report's `faults` instead of a traceback that loses the report; a recording that stopped
early (disk full) and services that counted failures of their own work (the map server's snapshot writes) are
added from their state.

Each fault is `{"t_s": seconds after the mission start (negative: during the start-up), "what": one line}`.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from services.monitor.events import counted_errors
from services.monitor.recording import Recorder
from services.monitor.view import MissionView

T = TypeVar("T")


@dataclass
class RunFaults:
    """The faults of one run, for its report.

    Attributes:
        t0_s: The mission's start on the monotonic clock [s] (the launcher moves it once every service is up).
        items: The faults in the order they were found.
    """

    t0_s: float = field(default_factory=time.monotonic)
    items: list[dict[str, Any]] = field(default_factory=list)

    def add(self, what: str, at_s: float | None = None, echo: bool = True) -> None:
        """Note a fault (`at_s`: when, on the monotonic clock; now if None) and print it on stderr (`echo`: unless
        it was said there already)."""
        t = time.monotonic() if at_s is None else at_s
        self.items.append({"t_s": round(t - self.t0_s, 1), "what": what})
        if echo:
            print(f"marvel up: {what}", file=sys.stderr, flush=True)

    def attempt(self, what: str, step: Callable[[], T], default: T) -> T:
        """Run `step`; if it raises, note `what failed: error` and return `default`."""
        try:
            return step()
        except Exception as e:  # noqa: BLE001 - whatever it is, the report is still written
            self.add(f"{what} failed: {type(e).__name__}: {e}")
            return default

    def recording(self, rec: Recorder | None) -> None:
        """Note a recording that stopped before the end (why, when, the messages not recorded; the recorder said
        so on stderr when it stopped)."""
        if rec is None or rec.failed is None:
            return
        st = rec.status()
        at = rec.opened_s + (rec.failed_at_s or 0.0)
        self.add(f"recording stopped at {at - self.t0_s:.1f} s: {st['failed']}; {st['dropped']} messages not "
                 f"recorded ({st['messages']} recorded in {rec.path.name}, readable)", at, echo=False)

    def services(self, view: MissionView) -> None:
        """Note each service (planners aside) whose last heartbeat counted errors, with what they count."""
        for sender, (hb, t_ns) in sorted(view.heartbeats.items()):
            if hb.role == "planner" or hb.errors == 0:
                continue
            self.add(f"{sender}: {counted_errors(hb.role, hb.errors, hb.decisions)}, by its last heartbeat",
                     t_ns / 1e9)


def drop_partial_json(path: Path) -> bool:
    """Remove `path` if it is not whole JSON (a report cut short by a full disk), so no reader takes a part for
    the report; True if it was removed. Never raises."""
    try:
        json.loads(path.read_bytes())
    except FileNotFoundError:
        return False
    except (OSError, ValueError):
        try:
            path.unlink()
        except OSError:
            return False
        return True
    return False
