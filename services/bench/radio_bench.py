"""Radio-bridge timings over repeated missions with four virtual Crazyflies (cflib `udp://` links).

Each trial: `marvel up --bridge crazyflie` on a generated map; at 20 % coverage cf2's link is dropped (the time
until a subscriber receives cf2's `lost` state is the link-loss latency), the link comes back after 2 s (the
bridge resumes cf2: hover policy); at 50 % coverage an e-stop is published and the time until each virtual
Crazyflie has the e-stop packet is the e-stop latency. Also the bridge's connect time (from its log).

    python -m services.bench.radio_bench --trials 10 --out deploy/results/radio

With `--link`, each trial is instead a mission without faults, run to its end (99 % coverage), and the figure is
each drone's link latency: the round trip of cflib's own latency pings (an echo on CRTP LINKCTRL channel 0 every
0.1 s) as the bridge times them, p50 / p95 per drone and over all of them, from the mission reports' samples
(link_latency.json / .md):

    python -m services.bench.radio_bench --link --trials 3 --out deploy/results/radio
"""

from __future__ import annotations

import argparse
import json
import os
import re
import time
from pathlib import Path
from typing import TypedDict

import numpy as np

from services.bench.radio_mission import start_radio_mission, wait_for


class Trial(TypedDict):
    """Timings of one mission [s] (one row of radio_bench.json)."""

    trial: int
    lost_latency_s: float
    resume_latency_s: float
    estop_latency_s: dict[str, float]
    estop_max_s: float
    connect_s: float | None
    coverage_at_estop: float


def trial(out: Path, map_spec: str, k: int) -> Trial:
    """One mission; returns its timings [s]."""
    m = start_radio_mission(out, map_spec=map_spec, mission=f"radiobench{k}", extra=("--max-time", "200"))
    try:
        m.connect()
        wait_for(lambda: m.watch.coverage > 0.2, 120, "20 % coverage", m.proc)
        victim = m.fleet.by_name("cf2")
        t_drop = time.monotonic()
        victim.drop_link(True)
        lost_s = m.watch.wait_first("cf2", "lost", t_drop, 10, "cf2 lost", m.proc) - t_drop
        time.sleep(max(0.0, t_drop + 2.0 - time.monotonic()))
        t_back = time.monotonic()
        victim.drop_link(False)
        back_s = m.watch.wait_first("cf2", "flying", t_back, 10, "cf2 back", m.proc) - t_back
        wait_for(lambda: m.watch.coverage > 0.5, 120, "50 % coverage", m.proc)
        t0 = m.estop("radio bench")
        wait_for(lambda: all(any(e.kind == "estop" and e.t_s >= t0 for e in v.events()) for v in m.fleet), 5,
                 "e-stop everywhere")
        estop = {v.name: min(e.t_s for e in v.events() if e.kind == "estop" and e.t_s >= t0) - t0 for v in m.fleet}
    finally:
        m.close()
    log = (m.run_dir / "logs" / "bridge-crazyflie.log").read_text()
    found = re.search(r"connected \d+ drones in ([0-9.]+) s", log)
    return {"trial": k, "lost_latency_s": lost_s, "resume_latency_s": back_s, "estop_latency_s": estop,
            "estop_max_s": max(estop.values()), "connect_s": float(found.group(1)) if found else None,
            "coverage_at_estop": m.watch.coverage}


class LinkTrial(TypedDict):
    """One fault-free mission's link figures (one row of link_latency.json)."""

    trial: int
    coverage: float
    duration_s: float
    link: dict[str, dict[str, float | int | None]]
    """The report's per-drone link figures (`MissionView.link_summary`)."""
    rtt_ms: dict[str, list[float]]
    """Every ping round trip per drone [ms]."""


def link_trial(out: Path, map_spec: str, k: int) -> LinkTrial:
    """One mission without faults, to its end; returns its report's link figures and round trips."""
    m = start_radio_mission(out, map_spec=map_spec, mission=f"radiolink{k}", extra=("--max-time", "200"))
    try:
        m.connect()
        m.proc.wait(240)
    finally:
        m.close()
    rep = json.loads((m.run_dir / "report.json").read_text())
    return {"trial": k, "coverage": rep["coverage"], "duration_s": rep["duration_s"], "link": rep["link"],
            "rtt_ms": rep["samples"]["link_rtt_ms"]}


