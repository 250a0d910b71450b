"""Settings of a mission started by `marvel up`, checked when they are made (every value that needs no file)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from services.bridge_cf.radio_plan import read_checked
from services.fleet.settings import Fleet
from shared.bus.keys import ID_RE, RUN_ID_RE, check_id
from shared.errors import ConfigError, SwarmError
from shared.planning.registry import needs_ground_truth
from shared.world.config import WorldConfig

SNAPSHOT_FILE = "map.snapshot"
"""The map server's snapshot in a run folder."""

SERVICE_NAMES = ("map-server", "sensor-sim", "arbiter", "bridge", "planners", "monitor", "dashboard")
"""What `services` may name (also `planner-<agent>` for one drone's planner)."""


@dataclass(frozen=True)
class UpSettings:
    """Settings of a one-machine mission.

    Attributes:
        agents: Number of drones.
        map: Map spec (file, folder's first map, `generated:SEED`).
        planner: Planner spec for every drone.
        fov_deg, range_m: Virtual sensor.
        seed: Start-state seed (the lockstep episode seed of the same start).
        time_scale: Simulated seconds per wall second (drones fly 1 m/s in simulated time).
        mission: Mission id (key scope).
        endpoint: Router endpoint (None: a free loopback port).
        out: Parent of the run folders: each run writes logs, snapshot, recording and report to its own
            `out/<time>-<mission>/`, and `out/latest` points at the newest.
        insecure: Allow a router endpoint on a non-loopback address (no TLS or authentication yet).
        resume: Continue the belief of an earlier run of the same mission and map: its run folder (a path, a
            folder name under `out`, or `latest`) or its `map.snapshot` file. None: start from an empty belief.
        max_time_s: Wall-time limit [s].
        monitor: Redraw the live view on stdout.
        record: Record every message to `out/mission.mcap`.
        done_coverage: Stop once coverage is above this.
        grace_s: Time children get to exit after SIGINT before SIGKILL [s].
        max_restarts: A service that exits is restarted after `restart_delay_s`, at most this many times (the
            map server resumes from its snapshot file, planners re-sync); then the mission ends.
        restart_delay_s: Wait before a restart [s].
        orphan_land_s: The arbiter lands a drone whose planner has been lost this long (no standby took it over).
        max_error_share: A mission in which a planner's decisions failed (exceptions; the drone stepped to a
            neighbour instead) more often than this share ends with a non-zero exit, naming the planner.
        planner_nice: Planners run this many nice steps below the other services: they are the CPU-heavy ones,
            the map, sensor, arbiter and bridge carry the latency-critical message loop.
        realtime: The router (this launcher, or its router process) and the services of
            `services.priority.REALTIME_ROLES` run under SCHED_RR `LOOP_RT_PRIORITY` where permitted (`--realtime`),
            so the decision loop does not wait behind the planners' or anyone's compute; the bridges take real-time
            priority by themselves. `MARVEL_PRIORITY=0` in the environment turns both off.
        stall_s: Stop when the coverage has not grown for this long [s] (nothing left the team can reach, or
            the drones block each other).
        bridge: `sim` (simulated drones) or `crazyflie` (the fleet of `crazyflies` over cflib; real time, the
            drones' count, names and take-off poses come from the fleet file).
        crazyflies: Fleet file for `bridge = crazyflie` (ours or Crazyswarm2's `crazyflies.yaml`). A file with a
            subset of the fleet, on the host of its radios, splits the radios over hosts: each such host runs
            `--services bridge` with its own `bridge_instance`.
        bridge_instance: The radio bridge's instance id (`bridge/<id>`), unique per bridge of the mission.
        services: The part of the mission this host runs (empty: all of it, with the router): names of
            `SERVICE_NAMES` or `planner-<agent>`. The host that runs the map server leads: it decides the end and
            tells every host (`MissionEnd`); the others wait for the services they need from other hosts, then
            start theirs, and stop when the lead says so.
        connect: Router to join instead of running one here (a host other than the base station's).
        run_id: The mission run's id, the same on every host of one mission (None: a new one; `--print-commands`
            prints one for all hosts).
        host: This host's name (its launcher's instance id and run-folder suffix; unique per mission).
        join_timeout_s: How long to wait for services of other hosts to come up [s].
        lead_lost_s: On a host that does not lead: end this host's part (its bridge lands its drones) once the
            lead's map server has been gone this long [s]: its launcher died (its services die with it), or the
            base station is cut off for longer than a partition the mission rides out.
        security: The secure profile's folder (`marvel security init`): every link mutual TLS with each
            service's own certificate and credential, the router (here, as `router/base`) enforcing the access-
            control list; endpoints are `tls/`. None: plain TCP, loopback only unless `insecure`.
        faults: Tests only: every service injects these message faults on receive (`shared.bus.faults`).
        dashboard_port: Serve the live web dashboard (`services.dashboard`) on this loopback port; None: none.
        dashboard_nice: The dashboard runs this many nice steps below the launcher: it serves its page at a fixed
            pace, and at nice 0 it would outrank the planners (nice 5), whose wake-up is the tail of the decision
            loop.
    """

    agents: int = 4
    map: str = "generated:0"
    planner: str = "explorer"
    fov_deg: float = WorldConfig.fov_deg
    range_m: float = WorldConfig.range_m
    seed: int = 0
    time_scale: float = 1.0
    mission: str = "up"
    endpoint: str | None = None
    out: str = "runs/up"
    max_time_s: float = 1800.0
    monitor: bool = True
    record: bool = True
    done_coverage: float = 0.99
    grace_s: float = 4.0
    stall_s: float = 60.0
    planner_nice: int = 5
    realtime: bool = True
    max_restarts: int = 3
    max_error_share: float = 0.1
    orphan_land_s: float = 2.0
    restart_delay_s: float = 1.0
    bridge: Literal["sim", "crazyflie"] = "sim"
    crazyflies: str | None = None
    bridge_instance: str = "crazyflie"
    resume: str | None = None
    insecure: bool = False
    services: tuple[str, ...] = ()
    connect: str | None = None
    run_id: str | None = None
    host: str = "main"
    join_timeout_s: float = 600.0
    lead_lost_s: float = 30.0
    security: str | None = None
    faults: str | None = None
    dashboard_port: int | None = None
    dashboard_nice: int = 10

    def __post_init__(self) -> None:
        """Check every value that needs no file: team size, sensor, planner spec, mission id, times.

        Raises:
            SwarmError: the first bad value, named.
        """
        if self.bridge not in ("sim", "crazyflie"):
            raise SwarmError(f"unknown bridge {self.bridge!r} (sim or crazyflie)")
        if self.bridge == "crazyflie" and not self.crazyflies:
            raise SwarmError("--bridge crazyflie needs --crazyflies FILE")
        if self.agents < 1:
            raise ConfigError(f"a mission needs at least one drone, got --agents {self.agents}")
        self.world_config()  # FoV and range
        if needs_ground_truth(self.planner):
            raise ConfigError(f"planner {self.planner!r} reads the ground truth, which a mission does not have: "
                              "it runs only in marvel bench")
        check_id(self.mission, "mission id")
        for name in ("time_scale", "max_time_s", "grace_s", "stall_s"):
            value = getattr(self, name)
            if not 0.0 < value < float("inf"):
                raise ConfigError(f"{name} must be a positive number, got {value:g}")
        if not 0.0 < self.done_coverage <= 1.0:
            raise ConfigError(f"done_coverage must be within (0, 1], got {self.done_coverage:g}")
        if self.max_restarts < 0:
            raise ConfigError(f"max_restarts must be >= 0, got {self.max_restarts}")
        check_id(self.host, "host name")
        check_id(self.bridge_instance, "bridge instance")
        for name in self.services:
            if name not in SERVICE_NAMES and not (name.startswith("planner-") and ID_RE.match(name[8:])):
                raise ConfigError(f"unknown service {name!r} in --services (use {', '.join(SERVICE_NAMES)} or "
                                  "planner-<agent>)")
        if self.connect and self.endpoint:
            raise ConfigError("give --listen (this host runs the router) or --connect (join another host's), "
                              "not both")
        if self.faults is not None:
            from shared.bus.faults import FaultSettings

            FaultSettings.parse(self.faults)
        if self.security is not None:
            for ep in (self.endpoint, self.connect):
                if ep is not None and not ep.startswith("tls/"):
                    raise ConfigError(f"--security: endpoint {ep} is not TLS: use tls/{ep.partition('/')[2]}")
        if self.run_id is not None and not RUN_ID_RE.match(self.run_id):
            raise ConfigError(f"invalid run id {self.run_id!r}")
        if self.dashboard_port is not None and not 0 < self.dashboard_port < 65536:
            raise ConfigError(f"dashboard port must be within 1-65535, got {self.dashboard_port}")
        if self.dashboard_port is not None and self.security is not None:
            raise ConfigError("--dashboard with --security: run `marvel dashboard --security DIR` with an operator "
                              "credential instead")

    @property
    def leads(self) -> bool:
        """Whether this host decides the mission's end (it runs the map server, or the whole mission)."""
        return self.runs("map-server")

    def runs(self, name: str) -> bool:
        """Whether this host runs the service `name` (as `service_commands` names them: `bridge-sim`,
        `planner-cf1`, ...), or the monitor."""
        if not self.services:
            return True
        if name in self.services:
            return True
        if name.startswith("bridge-"):
            return "bridge" in self.services
        return name.startswith("planner-") and "planners" in self.services

    def world_config(self) -> WorldConfig:
        """The world settings of this mission's sensor."""
        return WorldConfig(fov_deg=self.fov_deg, range_m=self.range_m)

    def fleet(self) -> Fleet | None:
        """The radio bridge's fleet file, read and checked with its radio plan (None with the simulated bridge).

        Raises:
            SwarmError: the file cannot be used, or its radio plan has errors (duplicate addresses).
        """
        return read_checked(self.crazyflies)[0].fleet if self.bridge == "crazyflie" and self.crazyflies else None
