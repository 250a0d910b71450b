"""`marvel estop`: stop (or land) every drone of a mission and say which drones confirmed it.

The command subscribes to the drones' states, sends the `EStop` (or `LandAll`) at once, then finds the mission's
drones from their liveliness tokens (a bridge declares `alive/drone/<agent>` for each drone it serves) and waits
until every drone's bridge reports it: mode `estop` after an e-stop; `landing`, `landed` or `estop` after a
land-all. It prints one line per drone and exits

* 0 when every drone confirmed within `--timeout`,
* 1 when a drone did not (it is named, with the last mode its bridge reported, or "no state") or when nothing of
  the mission is alive on that bus (a mistyped `--mission`, an ended mission),
* 2 when the bus cannot be joined (`marvel: error: ...`).

The decision (`Confirmations`) is pure; `run_estop` does the I/O.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

from shared.bus.streams import Streams
from shared.bus.zenoh_bus import Bus
from shared.msgs.models import EStop, LandAll

CONFIRMING_MODES = {"estop": frozenset({"estop"}), "land": frozenset({"landing", "landed", "estop"})}
"""The drone modes that confirm each command: a drone that is landing or down has taken a land-all, and an
e-stopped drone is down for good."""


@dataclass
class Confirmations:
    """Which drones have confirmed a command, from their states.

    Args:
        command: `estop` or `land`.
        drones: The drones expected to confirm.
        sent_s: When the command was sent [s, the caller's clock].
    """

    command: str
    drones: frozenset[str]
    sent_s: float
    confirmed: dict[str, float] = field(default_factory=dict)
    """Drone -> seconds from sending to its confirming state."""
    last_mode: dict[str, str] = field(default_factory=dict)

    def on_state(self, agent: str, mode: str, now_s: float) -> None:
        """Take a drone's reported mode at `now_s`."""
        self.last_mode[agent] = mode
        if agent in self.drones and agent not in self.confirmed and mode in CONFIRMING_MODES[self.command]:
            self.confirmed[agent] = max(0.0, now_s - self.sent_s)

    def missing(self) -> list[str]:
        """The drones that have not confirmed, sorted."""
        return sorted(self.drones - set(self.confirmed))

    def done(self) -> bool:
        """Whether every drone has confirmed."""
        return not self.missing()

    def lines(self) -> list[str]:
        """One line per drone: confirmed with the delay, or not, with its last reported mode."""
        out = [f"{a}: confirmed {self.last_mode.get(a, '?')} after {1e3 * t:.0f} ms"
               for a, t in sorted(self.confirmed.items())]
        out += [f"{a}: NOT CONFIRMED (last mode: {self.last_mode.get(a, 'no state')})" for a in self.missing()]
        return out


def run_estop(bus: Bus, land: bool, reason: str, timeout_s: float, extra_drones: Iterable[str] = (),
              clock: Callable[[], float] = time.monotonic, out: Callable[[str], None] = print) -> int:
    """Send an e-stop (or with `land` a land-all) on `bus`, then wait up to `timeout_s` for every live drone (and
    `extra_drones`) to confirm, print the outcome; the exit code (module docstring)."""
    command = "land" if land else "estop"
    name = "land-all" if land else "e-stop"
    lock = threading.Lock()
    seen: list[tuple[str, str, float]] = []
    bus.subscribe(Streams.STATE, lambda m, _k: _append(lock, seen, (m.agent, m.mode, clock())))
    sent = clock()  # the command first: finding out who should confirm it must not delay it
    if land:
        bus.publish(Streams.LAND_ALL, LandAll(hdr=bus.stamp(), reason=reason))
    else:
        bus.publish(Streams.ESTOP, EStop(hdr=bus.stamp(), reason=reason))
    everything = bus.live_tokens()
    if not everything:
        out(f"{name} sent, but nothing of mission {bus.keys.mission!r} is alive on this bus")
        return 1
    drones = {inst for role, inst, _zid in everything if role == "drone"} | set(extra_drones)
    conf = Confirmations(command, frozenset(drones), sent)
    if not drones:
        out(f"{name}: sent, but mission {bus.keys.mission!r} has no live drone to confirm it")
        return 1
    deadline = sent + timeout_s
    while clock() < deadline and not conf.done():
        time.sleep(0.02)
        with lock:
            batch, seen[:] = list(seen), []
        for agent, mode, t in batch:
            if t >= sent:  # a state sent before the command proves nothing
                conf.on_state(agent, mode, t)
    for line in conf.lines():
        out(f"{name}: {line}")
    missing = conf.missing()
    out(f"{name}: {len(conf.confirmed)} of {len(drones)} drones confirmed"
        + (f"; NOT confirmed within {timeout_s:g} s: {', '.join(missing)}" if missing else ""))
    return 1 if missing else 0


def _append(lock: threading.Lock, seen: list[tuple[str, str, float]], item: tuple[str, str, float]) -> None:
    with lock:
        seen.append(item)

