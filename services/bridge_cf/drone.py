"""One Crazyflie behind cflib: commands of the flight state machine to the high-level commander and the
supervisor, the pose log block to callbacks, and the link callbacks to a lost-link event.

Units at this boundary: cflib's high-level commander takes yaw in radians; the `stateEstimate.yaw` log variable
is in degrees (converted here, once).

Decisions: `stop_motors` (the bridge's e-stop callback, on a Zenoh thread) sends the supervisor e-stop at once and
latches the adapter: from then on only e-stops are sent, so a command the service loop had still in hand cannot
follow it. cflib's `send_packet` takes its own lock, so the two threads may send concurrently.

Link statistics: with a `LinkMeter`, the adapter times the answers to cflib's own latency pings (its callback on
LINKCTRL channel 0 beside cflib's) and counts every packet in and out, plus cflib's radio statistics where the
link is a Crazyradio (`services.bridge_cf.link_stats`).

A link cflib closed can be opened again on the same `Crazyflie` (`open_link`, TOCs from the cache): the service
does that (`services.bridge_cf.service`), then calls `link_back`, and starts the pose log again (cflib's log TOC
refresh resets the firmware's log blocks) without `prepare`: no estimator reset and no take-off for a drone that
is still in the air.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Mapping

from cflib.crazyflie import Crazyflie
from cflib.crazyflie.log import LogConfig
from cflib.crazyflie.param import ParamTocElement
from cflib.crtp.crtpstack import CRTPPacket, CRTPPort

from services.bridge_cf.link_stats import LinkMeter
from services.fleet.fsm import Command, CommandKind
from services.fleet.settings import ParamValue

POSE_VARIABLES = ("stateEstimate.x", "stateEstimate.y", "stateEstimate.z", "stateEstimate.yaw")
BATTERY_VARIABLE = "pm.vbat"
ESTOP_REPEATS = 3
FLOAT_TYPES = ("<f", "<d", "<e")
"""cflib's struct formats of the floating-point parameter types (float, double, FP16)."""