def link_main(trials: int, map_spec: str, out: Path, work: Path) -> int:
    """Run the fault-free missions and write link_latency.json / .md."""
    rows: list[LinkTrial] = []
    t_start, load_start = time.monotonic(), os.getloadavg()[0]
    for k in range(trials):
        r = link_trial(work / f"link{k}", map_spec, k)
        rows.append(r)
        print(f"trial {k}: coverage {100 * r['coverage']:.1f} % in {r['duration_s']:.1f} s; " + ", ".join(
            f"{a} p50 {_f(f['latency_ms_p50'])} / p95 {_f(f['latency_ms_p95'])} ms" for a, f in r["link"].items()),
            flush=True)
        (out / "link_latency.json").write_text(json.dumps(rows, indent=1))
    wall_s, load_end = time.monotonic() - t_start, os.getloadavg()[0]
    names = sorted({a for r in rows for a in r["rtt_ms"]})
    pooled = {a: np.array([v for r in rows for v in r["rtt_ms"].get(a, [])]) for a in names}
    every = np.concatenate([v for v in pooled.values() if v.size]) if names else np.zeros(0)
    tel = {a: [float(hz) for r in rows
               if isinstance(hz := r["link"].get(a, {}).get("telemetry_hz_median"), (int, float))] for a in names}
    lines = ["# Radio link latency (virtual Crazyflies over cflib udp://)", "",
             (f"{len(rows)} missions on {map_spec}, 4 drones, no faults, each to 99 % coverage; the round trip of "
              "cflib 0.1.34's own latency ping (an echo on CRTP LINKCTRL channel 0, every 0.1 s per drone), timed "
              f"by the bridge; {wall_s:.0f} s wall time on {os.cpu_count()} CPUs, load average {load_start:.1f} "
              f"at the start, {load_end:.1f} at the end"), "",
             "| drone | pings | p50 ms | p95 ms | max ms | telemetry packets/s (median) |",
             "|---|---:|---:|---:|---:|---:|"]
    for a in names:
        v = pooled[a]
        lines.append(f"| {a} | {v.size} | {_pct(v, 50)} | {_pct(v, 95)} | {_f(v.max() if v.size else None)} | "
                     f"{_f(float(np.median(tel[a])) if tel[a] else None)} |")
    lines += [(f"| all | {every.size} | {_pct(every, 50)} | {_pct(every, 95)} | "
               f"{_f(every.max() if every.size else None)} | |"), "",
              ("Loopback, one process serving the four virtual Crazyflies: this is the bridge's and cflib's own "
               "share of the latency (threads, GIL, scheduling), not a radio's; a Crazyradio adds its air time "
               "and retries."), ""]
    (out / "link_latency.md").write_text("\n".join(lines))
    print("\n".join(lines))
    return 0


def _pct(v: np.ndarray, q: float) -> str:
    return _f(float(np.percentile(v, q)) if v.size else None)


def _f(v: object) -> str:
    return f"{float(v):.1f}" if isinstance(v, (int, float, np.floating)) else "n/a"


def main(argv: list[str] | None = None) -> int:
    """Run the trials and write radio_bench.json / .md (with `--link`: link_latency.json / .md)."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--trials", type=int, default=10)
    p.add_argument("--map", default="generated:0")
    p.add_argument("--out", default="deploy/results/radio")
    p.add_argument("--work", default="runs/radio_bench", help="folder for the missions' logs")
    p.add_argument("--link", action="store_true", help="link latency of fault-free missions instead")
    args = p.parse_args(argv)
    out, work = Path(args.out), Path(args.work)
    out.mkdir(parents=True, exist_ok=True)
    if args.link:
        return link_main(args.trials, args.map, out, work)
    rows: list[Trial] = []
    t_start = time.monotonic()
    for k in range(args.trials):
        r = trial(work / f"trial{k}", args.map, k)
        rows.append(r)
        print(f"trial {k}: lost after {1e3 * r['lost_latency_s']:.0f} ms, resumed after "
              f"{1e3 * r['resume_latency_s']:.0f} ms, e-stop max {1e3 * r['estop_max_s']:.1f} ms, "
              f"connect {r['connect_s']} s", flush=True)
        (out / "radio_bench.json").write_text(json.dumps(rows, indent=1))
    lost = np.array([r["lost_latency_s"] for r in rows]) * 1e3
    estop = np.array([v for r in rows for v in r["estop_latency_s"].values()]) * 1e3
    conn = np.array([r["connect_s"] for r in rows if r["connect_s"] is not None])
    lines = ["# Radio bridge timings (virtual Crazyflies over cflib udp://)", "",
             (f"{len(rows)} missions on {args.map}, 4 drones, telemetry timeout 1.0 s, log period 50 ms; "
              f"{time.monotonic() - t_start:.0f} s wall time on {os.cpu_count()} CPUs"), "",
             (f"* link loss -> `lost` state at a subscriber: p50 {np.percentile(lost, 50):.0f} ms, max "
              f"{lost.max():.0f} ms (target <= 1500 ms)"),
             (f"* e-stop command -> packet at the virtual Crazyflie ({estop.size} drone-stops): p50 "
              f"{np.percentile(estop, 50):.1f} ms, p95 {np.percentile(estop, 95):.1f} ms, max {estop.max():.1f} ms "
              f"(target <= 100 ms)"),
             f"* bridge connect (4 links in parallel, cold TOC cache: each mission its own folder): p50 "
             f"{np.percentile(conn, 50):.2f} s, max {conn.max():.2f} s" if conn.size else "* connect: n/a", ""]
    (out / "radio_bench.md").write_text("\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
