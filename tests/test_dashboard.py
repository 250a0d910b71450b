"""The live dashboard in a real browser: Debian's chromium, headless, driven by Playwright, on one simulated mission
(`marvel up --dashboard`, shared by the tests of this file, in this order):

1. a page from another origin (a second loopback port, and a DNS-rebinding name) cannot command the fleet nor
   read the dashboard, even in the browser where the operator is logged in; neither can direct requests with a
   forged Host or Origin, the wrong content type, an unknown route or the wrong key: every attempt is refused
   with its status and no e-stop or land-all reaches the bus;
2. a page whose dashboard server is gone says so across the whole page, greys its tables, and says at once that
   an e-stop it cannot deliver was NOT DELIVERED (a standalone `marvel dashboard`, its own key, then killed);
3. the page's drone markers move, its coverage rises, and its emergency-stop button (after the page's
   confirmation) stops every drone: each bridge reports `estop`, and the page shows the server's confirmation.

Run with `-s` for the figures (attempts and deliveries per path)."""

from __future__ import annotations

import http.client
import http.server
import os
import re
import shutil
import signal
import threading
import time
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from helpers import await_for, client, spawn, start_up, stop

from services.bench.procs import group_pids
from shared.bus.streams import Streams
from shared.bus.zenoh_bus import Bus, free_tcp_endpoint

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
EVIL = "evil.example"  # resolved to 127.0.0.1 by the browser: a DNS-rebinding attacker's name
URL_LINE = re.compile(r"dashboard: (http://127\.0\.0\.1:(\d+)/login\?key=([A-Za-z0-9_-]+))")
WS_HEADERS = {"Upgrade": "websocket", "Connection": "Upgrade", "Sec-WebSocket-Key": "dGhlIHNhbXBsZSBub25jZQ==",
              "Sec-WebSocket-Version": "13"}

ATTACKER_PAGE = """<!doctype html><html><head><meta charset="utf-8"><title>not the dashboard</title></head><body>
<script>
window.attack = async (base) => {  // what a page of another origin tries against the dashboard at `base`
  const out = [], body = JSON.stringify({ confirm: true });
  const tries = [];
  for (const route of ["estop", "land"])
    for (const [ctype, mode] of [["text/plain", "no-cors"], ["text/plain", "cors"], ["application/json", "no-cors"],
                                 ["application/json", "cors"]])
      tries.push([`POST /api/${route} ${ctype} ${mode}`, () => fetch(`${base}/api/${route}`,
        { method: "POST", mode, credentials: "include", headers: { "content-type": ctype }, body })]);
  tries.push(["GET / cors (read the page)", () => fetch(`${base}/`, { mode: "cors", credentials: "include" })]);
  tries.push(["GET / no-cors", () => fetch(`${base}/`, { mode: "no-cors", credentials: "include" })]);
  for (const [name, run] of tries) {
    try {
      const r = await run();
      let read = ""; try { read = await r.text(); } catch (e) { read = ""; }
      out.push({ name, outcome: `${r.type} ${r.status}`, read });
    } catch (e) { out.push({ name, outcome: `failed: ${e.message}`, read: "" }); }
  }
  out.push(await new Promise((resolve) => {
    let read = "";
    const ws = new WebSocket(base.replace("http:", "ws:") + "/ws");
    ws.onopen = () => { read += "[open]"; };
    ws.onmessage = (ev) => { read += ev.data; };
    ws.onclose = (ev) => resolve({ name: "WebSocket /ws", outcome: `closed ${ev.code}`, read });
    setTimeout(() => resolve({ name: "WebSocket /ws", outcome: "no answer", read }), 5000);
  }));
  out.push(await new Promise((resolve) => {
    const f = document.createElement("iframe");
    f.src = `${base}/`;
    f.onload = () => {
      let read = ""; try { read = f.contentDocument.body.innerText; } catch (e) { read = ""; }
      resolve({ name: "iframe / (frame the page)", outcome: "loaded, cross-origin", read });
    };
    document.body.appendChild(f);
    setTimeout(() => resolve({ name: "iframe / (frame the page)", outcome: "no answer", read: "" }), 5000);
  }));
  return out;
};
</script></body></html>"""


