"""foxglove: a live view of a mission for the Foxglove and Lichtblick apps, over Foxglove's WebSocket protocol.

The server is foxglove-sdk's own. Its channels are the recording's views (`services.monitor.foxglove`):
`/foxglove/map` (`foxglove.Grid`), `/foxglove/scene` (`foxglove.SceneUpdate`) and `/foxglove/coverage`, the same
JSON with the same official schemas, so a layout made on a recording works live and back. A client that
subscribes gets the newest map and scene at once (not only at the next change), and a view that joins a mission
under way starts from the map server's belief (`services.monitor.joining`).

Read-only: the server advertises no capability (no client publishing, parameters or services), so nothing
connected to it can reach the bus or command a drone. Anyone who can reach its port can watch the mission: it
serves on loopback unless `--host` says otherwise, and with `--tls-cert`/`--tls-key` on `wss://` only. A web page
in a browser on the same host can also open a WebSocket to it (browsers do not apply the same-origin rule to
WebSockets and the protocol has no login), so do not serve it on a machine whose mission must stay private.

    marvel foxglove --connect tcp/127.0.0.1:7447 --mission m1      # then in Foxglove: Open connection,
                                                                   # Foxglove WebSocket, ws://127.0.0.1:8765
"""

from __future__ import annotations

import argparse
import json
import logging
import threading
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import foxglove
from foxglove.websocket import ChannelView, Client, ServerListener

from services.monitor import foxglove as views
from services.monitor.joining import join_map
from services.runtime import service_runtime
from shared.bus.zenoh_bus import Bus, BusSettings
from shared.errors import SwarmError
from shared.options import add_options, from_options, option

log = logging.getLogger("marvel.foxglove")

CHANNELS = {views.MAP_TOPIC: views.GRID_SCHEMA, views.SCENE_TOPIC: views.SCENE_SCHEMA,
            views.COVERAGE_TOPIC: views.COVERAGE_SCHEMA}
"""Topic -> (schema name, JSON schema) of every channel the live view advertises."""


@dataclass(frozen=True)
class FoxgloveSettings:
    """Settings of the live Foxglove view.

    Attributes:
        host: Address to serve on (anyone who reaches it can watch).
        port: WebSocket port (0: a free one; the address is printed).
        tls_cert: PEM certificate file: serve `wss://` only (with `tls_key`).
        tls_key: PEM (PKCS#8) private key file of `tls_cert`.
        instance: Instance id (several views may watch one mission). The view is a monitor on the bus (reads
            everything, writes its heartbeat only): with `--security` it uses the credential `monitor/INSTANCE`.
    """

    host: str = option("127.0.0.1", flag="--host", help="address to serve on (anyone who reaches it can watch)")
    port: int = option(8765, flag="--port", help="WebSocket port (0: a free one)")
    tls_cert: str | None = option(None, flag="--tls-cert", help="PEM certificate: serve wss:// only (with --tls-key)")
    tls_key: str | None = option(None, flag="--tls-key", help="PEM (PKCS#8) private key of --tls-cert")
    instance: str = option("foxglove", flag="--instance", help="instance id of this view (a monitor's: with "
                           "--security, its monitor credential's)")

    def check(self) -> None:
        """Raises SwarmError on a port out of range or half a TLS pair."""
        if not 0 <= self.port < 65536:
            raise SwarmError(f"--port must be within 0-65535, got {self.port}")
        if (self.tls_cert is None) != (self.tls_key is None):
            raise SwarmError("--tls-cert and --tls-key go together")


