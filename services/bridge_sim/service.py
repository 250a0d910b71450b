"""bridge-sim: simulated drones that fly approved goals; the same contract as the Crazyflie bridge.

In: `agent/<id>/goal` (approved goals), `estop`, `land_all`. Out: `agent/<id>/state` at `state_hz`.
Kinematics: straight line to the goal at `speed_m_s`, yaw toward the goal's yaw at most `yaw_rate_deg_s`, both in
simulated time, which runs `time_scale` times faster than the wall clock (1 = real time). A drone reports
`at_goal` once it holds the goal's position (1 cm) and yaw (0.5 deg). An e-stop stops every drone in place
(mode `estop`, motors off); land-all lands them where they are; a complete mission makes them hover in place
(mode `hovering`, no further goals), so path lengths stop at completion.
"""

from __future__ import annotations

import argparse
import math
import threading
import time
from dataclasses import dataclass, field

from services.runtime import service_runtime
from shared.bus.streams import Streams
from shared.bus.zenoh_bus import BusSettings
from shared.msgs.models import AgentState, EStop, Goal, LandAll, Mission


@dataclass(frozen=True)
class SimDroneSpec:
    """One simulated drone: id and take-off pose [map frame, m / rad]."""

    agent: str
    x_m: float
    y_m: float
    yaw_rad: float = 0.0


@dataclass(frozen=True)
class BridgeSimSettings:
    """Settings of the simulated bridge.

    Attributes:
        drones: The drones it simulates.
        speed_m_s: Cruise speed [m/s].
        yaw_rate_deg_s: Largest yaw rate [deg/s].
        state_hz: State publication rate, wall clock [Hz].
        time_scale: Simulated seconds per wall second.
        height_m: Flight height [m].
    """

    drones: tuple[SimDroneSpec, ...] = ()
    speed_m_s: float = 1.0
    yaw_rate_deg_s: float = 35.0
    state_hz: float = 20.0
    time_scale: float = 1.0
    height_m: float = 1.0


@dataclass
class SimDrone:
    """Kinematic state of one simulated drone."""

    spec: SimDroneSpec
    x: float
    y: float
    yaw: float
    z: float = 0.0
    mode: str = "flying"
    goal: Goal | None = None
    at_goal: bool = True
    path_m: float = 0.0
    vx: float = 0.0
    vy: float = 0.0
    extra: dict[str, float] = field(default_factory=dict)

    def step(self, dt_s: float, speed: float, yaw_rate_rad: float) -> None:
        """Advance `dt_s` simulated seconds toward the goal."""
        self.vx = self.vy = 0.0
        if self.mode in ("estop", "landed"):
            return
        if self.mode == "landing":
            self.z = max(0.0, self.z - 0.5 * dt_s)
            if self.z == 0.0:
                self.mode = "landed"
            return
        g = self.goal
        if g is None:
            return
        dx, dy = g.x_m - self.x, g.y_m - self.y
        d = math.hypot(dx, dy)
        step = min(d, speed * dt_s)
        if d > 0:
            self.x += dx / d * step
            self.y += dy / d * step
            self.path_m += step
            self.vx, self.vy = dx / d * speed, dy / d * speed
        dyaw = (g.yaw_rad - self.yaw + math.pi) % (2 * math.pi) - math.pi
        turn = max(-yaw_rate_rad * dt_s, min(yaw_rate_rad * dt_s, dyaw))
        self.yaw = (self.yaw + turn) % (2 * math.pi)
        self.z = g.z_m
        left = math.hypot(g.x_m - self.x, g.y_m - self.y)
        self.at_goal = left < 0.01 and abs(dyaw - turn) < math.radians(0.5)
        if self.at_goal:
            self.x, self.y = g.x_m, g.y_m


def main(settings: BridgeSimSettings, bus_settings: BusSettings, stop: threading.Event | None = None) -> int:
    """Fly the simulated drones until stopped."""
    unique = tuple(("drone", d.agent) for d in settings.drones)
    with service_runtime(bus_settings, "bridge", "sim", stop, unique=unique) as rt:
        bus = rt.bus
        drones = {d.agent: SimDrone(d, d.x_m, d.y_m, d.yaw_rad % (2 * math.pi), z=settings.height_m)
                  for d in settings.drones}
        for stream in (Streams.GOAL, Streams.ESTOP, Streams.LAND_ALL, Streams.MISSION):
            rt.subscribe(stream)
        rt.announce()
        for d in settings.drones:
            bus.declare_alive("drone", d.agent)
        period = 1.0 / settings.state_hz
        yaw_rate = math.radians(settings.yaw_rate_deg_s)
        last = time.monotonic()
        next_tick = last
        while not rt.stop.is_set():
            item = rt.next(max(0.0, next_tick - time.monotonic()))
            match item.msg if item is not None else None:
                case Goal() as g if g.agent in drones:
                    dr = drones[g.agent]
                    if dr.mode == "flying":
                        dr.goal, dr.at_goal = g, False
                case EStop():
                    for dr in drones.values():
                        dr.mode, dr.goal = "estop", None
                case Mission(state="complete"):
                    for dr in drones.values():  # mission done: hold where they are until told to land
                        if dr.mode == "flying":
                            dr.mode, dr.goal = "hovering", None
                case LandAll():
                    for dr in drones.values():
                        if dr.mode not in ("estop", "landed"):
                            dr.mode, dr.goal = "landing", None
            now = time.monotonic()
            if now < next_tick:
                continue
            dt = (now - last) * settings.time_scale
            last = now
            next_tick = now + period
            for dr in drones.values():
                dr.step(dt, settings.speed_m_s, yaw_rate)
                gid = dr.goal.goal_id if dr.goal is not None else -1
                bus.publish(Streams.STATE, AgentState(
                    hdr=bus.stamp(), agent=dr.spec.agent, x_m=dr.x, y_m=dr.y, z_m=dr.z, yaw_rad=dr.yaw,
                    vx_m_s=dr.vx, vy_m_s=dr.vy, mode=dr.mode, goal_id=gid, at_goal=dr.at_goal, path_m=dr.path_m),
                    agent=dr.spec.agent)
    return 0


def parse_drones(text: str) -> tuple[SimDroneSpec, ...]:
    """Drones from `id:x,y,yaw_deg;id:x,y,yaw_deg` [m, deg]."""
    out = []
    for part in text.split(";"):
        if not part.strip():
            continue
        agent, _, pose = part.partition(":")
        x, y, yaw = (float(v) for v in pose.split(","))
        out.append(SimDroneSpec(agent.strip(), x, y, math.radians(yaw)))
    return tuple(out)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """CLI options of the simulated bridge."""
    p.add_argument("--drones", required=True, help="id:x_m,y_m,yaw_deg;... take-off poses in the map frame")
    p.add_argument("--speed", type=float, default=1.0, help="cruise speed [m/s]")
    p.add_argument("--yaw-rate", type=float, default=35.0, help="largest yaw rate [deg/s]")
    p.add_argument("--state-hz", type=float, default=20.0, help="state rate [Hz]")
    p.add_argument("--time-scale", type=float, default=1.0, help="simulated seconds per wall second")


def settings_from(args: argparse.Namespace) -> BridgeSimSettings:
    """Settings from parsed CLI options."""
    return BridgeSimSettings(drones=parse_drones(args.drones), speed_m_s=args.speed, yaw_rate_deg_s=args.yaw_rate,
                             state_hz=args.state_hz, time_scale=args.time_scale)
