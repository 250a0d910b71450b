"""dashboard: a live web view of a mission, fed only by Zenoh subscriptions (so it runs on any host that reaches the
router), served by Starlette + uvicorn on a loopback port by default.

The page (`static/`, bundled, no build step, nothing fetched at run time) opens one WebSocket and gets:
* `init`: the map (size, cell, start, the whole belief once, base64 uint8) and the sensor;
* `tick`, `rate_hz` times a second: drones (pose, heading, mode, goal, battery, path; the page keeps trails), the
  cells changed since the last tick (base64 uint32 flat indices + uint8 values: deltas, never whole images),
  new coverage points, per-service health (liveliness, heartbeat age, message rates, rejections, planner
  errors) and, when the page asks, the frontiers and viewpoint graph (at most once a second).
The e-stop and land-all buttons POST `{"confirm": true}` as `application/json` to `/api/estop` and `/api/land`
(after the page's own confirmation); the server publishes the same `EStop` / `LandAll` as `marvel estop` and
answers with what it published. Only the dashboard's own page may: the page is opened with the run's secret key
(`/login?key=`, exchanged for a session cookie and a page token only the page holds), and every request's `Host`
and `Origin` are checked (`access.py`); no secret is ever sent over the WebSocket. Those two routes, the page,
`/login`, `/static/` and `/ws` are all there is: anything else is 404.
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import json
import logging
import os
import threading
import time
from collections import defaultdict, deque
from dataclasses import dataclass, field
from importlib.resources import files
from pathlib import Path
from typing import Any

import numpy as np
import uvicorn
from starlette.applications import Starlette
from starlette.datastructures import Headers
from starlette.exceptions import HTTPException
from starlette.middleware import Middleware
from starlette.requests import Request
from starlette.responses import FileResponse, JSONResponse, PlainTextResponse, RedirectResponse, Response
from starlette.routing import Mount, Route, WebSocketRoute
from starlette.staticfiles import StaticFiles
from starlette.types import ASGIApp, Message, Receive, Scope, Send
from starlette.websockets import WebSocket, WebSocketDisconnect

from services.dashboard.access import KEY_ENV, TOKEN_HEADER, WS_PROTOCOL, Guard, host_name, login_url, new_key
from services.monitor.joining import join_map
from services.monitor.scene import MissionScene
from services.runtime import freeze_startup_objects
from shared.bus.streams import Streams
from shared.bus.zenoh_bus import Bus, BusSettings
from shared.coord.liveness import HEARTBEAT_TIMEOUT_S
from shared.msgs.codec import Rejections, decode
from shared.msgs.models import EStop, Heartbeat, LandAll
from shared.options import add_options, from_options, option

log = logging.getLogger("dashboard")
STATIC = Path(str(files("services.dashboard") / "static"))
"""The page: package data of this package."""
DELTA_HISTORY = 200
"""Map deltas kept for pages that fall behind (older: the page gets the whole map again)."""


@dataclass(frozen=True)
class DashboardSettings:
    """Settings of the dashboard.

    Attributes:
        host: Address to serve on (loopback by default: the buttons command the fleet).
        port: TCP port (0: any free one, printed).
        rate_hz: Page updates per second.
        layers_period_s: Shortest time between two frontier/graph layers [s].
        instance: Instance id on the bus (several dashboards may watch one mission).
        allow_hosts: More names the page may be opened by (`Host` header), besides loopback and `host`.
    """

    host: str = option("127.0.0.1", flag="--host", help="address to serve on (loopback by default: the page can "
                       "e-stop the fleet, so serve it further only on a trusted network)")
    port: int = option(8050, flag="--port", help="TCP port (0: any free one)")
    rate_hz: float = option(10.0, flag="--rate", help="page updates per second", unit="Hz")
    layers_period_s: float = option(1.0, flag="--layers-period", help="shortest time between two frontier/graph "
                                    "layers", unit="s")
    instance: str = option("dashboard", flag="--instance", help="instance id (several dashboards may watch a mission)")
    allow_hosts: tuple[str, ...] = option((), flag="--allow-host", repeat=True, metavar="NAME",
                                          help="another name the page may be opened by (its Host header; loopback "
                                          "names and --host are always accepted; repeatable)")


@dataclass
class Health:
    """Per-service health from heartbeats and liveliness, and message rates per stream (no decode but the
    heartbeats')."""

    heartbeats: dict[str, tuple[Heartbeat, float]] = field(default_factory=dict)
    alive: dict[str, bool] = field(default_factory=dict)
    arrivals: dict[str, deque[float]] = field(default_factory=lambda: defaultdict(lambda: deque(maxlen=4000)))
    rejections: Rejections = field(default_factory=Rejections)

    def on_sample(self, key: str, payload: bytes, now: float) -> None:
        """Count one sample; read it if it is a heartbeat."""
        stream = Streams.for_key(key)
        self.arrivals[stream.name if stream else "unknown"].append(now)
        if stream is Streams.HEARTBEAT:
            hb = decode(payload, Heartbeat, self.rejections)
            if hb is not None:
                self.heartbeats[hb.hdr.sender] = (hb, now)

    def rows(self, now: float) -> dict[str, Any]:
        """Services (heartbeat age, loop rate, rejections, errors, token) and stream rates [1/s over 5 s]."""
        services = []
        for sender, (hb, t) in sorted(self.heartbeats.items()):
            token = self.alive.get(f"{hb.role}/{sender.removeprefix(hb.role + '-')}")
            services.append({"name": sender, "age_s": round(now - t, 2), "stale": now - t > HEARTBEAT_TIMEOUT_S,
                             "loop_hz": round(hb.loop_hz, 1),
                             "rejected": hb.rejected, "errors": hb.errors, "decisions": hb.decisions,
                             "token": token})
        rates = {k: round(sum(1 for t in q if now - t <= 5.0) / 5.0, 1) for k, q in sorted(self.arrivals.items())}
        gone = sorted(k for k, up in self.alive.items() if not up)
        return {"services": services, "rates": rates, "tokens_gone": gone,
                "rejected_here": self.rejections.snapshot()}


class Dashboard:
    """The dashboard's state: the bus, the mission scene and health, and the map deltas sent to pages."""

    def __init__(self, settings: DashboardSettings, bus: Bus, key: str | None = None) -> None:
        self.settings = settings
        self.bus = bus
        self.scene = MissionScene()
        self.health = Health()
        self.lock = threading.Lock()
        self.guard = Guard(key or new_key(), refused=bus.rejections, log=log)  # refusals go in the heartbeat
        self.deltas: deque[tuple[int, np.ndarray, np.ndarray]] = deque(maxlen=DELTA_HISTORY)
        self.delta_seq = 0
        self.commands: list[str] = []

    # ------------------------------------------------------------------ bus side
    def attach(self) -> None:
        """Subscribe to everything of the mission and to its liveliness tokens."""
        def on_sample(payload: bytes, key: str) -> None:
            now = time.monotonic()
            with self.lock:
                self.health.on_sample(key, payload, now)
                self.scene.feed(key, payload, time.monotonic_ns())

        def on_alive(key: str, alive: bool) -> None:
            parts = key.split("/")
            if len(parts) >= 5:
                with self.lock:
                    self.health.alive["/".join(parts[3:5])] = alive

        self.bus.subscribe_raw(self.bus.keys.everything(), on_sample)
        self.bus.watch_alive(on_alive)

    def sync_map(self) -> bool:
        """Ask the map server for the map and its current belief (once the map is known: True)."""
        return join_map(self.bus, self.scene, self.lock)  # the pages get the whole map in their init

    def command(self, what: str) -> dict[str, Any]:
        """Publish an e-stop (`estop`) or land-all (`land`), as `marvel estop [--land]` does; what was sent."""
        reason = f"dashboard {self.settings.instance}"
        hdr = self.bus.stamp()
        if what == "estop":
            self.bus.publish(Streams.ESTOP, EStop(hdr=hdr, reason=reason))
        else:
            self.bus.publish(Streams.LAND_ALL, LandAll(hdr=hdr, reason=reason))
        self.commands.append(what)
        log.warning("%s sent from the dashboard", "emergency stop" if what == "estop" else "land-all")
        at = time.strftime("%H:%M:%S", time.localtime(hdr.t_wall_ns / 1e9))
        return {"sent": what, "message": "EStop" if what == "estop" else "LandAll", "mission": self.bus.keys.mission,
                "sender": hdr.sender, "seq": hdr.seq, "at": at}

    # ------------------------------------------------------------------ page side
    def init_frame(self) -> dict[str, Any]:
        """What a page needs first: the map and the whole belief (None until the map is known)."""
        with self.lock:
            s = self.scene
            info, grid = s.info, s.grid
            fov, rng = s.sensor()
            return {"type": "init", "mission": self.bus.keys.mission,
                    "map": None if info is None or grid is None else {
                        "name": info.name, "width": info.width, "height": info.height, "cell_m": info.cell_m,
                        "start": [info.start_col, info.start_row],
                        "belief": base64.b64encode(grid.tobytes()).decode()},
                    "fov_deg": fov, "range_m": rng, "delta_seq": self.delta_seq,
                    "coverage": [list(c) for c in s.coverage]}

    def advance(self) -> None:
        """Move this tick's changed cells into the numbered delta history."""
        with self.lock:
            cells, values = self.scene.take_changes()
        if cells.size:
            self.delta_seq += 1
            self.deltas.append((self.delta_seq, cells.astype("<u4"), values.astype(np.uint8)))

    def tick_frame(self, since_delta: int, since_coverage: int, layers: bool) -> dict[str, Any]:
        """The update for a page that has deltas up to `since_delta` and `since_coverage` coverage points."""
        now = time.monotonic()
        with self.lock:
            s = self.scene
            drones = [{"id": d.agent, "x": round(d.x_m, 3), "y": round(d.y_m, 3), "yaw": round(d.yaw_rad, 4),
                       "mode": d.mode, "path_m": round(d.path_m, 2), "battery_v": d.battery_v,
                       "age_s": round((time.monotonic_ns() - d.t_ns) / 1e9, 2),
                       "goal": None if d.goal is None else [round(v, 3) for v in d.goal]}
                      for d in sorted(s.drones.values(), key=lambda d: d.agent)]
            coverage = [list(c) for c in s.coverage[since_coverage:]]
            health = self.health.rows(now)
            state, map_known = s.mission_state, s.info is not None
            planning = s.planning_layers() if layers else None
        pending = [d for d in self.deltas if d[0] > since_delta]
        frame: dict[str, Any] = {"type": "tick", "drones": drones, "coverage": coverage, "health": health,
                                 "mission_state": state, "delta_seq": self.delta_seq, "map_known": map_known,
                                 "commands": list(self.commands), "refused": dict(self.guard.counts)}
        if pending and pending[0][0] != since_delta + 1:
            frame["resync"] = True  # the page fell behind the kept history: it asks for init again
        elif pending:
            cells = np.concatenate([d[1] for d in pending])
            values = np.concatenate([d[2] for d in pending])
            frame["cells"] = base64.b64encode(cells.tobytes()).decode()
            frame["values"] = base64.b64encode(values.tobytes()).decode()
        if planning is not None:
            f, nodes, edges = planning
            frame["layers"] = {"frontiers": f.tolist(), "nodes": nodes.tolist(), "edges": edges.tolist()}
        return frame


def describe(scope: Scope) -> str:
    """A request in one line for the log: method, path, client, `Host` and `Origin`."""
    headers = Headers(scope=scope)
    client = scope.get("client") or ("?", 0)
    method = scope.get("method", "WS") if scope["type"] == "http" else "WS"
    return (f"{method} {scope.get('path', '?')} from {client[0]}:{client[1]} "
            f"(Host {headers.get('host')!r}, Origin {headers.get('origin')!r})")


class GuardMiddleware:
    """The checks of every request and WebSocket before any route (`Guard.check`), and the page's security headers
    on every answer."""

    def __init__(self, app: ASGIApp, guard: Guard) -> None:
        self.app = app
        self.guard = guard

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        """Refuse a request from anywhere but the dashboard's own page (421/403; a WebSocket: closed, 403)."""
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        headers = Headers(scope=scope)
        host = headers.get("host")
        ws = scope["type"] == "websocket"
        need_origin = ws or scope.get("method", "GET") not in ("GET", "HEAD")
        refusal = self.guard.check(host, headers.get("origin"), headers.get("sec-fetch-site"), need_origin)
        if refusal is not None:
            status, reason = refusal
            self.guard.refuse(reason, describe(scope))
            if ws:
                await send({"type": "websocket.close", "code": 1008})  # before accept: the handshake gets 403
            else:
                await PlainTextResponse(f"refused: {reason}\n", status_code=status)(scope, receive, send)
            return
        policy = ("default-src 'self'; img-src 'self' data:; connect-src 'self' ws://" + str(host) + "; "
                  "frame-ancestors 'none'; base-uri 'none'; form-action 'none'")

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                extra = [(b"content-security-policy", policy.encode()), (b"x-frame-options", b"DENY"),
                         (b"referrer-policy", b"no-referrer"), (b"x-content-type-options", b"nosniff"),
                         (b"cache-control", b"no-store")]
                message = {**message, "headers": [*message.get("headers", []), *extra]}
            await send(message)

        await self.app(scope, receive, send_with_headers)


def make_app(dash: Dashboard) -> Starlette:
    """The Starlette app of a dashboard: the login, the page, its files, the WebSocket and the two command routes
    (every request checked by `GuardMiddleware`; anything else 404)."""
    period = 1.0 / dash.settings.rate_hz
    guard = dash.guard

    def refused(request: Request, reason: str, status: int, text: str) -> Response:
        guard.refuse(reason, describe(request.scope))
        return PlainTextResponse(f"refused: {text}\n", status_code=status)

    async def index(request: Request) -> Response:
        if not guard.session_ok(request.cookies):
            return refused(request, "no session", 401, "open the dashboard with the URL (with its key) that "
                           "`marvel up --dashboard` or `marvel dashboard` printed")
        return FileResponse(STATIC / "index.html")

    async def login(request: Request) -> Response:
        if not guard.key_ok(request.query_params.get("key")):
            return refused(request, "wrong key", 403, "wrong or missing key")
        # the key leaves the address bar (and the history); the page token goes in the fragment: to the page only
        r = RedirectResponse(f"/#t={guard.page_token}", status_code=303)
        r.set_cookie(guard.cookie_name, guard.session, httponly=True, samesite="strict", path="/")
        return r

    async def command(request: Request) -> Response:
        what = "estop" if request.url.path == "/api/estop" else "land"
        if request.headers.get("origin") is None:
            return refused(request, "no origin", 403, "a command needs the page's Origin")
        ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
        if ctype != "application/json":
            return refused(request, "content type", 415, "commands are application/json only")
        if not guard.session_ok(request.cookies):
            return refused(request, "no session", 403, "no session: open the dashboard with its key first")
        if not guard.page_token_ok(request.headers.get(TOKEN_HEADER)):
            return refused(request, "no page token", 403, "no page token: open the dashboard with its key again")
        try:
            body = await request.json()
        except ValueError:
            return refused(request, "body", 400, "a JSON body is required")
        if not isinstance(body, dict) or body.get("confirm") is not True:
            return refused(request, "body", 400, 'the body must be {"confirm": true}')
        return JSONResponse(await asyncio.to_thread(dash.command, what))

    async def missing(request: Request, exc: Exception) -> Response:
        status = exc.status_code if isinstance(exc, HTTPException) else 404
        return refused(request, "not found" if status == 404 else f"status {status}", status,
                       "no such route" if status == 404 else f"{status}")

    async def stream(ws: WebSocket) -> None:
        session = guard.session_ok(ws.cookies)
        if not session or not guard.page_token_ok(guard.ws_token(ws.headers.get("sec-websocket-protocol"))):
            guard.refuse("no session" if not session else "no page token", describe(ws.scope))
            await ws.close(code=1008)  # before accept: the handshake gets 403
            return
        await ws.accept(subprotocol=WS_PROTOCOL)
        try:
            await ws.send_text(json.dumps(await asyncio.to_thread(dash.init_frame)))
        except (WebSocketDisconnect, RuntimeError):
            return  # gone already
        state = {"delta": dash.delta_seq, "coverage": len(dash.scene.coverage), "layers": False}
        next_layers = 0.0

        async def listen() -> None:
            while True:
                msg = json.loads(await ws.receive_text())
                if isinstance(msg, dict) and "layers" in msg:
                    state["layers"] = bool(msg["layers"])
                if isinstance(msg, dict) and msg.get("resync"):
                    init = await asyncio.to_thread(dash.init_frame)
                    state["delta"], state["coverage"] = init["delta_seq"], len(init["coverage"])
                    await ws.send_text(json.dumps(init))

        reader = asyncio.create_task(listen())
        due = time.monotonic()
        try:
            while not reader.done():
                t = time.monotonic()
                layers = bool(state["layers"]) and t >= next_layers
                if layers:
                    next_layers = t + dash.settings.layers_period_s
                frame = await asyncio.to_thread(dash.tick_frame, int(state["delta"]), int(state["coverage"]),
                                                layers)
                state["delta"] = frame["delta_seq"]
                state["coverage"] += len(frame["coverage"])
                await ws.send_text(json.dumps(frame))
                due = max(due + period, time.monotonic() - period)  # a fixed pace; no burst after a stall
                await asyncio.sleep(max(0.0, due - time.monotonic()))
        except (WebSocketDisconnect, RuntimeError):
            pass
        finally:
            reader.cancel()

    routes = [Route("/", index), Route("/login", login), Route("/api/estop", command, methods=["POST"]),
              Route("/api/land", command, methods=["POST"]), WebSocketRoute("/ws", stream),
              Mount("/static", StaticFiles(directory=STATIC))]
    app = Starlette(routes=routes, middleware=[Middleware(GuardMiddleware, guard=guard)],
                    exception_handlers={404: missing, 405: missing})
    app.router.redirect_slashes = False  # `/api/land/` is not found, not redirected
    return app


def main(settings: DashboardSettings, bus_settings: BusSettings, stop: threading.Event | None = None) -> int:
    """Serve the dashboard until stopped (Ctrl-C, or the mission's end). Its key: the launcher's (`KEY_ENV`), or
    a new one, printed in the page's URL."""
    from services.runtime import service_runtime

    key = os.environ.pop(KEY_ENV, None) or None  # not passed on to anything this process starts
    with service_runtime(bus_settings, "operator", settings.instance, stop) as rt:
        dash = Dashboard(settings, rt.bus, key)
        if settings.port:
            dash.guard.bind(settings.host, settings.port, settings.allow_hosts)
        dash.attach()
        rt.announce()
        config = uvicorn.Config(make_app(dash), host=settings.host, port=settings.port, log_level="warning",
                                lifespan="off", ws="websockets-sansio")
        server = uvicorn.Server(config)
        thread = threading.Thread(target=server.run, name="http", daemon=True)
        thread.start()
        while not server.started and thread.is_alive():
            time.sleep(0.05)
        if not server.started:
            log.error("cannot serve on %s:%d", settings.host, settings.port)
            return 1
        port = server.servers[0].sockets[0].getsockname()[1]
        dash.guard.bind(settings.host, port, settings.allow_hosts)
        if key is None:  # our own key: this is where the operator gets it
            print(f"dashboard: {login_url(settings.host, port, dash.guard.key)} (mission {bus_settings.mission})",
                  flush=True)
        else:  # the launcher's: it printed the URL with the key, which stays out of this log
            print(f"dashboard: http://{host_name(settings.host)}:{port}/ (mission {bus_settings.mission}; open it "
                  "with the URL the launcher printed)", flush=True)
        freeze_startup_objects()
        period = 1.0 / settings.rate_hz
        while not rt.stop.wait(period):
            rt.heartbeat()
            dash.sync_map()
            dash.advance()
        server.should_exit = True
        thread.join(5.0)
    return 0


def add_arguments(p: argparse.ArgumentParser) -> None:
    """CLI options of the dashboard (from `DashboardSettings`)."""
    add_options(p, DashboardSettings)


def settings_from(args: argparse.Namespace) -> DashboardSettings:
    """Settings from parsed CLI options."""
    return from_options(DashboardSettings, args)
