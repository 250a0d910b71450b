"""Key expressions of a mission and the QoS of each stream: the one table every service reads.

All keys live under `marvel/<mission>/`, so missions on one router never see each other. QoS names are
symbolic here (no zenoh import); `shared.bus.zenoh_bus` maps them to zenoh's enums.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Literal

from shared.errors import SwarmError

ID_RE = re.compile(r"^[a-z0-9_-]{1,32}$")


@dataclass(frozen=True)
class QoS:
    """Delivery of one stream."""

    priority: Literal["real_time", "interactive_high", "data_high", "data", "background"] = "data"
    congestion: Literal["drop", "block"] = "drop"
    express: bool = False
    latest_only: bool = False
    """Subscribers keep only the newest samples (a ring buffer), for state streams."""


STREAMS: dict[str, QoS] = {
    "state": QoS("data", "drop", latest_only=True),
    "intent": QoS("interactive_high", "block"),
    "goal": QoS("real_time", "block", express=True),
    "observation": QoS("data_high", "block"),
    "map_delta": QoS("data_high", "block"),
    "map_info": QoS("data", "block"),
    "mission": QoS("data", "drop", latest_only=True),
    "heartbeat": QoS("background", "drop", latest_only=True),
    "estop": QoS("real_time", "block", express=True),
    "land_all": QoS("real_time", "block", express=True),
}
"""QoS by stream: commands and safety BLOCK at high priority, state streams DROP and keep the latest."""


def check_id(value: str, what: str = "id") -> str:
    """Validate an agent, service or mission id (one lower-case key chunk).

    Raises:
        SwarmError: the id is not `[a-z0-9_-]{1,32}`.
    """
    if not ID_RE.match(value):
        raise SwarmError(f"invalid {what} {value!r}: use 1-32 characters of a-z, 0-9, '_' or '-'")
    return value


class Keys:
    """Key builders of one mission."""

    def __init__(self, mission: str) -> None:
        self.mission = check_id(mission, "mission id")
        self.root = f"marvel/{mission}"

    def state(self, agent: str = "*") -> str:
        """Drone state, from its bridge."""
        return f"{self.root}/agent/{agent}/state"

    def intent(self, agent: str = "*") -> str:
        """Planner intents, to the arbiter."""
        return f"{self.root}/agent/{agent}/intent"

    def goal(self, agent: str = "*") -> str:
        """Approved goals, to the bridge."""
        return f"{self.root}/agent/{agent}/goal"

    def observation(self, agent: str = "*") -> str:
        """Virtual-sensor observations, to the map server."""
        return f"{self.root}/agent/{agent}/observation"

    def map_delta(self) -> str:
        """Map deltas, from the map server."""
        return f"{self.root}/map/delta"

    def map_snapshot(self) -> str:
        """Queryable: the whole map (late joiners, restarts)."""
        return f"{self.root}/map/snapshot"

    def map_info(self) -> str:
        """The mission's map description (queryable and stream)."""
        return f"{self.root}/map/info"

    def mission_state(self) -> str:
        """Coverage and mission state, from the map server."""
        return f"{self.root}/mission"

    def heartbeat(self, role: str = "*", instance: str = "*") -> str:
        """Application heartbeats."""
        return f"{self.root}/heartbeat/{role}/{instance}"

    def estop(self) -> str:
        """Emergency stop of every drone."""
        return f"{self.root}/estop"

    def land_all(self) -> str:
        """Land every drone."""
        return f"{self.root}/land_all"

    def alive(self, role: str = "*", instance: str = "*", zid: str = "*") -> str:
        """Liveliness tokens; the session id in the key makes duplicate instances visible."""
        return f"{self.root}/alive/{role}/{instance}/{zid}"

    def everything(self) -> str:
        """All keys of the mission (for monitors and recorders)."""
        return f"{self.root}/**"