@dataclass
class Mission:
    """The shared mission: `marvel up --dashboard`, and what a bus subscriber of the test saw."""

    proc: Any
    endpoint: str
    port: int
    url: str
    key: str
    out: Path
    bus: Bus
    modes: dict[str, str] = field(default_factory=dict)
    commands: list[str] = field(default_factory=list)  # every EStop / LandAll seen on the bus
    rejected: dict[str, int] = field(default_factory=dict)  # last heartbeat `rejected` by sender


def _wait_http(url: str, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            with urllib.request.urlopen(url, timeout=2) as r:
                if r.status == 200:
                    return
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.3)


def _url_in(log: Path, timeout_s: float) -> re.Match[str]:
    deadline = time.monotonic() + timeout_s
    while True:
        m = URL_LINE.search(log.read_text(errors="replace")) if log.exists() else None
        if m is not None:
            return m
        assert time.monotonic() < deadline, f"no dashboard URL with a key in {log}"
        time.sleep(0.2)


def _request(port: int, method: str, path: str, headers: dict[str, str] | None = None,
             body: bytes | None = None) -> int:
    """The status of one raw request to the dashboard (headers exactly as given: Host included)."""
    c = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    try:
        c.request(method, path, body=body, headers={"Host": f"127.0.0.1:{port}", **(headers or {})})
        r = c.getresponse()
        r.read(0)
        return r.status
    finally:
        c.close()


@pytest.fixture(scope="module")
def mission(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Mission]:
    tmp = tmp_path_factory.mktemp("dash")
    port = int(free_tcp_endpoint().rsplit(":", 1)[1])
    proc, ep = start_up(tmp, "dash", 4, "generated:3", "--speed", "5", "--max-time", "240", "--dashboard",
                        "--dashboard-port", str(port))
    try:
        m = _url_in(tmp / "up.log", 60)
        assert int(m.group(2)) == port
        _wait_http(f"http://127.0.0.1:{port}/static/dashboard.css", 90)
        mi = Mission(proc, ep, port, m.group(1), m.group(3), tmp, client(ep, "dash"))
        mi.bus.subscribe(Streams.STATE, lambda s, _k: mi.modes.__setitem__(s.agent, s.mode))
        mi.bus.subscribe(Streams.ESTOP, lambda e, _k: mi.commands.append(f"EStop from {e.hdr.sender}"))
        mi.bus.subscribe(Streams.LAND_ALL, lambda e, _k: mi.commands.append(f"LandAll from {e.hdr.sender}"))
        mi.bus.subscribe(Streams.HEARTBEAT, lambda h, _k: mi.rejected.__setitem__(h.hdr.sender, h.rejected))
        yield mi
        mi.bus.close()
    finally:
        stop([proc])


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    from playwright.sync_api import sync_playwright

    assert Path(CHROMIUM).exists(), "the browser test needs Debian's chromium (.ci/run installs it)"
    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, headless=True,
                               args=["--no-sandbox", f"--host-resolver-rules=MAP {EVIL} 127.0.0.1"])
        yield b
        b.close()


def _open_dashboard(browser: Any, url: str) -> tuple[Any, Any, list[str]]:
    """A new browser context logged in to the dashboard at `url` (its login URL), its page and its script errors,
    once the page shows every drone."""
    ctx = browser.new_context(viewport={"width": 1400, "height": 950})
    page = ctx.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(url)
    page.wait_for_function("() => Object.keys(window.marvelDash.drones).length == 4 && window.marvelDash.connected",
                           timeout=120_000)
    return ctx, page, errors