class LiveViews(ServerListener):
    """The view channels on one foxglove `Context`: mission samples in (`feed`), view messages out to every
    subscriber; a new subscriber of the map or scene gets the newest one at once (thread-safe: samples come on
    Zenoh's threads, subscriptions on the server's)."""

    def __init__(self, context: foxglove.Context) -> None:
        self.views = views.FoxgloveViews()
        self.lock = threading.Lock()
        self.channels = {topic: foxglove.Channel(topic, message_encoding="json", context=context,
                                                 schema=foxglove.Schema(name=name, encoding="jsonschema", data=schema))
                         for topic, (name, schema) in CHANNELS.items()}
        self.latest: dict[str, tuple[bytes, int]] = {}
        self.sent: Counter[str] = Counter()
        """Messages logged per topic (resent ones included)."""
        self.subscriptions = 0

    def _log(self, topic: str, data: bytes, t_ns: int) -> None:
        self.channels[topic].log(data, log_time=t_ns)
        self.latest[topic] = (data, t_ns)
        self.sent[topic] += 1

    def feed(self, key: str, payload: bytes, t_wall_ns: int) -> None:
        """Take one mission sample (any key; a bad one shows nothing); log the view messages it makes due."""
        with self.lock:
            for topic, _schema, data in self.views.feed(key, payload, t_wall_ns):
                self._log(topic, data, t_wall_ns)

    def show_now(self, t_wall_ns: int) -> None:
        """Log the map and the scene as they are (after joining a mission under way)."""
        with self.lock:
            grid = views.grid_message(self.views.scene, t_wall_ns)
            if grid is not None:
                self._log(views.MAP_TOPIC, json.dumps(grid).encode(), t_wall_ns)
            if self.views.scene.drones:
                scene = views.scene_message(self.views.scene, t_wall_ns)
                self._log(views.SCENE_TOPIC, json.dumps(scene).encode(), t_wall_ns)

    def on_subscribe(self, client: Client, channel: ChannelView) -> None:
        """A client subscribed: send it the newest map or scene (the others subscribed get it again: both are
        whole states, so a repeat changes nothing they show)."""
        with self.lock:
            self.subscriptions += 1
            latest = self.latest.get(channel.topic) if channel.topic != views.COVERAGE_TOPIC else None
            if latest is not None:
                self._log(channel.topic, *latest)


def _read(path: str | None) -> bytes | None:
    if path is None:
        return None
    try:
        return Path(path).read_bytes()
    except OSError as e:
        raise SwarmError(f"cannot read {path}: {e.strerror or e}") from e


def main(settings: FoxgloveSettings, bus_settings: BusSettings, stop: threading.Event | None = None) -> int:
    """Serve the live view until stopped (Ctrl-C, or the mission's end)."""
    settings.check()
    cert, key = _read(settings.tls_cert), _read(settings.tls_key)
    with service_runtime(bus_settings, "monitor", settings.instance, stop) as rt:
        context = foxglove.Context()
        live = LiveViews(context)
        try:
            server = foxglove.start_server(name=f"marvel {bus_settings.mission}", host=settings.host,
                                           port=settings.port, context=context, server_listener=live,
                                           capabilities=[], tls_cert=cert, tls_key=key)
        except Exception as e:  # the SDK raises its own error types (a port in use, a bad certificate)
            raise SwarmError(f"cannot serve the Foxglove view on {settings.host}:{settings.port}: {e}") from e
        try:
            _attach(rt.bus, live)
            rt.announce()
            scheme = "wss" if cert is not None else "ws"
            print(f"foxglove: {scheme}://{settings.host}:{server.port} (mission {bus_settings.mission}; in Foxglove "
                  "or Lichtblick: Open connection, Foxglove WebSocket)", flush=True)
            joined = False
            while not rt.stop.wait(0.5):
                rt.heartbeat()
                if not joined and join_map(rt.bus, live.views.scene, live.lock):
                    joined = True
                    live.show_now(time.time_ns())
        finally:
            server.stop()
        log.info("served %s; %d subscriptions", dict(live.sent), live.subscriptions)
    return 0


def _attach(bus: Bus, live: LiveViews) -> None:
    def on_sample(payload: bytes, key: str) -> None:
        live.feed(key, payload, time.time_ns())

    bus.subscribe_raw(bus.keys.everything(), on_sample)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """CLI options of the live view (from `FoxgloveSettings`)."""
    add_options(p, FoxgloveSettings)


def settings_from(args: argparse.Namespace) -> FoxgloveSettings:
    """Settings from parsed CLI options."""
    return from_options(FoxgloveSettings, args)
