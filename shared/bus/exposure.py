"""Which endpoints expose a mission beyond this host. The bus has no TLS, authentication or access control yet, so
anyone who reaches an exposed port can publish goals, states or an e-stop: listening anywhere but on loopback
must be asked for explicitly (`--insecure`)."""

from __future__ import annotations

import ipaddress
import re
from collections.abc import Iterable

from shared.errors import SwarmError

_ENDPOINT = re.compile(r"^(?P<proto>[a-z0-9]+)/(?:\[(?P<v6>[^\]]+)\]|(?P<host>[^:/]+)):(?P<port>\d+)")


def is_exposed(endpoint: str) -> bool:
    """Whether a listen endpoint (`tcp/HOST:PORT`) is reachable from other hosts (anything but loopback)."""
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


def check_exposure(endpoints: Iterable[str], insecure: bool) -> list[str]:
    """The exposed endpoints among `endpoints` (to be logged as insecure).

    Raises:
        SwarmError: an endpoint is exposed and `insecure` was not given.
    """
    exposed = [e for e in endpoints if is_exposed(e)]
    if exposed and not insecure:
        raise SwarmError(f"listening on {', '.join(exposed)} would let any host that reaches it publish goals, "
                         "states and e-stops (no TLS or authentication yet): listen on 127.0.0.1 for one host, or "
                         "pass --insecure on a network you trust")
    return exposed
