"""The dashboard's cost: 8 drones at 5x, each mission run with and without the dashboard (a headless Debian
chromium page open on it through Playwright), alternating, same map and seed.

    python -m services.bench.dashboard_bench --maps generated:3 --pairs 2 --client browser
    python -m services.bench.dashboard_bench --maps generated:3 --pairs 2 --client ws

Figures: page updates per second (counted in the browser, or by the WebSocket client, over the mission), the
dashboard server's CPU (its process's user + system time over the mission's wall time, % of one core), and the
mission's decision loop (arrival state -> approved goal minus planning, `loop_ms` of the launcher's monitor) p99
with and without the dashboard. Targets: >= 10 updates/s, <= 25 % of a core, <= 2 ms added at p99. `--client
browser` opens the page in headless chromium on this machine (the browser's own drawing competes for the cores);
`--client ws` reads the same WebSocket feed from a small client in this process, the server's cost alone. Both
ask for the frontier and graph layers. The browser run also writes a screenshot mid-mission (`dashboard.png`).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
import urllib.request
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from services.bench.procs import child_with, cpu_seconds
from shared.bus.zenoh_bus import free_tcp_endpoint

PY = [sys.executable, "-m", "services.cli"]


@dataclass
class Mission:
    """One mission's figures."""

    map: str
    dashboard: bool
    coverage: float
    max_path_m: float
    wall_s: float
    loop_ms_p50: float | None
    loop_ms_p99: float | None
    page_updates_per_s: float | None = None
    page_frames: int | None = None
    server_cpu_pct: float | None = None


def run_mission(map_spec: str, out: Path, dashboard: bool, agents: int, speed: float,
                screenshot: Path | None, client: str = "browser") -> Mission:
    """One `marvel up` mission (with the dashboard and a browser on it, if asked)."""
    out.mkdir(parents=True, exist_ok=True)
    port = int(free_tcp_endpoint().rsplit(":", 1)[1])
    args = [*PY, "up", "--agents", str(agents), "--map", map_spec, "--speed", f"{speed:g}", "--no-monitor",
            "--out", str(out), "--max-time", "400", "--listen", free_tcp_endpoint(), "--mission", "db",
            *(["--dashboard", "--dashboard-port", str(port)] if dashboard else [])]
    t0 = time.monotonic()
    with (out / "up.log").open("wb") as log:
        proc = subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    fig: dict[str, float | int | None] = {}
    try:
        if dashboard:
            fig = _watch(proc, port, screenshot) if client == "browser" else _read_feed(proc, port)
        proc.wait(600)
    finally:
        if proc.poll() is None:
            proc.kill()
    wall = time.monotonic() - t0
    rep = json.loads((out / "latest" / "report.json").read_text())
    return Mission(map_spec, dashboard, float(rep["coverage"]), float(rep["max_path_m"]), wall,
                   rep.get("loop_ms_p50"), rep.get("loop_ms_p99"), **fig)  # type: ignore[arg-type]


def _server_up(proc: subprocess.Popen[bytes], port: int) -> int:
    """Wait for the dashboard to answer; its process id."""
    url = f"http://127.0.0.1:{port}/"
    deadline = time.monotonic() + 90
    while True:
        try:
            with urllib.request.urlopen(url, timeout=2):
                break
        except OSError:
            if time.monotonic() > deadline or proc.poll() is not None:
                raise
            time.sleep(0.3)
    server = child_with(proc.pid, "service dashboard")
    assert server is not None, "no dashboard process"
    return server


def _read_feed(proc: subprocess.Popen[bytes], port: int) -> dict[str, float | int | None]:
    """Read the dashboard's WebSocket feed for the whole mission (asking for the layers); count its frames and
    the server's CPU."""
    from websockets.exceptions import WebSocketException
    from websockets.sync.client import connect

    server = _server_up(proc, port)
    frames, t0, cpu0 = 0, time.monotonic(), cpu_seconds(server)
    cpu1, t1 = cpu0, t0
    with connect(f"ws://127.0.0.1:{port}/ws", max_size=None) as ws:
        ws.send(json.dumps({"layers": True}))
        while proc.poll() is None:
            try:
                json.loads(ws.recv(timeout=2.0))
                frames += 1
                cpu1, t1 = cpu_seconds(server), time.monotonic()
            except (TimeoutError, WebSocketException, OSError):
                break
    span = max(t1 - t0, 1e-9)
    return {"page_updates_per_s": frames / span, "page_frames": frames, "server_cpu_pct": 100.0 * (cpu1 - cpu0) / span}


