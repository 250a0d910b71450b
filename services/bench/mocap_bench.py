"""Motion capture to the drone: how long from a mocap frame to the external-pose packet at the Crazyflie.

    python -m services.bench.mocap_bench --agents 4 --hogs 2 --seconds 20     # loaded: two busy loops at nice 0
    python -m services.bench.mocap_bench --agents 4 --hogs 0 --seconds 20     # its baseline

A `marvel up --bridge crazyflie` mission (real processes) against virtual Crazyflies positioned only by a virtual
VRPN mocap of their true poses (`services.bench.radio_mission`, `mocap=True`). For every frame the mocap builds,
the time and each body's position (as the float32 the wire carries) are kept; every external pose a virtual
Crazyflie takes is matched to its frame by that position, so the latency is the whole path: VRPN over TCP, the
`motioncapture` client's own polling (100 Hz for VRPN), the bridge's feed, cflib's send queue and its udp link.
Both clocks are this process's `time.monotonic`. The mission flies from the 20 % coverage mark for `--seconds`.
Writes `<label>.json` and `.md` under `--out`.
"""

from __future__ import annotations

import argparse
import json
import struct
import tempfile
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from services.bench.load_bench import busy_loops
from services.bench.radio_mission import MocapOfFleet, start_radio_mission, wait_for
from services.virtual_mocap.server import Pose

Key = tuple[float, float, float]


def _f32(v: float) -> float:
    return struct.unpack("<f", struct.pack("<f", v))[0]


class FrameClock:
    """When each body's pose was put into a frame, by its float32 position (the last `keep` per body)."""

    def __init__(self, source: MocapOfFleet, keep: int = 400) -> None:
        self.source = source
        self.lock = threading.Lock()
        self.sent: dict[str, deque[tuple[Key, float]]] = {}
        self.keep = keep

    def poses(self) -> dict[str, Pose]:
        out = self.source.poses()
        now = time.monotonic()
        with self.lock:
            for name, (xyz, _q) in out.items():
                key = (_f32(xyz[0]), _f32(xyz[1]), _f32(xyz[2]))
                self.sent.setdefault(name, deque(maxlen=self.keep)).append((key, now))
        return out

    def when(self, name: str, key: Key) -> float | None:
        with self.lock:
            for k, t in reversed(self.sent.get(name, ())):
                if k == key:
                    return t
        return None


def run(agents: int, hogs: int, seconds: float, work: Path, map_spec: str) -> dict[str, Any]:
    """One mission; the latencies [ms] per drone and over all, and each drone's pose rate over the measured
    window."""
    m = start_radio_mission(work, map_spec=map_spec, agents=agents, mission="mocapbench", mocap=True,
                            extra=("--max-time", "300"))
    assert m.mocap is not None and m.mocap_source is not None
    clock = FrameClock(m.mocap_source)
    m.mocap.poses = clock.poses  # the server's pose source, now stamped
    lat: dict[str, list[float]] = {v.name: [] for v in m.fleet.vehicles}
    unmatched = [0]
    recording = threading.Event()
    def stamping(name: str, orig: Callable[..., bool]) -> Callable[..., bool]:
        def taken(x_m: float, y_m: float, z_m: float, quat_xyzw: tuple[float, float, float, float] | None = None,
                  ) -> bool:
            if recording.is_set():
                t = clock.when(name, (x_m, y_m, z_m))
                if t is None:
                    unmatched[0] += 1
                else:
                    lat[name].append((time.monotonic() - t) * 1e3)
            return orig(x_m, y_m, z_m, quat_xyzw)
        return taken

    for v in m.fleet.vehicles:
        v.vehicle.external_pose = stamping(v.name, v.vehicle.external_pose)  # type: ignore[method-assign]
    try:
        m.connect()
        with busy_loops(hogs, separate=True) as load:
            wait_for(lambda: m.watch.coverage > 0.2, 180, "20 % coverage", m.proc)
            recording.set()
            t_rec = time.monotonic()
            while time.monotonic() - t_rec < seconds and m.proc.poll() is None:
                time.sleep(0.1)
            recording.clear()
            window_s = time.monotonic() - t_rec
            load_text = load.what
    finally:
        m.close()
    every = [x for v in lat.values() for x in v]

    def pct(v: list[float], q: float) -> float | None:
        return round(float(np.percentile(v, q)), 2) if v else None

    return {"agents": agents, "hogs": hogs, "map": map_spec, "load": load_text, "seconds": round(window_s, 1),
            "poses": len(every), "unmatched": unmatched[0], "p50_ms": pct(every, 50), "p99_ms": pct(every, 99),
            "max_ms": pct(every, 100),
            "per_drone": {n: {"poses": len(v), "rate_hz": round(len(v) / window_s, 1), "p50_ms": pct(v, 50),
                              "p99_ms": pct(v, 99)} for n, v in lat.items()}}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--agents", type=int, default=4)
    p.add_argument("--hogs", type=int, default=2, help="busy loops at nice 0 while it runs")
    p.add_argument("--seconds", type=float, default=20.0, help="how long to measure (less if the mission ends)")
    p.add_argument("--map", default="generated:3", help="the mission's map")
    p.add_argument("--out", default="deploy/results/mocap")
    p.add_argument("--label", default=None)
    args = p.parse_args(argv)
    label = args.label or f"latency_{args.agents}_hogs{args.hogs}"
    with tempfile.TemporaryDirectory() as work:
        res = run(args.agents, args.hogs, args.seconds, Path(work), args.map)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{label}.json").write_text(json.dumps(res, indent=1))
    lines = [f"# Mocap frame -> external pose at the Crazyflie ({args.agents} drones, {res['load']})", "",
             (f"`python -m services.bench.mocap_bench --agents {args.agents} --hogs {args.hogs} --seconds "
             f"{args.seconds:g} --map {args.map}`"), "",
             (f"{res['poses']} external poses over {res['seconds']:g} s ({res['unmatched']} not matched to a frame): "
             f"p50 {res['p50_ms']} ms, p99 {res['p99_ms']} ms, max {res['max_ms']} ms"), "",
             "| drone | poses | rate [Hz] | p50 [ms] | p99 [ms] |", "|---|---|---|---|---|"]
    lines += [f"| {n} | {d['poses']} | {d['rate_hz']} | {d['p50_ms']} | {d['p99_ms']} |"
              for n, d in res["per_drone"].items()]
    (out / f"{label}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
