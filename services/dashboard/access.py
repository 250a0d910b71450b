"""Who may use the dashboard: only its own page, opened with the run's secret key.

The buttons of the page command the fleet, so every request is checked (`Guard.check`), before any route:
* `Host` must name this server: `127.0.0.1:PORT`, `localhost:PORT`, `[::1]:PORT`, the address it is bound to or
  one given with `--allow-host` (else 421). A DNS-rebinding page (`evil.example` resolved to 127.0.0.1) sends
  `Host: evil.example:PORT` and is refused.
* `Origin`, when sent, must be the page's own origin, `http://` + that `Host` (else 403); the WebSocket and the
  two commands require it. `Sec-Fetch-Site`, when sent, must be `same-origin` or `none` (an address typed or
  opened from a terminal; else 403). Another port of the same host is another origin but the *same site* (cookies
  do not tell ports apart), so these two checks, not the cookie's `SameSite`, are what stop a page served on
  another loopback port.
* The page, the WebSocket and the commands need the session cookie. It is set (`HttpOnly; SameSite=Strict;
  Path=/`) by `GET /login?key=KEY` with the run's key, which then redirects to `/` (the key leaves the address
  bar). The key is a per-run secret the launcher hands to the dashboard in its environment (`KEY_ENV`, never in
  argv: argv is readable by every user in /proc); the cookie is an HMAC of it, so a restarted dashboard accepts
  the pages it served before.
* A browser sends a host's cookies to every port of it: a server on another loopback port that the operator's
  browser visits receives the session cookie. So the WebSocket and the commands also need the page token, a second
  HMAC of the key that only the page holds: the login's redirect carries it in the URL fragment (`/#t=TOKEN`,
  never sent to any server), the page moves it to its `sessionStorage` (one origin's: port and tab) and sends it
  in `X-Marvel-Page` with each command and as a WebSocket subprotocol (`t.TOKEN`, with `marvel-dashboard`).
  No secret is ever sent over the WebSocket.

Every refusal is counted by reason and logged (one line each, at most one a second per reason).
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import secrets
import time
from collections.abc import Iterable

from shared.msgs.codec import Rejections

KEY_ENV = "MARVEL_DASHBOARD_KEY"
"""The environment variable that hands the run's dashboard key to the dashboard process."""

LOOPBACK_NAMES = ("127.0.0.1", "localhost", "[::1]")
WILDCARDS = ("0.0.0.0", "::", "[::]", "")
TOKEN_HEADER = "x-marvel-page"
"""The request header with the page token (a custom header: a cross-origin request with it needs a preflight)."""
WS_PROTOCOL = "marvel-dashboard"
"""The WebSocket subprotocol the server accepts; the page token comes as a second one, `t.TOKEN`."""
LOG_EVERY_S = 1.0
"""At most one log line a second per refusal reason (the others are counted and named in the next line)."""


def new_key() -> str:
    """A fresh per-run dashboard key (256 random bits, URL-safe)."""
    return secrets.token_urlsafe(32)


def host_name(host: str) -> str:
    """An address as it appears in a URL's authority (`::1` -> `[::1]`); a wildcard address: `127.0.0.1`."""
    if host in WILDCARDS:
        return "127.0.0.1"
    return f"[{host}]" if ":" in host and not host.startswith("[") else host


def login_url(host: str, port: int, key: str) -> str:
    """The URL that opens the dashboard's page with `key` (what `marvel up --dashboard` and `marvel dashboard`
    print)."""
    return f"http://{host_name(host)}:{port}/login?key={key}"


def session_of(key: str) -> str:
    """The session cookie's value for a key: an HMAC of it (the key itself never goes into a cookie)."""
    return hmac.new(key.encode(), b"marvel-dashboard session", hashlib.sha256).hexdigest()


def page_token_of(key: str) -> str:
    """The page token for a key: another HMAC of it (neither the key nor the cookie)."""
    return hmac.new(key.encode(), b"marvel-dashboard page", hashlib.sha256).hexdigest()


