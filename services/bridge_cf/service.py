"""bridge-crazyflie: the fleet of a `crazyflies.yaml` behind cflib; the same bus contract as bridge-sim.

In: `Streams.GOAL` (approved goals, map frame), `ESTOP`, `LAND_ALL`, `MISSION`. Out: `STATE` at
`state_hz` (map frame, from the drones' own state estimate), `LINK` at `link_hz` (each drone's ping round trips
and packet rates, `services.bridge_cf.link_stats`), one liveliness token per drone.

This service reads the fleet file, builds the cflib back-end (`services.bridge_cf.backend`: one `CfLink` per drone)
and runs the bridge server over it (`services.bridge.server`: the loop, the e-stop path, the landing before the
links close, as for bridge-sim). The decisions (geofence, link loss, reconnects, battery, at_goal) are in
`services.fleet.core`, the flight state machine in `services.fleet.fsm`.

Start-up: the fleet file (ours, or Crazyswarm2's `crazyflies.yaml`) is read and its radio plan checked
(`check_fleet`: the loader's notes and the plan's warnings are logged; duplicate addresses refuse the start). Every
drone is then connected in parallel, with a TOC cache (`cache_dir`), and its pose log block started. Once each
drone's first estimate is in (at most `first_estimate_s`), the drones on the ground get the fleet file's firmware
parameters, the high-level commander and a Kalman filter reset, then arm and take off together; a drone already in
the air (the bridge restarted mid-mission) is resumed where its own estimate puts it, hovering: no parameters, no
estimator reset, no arming, no take-off (`FleetCore.start`). A drone that does not connect within
`connect_timeout_s` ends the service with exit code 2 and names it. On SIGINT/SIGTERM (and at the mission's end)
the bridge lands what is airborne and closes the links only once every drone reports landed by its own estimate
(low and still) or is e-stopped, at most the landing time plus `LAND_WAIT_EXTRA_S`; a drone still not down is named
in an error with what it reports (closing a link sends cflib's zero-thrust setpoint).

Several radios: cflib runs one thread per Crazyradio and one per link (`services.bridge_cf.radio_plan`), so links
on `radio://0/...` and `radio://1/...` connect and exchange packets in parallel. The loop only hands each packet to
its link's one-packet queue. Several bridges can also share a fleet: each one flies its own fleet file (a subset,
e.g. one per radio host) under its own `--instance`, and no drone can be flown by two of them (each drone's
liveliness token is unique).

Reconnect: when cflib closes a link, the core plans attempts to reopen it with back-off
(`services.fleet.core.Backoff`: 0.5 s, doubling to 4 s) while the drone is `lost`; each attempt runs on a thread of
its own (`CfLink.reopen`: no packet to the drone until it is open again, TOCs from the cache, the pose log started
again; no parameters, estimator reset, arming or take-off), and the drone rejoins with its next telemetry sample.

Decisions (the e-stop path, the bridge server's):
* An e-stop is handled on the Zenoh callback thread that receives it (`Runtime.subscribe_urgent`), without the
  core and without a lock: the supervisor e-stop packets go to every drone whose link cflib has not closed (the
  core's own choice, `FleetCore.emergency_stop`), each drone's adapter latches (no later command but an e-stop
  is sent), and the drones' last states go out again as `estop`. Nothing the service loop does (a long event, a
  blocked publish, a thread pushed off the CPU) can delay it. The message then also goes into the inbox, so the
  loop brings the core to the same state (its FSM, one more round of packets); the loop also catches up as soon
  as it sees the callback's flag, before its next tick or publication. Repeated e-stops (the arbiter relays a
  latched one every second) send the packets again but are logged and published once.
* The bridge runs under SCHED_RR (`priority.raise_priority`) where that is permitted (root, CAP_SYS_NICE or an
  rtprio limit), so busy processes at normal priority on the same cores do not delay it; otherwise it logs that
  it kept normal priority. `--no-realtime` (or MARVEL_PRIORITY=0 in its environment) keeps normal priority.
* Each e-stop is logged with how long after its sender's wall-clock stamp the packets were out.
"""

from __future__ import annotations

import argparse
import logging
import threading
from dataclasses import dataclass
from pathlib import Path

from services.bridge.server import BridgeServer, ServerSettings
from services.bridge_cf.backend import CfBackend, CfLink
from services.bridge_cf.radio_plan import read_checked
from services.fleet.core import FleetCore
from services.fleet.settings import Fleet
from services.priority import RT_PRIORITY, priority_levers_on, raise_priority
from services.runtime import service_runtime
from shared.bus.keys import check_id
from shared.bus.zenoh_bus import BusSettings
from shared.options import add_options, from_options, option

log = logging.getLogger("marvel.bridge-cf")