def _serve(html: str, cookies: list[str]) -> tuple[http.server.ThreadingHTTPServer, int]:
    """A tiny web server on another loopback port, in a thread, serving `html` at every path and keeping the
    `Cookie` headers browsers send it."""
    page = html.encode()

    class Handler(http.server.BaseHTTPRequestHandler):
        def do_GET(self) -> None:
            cookies.append(self.headers.get("Cookie") or "")
            self.send_response(200)
            self.send_header("Content-Type", "text/html; charset=utf-8")
            self.send_header("Content-Length", str(len(page)))
            self.end_headers()
            self.wfile.write(page)

        def log_message(self, *_args: Any) -> None:
            pass

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return server, int(server.server_address[1])


def _refused_total(page: Any) -> int:
    return int(page.evaluate("Object.values(window.marvelDash.refused || {}).reduce((a, b) => a + b, 0)"))


@pytest.mark.timeout(300)
def test_that_no_page_of_another_origin_nor_a_forged_request_can_command_the_fleet_or_read_the_dashboard(
        mission: Mission, browser: Any) -> None:
    port, key = mission.port, mission.key
    own = f"http://127.0.0.1:{port}"
    # the operator's page, logged in with the printed URL: the key left the address bar for a strict HttpOnly
    # cookie, and neither the key nor the session ever goes over the WebSocket
    ctx = browser.new_context(viewport={"width": 1400, "height": 950})
    page = ctx.new_page()
    frames: list[str] = []
    page.on("websocket", lambda ws: ws.on("framereceived", lambda payload: frames.append(str(payload))))
    page.goto(mission.url)
    page.wait_for_function("() => Object.keys(window.marvelDash.drones).length == 4 && window.marvelDash.connected",
                           timeout=120_000)
    assert page.url == f"{own}/", page.url
    (cookie,) = ctx.cookies()
    assert cookie["httpOnly"] and cookie["sameSite"] == "Strict" and cookie["path"] == "/", cookie
    assert key not in cookie["value"]
    token = page.evaluate("sessionStorage.getItem('marvel-dashboard-page')")  # the page token: this tab's only
    assert len(token) == 64 and token not in (key, cookie["value"])
    assert frames and not any(s in f for f in frames for s in (key, cookie["value"], token)), \
        "a secret went over the socket"
    assert page.evaluate("document.cookie") == ""  # the page's script cannot read its session
    # the key is in no process's argv (world-readable) and not in the dashboard's log, only where the launcher
    # printed it
    argvs = []
    for pid in group_pids(mission.proc.pid):
        try:
            argvs.append((Path("/proc") / str(pid) / "cmdline").read_bytes())
        except OSError:
            continue
    assert len(argvs) >= 8 and not any(key.encode() in a for a in argvs)
    assert key not in (mission.out / "latest" / "logs" / "dashboard.log").read_text()
    refused_before = _refused_total(page)

    # Test: a page of another loopback origin, in the browser where the operator is logged in (the cookie would
    # go with its requests: another port of the same host is the same *site*)
    stolen: list[str] = []
    server, attacker_port = _serve(ATTACKER_PAGE, stolen)
    seen: list[tuple[str, str, int]] = []  # what the browser's network saw (no-cors answers included)
    evil = ctx.new_page()
    evil.on("response", lambda r: seen.append((r.request.method, r.url, r.status)))
    evil.goto(f"http://127.0.0.1:{attacker_port}/")
    cross = evil.evaluate("(base) => window.attack(base)", own)
    # DNS rebinding: the attacker's name now resolves to 127.0.0.1, so its page is "same-origin" with the
    # dashboard's port; the Host header gives it away
    rebound = ctx.new_page()
    first = rebound.goto(f"http://{EVIL}:{port}/")
    assert first is not None
    rebind = [{"name": f"GET http://{EVIL}:{port}/", "outcome": str(first.status), "read": ""}]
    rebind += rebound.evaluate("""async () => {
      const out = [];
      for (const route of ["estop", "land"]) {
        const r = await fetch(`/api/${route}`, { method: "POST", headers: { "content-type": "application/json" },
                                                 body: JSON.stringify({ confirm: true }) });
        out.push({ name: `POST /api/${route} application/json same-origin`, outcome: String(r.status),
                   read: await r.text() });
      }
      out.push(await new Promise((resolve) => {
        const ws = new WebSocket(`ws://${location.host}/ws`); let read = "";
        ws.onopen = () => { read += "[open]"; };
        ws.onmessage = (ev) => { read += ev.data; };
        ws.onclose = (ev) => resolve({ name: "WebSocket /ws", outcome: `closed ${ev.code}`, read });
      }));
      return out;
    }""")
    server.shutdown()
    browser_attempts = len(cross) + len(rebind)
    # Test: direct requests (not a browser), with the operator's own session cookie where it matters
    session = f"{cookie['name']}={cookie['value']}"
    good = {"Origin": own, "Content-Type": "application/json", "Cookie": session, "X-Marvel-Page": token}
    ws_good = {**WS_HEADERS, "Origin": own, "Cookie": session, "Sec-WebSocket-Protocol": f"marvel-dashboard, t.{token}"}
    # the attacker's server got the dashboard's cookie (a browser sends a host's cookies to all its ports), not
    # the page token
    assert any(session in c for c in stolen), stolen
    thief = {"Origin": own, "Content-Type": "application/json", "Cookie": session}
    body = b'{"confirm": true}'
    direct = [
        ("GET / Host: evil.example", 421, "GET", "/", {"Host": EVIL, "Cookie": session}, None),
        (f"GET / Host: {EVIL}:{port}", 421, "GET", "/", {"Host": f"{EVIL}:{port}", "Cookie": session}, None),
        ("POST /api/estop Host+Origin evil", 421, "POST", "/api/estop",
         {**good, "Host": f"{EVIL}:{port}", "Origin": f"http://{EVIL}:{port}"}, body),
        ("POST /api/estop bogus Origin", 403, "POST", "/api/estop", {**good, "Origin": "http://127.0.0.1:1"}, body),
        ("POST /api/land Origin localhost", 403, "POST", "/api/land", {**good, "Origin": f"http://localhost:{port}"},
         body),
        ("POST /api/estop Origin null", 403, "POST", "/api/estop", {**good, "Origin": "null"}, body),
        ("POST /api/estop no Origin", 403, "POST", "/api/estop", {k: v for k, v in good.items() if k != "Origin"},
         body),
        ("POST /api/estop Sec-Fetch-Site cross-site", 403, "POST", "/api/estop",
         {**good, "Sec-Fetch-Site": "cross-site"}, body),
        ("POST /api/estop text/plain", 415, "POST", "/api/estop", {**good, "Content-Type": "text/plain"}, body),
        ("POST /api/land form", 415, "POST", "/api/land",
         {**good, "Content-Type": "application/x-www-form-urlencoded"}, b"confirm=true"),
        ("POST /api/estop no cookie", 403, "POST", "/api/estop", {"Origin": own, "Content-Type": "application/json"},
         body),
        ("POST /api/land wrong cookie", 403, "POST", "/api/land", {**good, "Cookie": f"{cookie['name']}=x"}, body),
        ("POST /api/estop cookie = key", 403, "POST", "/api/estop", {**good, "Cookie": f"{cookie['name']}={key}"},
         body),
        ("POST /api/estop stolen cookie, forged Origin", 403, "POST", "/api/estop", thief, body),
        ("POST /api/land stolen cookie, forged Origin", 403, "POST", "/api/land", thief, body),
        ("POST /api/estop wrong page token", 403, "POST", "/api/estop", {**thief, "X-Marvel-Page": "0" * 64}, body),
        ("POST /api/estop page token, no cookie", 403, "POST", "/api/estop",
         {**good, "Cookie": "other=1"}, body),
        ("WS /ws stolen cookie, forged Origin", 403, "GET", "/ws",
         {**ws_good, "Sec-WebSocket-Protocol": "marvel-dashboard"}, None),
        ("WS /ws wrong page token", 403, "GET", "/ws", {**ws_good, "Sec-WebSocket-Protocol": "t." + "0" * 64}, None),
        ("POST /api/estop not confirmed", 400, "POST", "/api/estop", good, b'{"confirm": false}'),
        ("POST /api/foo", 404, "POST", "/api/foo", good, body),
        ("POST /api/land/", 404, "POST", "/api/land/", good, body),
        ("POST /api/estop/x", 404, "POST", "/api/estop/x", good, body),
        ("GET /api/estop", 405, "GET", "/api/estop", {"Cookie": session}, None),
        ("PUT /api/land", 405, "PUT", "/api/land", good, body),
        ("OPTIONS /api/estop preflight", 403, "OPTIONS", "/api/estop",
         {"Origin": "http://127.0.0.1:1", "Access-Control-Request-Method": "POST"}, None),
        ("GET /login wrong key", 403, "GET", "/login?key=" + "A" * len(key), None, None),
        ("GET /login no key", 403, "GET", "/login", None, None),
        ("GET / no cookie", 401, "GET", "/", None, None),
        ("GET /static/../access.py", 404, "GET", "/static/../access.py", None, None),
        ("WS /ws the page's own credentials (control)", 101, "GET", "/ws", ws_good, None),
        ("WS /ws bogus Origin", 403, "GET", "/ws", {**ws_good, "Origin": "http://127.0.0.1:1"}, None),
        ("WS /ws no Origin", 403, "GET", "/ws", {k: v for k, v in ws_good.items() if k != "Origin"}, None),
        ("WS /ws no cookie", 403, "GET", "/ws", {k: v for k, v in ws_good.items() if k != "Cookie"}, None),
        ("WS /ws Host evil", 403, "GET", "/ws", {**ws_good, "Host": f"{EVIL}:{port}", "Origin": f"http://{EVIL}:{port}"},
         None),
    ]
    statuses = [(name, want, _request(port, method, path, headers, data))
                for name, want, method, path, headers, data in direct]
    time.sleep(1.5)  # anything delivered has reached the bus and the bridges by now
    page.wait_for_function(f"() => Object.values(window.marvelDash.refused || {{}}).reduce((a, b) => a + b, 0) >= "
                           f"{refused_before + browser_attempts + len(direct)}", timeout=10_000)
    refused = page.evaluate("window.marvelDash.refused")
    on_page = page.evaluate("window.marvelDash.commands")
    for r in cross + rebind:
        print(f"  browser  {r['name']:<45} {r['outcome']}")
    for method, url, status in seen:
        if f":{port}/" in url:
            print(f"  network  {method} {url.replace(own, ''):<37} {status}")
    for name, want, got in statuses:
        print(f"  direct   {name:<45} {got} (want {want})")
    print(f"cross-origin page: {len(cross)} attempts, rebinding page: {len(rebind)}, direct: {len(direct)}; "
          f"deliveries on the bus: {len(mission.commands)}; refused by the dashboard: "
          f"{_refused_total(page) - refused_before} {refused}; dashboard heartbeat rejected "
          f"{mission.rejected.get('operator-dashboard')}")
    page.screenshot(path=str(mission.out / "dashboard-attacked.png"))
    ctx.close()
    # Assert: nothing delivered, nothing read, every attempt refused with its status
    assert mission.commands == [] and on_page == [], (mission.commands, on_page)
    assert len(mission.modes) == 4 and not set(mission.modes.values()) & {"estop", "landing", "landed"}, mission.modes
    for r in cross:
        assert "[open]" not in r["read"] and "marvel" not in r["read"] and key not in r["read"], r
        assert r["outcome"].startswith(("failed", "opaque 0", "closed 1006", "loaded, cross-origin")), r
    assert [r["outcome"] for r in rebind] == ["421", "421", "421", "closed 1006"], rebind
    assert all(status in (403, 421) for method, url, status in seen if f":{port}/" in url), seen
    assert [(n, got) for n, want, got in statuses if got != want] == []
    assert refused.get("origin", 0) >= 10 and refused.get("host", 0) >= 6 and refused.get("fetch site", 0) >= 2, \
        refused
    assert mission.proc.poll() is None


