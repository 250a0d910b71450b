"""The live dashboard in a real browser: Debian's chromium, headless, driven by Playwright. A simulated mission
with `marvel up --dashboard`; the page's drone markers move, its coverage rises, and its emergency-stop button
(after the page's confirmation) stops every drone: each bridge reports `estop`."""

from __future__ import annotations

import shutil
import time
import urllib.request
from pathlib import Path

import pytest
from test_services import client, start_up, stop

from shared.bus.streams import Streams
from shared.bus.zenoh_bus import free_tcp_endpoint

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"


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


@pytest.mark.timeout(300)
def test_that_the_dashboard_shows_the_drones_moving_and_the_coverage_rising_and_its_estop_stops_every_drone(
        tmp_path: Path) -> None:
    from playwright.sync_api import sync_playwright

    assert Path(CHROMIUM).exists(), "the browser test needs Debian's chromium (.ci/run installs it)"
    port = int(free_tcp_endpoint().rsplit(":", 1)[1])
    proc, ep = start_up(tmp_path, "dash", 4, "generated:3", "--speed", "5", "--max-time", "240", "--dashboard",
                        "--dashboard-port", str(port))
    try:
        url = f"http://127.0.0.1:{port}/"
        _wait_http(url, 90)
        bus = client(ep, "dash")
        modes: dict[str, str] = {}
        bus.subscribe(Streams.STATE, lambda m, _k: modes.__setitem__(m.agent, m.mode))
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=["--no-sandbox"])
            page = browser.new_page(viewport={"width": 1400, "height": 950})
            errors: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(url)
            page.wait_for_function("Object.keys(window.marvelDash.drones).length == 4 && "
                                   "window.marvelDash.coverage.length > 0 && "
                                   "Object.values(window.marvelDash.drones).every(d => d.path_m > 1)",
                                   timeout=120_000)  # every drone under way
            first = page.evaluate("window.marvelDash.drones")
            cov0 = page.evaluate("window.marvelDash.coverage.at(-1)[1]")
            page.wait_for_timeout(4000)
            page.check("#layers")
            page.wait_for_function("window.marvelDash.layers !== null", timeout=10_000)
            later = page.evaluate("window.marvelDash.drones")
            cov1 = page.evaluate("window.marvelDash.coverage.at(-1)[1]")
            ups = page.evaluate("window.marvelDash.updatesPerSecond()")
            moved = {a: ((later[a]["x"] - d["x"]) ** 2 + (later[a]["y"] - d["y"]) ** 2) ** 0.5
                     for a, d in first.items()}
            page.screenshot(path=str(tmp_path / "dashboard.png"))  # the test's artifact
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
            while not (len(modes) == 4 and set(modes.values()) == {"estop"}):
                assert time.monotonic() < deadline, modes
                time.sleep(0.05)
            page.wait_for_function("document.querySelectorAll('#drones tr.estop').length == 4", timeout=10_000)
            page.screenshot(path=str(tmp_path / "dashboard-estop.png"))
            browser.close()
        bus.close()
    finally:
        stop([proc])
    assert "emergency stop sent from the dashboard" in (tmp_path / "latest" / "logs" / "dashboard.log").read_text()
