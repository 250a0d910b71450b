"""The swarm's Zenoh session: explicit endpoints, multicast scouting off, QoS from the stream table, one decode
boundary on every subscription, liveliness tokens with the session id in the key, and a close with a deadline.

Rules it enforces (docs/bus.md §4, §8, §11): callbacks only decode and hand over (never plan in them);
`connect/timeout_ms` is always set so `open()` cannot hang; `close()` runs in a daemon thread under a deadline
because a frozen peer can block it for ~12 s.
"""

from __future__ import annotations

import json
import socket
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal, Self, TypeVar

import zenoh
from pydantic import BaseModel

from shared.bus.faults import Arrivals, FaultInjector, FaultSettings
from shared.bus.keys import RUN_ID_RE, Keys, check_id
from shared.bus.streams import Stream
from shared.errors import ConfigError, SwarmError
from shared.msgs.codec import HeaderStamper, Rejections, decode, encode
from shared.msgs.models import Header
from shared.options import option

M = TypeVar("M", bound=BaseModel)

_PRIORITY = {"real_time": zenoh.Priority.REAL_TIME, "interactive_high": zenoh.Priority.INTERACTIVE_HIGH,
             "data_high": zenoh.Priority.DATA_HIGH, "data": zenoh.Priority.DATA,
             "background": zenoh.Priority.BACKGROUND}
RAW_QUEUE = 65_536
"""Samples a raw subscription (`Bus.subscribe_raw`) holds for its handler thread."""
_CONGESTION = {"drop": zenoh.CongestionControl.DROP, "block": zenoh.CongestionControl.BLOCK}


def parse_cfg(text: str) -> tuple[str, str]:
    """`KEY:JSON5` as (key, value).

    Raises:
        ConfigError: no `:`.
    """
    key, sep, value = text.partition(":")
    if not sep or not key:
        raise ConfigError(f"--cfg {text!r}: use KEY:JSON5")
    return key, value


@dataclass(frozen=True)
class BusSettings:
    """How a service joins the swarm's Zenoh network.

    Attributes:
        mission: Mission id; every key lives under `marvel/<mission>/`.
        connect: Endpoints to connect to (e.g. `tcp/127.0.0.1:7447`, a router on a base station).
        listen: Endpoints to listen on (a router lists its own; peers usually none).
        mode: Zenoh session mode; None: the config file's, or `client` without one.
        lease_ms: Transport lease: a hung peer is declared gone after about this long.
        connect_timeout_ms: How long `open()` may try the connect endpoints before failing.
        config_file: Optional JSON5 Zenoh config loaded first; the fields above override it only where they are
            given (a `tls/` listen endpoint or the mode in the file stays unless `listen` / `mode` are set).
        extra: Further `key: json5-value` config entries (like zenoh's `--cfg KEY:VALUE`).
        run_id: The mission run this process belongs to: a service stops on that run's `MissionEnd` and ignores
            another run's. None: it stops on any `MissionEnd` of its mission.
        faults: Message faults injected on receive, for tests (`shared.bus.faults.FaultSettings.parse` spec, e.g.
            `drop=0.05,duplicate=0.05,reorder=0.1,seed=1`); None (production): no faults.
        security: The secure profile's folder (`marvel security init DIR`, layout in `shared.bus.security`), or
            None for plain links. With it, every link is mutual TLS with this instance's certificate and
            user/password, a router also enforces the folder's access-control list and logs its decisions, every
            endpoint must be `tls/`, and the mode must be client or router (peer links would bypass the router).
    """

    mission: str = option("up", flag="--mission", help="mission id: scopes every key")
    connect: tuple[str, ...] = option((), flag="--connect", repeat=True, metavar="ENDPOINT",
                                      help="Zenoh endpoint to connect to (repeatable), e.g. tcp/192.168.1.10:7447 "
                                      "(default: the bus of this user's mission --mission on this host)")
    listen: tuple[str, ...] = option((), flag="--listen", repeat=True, metavar="ENDPOINT",
                                     help="Zenoh endpoint to listen on (repeatable)")
    mode: Literal["peer", "client", "router"] | None = option(
        None, flag="--mode", help="Zenoh session mode (default: the --zenoh-config file's, else client)")
    lease_ms: int = option(2000, flag="--lease-ms", help="Zenoh transport lease", unit="ms")
    connect_timeout_ms: int = option(5000, flag="--connect-timeout-ms", unit="ms",
                                     help="how long opening the session may try the connect endpoints")
    config_file: str | None = option(None, flag="--zenoh-config", metavar="FILE",
                                     help="JSON5 Zenoh config file (multicast scouting is forced off)")
    extra: tuple[tuple[str, str], ...] = option((), flag="--cfg", repeat=True, metavar="KEY:JSON5",
                                                parse=lambda t: parse_cfg(t), show=":".join,  # noqa: PLW0108
                                                help="extra Zenoh config entry (repeatable)")
    run_id: str | None = option(None, flag="--run-id", help="the mission run this process belongs to: it stops on "
                                "that run's mission end (default: on any run's); the map server resumes only this "
                                "run's snapshot")
    security: str | None = option(None, flag="--security", metavar="DIR",
                                  help="secure profile (marvel security init): mutual TLS with this instance's "
                                  "certificate and credential from DIR; tls/ endpoints only")
    faults: str | None = option(None, flag="--faults", metavar="SPEC", help="tests only: inject message faults on "
                                "receive, e.g. drop=0.05,duplicate=0.05,reorder=0.1,seed=1 (shared/bus/faults.py)",
                                hidden=True)

    def __post_init__(self) -> None:
        check_id(self.mission, "mission id")
        if self.run_id is not None and not RUN_ID_RE.match(self.run_id):
            raise SwarmError(f"invalid run id {self.run_id!r}: use 1-64 characters of A-Z, a-z, 0-9, '_', '.', '-'")