class CflibDrone:
    """Adapter from `Command`s to one `Crazyflie` (any cflib link: radio, USB, or `udp://` for a simulator).

    Args:
        cf: The cflib Crazyflie (real, or `MagicMock(spec=Crazyflie)` in tests).
        on_pose: Called with (x_m, y_m, z_m, yaw_rad, timestamp_ms) [arena frame] for every pose sample.
        on_lost: Called with a reason when cflib reports the link lost.
        on_battery: Called with the battery voltage [V] of every sample (when the log block carries `pm.vbat`).
        meter: Counts the link's ping round trips and packets (None: not measured).
    """

    def __init__(self, cf: Crazyflie, on_pose: Callable[[float, float, float, float, int], None],
                 on_lost: Callable[[str], None], on_battery: Callable[[float], None] | None = None,
                 meter: LinkMeter | None = None) -> None:
        self.cf = cf
        self._on_pose = on_pose
        self._on_lost = on_lost
        self._on_battery = on_battery
        self.lost = threading.Event()
        self.estopped = threading.Event()
        """Latched by `stop_motors`: every command but an e-stop is dropped."""
        self.log_config: LogConfig | None = None
        self.meter = meter
        cf.connection_lost.add_callback(self._link_lost)
        if meter is not None:
            cf.add_header_callback(self._echo, CRTPPort.LINKCTRL, 0)
            cf.packet_received.add_callback(lambda pk: meter.on_packet(pk.port, pk.channel))
            cf.packet_sent.add_callback(lambda _pk: meter.on_sent())
            stats = cf.link_statistics  # called by cflib's radio driver only
            for what, caller in (("link_quality", stats.link_quality_updated), ("uplink_rate",
                                 stats.uplink_rate_updated), ("downlink_rate", stats.downlink_rate_updated)):
                caller.add_callback(lambda value, what=what: meter.on_radio(what, value))

    def _echo(self, pk: CRTPPacket) -> None:
        if self.meter is not None:
            self.meter.on_echo(bytes(pk.data))

    def prepare(self, reset_estimator: bool = True) -> list[str]:
        """After connecting: enable the high-level commander where the firmware still has that parameter
        (`commander.enHighLevel` is deprecated and gone from recent firmware) and, for positioning systems, reset
        the Kalman filter. Returns the parameters it set."""
        toc = self.cf.param.toc
        wanted = [("commander.enHighLevel", "1")]
        if reset_estimator:
            wanted += [("kalman.resetEstimation", "1"), ("kalman.resetEstimation", "0")]
        done = []
        for name, value in wanted:
            if toc.get_element_by_complete_name(name) is not None:
                self.cf.param.set_value(name, value)
                done.append(name)
        return done

    def set_firmware_params(self, params: Mapping[str, ParamValue]) -> tuple[list[str], list[tuple[str, str]]]:
        """After connecting, set the fleet file's firmware parameters (`DroneEntry.firmware_params`). Each one is
        set only where the firmware's parameter TOC has it and it can be set. Call this before `prepare`, so that
        an estimator chosen here is the one `prepare` resets.

        Returns:
            (names set, (name, why) of those skipped): not in the TOC, read-only, or a fraction for an integer
            parameter (cflib would cut it off).
        """
        toc = self.cf.param.toc
        done: list[str] = []
        skipped: list[tuple[str, str]] = []
        for name, value in params.items():
            element = toc.get_element_by_complete_name(name)
            if element is None:
                skipped.append((name, "not in the firmware's parameter TOC"))
            elif element.access == ParamTocElement.RO_ACCESS:
                skipped.append((name, "read-only in the firmware"))
            elif element.pytype not in FLOAT_TYPES and not float(value).is_integer():
                skipped.append((name, f"{value:g} is not a whole number, and the parameter is {element.ctype}"))
            else:
                self.cf.param.set_value(name, value)
                done.append(name)
        return done, skipped

    def _link_lost(self, uri: str, msg: str) -> None:
        if not self.lost.is_set():
            self.lost.set()
            self._on_lost(f"{uri}: {msg}")

    def link_back(self) -> None:
        """The link is open again (reopened after cflib closed it): commands are sent again (only e-stops if
        `stop_motors` latched), and a later loss is reported again."""
        self.lost.clear()

    def start_pose_log(self, period_ms: int = 50, battery: bool = False) -> LogConfig:
        """Stream stateEstimate x/y/z/yaw (and `pm.vbat` with `battery`: 20 of a log packet's 26 data bytes) every
        `period_ms` (10..2550 ms, 10 ms steps)."""
        if not 10 <= period_ms <= 2550:
            raise ValueError(f"log period {period_ms} ms outside cflib's 10..2550 ms")
        lc = LogConfig(name="pose", period_in_ms=period_ms)
        for name in POSE_VARIABLES:
            lc.add_variable(name, "float")
        if battery:
            lc.add_variable(BATTERY_VARIABLE, "float")
        self.cf.log.add_config(lc)
        lc.data_received_cb.add_callback(self._pose)
        lc.start()
        self.log_config = lc
        return lc

    def _pose(self, timestamp: int, data: dict[str, float], _conf: LogConfig) -> None:
        if self._on_battery is not None and BATTERY_VARIABLE in data:
            self._on_battery(float(data[BATTERY_VARIABLE]))
        self._on_pose(float(data["stateEstimate.x"]), float(data["stateEstimate.y"]), float(data["stateEstimate.z"]),
                      math.radians(float(data["stateEstimate.yaw"])), int(timestamp))

    def stop_motors(self) -> bool:
        """E-stop now (any thread) and latch: later commands other than an e-stop are dropped. Returns whether the
        packets went out (not once the link is lost)."""
        self.estopped.set()
        if self.lost.is_set():
            return False
        for _ in range(ESTOP_REPEATS):
            self.cf.supervisor.send_emergency_stop()
        return True

    def execute(self, cmd: Command) -> None:
        """Send one command (nothing once the link is lost; only e-stops once `stop_motors` latched)."""
        if self.lost.is_set() or (self.estopped.is_set() and cmd.kind != CommandKind.EMERGENCY_STOP):
            return
        hlc = self.cf.high_level_commander
        match cmd.kind:
            case CommandKind.ARM:
                self.cf.supervisor.send_arming_request(True)
            case CommandKind.TAKEOFF:
                hlc.takeoff(cmd.z_m, cmd.duration_s)
            case CommandKind.GO_TO:
                hlc.go_to(cmd.x_m, cmd.y_m, cmd.z_m, cmd.yaw_rad, cmd.duration_s, relative=False)
            case CommandKind.LAND:
                hlc.land(cmd.z_m, cmd.duration_s)
            case CommandKind.STOP:
                hlc.stop()
            case CommandKind.EMERGENCY_STOP:
                for _ in range(ESTOP_REPEATS):  # latching and unacknowledged on some links: repeat, it costs nothing
                    self.cf.supervisor.send_emergency_stop()
            case CommandKind.WATCHDOG:
                self.cf.supervisor.send_emergency_stop_watchdog()
            case _:
                raise ValueError(f"unknown command {cmd.kind!r}")