def allowed_hosts(bound: str, port: int, extra: Iterable[str] = ()) -> frozenset[str]:
    """The `Host` header values a dashboard bound to `bound:port` answers (lower case)."""
    names = set(LOOPBACK_NAMES) | {host_name(h) for h in extra}
    if bound not in WILDCARDS:
        names.add(host_name(bound))
    return frozenset(f"{n.lower()}:{port}" for n in names)


class Guard:
    """The dashboard's request checks, its key and session, and its refusal counters.

    Attributes:
        key: The run's key (`GET /login?key=`).
        session: The session cookie's value.
        hosts: Accepted `Host` values (empty until the port is known: everything is refused).
        refused: Refusals by reason.
    """

    def __init__(self, key: str, hosts: frozenset[str] = frozenset(), refused: Rejections | None = None,
                 log: logging.Logger | None = None) -> None:
        self.key = key
        self.session = session_of(key)
        self.page_token = page_token_of(key)
        self.hosts = hosts
        self.port = 0
        self.refused = refused if refused is not None else Rejections()
        self.counts: dict[str, int] = {}
        self.log = log or logging.getLogger("dashboard")
        self._logged: dict[str, float] = {}
        self._quiet: dict[str, int] = {}

    def bind(self, bound: str, port: int, extra: Iterable[str] = ()) -> None:
        """Accept the `Host` names of `bound:port` (once the server's port is known)."""
        self.port = port
        self.hosts = allowed_hosts(bound, port, extra)

    @property
    def cookie_name(self) -> str:
        """The session cookie's name, one per port (a browser sends a host's cookies to all its ports)."""
        return f"marvel_dashboard_{self.port}"

    def check(self, host: str | None, origin: str | None, fetch_site: str | None,
              need_origin: bool = False) -> tuple[int, str] | None:
        """None if a request with these headers may go on, else (HTTP status, reason)."""
        if host is None or host.lower() not in self.hosts:
            return 421, "host"
        if origin is None:
            if need_origin:
                return 403, "no origin"
        elif origin.lower() != f"http://{host.lower()}":
            return 403, "origin"
        if fetch_site is not None and fetch_site.lower() not in ("same-origin", "none"):
            return 403, "fetch site"
        return None

    def key_ok(self, key: str | None) -> bool:
        """The run's key (compared in constant time)."""
        return key is not None and hmac.compare_digest(key.encode(), self.key.encode())

    def session_ok(self, cookies: dict[str, str]) -> bool:
        """The request carries this dashboard's session cookie (compared in constant time)."""
        value = cookies.get(self.cookie_name)
        return value is not None and hmac.compare_digest(value.encode(), self.session.encode())

    def page_token_ok(self, value: str | None) -> bool:
        """The page token (from `X-Marvel-Page`, or a `t.` WebSocket subprotocol), compared in constant time."""
        return value is not None and hmac.compare_digest(value.encode(), self.page_token.encode())

    @staticmethod
    def ws_token(protocols: str | None) -> str | None:
        """The page token among the subprotocols a WebSocket offers (`Sec-WebSocket-Protocol`), if any."""
        offered = [p.strip() for p in (protocols or "").split(",")]
        return next((p[2:] for p in offered if p.startswith("t.")), None)

    def refuse(self, reason: str, what: str) -> None:
        """Count a refusal and log it (one line; at most one a second per reason, the rest counted)."""
        self.refused.add(f"http {reason}")
        self.counts[reason] = self.counts.get(reason, 0) + 1
        now = time.monotonic()
        if now - self._logged.get(reason, -LOG_EVERY_S) < LOG_EVERY_S:
            self._quiet[reason] = self._quiet.get(reason, 0) + 1
            return
        quiet = self._quiet.pop(reason, 0)
        self._logged[reason] = now
        self.log.warning("refused (%s): %s%s", reason, what, f" (+{quiet} more not logged)" if quiet else "")