@pytest.mark.timeout(200)
def test_that_a_disconnected_page_says_so_greys_its_tables_and_reports_an_undeliverable_estop_at_once(
        mission: Mission, browser: Any) -> None:
    # a second dashboard of the same mission, standalone: its own key in the URL it prints
    port = int(free_tcp_endpoint().rsplit(":", 1)[1])
    log = mission.out / "dashboard2.log"
    proc = spawn("dashboard", "--connect", mission.endpoint, "--mission", "dash", "--port", str(port),
                 "--instance", "page2", log=log)
    try:
        m = _url_in(log, 60)
        assert m.group(3) != mission.key
        _wait_http(f"http://127.0.0.1:{port}/static/dashboard.css", 60)
        ctx, page, errors = _open_dashboard(browser, m.group(1))
        page.wait_for_selector("#drones tbody tr", timeout=10_000)
        assert page.is_hidden("#offline") and "disconnected" not in page.evaluate("document.body.className")
        # Test: the dashboard server is gone (killed)
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(10)
        t_kill = time.monotonic()
        page.wait_for_function("() => !window.marvelDash.connected", timeout=5_000)
        banner_s = time.monotonic() - t_kill
        banner = page.inner_text("#offline")
        look = page.evaluate("""() => { const t = getComputedStyle(document.querySelector('#drones'));
          return { opacity: Number(t.opacity), filter: t.filter,
                   state: getComputedStyle(document.querySelector('#state')).textDecorationLine }; }""")
        # Test: e-stop, confirmed in the page's dialog, then land-all
        page.on("dialog", lambda d: d.accept())
        t0 = time.monotonic()
        page.click("#estop")
        page.wait_for_selector("#cmdresult.fail", timeout=5_000)
        estop_s = time.monotonic() - t0
        estop_text = page.inner_text("#cmdresult")
        estop_ms = page.evaluate("window.marvelDash.lastCommand.tookMs")  # from the dialog's OK to the answer
        page.click("#land")
        page.wait_for_function("() => window.marvelDash.lastCommand && window.marvelDash.lastCommand.what == 'land'",
                               timeout=5_000)
        land_text = page.inner_text("#cmdresult")
        page.screenshot(path=str(mission.out / "dashboard-disconnected.png"))
        print(f"disconnected: banner after {banner_s:.2f} s: {banner!r}; table {look}; e-stop answer after "
              f"{estop_ms:.0f} ms in the page ({estop_s:.2f} s as the test saw it): {estop_text!r}; "
              f"land: {land_text!r}; deliveries on the bus: {len(mission.commands)}")
        ctx.close()
    finally:
        stop([proc])
    # Assert: the whole page says it is stale; the tables are greyed; both commands say NOT DELIVERED at once
    assert re.search(r"DISCONNECTED from the dashboard server since \d\d:\d\d:\d\d", banner), banner
    assert "stale" in banner and banner_s < 3.0
    assert look["opacity"] < 0.5 and "grayscale" in look["filter"] and look["state"] == "line-through", look
    assert "EMERGENCY STOP NOT DELIVERED" in estop_text and "cannot be reached" in estop_text, estop_text
    assert estop_ms < 1000 and estop_s < 5.0, (estop_ms, estop_s)
    assert "LAND ALL NOT DELIVERED" in land_text, land_text
    assert errors == []
    assert mission.commands == []


