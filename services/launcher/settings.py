"""Settings of a mission started by `marvel up`, checked when they are made (every value that needs no file)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

from services.arbiter.service import ArbiterServiceSettings
from services.bridge_cf.radio_plan import read_checked
from services.bridge_cf.service import BridgeCfSettings
from services.bridge_sim.service import BridgeSimSettings
from services.fleet.settings import Fleet
from services.map_server.service import MapServerSettings
from services.planner.settings import PlannerSettings
from services.sensor_sim.service import SensorSettings
from shared.bus.keys import ID_RE, RUN_ID_RE, check_id
from shared.bus.zenoh_bus import BusSettings
from shared.errors import ConfigError, SwarmError
from shared.options import option, same_as
from shared.planning.registry import needs_ground_truth
from shared.world.config import WorldConfig

SNAPSHOT_FILE = "map.snapshot"
"""The map server's snapshot in a run folder."""

DRONES_ALONE = 8
"""Up to this many drones, each has a planner process of its own by default (`UpSettings.planner_processes`)."""
DRONES_PER_PLANNER = 16
"""Beyond `DRONES_ALONE` drones, a planner process plans for up to this many by default: the map replica, its graph
and the bus session are paid once per process, not per drone. Measured on a 2-core host
(deploy/results/scale/README.md): at 49 drones, 4 processes of 12-13 drones flew with no orphan landing at 0.85
of the commanded speed, 7 processes of 7 drones at 0.76, 13 processes of 3-4 drones at 0.45-0.53 (hundreds of
orphan landings: the processes' heartbeats fell behind); at 16 drones one process had the lowest decision times."""

SERVICE_NAMES = ("map-server", "sensor-sim", "arbiter", "bridge", "planners", "monitor", "dashboard", "foxglove")
"""What `services` may name (also `planner-<agent>` for one planner process, named for its first drone)."""


def shares(items: Sequence[str], k: int) -> list[tuple[str, ...]]:
    """`items` cut into `k` contiguous shares, in order, whose sizes differ by at most one."""
    edges = [round(i * len(items) / k) for i in range(k + 1)]
    return [tuple(items[edges[i]:edges[i + 1]]) for i in range(k)]


