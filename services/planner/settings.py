"""Settings of one drone's planner process (`marvel service planner`), each field its command-line option."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from shared.bus.recovery import RecoverySettings
from shared.errors import ConfigError, SwarmError
from shared.msgs.identity import mission_sensor
from shared.msgs.models import MapInfo
from shared.options import option
from shared.planning.registry import needs_ground_truth
from shared.world.config import WorldConfig


@dataclass(frozen=True, kw_only=True)
class PlannerSettings:
    """Settings of one drone's planner.

    Attributes:
        agent: The drone this planner serves.
        team: Every drone of the mission, in a fixed order (planners index teammates by it).
        planner: Planner spec (`explorer`, `nearest`, `marvel`, `explorer:restarts=8`, ...).
        fov_deg, range_m: Sensor of the mission (planners score headings with it); None: the mission's, from the
            map server's `MapInfo` (a value given must agree with it).
        seed: Seed of the planner's own randomness.
        arrival_wait_s: Longest wait for the arrival scan before deciding anyway [s].
        hold_backoff_s: Wait after a refused intent before deciding again [s].
        goal_timeout_s: Re-send the intent if no goal answers it within this time, or if the drone has not taken
            up its approved goal within it (the goal was lost on the way to the bridge) [s].
        standby: Wait, on any host, for a drone of the team whose planner is lost (its liveliness token gone, or
            its heartbeat stale, while the rest of the swarm is heard) and that still flies, then take it over:
            claim its planner id and plan for it from the shared map. `agent` is then empty.
        link_gap_s: Our drone's states missing for longer than this mean a link was down (a partition): a
            pending intent is re-sent as soon as states come back, instead of after `goal_timeout_s` [s].
        delta_recovery: When to ask the map server again for map revisions that did not arrive (a later delta,
            or the mission's revision, shows they exist), and when to give up and re-sync from a snapshot.
    """

    agent: str = option("", flag="--agent", help="drone id (required unless --standby)")
    team: tuple[str, ...] = option(flag="--team", help="all drone ids, comma-separated, same order for every planner")
    planner: str = option("explorer", flag="--planner", help="planner spec (see `marvel planners`)")
    fov_deg: float | None = option(None, flag="--fov", unit="deg", help="sensor field of view (default: the "
                                   "mission's, from the map server; a value given must agree with it)")
    range_m: float | None = option(None, flag="--range", help="sensor range (default: the mission's)", unit="m")
    seed: int = option(0, flag="--seed", help="planner seed")
    arrival_wait_s: float = option(1.0, flag="--arrival-wait", unit="s",
                                   help="longest wait for the arrival scan before deciding anyway")
    hold_backoff_s: float = option(0.3, flag="--hold-backoff", unit="s",
                                   help="wait after a refused intent before deciding again")
    goal_timeout_s: float = option(2.0, flag="--goal-timeout", unit="s",
                                   help="re-send an intent no goal answered (or not taken up) within this time")
    link_gap_s: float = option(1.0, flag="--link-gap", unit="s",
                               help="own states missing this long mean a link was down: re-send at once after")
    standby: bool = option(False, flag="--standby",
                           help="wait for a drone of --team whose planner is lost, then take it over")
    delta_recovery: RecoverySettings = field(
        default_factory=lambda: RecoverySettings(wait_s=0.05, retry_s=0.2, give_up_s=2.0))

    def __post_init__(self) -> None:
        if not self.agent and not self.standby:
            raise ConfigError("planner: --agent AGENT is required (or --standby)")
        if needs_ground_truth(self.planner):
            raise ConfigError(f"planner {self.planner!r} reads the ground truth, which a mission does not have: "
                              "it runs only in marvel bench")
        if self.standby and not self.agent:
            return
        if self.agent not in self.team:
            raise SwarmError(f"agent {self.agent!r} is not in the team {list(self.team)}")
        self.world_config()  # checks the sensor

    def world_config(self) -> WorldConfig:
        """World settings with this sensor (protocol defaults for values not given)."""
        given = {k: v for k, v in (("fov_deg", self.fov_deg), ("range_m", self.range_m)) if v is not None}
        return WorldConfig().with_(**given)

    def for_mission(self, info: MapInfo) -> PlannerSettings:
        """These settings with the mission's sensor from `info`, checked to agree with the ones given and with
        the mission's team.

        Raises:
            SwarmError: a FoV, range or team that differs from the map server's (both named).
        """
        who = f"planner {self.agent}"
        fov, rng = mission_sensor(info.identity, self.fov_deg, self.range_m, who)
        team = info.identity.team if info.identity is not None else []
        if team and list(self.team) != team:
            raise SwarmError(f"{who}: team {','.join(self.team)} differs from the mission's {','.join(team)}")
        return replace(self, fov_deg=fov, range_m=rng)
