"""The JSON control protocol of a virtual fleet: fault switches and queries, one JSON datagram in, one back.

    {"name": "cf1", "fault": "drop", "on": true}     cut the link both ways (no name: every vehicle)
    {"fault": "delay", "value": 0.2}                 send every datagram 0.2 s late (order kept)
    {"fault": "freeze", "on": true}                  link alive, but no log data and no motion
    {"name": "cf1", "fault": "close", "on": true}    close its UDP port: cflib closes the link (false: reopen)
    {"name": "cf1", "fault": "drain", "value": 0.01} battery drain [V/s]; "vbat" sets the voltage
    {"name": "cf1", "query": "events", "last": 100}  events, pose, flags, counters

`control` applies one message to a fleet; `ControlServer` answers them on a UDP port
(`python -m services.virtual_cf.server --control-port P`).
"""

from __future__ import annotations

import contextlib
import json
import socket
import threading
from dataclasses import asdict
from typing import Any, Self

from services.fleet.vehicle import VehicleEvent
from services.virtual_cf.fleet import VirtualFleet
from services.virtual_cf.udp_vehicle import VirtualCrazyflie


def _event_json(e: VehicleEvent) -> dict[str, Any]:
    return {"kind": e.kind, "t_s": e.t_s, "data": e.data}


def vehicle_report(v: VirtualCrazyflie, last: int = 100) -> dict[str, Any]:
    """A JSON-able report of one vehicle: pose, flags, faults, counters and the last `last` events."""
    s = v.state()
    events = v.events()
    return {"name": v.name, "uri": v.uri, "pose": asdict(s.pose), "armed": s.armed, "flying": s.flying,
            "locked": s.locked, "vbat_v": s.vbat_v, "faults": asdict(v.faults()), "counters": asdict(v.counters()),
            "events_total": len(events), "events": [_event_json(e) for e in events[-last:] if last > 0]}


def control(fleet: VirtualFleet, msg: dict[str, Any]) -> dict[str, Any]:
    """Apply one control message (see the module docstring); returns the JSON-able reply, never raises."""
    try:
        name = msg.get("name")
        targets = [fleet.by_name(str(name))] if name is not None else list(fleet)
        if "fault" in msg:
            fault = msg["fault"]
            for v in targets:
                if fault == "drop":
                    v.drop_link(bool(msg.get("on", True)))
                elif fault == "freeze":
                    v.freeze(bool(msg.get("on", True)))
                elif fault == "close":
                    v.close_port(bool(msg.get("on", True)))
                elif fault == "delay":
                    v.delay_s(float(msg["value"]))
                elif fault == "drain":
                    v.set_drain(float(msg["value"]))
                elif fault == "vbat":
                    v.set_vbat(float(msg["value"]))
                else:
                    return {"ok": False, "error": f"unknown fault {fault!r}"}
            return {"ok": True, "applied": [v.name for v in targets]}
        query = msg.get("query")
        if query == "list":
            return {"ok": True, "vehicles": {v.name: v.uri for v in fleet}}
        if query in ("events", "state"):
            last = int(msg.get("last", 100)) if query == "events" else 0
            if name is not None:
                return {"ok": True, **vehicle_report(targets[0], last)}
            return {"ok": True, "vehicles": {v.name: vehicle_report(v, last) for v in targets}}
        return {"ok": False, "error": "expected a 'fault' or a 'query'"}
    except KeyError as e:
        return {"ok": False, "error": f"no such vehicle or field: {e}"}
    except (TypeError, ValueError, AttributeError, OSError) as e:
        return {"ok": False, "error": str(e)}


class ControlServer:
    """The JSON fault/query port of a fleet (one datagram in, one JSON datagram back)."""

    MAX_REPLY_BYTES = 60000

    def __init__(self, fleet: VirtualFleet, host: str = "127.0.0.1", port: int = 0) -> None:
        self.fleet = fleet
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind((host, port))
        self._sock.settimeout(0.1)
        self.port: int = self._sock.getsockname()[1]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="virtual-cf-control", daemon=True)

    def start(self) -> Self:
        """Start answering."""
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop and close the socket."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(1.0)
        self._sock.close()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data, addr = self._sock.recvfrom(65535)
            except TimeoutError:
                continue
            except OSError:
                if self._stop.is_set():
                    break
                continue
            reply: dict[str, Any]
            try:
                msg = json.loads(data.decode("utf-8"))
                reply = control(self.fleet, msg) if isinstance(msg, dict) else {"ok": False,
                                                                                 "error": "expected an object"}
            except (UnicodeError, ValueError) as e:
                reply = {"ok": False, "error": f"bad JSON: {e}"}
            raw = json.dumps(reply).encode("utf-8")
            while len(raw) > self.MAX_REPLY_BYTES and isinstance(reply.get("events"), list) and reply["events"]:
                events: list[Any] = reply["events"]
                reply["events"] = events[len(events) // 2 + 1:]  # keep the newest half
                raw = json.dumps(reply).encode("utf-8")
            with contextlib.suppress(OSError):
                self._sock.sendto(raw[:self.MAX_REPLY_BYTES], addr)