@dataclass(frozen=True)
class BridgeCfSettings:
    """Settings of the radio bridge.

    Attributes:
        fleet_path: The fleet file (deploy/crazyflies.yaml format, or Crazyswarm2's crazyflies.yaml).
        agents: Drones of the fleet this bridge flies (empty: all).
        instance: This bridge's instance id (`bridge/<instance>` on the bus, and in the secure profile): one per
            bridge when several fly parts of one fleet (one per radio host).
        cache_dir: cflib TOC cache folder.
        connect_timeout_s: Longest wait for one drone's link and TOCs [s].
        state_hz: Agent-state publication rate [Hz].
        link_hz: Link-statistics publication rate per drone [Hz].
        reopen_timeout_s: Longest wait for one attempt to reopen a closed link [s] (then it counts as failed).
        tick_hz: Rate of the decision loop (timeouts, waiting goals, reconnects) [Hz].
        reset_estimator: Reset the Kalman filter after connecting (positioning decks).
        realtime: Run under SCHED_RR where permitted (default: on unless MARVEL_PRIORITY=0).
        rt_priority: Its real-time priority (1..99).
        first_estimate_s: Longest wait for each drone's first pose sample after connecting [s]: a drone already
            in the air (this bridge restarted mid-mission) is resumed there, not taken off.
    """

    fleet_path: str = option(flag="--crazyflies", help="fleet file: deploy/crazyflies.yaml's format, or "
                             "Crazyswarm2's crazyflies.yaml (`marvel fleet check FILE` shows its radio plan)")
    agents: tuple[str, ...] = option((), flag="--agents", help="comma-separated subset of the fleet (default: all)")
    instance: str = option("crazyflie", flag="--instance", help="this bridge's instance id, one per bridge when "
                           "several fly parts of one fleet (e.g. one per radio host, each with its own --crazyflies)")
    cache_dir: str = option("runs/cf-toc-cache", flag="--cache-dir", help="cflib TOC cache folder")
    connect_timeout_s: float = option(20.0, flag="--connect-timeout", help="longest wait for one link", unit="s")
    state_hz: float = option(20.0, flag="--state-hz", help="agent-state rate", unit="Hz")
    link_hz: float = option(1.0, flag="--link-hz", help="link-statistics rate per drone", unit="Hz")
    reopen_timeout_s: float = option(5.0, flag="--reopen-timeout", help="longest wait for one attempt to reopen a "
                                     "closed link", unit="s")
    tick_hz: float = option(50.0, flag="--tick-hz", help="rate of the decision loop", unit="Hz")
    reset_estimator: bool = option(True, flag="--no-estimator-reset", help="skip the Kalman reset after connecting")
    realtime: bool = option(flag="--no-realtime", factory=priority_levers_on,
                            help="keep normal priority (default: SCHED_RR where permitted, unless MARVEL_PRIORITY=0)")
    rt_priority: int = option(RT_PRIORITY, flag="--rt-priority", help="SCHED_RR priority (1..99)")
    first_estimate_s: float = option(2.0, flag="--first-estimate", help="longest wait for each drone's first pose "
                                     "after connecting (one in the air is resumed there)", unit="s")


def check_fleet(path: str) -> Fleet:
    """Read the fleet file (either format) and check its radio plan. The loader's notes (info or warning) and the
    plan (each radio and its drones; its warnings as warnings) are logged, one line each.

    Raises:
        SwarmError: the file cannot be used, or the plan has errors (two drones on one channel, rate and address,
            or one URI twice): the bridge refuses to start.
    """
    loaded, plan = read_checked(path)
    for note in loaded.notes:
        (log.warning if note.level == "warning" else log.info)("%s: %s", path, note.text)
    for line in plan.lines():
        (log.warning if line.startswith("warning: ") else log.info)("radio plan: %s", line.removeprefix("warning: "))
    return loaded.fleet


def main(settings: BridgeCfSettings, bus_settings: BusSettings, stop: threading.Event | None = None) -> int:
    """Fly the fleet until stopped."""
    import cflib.crtp

    logging.getLogger("cflib").setLevel(logging.WARNING)  # cflib logs every connection step at INFO
    log.info("%s", raise_priority(settings.rt_priority) if settings.realtime else "real-time priority off")
    fleet = check_fleet(settings.fleet_path)
    core = FleetCore(fleet, settings.agents)
    uris = {d.name: d.uri for d in fleet.drones}
    unique = tuple(("drone", n) for n in core.names)
    with service_runtime(bus_settings, "bridge", check_id(settings.instance, "bridge instance"), stop,
                         unique=unique) as rt:
        cflib.crtp.init_drivers()
        Path(settings.cache_dir).mkdir(parents=True, exist_ok=True)
        links = {n: CfLink(n, uris[n], rt, settings.cache_dir) for n in core.names}
        server = BridgeServer(CfBackend(links, fleet, settings, rt.post), core, rt, log, ServerSettings(
            tick_hz=settings.tick_hz, state_hz=settings.state_hz, link_hz=settings.link_hz,
            first_sample_s=settings.first_estimate_s, land_wait_s=fleet.flight.land_s + LAND_WAIT_EXTRA_S))
        return server.run()


LAND_WAIT_EXTRA_S = 4.0
"""The landing before the links close waits at most the landing time plus this for every drone to report landed [s]
(the launcher gives the bridge its grace, 4 s, plus the landing time plus 3 s before SIGKILL)."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    """CLI options of the radio bridge (from `BridgeCfSettings`)."""
    add_options(p, BridgeCfSettings)


def settings_from(args: argparse.Namespace) -> BridgeCfSettings:
    """Settings from parsed CLI options."""
    return from_options(BridgeCfSettings, args)
