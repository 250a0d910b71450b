"""`marvel up --print-commands` and `--placement`: a mission written out as the commands of each host and
process, and where each drone stands in the arena before take-off. Printing only; nothing starts."""

from __future__ import annotations

import sys

from services.launcher.settings import UpSettings, shares
from shared.errors import ConfigError

HOSTS = (("base", "map-server,arbiter,monitor", "base station: the router, map server, arbiter and monitor"),
         ("fleet", "bridge,sensor-sim", "fleet host: the drone bridge (radios) and the virtual sensor"),
         ("planning", "planners", "planning host: the planners (per drone, or per share: --planner-processes)"))
"""The lab split `--print-commands` prints: host name, its services, what it is."""


def planning_host_names(n: int) -> tuple[str, ...]:
    """The planning hosts' names: `planning` alone, else `planning-1` ... `planning-N`."""
    return ("planning",) if n == 1 else tuple(f"planning-{i + 1}" for i in range(n))


def host_services(s: UpSettings, team: list[str], planning_hosts: int = 1) -> list[tuple[str, str, str]]:
    """The hosts of the lab split (name, `--services`, what it is): `HOSTS`, the planning host replaced by
    `planning_hosts` hosts (`planning_host_names`) that share the planner processes of `team` out in team order.

    Raises:
        ConfigError: more planning hosts than planner processes.
    """
    leads = [g[0] for g in s.planner_groups(team)]
    if not 1 <= planning_hosts <= len(leads):
        raise ConfigError(f"--planning-hosts must be within 1-{len(leads)} (the planner processes), got "
                          f"{planning_hosts}")
    if planning_hosts == 1:
        return list(HOSTS)
    planning = [(name, ",".join(f"planner-{a}" for a in part), f"planning host {i + 1} of {planning_hosts}")
                for i, (name, part) in enumerate(zip(planning_host_names(planning_hosts),
                                                     shares(leads, planning_hosts), strict=True))]
    return [h for h in HOSTS if h[0] != "planning"] + planning


def print_commands(s: UpSettings, planning_hosts: int = 1) -> int:
    """Print a mission split over hosts (one `marvel up --services` line each, sharing one run id: base station,
    fleet host, `planning_hosts` planning hosts), then the same as one `marvel service` line per process for
    those who start services by hand."""
    import shlex
    from dataclasses import replace
    from pathlib import Path

    from services.launcher.commands import service_commands
    from services.launcher.team import start_poses
    from shared.bus.exposure import is_exposed
    from shared.msgs.identity import new_run_id
    from shared.options import to_argv

    drones = start_poses(s)  # the map loads and the team fits, once for the hosts' lines and the processes'
    hosts = host_services(s, [d[0] for d in drones], planning_hosts)
    ep = s.endpoint or ("tls/127.0.0.1:7447" if s.security else "tcp/127.0.0.1:7447")
    run_id = s.run_id or new_run_id()
    # the mission's own settings, the same on every host; each host adds its name, services and endpoint
    mission = to_argv(replace(s, run_id=run_id), skip=("host", "services", "endpoint", "connect", "insecure",
                                                       "dashboard_port", "foxglove_port"))
    insecure = ["--insecure"] if is_exposed(ep) and not (s.security and ep.startswith("tls/")) else []
    if s.security:
        addr = ep.partition("/")[2].rpartition(":")[0]
        print(f"# secure profile: made once where certificates are issued, then each host gets ca.pem and its own "
              f"folders (deploy/security.md):\n# marvel security init {s.security} --team "
              f"{','.join(f'cf{i + 1}' for i in range(s.agents))} --hosts {addr} --launchers "
              f"{','.join(h[0] for h in hosts)}")
    print(f"# mission run {run_id} over {len(hosts)} hosts; start the base station first. Every host needs the "
          f"map ({s.map}){' and the fleet file' if s.crazyflies else ''}.")
    for host, services, what in hosts:
        net = ["--listen", ep, *insecure] if host == "base" else ["--connect", ep]
        print(f"# {what}:\nmarvel up --host {host} --services {services} {shlex.join([*net, *mission])}")
    snapshot = str(Path(s.out) / f"{run_id}-{s.mission}" / "map.snapshot")
    print(f"\n# or one process at a time: the router (base station"
          f"{'; --insecure: no TLS or authentication, use a network you trust' if insecure else ''}):\n"
          f"marvel router --listen {ep}{' --insecure' if insecure else ''}"
          f"{f' --security {s.security}' if s.security else ''}{' --realtime' if s.realtime else ''}")
    print("# restarting the map server with the same command resumes its snapshot")
    for name, cmd in service_commands(s, ep, run_id, snapshot, drones=drones):
        print(f"# {name}:\nmarvel service {shlex.join(cmd)}")
    print(f"# monitor (any machine):\nmarvel service monitor --connect {ep} --mission {s.mission}")
    print(f"# web dashboard (any machine; prints its URL there, http://127.0.0.1:8050/login?key=...):\n"
          f"marvel dashboard --connect {ep} --mission {s.mission}")
    print(f"# live Foxglove view (any machine; Foxglove or Lichtblick: Open connection, ws://127.0.0.1:8765):\n"
          f"marvel foxglove --connect {ep} --mission {s.mission}")
    return 0


def print_placement(s: UpSettings) -> int:
    """Where the map lies in the arena and where each drone should stand before take-off."""
    from services.bridge_cf.fleet import read_fleet
    from services.bridge_cf.placement import arena_placement, centred_origin
    from services.launcher.team import start_poses
    from shared.world.config import WorldConfig
    from shared.world.mapspec import load_one

    if not s.crazyflies:
        print("marvel up --placement: needs --crazyflies FILE", file=sys.stderr)
        return 2
    loaded = read_fleet(s.crazyflies)
    fleet = loaded.fleet
    grid = load_one(s.map)
    ox, oy = centred_origin(grid, fleet.transform, WorldConfig().cell_size_m)
    print(f"# map {s.map}: transform.origin_m that centres it in the arena: [{ox:.3f}, {oy:.3f}]"
          f" (the file has [{fleet.transform.origin_m[0]:.3f}, {fleet.transform.origin_m[1]:.3f}])")
    sim = UpSettings(agents=len(fleet.drones), map=s.map, fov_deg=s.fov_deg, range_m=s.range_m, seed=s.seed)
    names = [d.name for d in fleet.drones]
    poses = [(names[i], x, y, yaw) for i, (_n, x, y, yaw) in enumerate(start_poses(sim))]
    placed = arena_placement(fleet.transform, poses)
    if loaded.format == "crazyswarm2":  # in the keys its `robots:` entries have: Crazyswarm2's format has no yaw
        print("# take-off positions of the benchmark's start state, arena frame, as robots.<name>.initial_position "
              "of this file; Crazyswarm2's format has no yaw, so each drone flies from yaw 0 (facing arena +x): "
              "stand it so (the benchmark's own yaw is in the comment)")
        for name, x, y, yaw in placed:
            print(f"{name}: {{initial_position: [{x:.3f}, {y:.3f}, 0.0]}}  # benchmark yaw {yaw:.1f} deg")
        return 0
    print("# take-off poses of the benchmark's start state, arena frame (initial_position, initial_yaw_deg):")
    for name, x, y, yaw in placed:
        print(f"{name}: {{initial_position: [{x:.3f}, {y:.3f}, 0.0], initial_yaw_deg: {yaw:.1f}}}")
    return 0
