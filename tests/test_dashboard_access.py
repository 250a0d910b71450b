"""The dashboard's request checks on their own (`services/dashboard/access.py`): which Host, Origin and
Sec-Fetch-Site values pass, the key, cookie and page token comparisons, the printed URL, and the refusal counters
and their rate-limited log. The same checks against the real server and a real browser: tests/test_dashboard.py."""

from __future__ import annotations

import logging

import pytest

from services.dashboard.access import (
    Guard,
    allowed_hosts,
    login_url,
    new_key,
    page_token_of,
    session_of,
)
from shared.msgs.codec import Rejections


def test_that_the_printed_url_names_the_login_route_with_the_key() -> None:
    key = new_key()
    assert len(key) >= 43 and key != new_key()
    assert login_url("127.0.0.1", 8050, key) == f"http://127.0.0.1:8050/login?key={key}"
    assert login_url("::1", 8050, "k") == "http://[::1]:8050/login?key=k"
    assert login_url("0.0.0.0", 8050, "k") == "http://127.0.0.1:8050/login?key=k"  # a wildcard: open it on loopback


def test_that_the_accepted_hosts_are_loopback_the_bound_address_and_the_allowed_names_on_the_port_only() -> None:
    assert allowed_hosts("127.0.0.1", 8050) == {"127.0.0.1:8050", "localhost:8050", "[::1]:8050"}
    assert allowed_hosts("0.0.0.0", 8050) == {"127.0.0.1:8050", "localhost:8050", "[::1]:8050"}
    assert "10.0.0.1:8050" in allowed_hosts("10.0.0.1", 8050)
    assert "base.local:8050" in allowed_hosts("0.0.0.0", 8050, ["Base.Local"])


@pytest.mark.parametrize(("host", "origin", "site", "need", "want"), [
    ("127.0.0.1:8050", None, None, False, None),  # an address typed in (GET)
    ("127.0.0.1:8050", "http://127.0.0.1:8050", "same-origin", True, None),  # the page's own request
    ("LOCALHOST:8050", "http://localhost:8050", None, True, None),
    ("[::1]:8050", "http://[::1]:8050", "none", False, None),
    (None, None, None, False, (421, "host")),  # HTTP/1.0, no Host
    ("evil.example:8050", "http://evil.example:8050", "same-origin", True, (421, "host")),  # DNS rebinding
    ("127.0.0.1:8051", None, None, False, (421, "host")),  # another port's name
    ("127.0.0.1", None, None, False, (421, "host")),
    ("127.0.0.1:8050", None, None, True, (403, "no origin")),  # a POST or WebSocket without Origin
    ("127.0.0.1:8050", "http://127.0.0.1:9999", None, True, (403, "origin")),  # another loopback port
    ("127.0.0.1:8050", "http://localhost:8050", None, True, (403, "origin")),  # another name of this server
    ("127.0.0.1:8050", "https://127.0.0.1:8050", None, True, (403, "origin")),
    ("127.0.0.1:8050", "null", None, True, (403, "origin")),  # a sandboxed frame or a file: page
    ("127.0.0.1:8050", None, "same-site", False, (403, "fetch site")),  # a no-cors GET from another port
    ("127.0.0.1:8050", None, "cross-site", False, (403, "fetch site")),
])
def test_that_only_requests_naming_this_server_from_its_own_origin_pass(
        host: str | None, origin: str | None, site: str | None, need: bool, want: tuple[int, str] | None) -> None:
    guard = Guard("k", allowed_hosts("127.0.0.1", 8050))
    assert guard.check(host, origin, site, need_origin=need) == want


def test_that_a_guard_without_a_port_refuses_everything() -> None:
    assert Guard("k").check("127.0.0.1:8050", None, None) == (421, "host")


def test_that_the_key_cookie_and_page_token_are_three_different_values_each_checked_exactly() -> None:
    key = new_key()
    guard = Guard(key)
    guard.bind("127.0.0.1", 8050)
    assert len({key, session_of(key), page_token_of(key)}) == 3
    assert guard.cookie_name == "marvel_dashboard_8050"
    assert guard.key_ok(key) and not guard.key_ok(key[:-1]) and not guard.key_ok(None) and not guard.key_ok("")
    assert guard.session_ok({"marvel_dashboard_8050": session_of(key)})
    assert not guard.session_ok({"marvel_dashboard_8051": session_of(key)})  # another dashboard's cookie
    assert not guard.session_ok({"marvel_dashboard_8050": key})
    assert not guard.session_ok({})
    assert guard.page_token_ok(page_token_of(key)) and not guard.page_token_ok(session_of(key))
    assert not guard.page_token_ok(None)
    assert Guard(key).session == session_of(key)  # a restarted dashboard accepts the pages it served
    assert Guard.ws_token(f"marvel-dashboard, t.{page_token_of(key)}") == page_token_of(key)
    assert Guard.ws_token("marvel-dashboard") is None and Guard.ws_token(None) is None


def test_that_refusals_are_counted_by_reason_and_logged_at_most_once_a_second_per_reason(
        caplog: pytest.LogCaptureFixture) -> None:
    counted = Rejections()
    guard = Guard("k", refused=counted, log=logging.getLogger("dashboard-test"))
    with caplog.at_level(logging.WARNING, logger="dashboard-test"):
        for i in range(50):
            guard.refuse("origin", f"POST /api/estop #{i}")
        guard.refuse("host", "GET /")
    assert guard.counts == {"origin": 50, "host": 1}
    assert counted.snapshot() == {"http origin": 50, "http host": 1}  # what the heartbeat's `rejected` adds up
    lines = [r.getMessage() for r in caplog.records]
    assert lines == ["refused (origin): POST /api/estop #0", "refused (host): GET /"], lines