@pytest.mark.timeout(300)
def test_that_the_dashboard_shows_the_drones_moving_and_the_coverage_rising_and_its_estop_stops_every_drone(
        mission: Mission, browser: Any) -> None:
    ctx, page, errors = _open_dashboard(browser, mission.url)
    page.wait_for_function("() => window.marvelDash.coverage.length > 0 && "
                           "Object.values(window.marvelDash.drones).every(d => d.path_m > 1)",
                           timeout=120_000)  # every drone under way
    first = page.evaluate("window.marvelDash.drones")
    cov0 = page.evaluate("window.marvelDash.coverage.at(-1)[1]")
    page.wait_for_timeout(4000)
    page.check("#layers")
    page.wait_for_function("() => window.marvelDash.layers !== null", timeout=10_000)
    later = page.evaluate("window.marvelDash.drones")
    cov1 = page.evaluate("window.marvelDash.coverage.at(-1)[1]")
    ups = page.evaluate("window.marvelDash.updatesPerSecond()")
    moved = {a: ((later[a]["x"] - d["x"]) ** 2 + (later[a]["y"] - d["y"]) ** 2) ** 0.5 for a, d in first.items()}
    page.screenshot(path=str(mission.out / "dashboard.png"))  # the test's artifact
    print(f"page: {ups:.1f} updates/s; moved {moved}; coverage {cov0:.3f} -> {cov1:.3f}")
    # Assert: markers move, coverage rises, the page is updated several times a second, no script error
    assert sum(m > 0.5 for m in moved.values()) >= 3, moved
    assert cov1 > cov0
    assert ups >= 5.0
    assert errors == []
    # Test: the e-stop button, confirmed in the page's dialog
    page.on("dialog", lambda d: d.accept())
    page.click("#estop")
    deadline = time.monotonic() + 10
    while not (len(mission.modes) == 4 and set(mission.modes.values()) == {"estop"}):
        assert time.monotonic() < deadline, mission.modes
        time.sleep(0.05)
    page.wait_for_function("() => document.querySelectorAll('#drones tr.estop').length == 4", timeout=10_000)
    answer = page.inner_text("#cmdresult")
    page.screenshot(path=str(mission.out / "dashboard-estop.png"))
    ctx.close()
    print(f"e-stop from the page: {answer!r}; on the bus: {mission.commands}")
    assert "EMERGENCY STOP DELIVERED" in answer and "published EStop for mission dash" in answer, answer
    assert any(c.startswith("EStop from operator-dashboard") for c in mission.commands), mission.commands
    assert "emergency stop sent from the dashboard" in (mission.out / "latest" / "logs" / "dashboard.log").read_text()