def _watch(proc: subprocess.Popen[bytes], port: int, screenshot: Path | None) -> dict[str, float | int | None]:
    """Open the page in headless chromium for the whole mission (layers on); count its updates and the server's
    CPU."""
    from playwright.sync_api import sync_playwright

    url = f"http://127.0.0.1:{port}/"
    server = _server_up(proc, port)
    chromium = shutil.which("chromium") or "/usr/bin/chromium"
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=chromium, headless=True, args=["--no-sandbox"])
        page = browser.new_page(viewport={"width": 1400, "height": 950})
        page.goto(url)
        page.wait_for_function("window.marvelDash.frames > 0", timeout=60_000)
        page.check("#layers")
        cpu0, t0 = cpu_seconds(server), time.monotonic()
        frames0 = int(page.evaluate("window.marvelDash.frames"))
        shot_at = None
        cpu1, t1, frames1 = cpu0, t0, frames0
        while proc.poll() is None:
            page.wait_for_timeout(1000)
            try:
                cpu1, t1 = cpu_seconds(server), time.monotonic()
                frames1 = int(page.evaluate("window.marvelDash.frames"))
                cov = page.evaluate("window.marvelDash.coverage.length ? window.marvelDash.coverage.at(-1)[1] : 0")
            except (OSError, ValueError):
                break  # the dashboard ended with the mission
            if screenshot is not None and shot_at is None and cov > 0.5:
                page.screenshot(path=str(screenshot))
                shot_at = cov
        browser.close()
    span = max(t1 - t0, 1e-9)
    return {"page_updates_per_s": (frames1 - frames0) / span, "page_frames": frames1 - frames0,
            "server_cpu_pct": 100.0 * (cpu1 - cpu0) / span}


def main(argv: list[str] | None = None) -> int:
    """Run the pairs and write `dashboard.json` / `.md`."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--maps", default="generated:3", help="comma-separated map specs, one pair each")
    p.add_argument("--pairs", type=int, default=2, help="with/without pairs per map")
    p.add_argument("--agents", type=int, default=8)
    p.add_argument("--speed", type=float, default=5.0)
    p.add_argument("--client", choices=("browser", "ws"), default="browser",
                   help="who reads the dashboard: headless chromium here, or a WebSocket client in this process")
    p.add_argument("--work", default="/tmp/marvel-dashboard-bench")
    p.add_argument("--out", default="deploy/results/dashboard")
    a = p.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    runs: list[Mission] = []
    load_before = os.getloadavg()
    for spec in a.maps.split(","):
        for k in range(a.pairs):
            for dash in ((True, False) if k % 2 == 0 else (False, True)):
                first = dash and a.client == "browser" and not any(r.dashboard for r in runs)
                r = run_mission(spec, Path(a.work) / f"{spec.replace(':', '_')}-{k}-{int(dash)}", dash, a.agents,
                                a.speed, out / "dashboard.png" if first else None, a.client)
                runs.append(r)
                print(json.dumps(asdict(r)), flush=True)
    wall = time.monotonic() - t0
    with_d = [r for r in runs if r.dashboard]
    without = [r for r in runs if not r.dashboard]

    def mean(v: list[float | None]) -> float | None:
        x = [float(e) for e in v if e is not None]
        return float(np.mean(x)) if x else None

    res = {"runs": [asdict(r) for r in runs], "wall_time_s": wall, "cpus": os.cpu_count(),
           "load_before": load_before, "load_after": os.getloadavg(), "agents": a.agents, "speed": a.speed,
           "maps": a.maps, "page_updates_per_s_min": min((r.page_updates_per_s or 0.0) for r in with_d),
           "server_cpu_pct_max": max((r.server_cpu_pct or 0.0) for r in with_d),
           "loop_p99_with_ms": mean([r.loop_ms_p99 for r in with_d]),
           "loop_p99_without_ms": mean([r.loop_ms_p99 for r in without])}
    added = (res["loop_p99_with_ms"] - res["loop_p99_without_ms"]
             if res["loop_p99_with_ms"] is not None and res["loop_p99_without_ms"] is not None else None)
    res["loop_p99_added_ms"] = added
    res["client"] = a.client
    (out / f"dashboard_{a.client}.json").write_text(json.dumps(res, indent=1))

    def f(v: float | None, d: int = 1) -> str:
        return "-" if v is None else f"{v:.{d}f}"

    lines = [(f"# Dashboard cost, read by {'headless chromium' if a.client == 'browser' else 'a WebSocket client'}: "
              f"{a.agents} drones at {a.speed:g}x, {a.maps}, {a.pairs} with/without pairs"), "",
             (f"`python -m services.bench.dashboard_bench --maps {a.maps} --pairs {a.pairs} --agents {a.agents} "
             f"--speed {a.speed:g} --client {a.client}`"), "",
             (f"{wall:.0f} s wall time on {os.cpu_count()} CPUs; load average before {load_before[0]:.2f}, after "
             f"{os.getloadavg()[0]:.2f}."), "",
             (f"* page updates: at least {f(res['page_updates_per_s_min'])}/s over each mission, counted by the "
              f"{'browser' if a.client == 'browser' else 'client'} (target >= 10)"),
             f"* dashboard server CPU: at most {f(res['server_cpu_pct_max'])} % of one core (target <= 25 %)",
             (f"* decision loop p99: {f(res['loop_p99_with_ms'])} ms with the dashboard, "
             f"{f(res['loop_p99_without_ms'])} ms without: {f(added, 2)} ms added (target <= 2 ms)"), "",
             ("| map | dashboard | coverage | longest path [m] | wall [s] | loop p50 / p99 [ms] | page updates/s | "
             "server CPU [% core] |"), "|---|---|---|---|---|---|---|---|"]
    lines += [f"| {r.map} | {'yes' if r.dashboard else 'no'} | {r.coverage:.4f} | {r.max_path_m:.1f} | "
              f"{r.wall_s:.0f} | {f(r.loop_ms_p50)} / {f(r.loop_ms_p99)} | {f(r.page_updates_per_s)} | "
              f"{f(r.server_cpu_pct)} |" for r in runs]
    (out / f"dashboard_{a.client}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines[:10]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
