"""Settings of a planner process (`marvel service planner`: one drone, or several sharing one map replica), each
field its command-line option."""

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
    """Settings of a planner process.

    Attributes:
        agent: The drone this planner serves (one drone per process).
        agents: The drones this process plans for (several per process, instead of `agent`): one map replica,
            one viewpoint graph and one bus session for all, while each drone decides on its own arrivals, as
            with a process each. Its bus identity is the first drone's; every drone keeps its own liveliness
            token, heartbeat and message sender (`planner-<agent>`), so teammates, the arbiter and standbys see
            one planner per drone.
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

    agent: str = option("", flag="--agent", help="drone id (required unless --agents or --standby)")
    agents: tuple[str, ...] = option((), flag="--agents", help="several drone ids, comma-separated: one process "
                                     "plans for them all on one map replica (instead of --agent)")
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
        if self.agent and self.agents:
            raise ConfigError("planner: give --agent AGENT or --agents A,B,..., not both")
        if not self.agent and not self.agents and not self.standby:
            raise ConfigError("planner: --agent AGENT is required (or --agents, or --standby)")
        if len(set(self.agents)) != len(self.agents):
            raise ConfigError(f"planner: --agents {','.join(self.agents)} names a drone twice")
        if needs_ground_truth(self.planner):
            raise ConfigError(f"planner {self.planner!r} reads the ground truth, which a mission does not have: "
                              "it runs only in marvel bench")
        if self.standby and not self.served:
            return
        for a in self.served:
            if a not in self.team:
                raise SwarmError(f"agent {a!r} is not in the team {list(self.team)}")
        self.world_config()  # checks the sensor

    @property
    def served(self) -> tuple[str, ...]:
        """The drones this process plans for (`agents`, or the one `agent`; none for a standby that waits)."""
        return self.agents or ((self.agent,) if self.agent else ())

    def for_drone(self, agent: str) -> PlannerSettings:
        """The settings of one served drone's decision cycle (`DronePlanner`): `agent` set, `agents` empty, and
        the drone's own seed (the process's seed plus the drone's place among those it serves)."""
        return replace(self, agent=agent, agents=(), seed=self.seed + self.served.index(agent))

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
        who = f"planner {','.join(self.served)}"
        fov, rng = mission_sensor(info.identity, self.fov_deg, self.range_m, who)
        team = info.identity.team if info.identity is not None else []
        if team and list(self.team) != team:
            raise SwarmError(f"{who}: team {','.join(self.team)} differs from the mission's {','.join(team)}")
        return replace(self, fov_deg=fov, range_m=rng)
