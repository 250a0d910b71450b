"""The one table of the swarm's streams: for each, its name, key pattern, message model and QoS together.

Every publisher and subscriber names a stream from `Streams`, never a key string or a QoS of its own:

    bus.publish(Streams.OBSERVATION, obs, agent="cf1")      # key marvel/<mission>/agent/cf1/observation
    bus.subscribe(Streams.STATE, on_state)                  # every drone: agent=*

The key of a stream is `marvel/<mission>/` + its pattern with the `{part}` fields filled in (a missing part is the
wildcard `*`, for subscriptions). The bus checks that a published message is the stream's model, and decodes
received payloads against it. QoS names are symbolic here (no zenoh import); `shared.bus.zenoh_bus` maps them to
zenoh's enums. Every subscriber sees every sample that arrives: state streams use DROP congestion control, so a
congested link drops old states instead of blocking the sender, while commands and map data BLOCK.
"""

from __future__ import annotations

import re
import string
from dataclasses import dataclass
from typing import Generic, Literal, TypeVar

from pydantic import BaseModel

from shared.errors import SwarmError
from shared.msgs.models import (
    AgentState,
    DroneNote,
    EStop,
    Goal,
    Heartbeat,
    Intent,
    LandAll,
    LinkStats,
    MapDelta,
    MapDeltaNack,
    MapInfo,
    MapSnapshot,
    Mission,
    MissionEnd,
    Observation,
    ObservationNack,
)

M = TypeVar("M", bound=BaseModel)

_PART = re.compile(r"^[a-z0-9_-]{1,32}$|^\*$")


@dataclass(frozen=True)
class QoS:
    """Delivery of one stream."""

    priority: Literal["real_time", "interactive_high", "data_high", "data", "background"] = "data"
    congestion: Literal["drop", "block"] = "drop"
    express: bool = False
    """Send at once instead of batching (commands where every millisecond counts)."""


@dataclass(frozen=True)
class Stream(Generic[M]):
    """One stream of the swarm.

    Attributes:
        name: Short name (logs, reports).
        pattern: Key under the mission root, with `{part}` fields (`agent/{agent}/state`).
        model: The message model it carries.
        qos: How it is delivered.
        queryable: Served as a query answer (`Bus.serve` / `Bus.query`) rather than published.
        writers: Service roles that may write it (publish, or answer its queries); `*`: every role. The secure
            profile's access-control list is generated from this column.
        order: `latest`: only a sender's newest message per key counts, an older one arriving late is stale and
            dropped (states, intents, goals: a late goal is never flown); `all`: every message counts, exact
            duplicates are dropped (`shared.bus.faults.Arrivals`).
        scoped: Of `writers`, the roles that may write only their own instance's keys (a planner `cf1` writes
            `agent/cf1/intent`, never `agent/cf2/intent`): the `agent` or `role`/`instance` part is theirs.
        doc: Who writes it and who reads it.
    """

    name: str
    pattern: str
    model: type[M]
    qos: QoS
    queryable: bool = False
    writers: tuple[str, ...] = ()
    scoped: tuple[str, ...] = ()
    order: Literal["latest", "all"] = "all"
    doc: str = ""

    @property
    def parts(self) -> tuple[str, ...]:
        """The `{part}` field names of the pattern, in order."""
        return tuple(f for _, f, _, _ in string.Formatter().parse(self.pattern) if f)

    def part_of(self, root: str, key: str, name: str) -> str | None:
        """The value of part `name` in a concrete `key` of this stream under `root` (None if the key does not fit
        the pattern or the stream has no such part)."""
        chunks = self.pattern.split("/")
        field = "{" + name + "}"
        if field not in chunks or not key.startswith(root + "/"):
            return None
        got = key[len(root) + 1:].split("/")
        return got[chunks.index(field)] if len(got) == len(chunks) else None

    def key(self, root: str, **parts: str) -> str:
        """The key under `root` with `parts` filled in (missing parts: `*`).

        Raises:
            SwarmError: a part the pattern does not have, or a value that is not one key chunk.
        """
        unknown = set(parts) - set(self.parts)
        if unknown:
            raise SwarmError(f"stream {self.name} has no key part {sorted(unknown)} (it has {list(self.parts)})")
        values = {p: parts.get(p, "*") for p in self.parts}
        for p, v in values.items():
            if not _PART.match(v):
                raise SwarmError(f"stream {self.name}: bad {p} {v!r} (one lower-case key chunk or *)")
        return f"{root}/{self.pattern.format(**values)}"


