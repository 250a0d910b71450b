"""Which endpoints expose a mission beyond this host. Without the secure profile (`--security DIR`, see
`shared.bus.security`) the bus has no TLS, authentication or access control, so anyone who reaches an exposed port
can publish goals, states or an e-stop: listening anywhere but on loopback must be asked for explicitly
(`--insecure`). A `tls/` endpoint of a secured router is not insecure: only holders of the CA's certificates join,
and the router's access-control list limits what each may write."""

from __future__ import annotations

import ipaddress
import re
from collections.abc import Iterable

from shared.errors import SwarmError

_ENDPOINT = re.compile(r"^(?P<proto>[a-z0-9]+)/(?:\[(?P<v6>[^\]]+)\]|(?P<host>[^:/]+)):(?P<port>\d+)")


def is_exposed(endpoint: str) -> bool:
    """Whether a listen endpoint (`tcp/HOST:PORT`) is reachable from other hosts (anything but loopback and a
    Unix-domain socket)."""
    if endpoint.strip().startswith("unixsock-stream/"):
        return False
    m = _ENDPOINT.match(endpoint.strip())
    if m is None:
        return True  # not understood: treat as exposed
    host = m.group("v6") or m.group("host") or ""
    if host == "localhost":
        return False
    try:
        return not ipaddress.ip_address(host).is_loopback
    except ValueError:
        return True  # a host name: it resolves to whatever it resolves to


def check_exposure(endpoints: Iterable[str], insecure: bool, secured: bool = False) -> list[str]:
    """The insecurely exposed endpoints among `endpoints` (to be logged as insecure).

    Args:
        endpoints: Listen endpoints.
        insecure: Exposure was asked for (`--insecure`).
        secured: The secure profile is on (mutual TLS, credentials, ACL): its `tls/` endpoints do not count.

    Raises:
        SwarmError: an endpoint is exposed and `insecure` was not given.
    """
    exposed = [e for e in endpoints if is_exposed(e) and not (secured and e.strip().startswith("tls/"))]
    if exposed and not insecure:
        raise SwarmError(f"listening on {', '.join(exposed)} would let any host that reaches it publish goals, "
                         "states and e-stops (no TLS or authentication): listen on 127.0.0.1 for one host, use the "
                         "secure profile (--security DIR, tls/ endpoints), or pass --insecure on a network you trust")
    return exposed


def open_to_local_users(endpoint: str) -> bool:
    """Whether any process of this host, of any user, can join a listen endpoint that is not exposed: a loopback
    TCP port (a Unix-domain socket in a private directory is this user's only, `shared.bus.local`)."""
    return not endpoint.strip().startswith(("unixsock-stream/", "tls/")) and not is_exposed(endpoint)