def zenoh_config(s: BusSettings, identity: tuple[str, str] | None = None) -> zenoh.Config:
    """The Zenoh config of a settings value (multicast scouting always off).

    Args:
        s: The settings.
        identity: (role, instance) of the session: with `s.security`, whose certificate and credential it uses.

    Raises:
        SwarmError: with `s.security`: no identity, a non-`tls/` endpoint, a peer, or a missing certificate
            (`shared.errors.ConfigError`).
    """
    c = zenoh.Config.from_file(s.config_file) if s.config_file else zenoh.Config()
    if s.mode is not None or not s.config_file:
        c.insert_json5("mode", json.dumps(s.mode or "client"))
    c.insert_json5("scouting/multicast/enabled", "false")
    if s.connect:
        c.insert_json5("connect/endpoints", json.dumps(list(s.connect)))
        c.insert_json5("connect/timeout_ms", str(int(s.connect_timeout_ms)))
        c.insert_json5("connect/exit_on_failure", "true")
        c.insert_json5("connect/retry", json.dumps({"period_init_ms": 100, "period_max_ms": 1000,
                                                    "period_increase_factor": 2}))
    if s.listen or not s.config_file:
        c.insert_json5("listen/endpoints", json.dumps(list(s.listen)))
    c.insert_json5("transport/link/tx/lease", str(int(s.lease_ms)))
    c.insert_json5("transport/shared_memory/enabled", "false")
    for key, value in s.extra:
        c.insert_json5(key, value)
    if s.security is not None:
        _secure(c, s.security, identity)
    return c


def _endpoints(c: zenoh.Config, key: str) -> list[str]:
    value = json.loads(c.get_json(key))
    if isinstance(value, dict):  # per-mode lists: {router: [...], peer: [...]}
        return [e for v in value.values() for e in (v or [])]
    return list(value or [])


def _secure(c: zenoh.Config, directory: str, identity: tuple[str, str] | None) -> None:
    """Apply the secure profile of `directory` to a config (see `BusSettings.security`)."""
    from shared.bus.security import secure_config_entries

    if identity is None:
        raise SwarmError("the secure profile needs the session's role and instance (its certificate)")
    mode = json.loads(c.get_json("mode"))
    if mode not in ("client", "router"):
        raise SwarmError(f"--security: mode {mode!r} is not allowed (client or router): a peer's direct links "
                         "would bypass the router's access control")
    for key in ("listen/endpoints", "connect/endpoints"):
        for ep in _endpoints(c, key):
            if not ep.startswith("tls/"):
                raise SwarmError(f"--security: endpoint {ep} is not TLS: use tls/{ep.partition('/')[2] or 'HOST:PORT'}")
    if mode != "router" and _endpoints(c, "listen/endpoints"):
        raise SwarmError("--security: only a router listens (a client connects to it)")
    for key, value in secure_config_entries(directory, identity[0], identity[1], router=mode == "router"):
        c.insert_json5(key, value)


def log_filter(s: BusSettings) -> str:
    """The zenoh log filter used when RUST_LOG is not set: errors, and on a secured router every access-control
    decision (`shared.bus.security.ROUTER_LOG_FILTER`: denials are logged at TRACE only)."""
    if s.security is not None and s.mode == "router":
        from shared.bus.security import ROUTER_LOG_FILTER

        return ROUTER_LOG_FILTER
    return "error"


