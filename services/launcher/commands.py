"""A mission as `marvel service ...` command lines: what `marvel up` starts, and what `--print-commands` prints
for several machines."""

from __future__ import annotations

from pathlib import Path

from services.bridge_cf.placement import map_fence
from services.launcher.settings import UpSettings
from services.launcher.team import start_poses
from services.priority import REALTIME_ROLES
from shared.world.config import WorldConfig
from shared.world.mapspec import load_one


def service_commands(settings: UpSettings, endpoint: str, run_id: str, snapshot: str | None = None,
                     resume: bool = False, drones: list[tuple[str, float, float, float]] | None = None
                     ) -> list[tuple[str, list[str]]]:
    """Every service of a mission as `marvel service ...` arguments, in start-up order (name, args).

    The sensor settings and the team go to the map server only; it publishes them in `MapInfo`, and the sensor and
    the planners take them from there.

    Loads the map and places the team on it (unless `drones`, the team's `start_poses`, are given), so a map that
    cannot be read or a team that does not fit fails here, before any process starts.
    """
    grid = load_one(settings.map)
    drones = drones if drones is not None else start_poses(settings)
    cell = WorldConfig().cell_size_m
    (h, w), (sc, sr) = grid.shape, grid.start_cell
    fence = f"{-sc * cell:g},{-sr * cell:g},{(w - 1 - sc) * cell:g},{(h - 1 - sr) * cell:g}"
    common = ["--connect", endpoint, "--mission", settings.mission, "--run-id", run_id,
              *(["--security", settings.security] if settings.security else []),
              *(["--faults", settings.faults] if settings.faults else [])]
    team = ",".join(d[0] for d in drones)
    fleet = settings.fleet()
    if fleet is not None and settings.crazyflies:
        fence = ",".join(f"{v:g}" for v in map_fence(fleet, grid, cell))  # the map cut to the arena
        instance = [] if settings.bridge_instance == "crazyflie" else ["--instance", settings.bridge_instance]
        bridge = ("bridge-crazyflie", ["bridge-crazyflie", *common, "--crazyflies", settings.crazyflies,
                                       "--cache-dir", str(Path(settings.out) / "cf-toc-cache"), *instance])
    else:
        bridge = ("bridge-sim", ["bridge-sim", *common, "--time-scale", f"{settings.time_scale:g}",
                                 "--drones=" + ";".join(f"{a}:{x:g},{y:g},{yaw:g}" for a, x, y, yaw in drones)])
    cmds: list[tuple[str, list[str]]] = [
        ("map-server", ["map-server", *common, "--map", settings.map, "--team", team,
                        "--fov", f"{settings.fov_deg:g}", "--range", f"{settings.range_m:g}",
                        *(["--snapshot", snapshot] if snapshot else []), *(["--resume"] if resume else [])]),
        ("sensor-sim", ["sensor-sim", *common, "--map", settings.map]),  # its sensor: the map server's
        ("arbiter", ["arbiter", *common, f"--fence={fence}", "--orphan-land", f"{settings.orphan_land_s:g}"]),
        bridge,
    ]
    if settings.dashboard_port is not None:
        cmds.append(("dashboard", ["dashboard", *common, "--port", str(settings.dashboard_port)]))
    for i, (a, *_pose) in enumerate(drones):
        cmds.append((f"planner-{a}", ["planner", *common, "--agent", a, "--team", team, "--planner",
                                      settings.planner, "--seed", str(settings.seed + i)]))
    if settings.realtime:
        cmds = [(n, [a[0], "--realtime", *a[1:]] if n in REALTIME_ROLES else a) for n, a in cmds]
    return cmds
