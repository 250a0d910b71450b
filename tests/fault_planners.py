"""Planners that misbehave on purpose, loaded by real planner processes as `--planner fault_planners:NAME` (with
this folder on PYTHONPATH): the failover tests' faults that no signal can make."""

from __future__ import annotations

import time

from shared.planning.explorer import ExplorerPlanner
from shared.world.view import AgentView, Decision

HANG_AGENT = 3
"""Team index of the drone whose planner hangs (cf4 in a team cf1..cf4)."""
HANG_AT_DECISION = 6
HANG_S = 8.0
"""How long its planning busy-loops: more than the 3 s heartbeat timeout, then it plans on as if nothing happened."""


class HangingExplorer(ExplorerPlanner):
    """The explorer, except that drone `HANG_AGENT`'s planner spins in a busy loop for `HANG_S` (connected, its
    liveliness token alive, its heartbeats stopped) at its `HANG_AT_DECISION`-th decision."""

    def __init__(self) -> None:
        super().__init__()
        self.decisions = 0

    def plan(self, view: AgentView) -> Decision:
        self.decisions += 1
        if view.agent_id == HANG_AGENT and self.decisions == HANG_AT_DECISION:
            print(f"hanging at wall time {time.time():.3f}", flush=True)
            end = time.monotonic() + HANG_S
            while time.monotonic() < end:
                pass
        return super().plan(view)