@pytest.mark.timeout(240)
def test_that_a_replayed_mission_shows_its_map_and_drones_in_the_browser(browser: Any, tmp_path: Path,
                                                                       mission_mcap: Path) -> None:
    """A recorded mission replayed into a fresh router: a dashboard that joins it draws the map (the replay answers
    the map queries with the belief so far) and the drones, as for a live mission."""
    mcap = mission_mcap
    listen = free_tcp_endpoint()
    port = int(free_tcp_endpoint().rsplit(":", 1)[1])
    replay = spawn("replay", str(mcap), "--listen", listen, "--mission", "past", "--speed", "0.25",
                   log=tmp_path / "replay.log")
    watcher = client(listen, "past")
    deltas: list[int] = []
    watcher.subscribe(Streams.MAP_DELTA, lambda d, _k: deltas.append(d.rev))
    await_for(lambda: len(deltas) >= 10, 60, "replayed map deltas")  # the dashboard joins a replay under way
    watcher.close()
    dash = spawn("dashboard", "--connect", listen, "--mission", "past", "--port", str(port),
                 log=tmp_path / "dash.log")
    try:
        ctx, page, errors = _open_dashboard(browser, _url_in(tmp_path / "dash.log", 60).group(1))
        page.wait_for_function("() => window.marvelDash.map !== null", timeout=60_000)
        known = page.evaluate("(() => { const b = atob(window.marvelDash.map.belief); let n = 0;"  # free or wall
                              " for (let i = 0; i < b.length; i++) { const c = b.charCodeAt(i);"
                              " if (c === 255 || c === 1) n++; } return n; })()")
        size = page.evaluate("window.marvelDash.map.width * window.marvelDash.map.height")
        drones = page.evaluate("Object.keys(window.marvelDash.drones).sort()")
        print(f"replayed map: {known} of {size} cells known in the page, drones {drones}")
        assert drones == ["cf1", "cf2", "cf3", "cf4"] and known > 1000, (known, drones)
        assert not errors, errors
        ctx.close()
    finally:
        stop([dash, replay])