def host_name() -> str:
    """This machine's name as a key chunk (`marvel up --host` default with `--services`)."""
    import re
    import socket

    return re.sub(r"[^a-z0-9_-]", "-", socket.gethostname().lower())[:32] or "main"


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
        planner_processes: Planner processes for the team: each plans for a contiguous share of the drones (sizes
            within one of each other) on one map replica (`marvel service planner --agents`), named for its
            first drone (`planner-cf1`). None: one process per drone up to `DRONES_ALONE` drones, beyond that
            `DRONES_PER_PLANNER` drones per process. The secure profile keeps one per drone: each planner's
            credential may write only its own drone's keys.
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
        foxglove_port: Serve the live Foxglove view (`services.monitor.foxglove_live`, Foxglove's WebSocket
            protocol, read-only) on this loopback port; None: none.
    """

    agents: int = option(4, flag="--agents", help="team size")
    map: str = same_as(MapServerSettings, "map", also=((SensorSettings, "map"),),
                       help="map file, folder (first map) or generated:SEED")
    planner: str = same_as(PlannerSettings, "planner", help="planner spec for every drone (see `marvel planners`)")
    fov_deg: float = same_as(MapServerSettings, "fov_deg", help="field of view")
    range_m: float = same_as(MapServerSettings, "range_m", help="sensor range")
    seed: int = option(0, flag="--seed", help="start-state seed (as the lockstep episode seed; planner i gets "
                       "seed + i)")
    time_scale: float = same_as(BridgeSimSettings, "time_scale", flag="--speed")
    mission: str = same_as(BusSettings, "mission")
    endpoint: str | None = option(None, flag="--listen", metavar="ENDPOINT",
                                  help="router endpoint (default: a private Unix socket of this user's)")
    out: str = option("runs/up", flag="--out", help="parent of the run folders: each run writes its logs, snapshot, "
                      "recording and report to OUT/<time>-<mission>/ (OUT/latest points at the newest)")
    max_time_s: float = option(1800.0, flag="--max-time", help="wall-time limit", unit="s")
    monitor: bool = option(True, flag="--no-monitor", help="do not draw the live view")
    record: bool = option(True, flag="--no-record", help="do not record the mission's messages")
    done_coverage: float = same_as(MapServerSettings, "done_coverage")
    grace_s: float = option(4.0, flag="--grace", unit="s",
                            help="time children get to exit after SIGINT before SIGKILL")
    stall_s: float = option(60.0, flag="--stall", unit="s", help="stop when the coverage has not grown this long")
    planner_processes: int | None = option(None, flag="--planner-processes", metavar="N",
                                           help="planner processes for the team, each planning for a share of the "
                                           f"drones on one map replica (default: one per drone up to "
                                           f"{DRONES_ALONE} drones, then {DRONES_PER_PLANNER} drones per process)")
    planner_nice: int = option(5, flag="--planner-nice", help="planners run this many nice steps below the other "
                               "services")
    realtime: bool = option(True, flag="--no-realtime", help="keep the router, sensor, map server and arbiter at "
                            "normal priority (default: SCHED_RR below the bridges where permitted; MARVEL_PRIORITY=0 "
                            "also turns the bridges' off)")
    max_restarts: int = option(3, flag="--max-restarts", help="restarts of a service that exits (then a planner is "
                               "left out, another service ends the mission)")
    max_error_share: float = option(0.1, flag="--max-error-share", help="a planner whose decisions failed more "
                                    "often than this share makes the exit non-zero")
    orphan_land_s: float = same_as(ArbiterServiceSettings, "orphan_land_s")
    arrival_wait_s: float = same_as(PlannerSettings, "arrival_wait_s")
    takeoff_field_m: float | None = same_as(SensorSettings, "takeoff_field_m")
    restart_delay_s: float = option(1.0, flag="--restart-delay", help="wait before a restart", unit="s")
    bridge: Literal["sim", "crazyflie"] = option("sim", flag="--bridge", help="simulated drones, or the Crazyflies "
                                                 "of --crazyflies over cflib (real time)")
    crazyflies: str | None = option(None, flag="--crazyflies", metavar="FILE",
                                    help="fleet file for --bridge crazyflie: deploy/crazyflies.yaml's format or "
                                    "Crazyswarm2's crazyflies.yaml (check it with `marvel fleet check FILE`)")
    bridge_instance: str = same_as(BridgeCfSettings, "instance", flag="--bridge-instance",
                                   help="the radio bridge's instance id; one per host when hosts split the radios "
                                   "(each with --services bridge and a --crazyflies file of its own drones)")
    resume: str | None = option(None, flag="--resume", const="latest", metavar="RUN",
                                help="continue the map of an earlier run of the same mission and map (a run folder, "
                                "its name under --out, or its map.snapshot; default: latest) instead of an empty one")
    insecure: bool = option(False, flag="--insecure", help="allow a router endpoint on a non-loopback address "
                            "without TLS or authentication")
    services: tuple[str, ...] = option((), flag="--services", metavar="LIST",
                                       help="run only these services on this host, comma-separated: map-server, "
                                       "sensor-sim, arbiter, bridge, planners, planner-<agent>, monitor, dashboard, "
                                       "foxglove "
                                       "(default: all, with the router)")
    connect: str | None = option(None, flag="--connect", metavar="ENDPOINT",
                                 help="join the router at ENDPOINT (the base station's) instead of running one here")
    run_id: str | None = option(None, flag="--run-id", help="the mission run's id, the same on every host "
                                "(default: new)")
    host: str | None = option(None, flag="--host", help="this host's name, unique in the mission (default: the "
                              "hostname with --services, else main)")
    join_timeout_s: float = option(600.0, flag="--join-timeout", unit="s",
                                   help="how long to wait for services on other hosts")
    lead_lost_s: float = option(30.0, flag="--lead-lost", unit="s", help="on a host that does not run the map "
                                "server: end this host's part once the map server has been gone this long")
    security: str | None = same_as(BusSettings, "security", help="the secure profile (marvel security init DIR): "
                                   "mutual TLS, a credential per service, the router's access-control list; "
                                   "endpoints tls/")
    faults: str | None = same_as(BusSettings, "faults")
    dashboard_port: int | None = option(None, flag="--dashboard-port", help="serve the live web dashboard on this "
                                        "loopback port (--dashboard: on a free one)")
    dashboard_nice: int = option(10, flag="--dashboard-nice", help="the dashboard runs this many nice steps below "
                                 "the launcher")
    foxglove_port: int | None = option(None, flag="--foxglove-port", help="serve the live Foxglove view (Foxglove "
                                       "WebSocket, read-only) on this loopback port")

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
        check_id(self.host_id, "host name")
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
        if self.planner_processes is not None and not 1 <= self.planner_processes <= self.agents:
            raise ConfigError(f"--planner-processes must be within 1-{self.agents} (the team), got "
                              f"{self.planner_processes}")
        if self.security is not None and self.planner_processes not in (None, self.agents):
            raise ConfigError("--planner-processes with --security: the secure profile runs one planner per drone "
                              "(each planner's credential writes only its own drone's keys)")
        if self.dashboard_port is not None and not 0 < self.dashboard_port < 65536:
            raise ConfigError(f"dashboard port must be within 1-65535, got {self.dashboard_port}")
        if self.dashboard_port is not None and self.security is not None:
            raise ConfigError("--dashboard with --security: run `marvel dashboard --security DIR` with an operator "
                              "credential instead")
        if self.foxglove_port is not None and not 0 < self.foxglove_port < 65536:
            raise ConfigError(f"Foxglove port must be within 1-65535, got {self.foxglove_port}")
        if self.foxglove_port is not None and self.security is not None:
            raise ConfigError("--foxglove-port with --security: run `marvel foxglove --security DIR --instance ID` "
                              "with a monitor credential (monitor/ID) instead")

    @property
    def host_id(self) -> str:
        """This host's name: `host`, else this machine's name when it runs a part of the mission, else `main`."""
        return self.host or (host_name() if self.services else "main")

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

    def planner_groups(self, team: Sequence[str]) -> list[tuple[str, ...]]:
        """The drones of each planner process, in team order (`planner_processes`)."""
        n = len(team)
        k = self.planner_processes or (n if n <= DRONES_ALONE or self.security is not None
                                       else math.ceil(n / DRONES_PER_PLANNER))
        return shares(team, max(1, min(k, n)))

    def check_planner_names(self, team: Sequence[str]) -> None:
        """Every `planner-<id>` in `services` names a planner process of this mission's split.

        Raises:
            ConfigError: one that does not (a process is named for its first drone), with the names there are.
        """
        names = [f"planner-{g[0]}" for g in self.planner_groups(team)]
        wrong = [n for n in self.services if n.startswith("planner-") and n not in names]
        if wrong:
            raise ConfigError(f"--services {','.join(wrong)}: no such planner process in this mission (a process is "
                              f"named for its first drone: {','.join(names)})")

    def world_config(self) -> WorldConfig:
        """The world settings of this mission's sensor."""
        return WorldConfig(fov_deg=self.fov_deg, range_m=self.range_m, takeoff_field_m=self.takeoff_field_m)

    def fleet(self) -> Fleet | None:
        """The radio bridge's fleet file, read and checked with its radio plan (None with the simulated bridge).

        Raises:
            SwarmError: the file cannot be used, or its radio plan has errors (duplicate addresses).
        """
        return read_checked(self.crazyflies)[0].fleet if self.bridge == "crazyflie" and self.crazyflies else None