def free_tcp_endpoint(host: str = "127.0.0.1") -> str:
    """A `tcp/host:port` endpoint on a port that was free a moment ago (for launchers and tests)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        return f"tcp/{host}:{sock.getsockname()[1]}"


class DuplicateInstance(SwarmError):
    """Another live service already holds this role and instance id."""


class Bus:
    """One service instance's view of the swarm network.

    Args:
        settings: Network settings.
        role: Service role (`planner`, `map-server`, ...), a key chunk.
        instance: Instance id within the role (the agent id for per-drone services).
    """

    def __init__(self, settings: BusSettings, role: str, instance: str) -> None:
        zenoh.init_log_from_env_or(log_filter(settings))
        self.settings = settings
        self.role, self.instance = check_id(role, "role"), check_id(instance, "instance id")
        self.keys = Keys(settings.mission)
        self.rejections = Rejections()
        self.stamp = HeaderStamper(f"{role}-{instance}"[:32])
        try:
            self.session = zenoh.open(zenoh_config(settings, (role, instance)))
        except zenoh.ZError as e:
            hint = (" (secure profile: is this a certificate of the router's CA, and the credential the router's "
                    "users.txt lists?)" if settings.security else "")
            raise SwarmError(f"cannot join the Zenoh network at {list(settings.connect) or 'no endpoint'}: {e}{hint}"
                             ) from e
        self.zid = str(self.session.zid())
        self.faults = FaultSettings.parse(settings.faults) if settings.faults else None
        self.injectors: list[FaultInjector] = []
        self._pubs: dict[str, Any] = {}
        self._decls: list[Any] = []
        self._token: Any = None

    # ------------------------------------------------------------------ identity
    def live_instances(self, role: str, instance: str, timeout_s: float = 1.0) -> list[str]:
        """Session ids holding a liveliness token for a role and instance."""
        replies = self.session.liveliness().get(self.keys.alive(role, instance), timeout=timeout_s)
        return [str(r.ok.key_expr).rsplit("/", 1)[-1] for r in replies if r.ok is not None]

    def live_tokens(self, role: str = "*", instance: str = "*", timeout_s: float = 1.0) -> list[tuple[str, str, str]]:
        """Every liveliness token of the mission matching `role`/`instance` (`*`: any), as (role, instance,
        session id)."""
        replies = self.session.liveliness().get(self.keys.alive(role, instance), timeout=timeout_s)
        out = []
        for r in replies:
            if r.ok is not None:
                parts = str(r.ok.key_expr).removeprefix(self.keys.root + "/alive/").split("/")
                if len(parts) == 3:
                    out.append((parts[0], parts[1], parts[2]))
        return out

    def claim(self, unique: bool = True) -> None:
        """Declare this instance's liveliness token; with `unique`, refuse to start if the id is taken.

        Raises:
            DuplicateInstance: another live session holds a token for the same role and instance.
        """
        if unique:
            self.ensure_unique(self.role, self.instance)
        self._token = self.session.liveliness().declare_token(self.keys.alive(self.role, self.instance, self.zid))

    def ensure_unique(self, role: str, instance: str) -> None:
        """Raise DuplicateInstance if another live session holds a token for `role`/`instance`."""
        others = [z for z in self.live_instances(role, instance) if z != self.zid]
        if others:
            raise DuplicateInstance(f"{role} {instance!r} is already running (session {others[0]}); "
                                    "refusing to start a second one")

    def declare_alive(self, role: str, instance: str) -> None:
        """An extra liveliness token (e.g. one per drone a bridge serves), kept until `close()`."""
        self._decls.append(self.session.liveliness().declare_token(self.keys.alive(role, instance, self.zid)))

    # ------------------------------------------------------------------ publish
    def publish(self, stream: Stream[M], msg: M, **parts: str) -> int:
        """Encode and publish a message on `stream` (key parts such as `agent=`) with the stream's QoS; returns
        the payload size [bytes].

        Raises:
            TypeError: `msg` is not the stream's model.
        """
        if not isinstance(msg, stream.model):
            raise TypeError(f"stream {stream.name} carries {stream.model.__name__}, not {type(msg).__name__}")
        key = self.keys.of(stream, **parts)
        payload = encode(msg)
        pub = self._pubs.get(key)
        if pub is None:
            q = stream.qos
            pub = self.session.declare_publisher(key, priority=_PRIORITY[q.priority],
                                                 congestion_control=_CONGESTION[q.congestion], express=q.express)
            self._pubs[key] = pub
        pub.put(payload)
        return len(payload)

    def put_raw(self, key: str, payload: bytes) -> None:
        """Publish raw bytes, reliably (tests and fault injection)."""
        self.session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)

    # ------------------------------------------------------------------ subscribe
    def subscribe(self, stream: Stream[M], handler: Callable[[M, str], None], **parts: str) -> None:
        """Call `handler(msg, key)` for every valid message of `stream` (parts not given: every one); payloads
        that are not the stream's model, and a drone's message on another drone's key, are counted and dropped.

        The handler runs on a Zenoh callback thread: it must only store or enqueue.
        """
        model = stream.model
        arrivals = Arrivals(latest=stream.order == "latest")
        by_agent = "agent" in stream.parts and "agent" in model.model_fields
        lock = threading.Lock()

        def deliver(payload: bytes, key: str) -> None:
            msg = decode(payload, model, self.rejections)
            if msg is None:
                return
            if by_agent and getattr(msg, "agent", None) != stream.part_of(self.keys.root, key, "agent"):
                self.rejections.add("wrong_key")  # a drone's message on another drone's key
                return
            hdr = getattr(msg, "hdr", None)
            with lock:
                why = arrivals.accept(hdr, key) if isinstance(hdr, Header) else None
            if why is not None:
                self.rejections.add(why)
                return
            handler(msg, key)

        faults = self.faults if self.faults is not None and self.faults.applies_to(stream.name) else None
        injector = FaultInjector(faults, f"{self.role}/{self.instance}/{stream.name}") if faults is not None else None
        if injector is not None:
            self.injectors.append(injector)

        def on_sample(sample: zenoh.Sample) -> None:
            payload, key = sample.payload.to_bytes(), str(sample.key_expr)
            if injector is None:
                deliver(payload, key)
                return
            for delay_s, p in injector.deliveries(payload):
                if delay_s <= 0:
                    deliver(p, key)
                else:
                    t = threading.Timer(delay_s, deliver, (p, key))
                    t.daemon = True
                    t.start()

        key = self.keys.of(stream, **parts)

        self._decls.append(self.session.declare_subscriber(key, on_sample))

    def subscribe_raw(self, key: str, handler: Callable[[bytes, str], None]) -> None:
        """Call `handler(payload, key)` for every sample, in arrival order, on a thread of its own (monitors and
        recorders).

        The samples go through a Zenoh FIFO channel, not a callback: in a process that is also the router (the
        launcher), a callback runs on the thread that routes the message, so a slow handler (the monitor decodes
        every message, the recorder writes it and its Foxglove views) would hold up the hops of the mission
        behind it. The channel holds `RAW_QUEUE` samples; a handler that falls that far behind slows the routing
        again rather than losing any. (On a 4-drone mission at 10x with a training run beside it, each hop's p50
        moved by about 0.1 ms: the monitor keeps up there; the channel is for the missions where it does not.)
        """
        sub = self.session.declare_subscriber(key, zenoh.handlers.FifoChannel(RAW_QUEUE))
        self._decls.append(sub)

        def pump() -> None:
            try:
                for s in sub:
                    handler(s.payload.to_bytes(), str(s.key_expr))
            except zenoh.ZError:  # the subscriber was undeclared
                pass

        threading.Thread(target=pump, daemon=True, name=f"raw-{key}"[:15]).start()

    def watch_alive(self, handler: Callable[[str, bool], None]) -> None:
        """Call `handler(token_key, alive)` for every liveliness token of the mission (existing ones first)."""
        def on_token(sample: zenoh.Sample) -> None:
            handler(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

        self._decls.append(self.session.liveliness().declare_subscriber(f"{self.keys.root}/alive/**", on_token,
                                                                        history=True))

    # ------------------------------------------------------------------ query
    def serve(self, stream: Stream[M], answer: Callable[[dict[str, str]], M | None], **parts: str) -> None:
        """Answer queries of a queryable stream with `answer(parameters)` (None: no reply)."""
        key = self.keys.of(stream, **parts)

        def on_query(q: zenoh.Query) -> None:
            params = dict(p.split("=", 1) for p in str(q.parameters).split(";") if "=" in p)
            msg = answer(params)
            if msg is not None:
                q.reply(key, encode(msg))

        self._decls.append(self.session.declare_queryable(key, on_query))

    def query(self, stream: Stream[M], timeout_s: float = 2.0, **parts: str) -> M | None:
        """First valid reply to a query of a queryable stream, or None."""
        for r in self.session.get(self.keys.of(stream, **parts), timeout=timeout_s):
            if r.ok is not None:
                msg = decode(r.ok.payload.to_bytes(), stream.model, self.rejections)
                if msg is not None:
                    return msg
        return None

    # ------------------------------------------------------------------ teardown
    def close(self, deadline_s: float = 3.0) -> bool:
        """Undeclare everything and close the session within a deadline; False if the close did not finish."""
        def run() -> None:
            try:
                if self._token is not None:
                    self._token.undeclare()
                for d in self._decls:
                    d.undeclare()
                for p in self._pubs.values():
                    p.undeclare()
                self.session.close()
            except zenoh.ZError:
                pass

        t = threading.Thread(target=run, daemon=True, name="zenoh-close")
        t.start()
        t.join(deadline_s)
        return not t.is_alive()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