class Streams:
    """Every stream of a mission (the architecture table of the README lists the same)."""

    STATE = Stream("state", "agent/{agent}/state", AgentState, QoS("data", "drop"), writers=("bridge",), order="latest",
                   doc="drone pose, mode and goal progress; bridge -> the arbiter, the sensor and monitors, 20 Hz per "
                   "drone")
    TEAM_STATE = Stream("team_state", "agent/{agent}/team_state", AgentState, QoS("data", "drop"), writers=("bridge",),
                        order="latest",
                        doc="the same state for the planners (the drone's own and its teammates') and standbys, at the "
                        "rate planning needs: 2 Hz per drone and at once when its mode, goal or arrival changes; "
                        "bridge -> planners")
    LINK = Stream("link", "agent/{agent}/link", LinkStats, QoS("data", "drop"), writers=("bridge",), order="latest",
                  doc="radio link of a drone: ping round trips, packet rates, reopened links; bridge-crazyflie -> "
                  "monitors, 1 Hz per drone")
    NOTE = Stream("note", "agent/{agent}/note", DroneNote, QoS("data", "block"), writers=("bridge",),
                  doc="what a bridge decided about a drone on its own (pre-flight battery checks, telemetry "
                  "timeouts, goals it stopped flying); bridge -> monitors and the mission report, as it happens")
    INTENT = Stream("intent", "agent/{agent}/intent", Intent, QoS("interactive_high", "block"),
                    writers=("planner",), scoped=("planner",), order="latest",
                    doc="the viewpoint a planner wants next; planner -> arbiter and teammates")
    GOAL = Stream("goal", "agent/{agent}/goal", Goal, QoS("real_time", "block", express=True), writers=("arbiter",),
                  order="latest",
                  doc="approved (or held) goal; arbiter -> bridge and planner")
    OBSERVATION = Stream("observation", "agent/{agent}/observation", Observation, QoS("data_high", "block"),
                         writers=("sensor-sim", "planner"), scoped=("planner",),
                         doc="cells a scan revealed; sensor (and re-syncing planners) -> map server")
    OBSERVATION_NACK = Stream("observation_nack", "map/nack", ObservationNack, QoS("data_high", "block"),
                              writers=("map-server",),
                              doc="scan numbers the map server missed; map server -> the sensor, which re-sends")
    MAP_DELTA = Stream("map_delta", "map/delta", MapDelta, QoS("data_high", "block"), writers=("map-server",),
                       doc="cells that changed in the shared belief; map server -> planners, monitors")
    MAP_DELTA_NACK = Stream("map_delta_nack", "agent/{agent}/delta_nack", MapDeltaNack, QoS("data_high", "block"),
                            writers=("planner",), scoped=("planner",),
                            doc="map revisions a planner missed; planner -> map server, which re-publishes them")
    MAP_INFO = Stream("map_info", "map/info", MapInfo, QoS("data", "block"), queryable=True,
                      writers=("map-server",),
                      doc="the mission's map, identity and sensor settings; map server, queried at start")
    MAP_SNAPSHOT = Stream("map_snapshot", "map/snapshot", MapSnapshot, QoS("data", "block"), queryable=True,
                          writers=("map-server",),
                          doc="the whole belief; map server, queried by late joiners and after a restart")
    MISSION = Stream("mission", "mission", Mission, QoS("data", "drop"), writers=("map-server",), order="latest",
                     doc="coverage and mission state; map server -> everyone, 2 Hz and on completion")
    MISSION_END = Stream("mission_end", "mission/end", MissionEnd, QoS("real_time", "block", express=True),
                         writers=("launcher",),
                         doc="the run is over; the deciding launcher -> every launcher and service, which stop")
    HEARTBEAT = Stream("heartbeat", "heartbeat/{role}/{instance}", Heartbeat, QoS("background", "drop"),
                       writers=("*",), scoped=("*",), order="latest",
                       doc="application heartbeat of every service, 2 Hz")
    ESTOP = Stream("estop", "estop", EStop, QoS("real_time", "block", express=True),
                   writers=("operator", "launcher", "arbiter"),
                   doc="emergency stop of every drone; operator, launcher, arbiter relay -> bridges")
    LAND_ALL = Stream("land_all", "land_all", LandAll, QoS("real_time", "block", express=True),
                      writers=("operator", "launcher", "arbiter"),
                      doc="land every drone; operator, launcher, arbiter relay -> bridges")

    @classmethod
    def all(cls) -> list[Stream[BaseModel]]:
        """Every stream, in table order."""
        return [v for v in vars(cls).values() if isinstance(v, Stream)]

    @classmethod
    def for_key(cls, key: str) -> Stream[BaseModel] | None:
        """The stream a concrete mission key (`marvel/<mission>/agent/cf1/state`) belongs to, None for a key that
        no stream has (liveliness tokens, a stranger's key)."""
        chunks = key.split("/")
        if len(chunks) < 3 or chunks[0] != "marvel":
            return None
        rest = chunks[2:]
        for s in cls.all():
            pat = s.pattern.split("/")
            if len(pat) == len(rest) and all(p == r or (p.startswith("{") and bool(r)) for p, r in zip(pat, rest,
                                                                                                       strict=True)):
                return s
        return None
