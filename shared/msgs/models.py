"""Versioned message models of the swarm (pydantic v2; no zenoh or torch here).

Every message is frozen, forbids extra fields and carries a `kind` tag with its version (`agent_state_v1`), so
one tagged union decodes any of them and a rename bumps the version. Frames and units:

* map frame: metres, origin at the map's start cell, x along image columns (right), y along image rows (down),
  z up; yaw in radians, 0 along +x, positive toward +y (the reference's angle convention in radians);
* times: `t_mono_ns` is the sender's monotonic clock (for rates and staleness on the sender), `t_wall_ns` its wall
  clock (for logs); ordering uses (sender, seq), never wall time across machines.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

AgentId = Annotated[str, Field(pattern=r"^[a-z0-9_-]{1,32}$")]
"""Agent and service ids: one lower-case key-expression chunk."""
Finite = Annotated[float, Field(allow_inf_nan=False)]
"""A float that must be finite (NaN and infinities are rejected at the decode boundary)."""


class _Msg(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", strict=True)


class Header(_Msg):
    """Who sent a message, its sequence number, and when."""

    sender: AgentId
    seq: Annotated[int, Field(ge=0)]
    t_mono_ns: Annotated[int, Field(ge=0)]
    t_wall_ns: Annotated[int, Field(ge=0)]


Mode = Literal["idle", "takeoff", "flying", "hovering", "landing", "landed", "estop", "lost"]
"""Flight mode of a drone as its bridge reports it."""


class AgentState(_Msg):
    """Pose of a drone [map frame], published by its bridge at 20 Hz."""

    kind: Literal["agent_state_v1"] = "agent_state_v1"
    hdr: Header
    agent: AgentId
    x_m: Finite
    y_m: Finite
    z_m: Finite
    yaw_rad: Finite
    vx_m_s: Finite = 0.0
    vy_m_s: Finite = 0.0
    mode: Mode = "flying"
    goal_id: Annotated[int, Field(ge=-1)] = -1
    """Approved goal being flown (-1: none)."""
    at_goal: bool = False
    """True once the drone holds the position and yaw of `goal_id`."""
    battery_v: Finite | None = None
    path_m: Annotated[float, Field(ge=0.0, allow_inf_nan=False)] = 0.0
    """Distance flown since take-off [m] (the bridge's odometer)."""


NonNegative = Annotated[float, Field(ge=0.0, allow_inf_nan=False)]
"""A finite float >= 0 (durations, rates)."""


class LinkStats(_Msg):
    """A drone's radio link as its bridge sees it (bridge, 1 Hz per drone): the round trips of cflib's latency
    pings (an echo on CRTP LINKCTRL channel 0 every 0.1 s) and packet rates."""

    kind: Literal["link_stats_v1"] = "link_stats_v1"
    hdr: Header
    agent: AgentId
    up: bool = True
    """The link is open (False: cflib closed it and the bridge is reopening it)."""
    rtt_ms: Annotated[list[NonNegative], Field(max_length=64)] = []
    """Round trip of every ping answered since the previous message [ms], oldest first."""
    latency_p50_ms: NonNegative | None = None
    """Median round trip over the last 10 s [ms] (None: no answer in that time)."""
    latency_p95_ms: NonNegative | None = None
    telemetry_hz: NonNegative = 0.0
    """Log-data (telemetry) packets the bridge received per second since the previous message."""
    rx_hz: NonNegative = 0.0
    """All packets received per second since the previous message."""
    tx_hz: NonNegative = 0.0
    """All packets sent per second since the previous message."""
    link_quality_pct: Annotated[float, Field(ge=0.0, le=100.0)] | None = None
    """cflib's radio link quality (share of packets acknowledged without retries), Crazyradio links only."""
    uplink_rate_hz: NonNegative | None = None
    """cflib's radio uplink packet rate, Crazyradio links only."""
    downlink_rate_hz: NonNegative | None = None
    reconnects: Annotated[int, Field(ge=0)] = 0
    """Times the bridge has reopened this link after cflib closed it."""


class DroneNote(_Msg):
    """Something a drone's bridge decided about it on its own, in one line, as it happened (bridge): a pre-flight
    battery check that warned or refused the take-off, a telemetry timeout, a goal it stopped flying."""

    kind: Literal["drone_note_v1"] = "drone_note_v1"
    hdr: Header
    agent: AgentId
    what: Annotated[str, Field(min_length=1, max_length=300)]


class Intent(_Msg):
    """A planner's next viewpoint for its drone (planner -> arbiter)."""

    kind: Literal["intent_v1"] = "intent_v1"
    hdr: Header
    agent: AgentId
    x_m: Finite
    y_m: Finite
    yaw_rad: Finite
    goal_x_m: Finite | None = None
    """Longer-term goal the move heads for, for teammates' coordination."""
    goal_y_m: Finite | None = None
    planner: str = ""
    trigger_t_mono_ns: Annotated[int, Field(ge=0)] = 0
    """Monotonic time of the drone state that triggered this decision (latency tracing on one host)."""
    plan_ms: Annotated[float, Field(ge=0.0, allow_inf_nan=False)] = 0.0
    """Planner compute spent on this intent (map update + decision) [ms]."""


class Goal(_Msg):
    """An approved goal for a drone (arbiter -> bridge)."""

    kind: Literal["goal_v1"] = "goal_v1"
    hdr: Header
    agent: AgentId
    goal_id: Annotated[int, Field(ge=0)]
    x_m: Finite
    y_m: Finite
    z_m: Finite
    yaw_rad: Finite
    intent_seq: Annotated[int, Field(ge=0)]
    """Sequence number of the intent this goal answers."""
    hold: bool = False
    """True when the arbiter refused the intent and the drone is to hold where it is (see `reason`)."""
    lifespan_s: Annotated[float, Field(gt=0.0, allow_inf_nan=False)] = 2.0
    """A goal older than this (its sender's wall clock against the bridge's; hosts keep NTP time to well under
    it) is stale and never flown: the drone holds and the planner asks again."""
    land: bool = False
    """Land this drone where it is (the arbiter's answer for a drone whose planner has been lost too long)."""
    takeoff: bool = False
    """Take this landed drone off again where it is (the arbiter's answer once the planner of a drone it landed is
    back); a bridge ignores it for a drone that is not `landed` (an e-stopped one never flies again)."""
    reason: str = ""

    @model_validator(mode="after")
    def _one_order(self) -> Goal:
        if self.land and self.takeoff:
            raise ValueError("a goal cannot both land and take off")
        return self


def goal_expired(goal: Goal, wall_now_ns: int) -> bool:
    """Whether `goal` is past its lifespan at the receiver's wall time `wall_now_ns`."""
    return wall_now_ns - goal.hdr.t_wall_ns > goal.lifespan_s * 1e9


class Observation(_Msg):
    """Cells one sensor scan wrote (sensor -> map server), as `shared.msgs.cells` packed lists: `cells` and their
    `values` (uint8: 255 free, 1 occupied), and `passed`, the cells a ray went through and beyond (the input of
    the sticky-frontier rule)."""

    kind: Literal["observation_v1"] = "observation_v1"
    hdr: Header
    agent: AgentId
    cells: bytes
    values: bytes
    passed: bytes = b""
    x_m: Finite = 0.0
    """Sensor pose [map frame] (for logs and pictures)."""
    y_m: Finite = 0.0
    yaw_rad: Finite = 0.0
    arrival_goal_id: Annotated[int, Field(ge=-1)] = -1
    """The goal whose arrival this scan marks (-1: a scan on the way). Sent even when the pose did not change
    (then with no cells), so the drone's planner knows its map holds everything seen on arrival."""
    scan_seq: Annotated[int, Field(ge=-1)] = -1
    """The sensor's scan number, consecutive from 0 within one `scan_epoch` (-1: not numbered, e.g. cells a
    re-syncing planner gives back): the map server asks again for a number it missed (`ObservationNack`)."""
    scan_epoch: Annotated[int, Field(ge=0)] = 0
    """When the numbering started (the sensor's start, wall clock [ns]): a restarted sensor numbers anew."""


class ObservationNack(_Msg):
    """Scans the map server is missing from one sensor (map server -> that sensor, which sends them again)."""

    kind: Literal["observation_nack_v1"] = "observation_nack_v1"
    hdr: Header
    sensor: AgentId
    """The `hdr.sender` of the sensor asked."""
    scan_epoch: Annotated[int, Field(ge=0)]
    seqs: Annotated[list[Annotated[int, Field(ge=0)]], Field(max_length=256)]


class MapDeltaNack(_Msg):
    """Map revisions a planner's replica is missing (planner -> map server, which publishes them again as
    `MapDelta`s): a lost delta is filled in a fraction of a second instead of re-syncing the whole map."""

    kind: Literal["map_delta_nack_v1"] = "map_delta_nack_v1"
    hdr: Header
    agent: AgentId
    """The drone whose planner asks."""
    epoch: Annotated[int, Field(ge=0)]
    """The map server epoch the replica follows; a nack for another epoch is ignored."""
    revs: Annotated[list[Annotated[int, Field(ge=1)]], Field(min_length=1, max_length=64)]


class MapDelta(_Msg):
    """Cells that changed from revision `base_rev` to `rev` (map server -> everyone), packed as in
    `Observation`; `passed` repeats the observation's passed-through cells so every replica keeps the same
    sticky-frontier counts."""

    kind: Literal["map_delta_v1"] = "map_delta_v1"
    hdr: Header
    rev: Annotated[int, Field(ge=1)]
    base_rev: Annotated[int, Field(ge=0)]
    cells: bytes
    values: bytes
    passed: bytes = b""
    source: str = ""
    """Agent whose observation made this delta ("" for merged or unknown sources)."""
    epoch: Annotated[int, Field(ge=0)] = 0
    """Start time of the map server process [ns]: a new epoch means it restarted, and replicas re-sync."""
    arrival_goal_id: Annotated[int, Field(ge=-1)] = -1
    """The observation's `arrival_goal_id`."""


class MissionIdentity(_Msg):
    """Which mission a belief belongs to: the mission id, the run (one start of `marvel up` or of a map server
    without `--run-id`), the map's content and the settings its cells were sensed with. A map server resumes a
    snapshot only of its own identity (`shared.msgs.identity`)."""

    mission: AgentId
    run_id: Annotated[str, Field(pattern=r"^[A-Za-z0-9_.-]{1,64}$")]
    map_name: Annotated[str, Field(max_length=256)]
    map_sha256: Annotated[str, Field(pattern=r"^[0-9a-f]{64}$")]
    """SHA-256 of the ground-truth grid (shape, start cell and cells), so two files of one map match."""
    cell_m: Annotated[float, Field(gt=0, allow_inf_nan=False)]
    fov_deg: Annotated[float, Field(ge=1, le=360)]
    range_m: Annotated[float, Field(gt=0, allow_inf_nan=False)]
    team: Annotated[list[AgentId], Field(max_length=64)] = []
    """Drone ids of the mission, in start order (empty: not told)."""


class MapSnapshot(_Msg):
    """The whole belief at revision `rev` (zlib-compressed uint8 grid, row-major) and the sticky-frontier pass
    counts (zlib-compressed uint16 grid)."""

    kind: Literal["map_snapshot_v1"] = "map_snapshot_v1"
    hdr: Header
    rev: Annotated[int, Field(ge=0)]
    height: Annotated[int, Field(ge=1, le=4096)]
    width: Annotated[int, Field(ge=1, le=4096)]
    data: bytes
    passes: bytes = b""
    epoch: Annotated[int, Field(ge=0)] = 0
    """The map server's epoch (see `MapDelta.epoch`)."""
    identity: MissionIdentity | None = None
    """The mission this belief belongs to (None: written before identities existed; never resumed)."""


class MapInfo(_Msg):
    """The map a mission explores (static for the mission)."""

    kind: Literal["map_info_v1"] = "map_info_v1"
    hdr: Header
    name: str
    height: Annotated[int, Field(ge=1, le=4096)]
    width: Annotated[int, Field(ge=1, le=4096)]
    cell_m: Annotated[float, Field(gt=0, allow_inf_nan=False)]
    start_col: Annotated[int, Field(ge=0)]
    start_row: Annotated[int, Field(ge=0)]
    n_free: Annotated[int, Field(ge=1)]
    """Free cells of the ground truth, for the coverage figure."""
    identity: MissionIdentity | None = None
    """The mission the map server serves (run, map hash, sensor settings, team)."""


class Mission(_Msg):
    """Mission progress (map server, ~2 Hz)."""

    kind: Literal["mission_v1"] = "mission_v1"
    hdr: Header
    rev: Annotated[int, Field(ge=0)]
    coverage: Annotated[float, Field(ge=0.0, le=1.0)]
    state: Literal["starting", "running", "complete", "stopped"]


class Heartbeat(_Msg):
    """Application health of a service (2 Hz): the process is alive and its loop is turning."""

    kind: Literal["heartbeat_v1"] = "heartbeat_v1"
    hdr: Header
    role: AgentId
    ok: bool = True
    loop_hz: Finite = 0.0
    rejected: Annotated[int, Field(ge=0)] = 0
    """Messages this service has refused at its decode boundary so far."""
    progress: Annotated[int, Field(ge=0)] = 0
    """Turns of the service's loop so far: a heartbeat is sent from the loop, so a hung loop sends none, and a
    progress that stops growing between heartbeats means a loop that turns without work."""
    errors: Annotated[int, Field(ge=0)] = 0
    """Failures of the service's own work so far (a planner's exceptions in deciding)."""
    decisions: Annotated[int, Field(ge=0)] = 0
    """Work done so far (a planner's decisions; 0 where the service has no such unit)."""


class EStop(_Msg):
    """Emergency stop of every drone (motors off)."""

    kind: Literal["estop_v1"] = "estop_v1"
    hdr: Header
    reason: str = ""


class LandAll(_Msg):
    """Land every drone where it is."""

    kind: Literal["land_all_v1"] = "land_all_v1"
    hdr: Header
    reason: str = ""


class MissionEnd(_Msg):
    """A mission run is over: every launcher and service of that run stops (the bridges land their drones).

    Sent by the launcher that decides the end (the one running the map server) a few times, so a host that
    misses one still hears it; services ignore it for another `run_id`."""

    kind: Literal["mission_end_v1"] = "mission_end_v1"
    hdr: Header
    run_id: Annotated[str, Field(pattern=r"^[A-Za-z0-9_.-]{1,64}$")]
    reason: str = ""


Message = Annotated[
    AgentState | LinkStats | DroneNote | Intent | Goal | Observation | ObservationNack | MapDeltaNack | MapDelta
    | MapSnapshot | MapInfo | Mission | Heartbeat | EStop | LandAll | MissionEnd,
    Field(discriminator="kind"),
]
"""Any message, tagged by `kind`."""
