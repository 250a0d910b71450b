"""Replay fidelity: a whole 4-drone mission recorded by `marvel up`, replayed at `--speed` into a fresh router and
recorded again by a monitor there; the two recordings compared message by message.

    python -m services.bench.replay_bench --map generated:3 --speed 4 --out deploy/results/replay

Figures: messages in each, whether keys (under the new mission id), bytes and order are equal, the recorded span
against the replayed span (target: 1/speed of it within 10 %), the worst offset of a message from its scheduled
time, and the `mcap` library's summary of the original (messages, channels, chunks, schemas).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from mcap.reader import make_reader

from services.monitor.recording import read_recording
from shared.bus.zenoh_bus import Bus, BusSettings, free_tcp_endpoint

PY = [sys.executable, "-m", "services.cli"]


def _run(args: list[str], log: Path, timeout_s: float) -> int:
    with log.open("wb") as f:
        return subprocess.run([*PY, *args], stdout=f, stderr=subprocess.STDOUT, timeout=timeout_s,
                              check=False).returncode


def main(argv: list[str] | None = None) -> int:
    """Record, replay, compare; write `replay.json` / `.md`."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--map", default="generated:3")
    p.add_argument("--agents", type=int, default=4)
    p.add_argument("--mission-speed", type=float, default=5.0, help="the recorded mission's --speed")
    p.add_argument("--speed", type=float, default=4.0, help="the replay's pace")
    p.add_argument("--work", default="/tmp/marvel-replay-bench")
    p.add_argument("--out", default="deploy/results/replay")
    a = p.parse_args(argv)
    work, out = Path(a.work), Path(a.out)
    work.mkdir(parents=True, exist_ok=True)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    _run(["up", "--agents", str(a.agents), "--map", a.map, "--speed", f"{a.mission_speed:g}", "--no-monitor",
          "--out", str(work / "mission"), "--max-time", "600", "--listen", free_tcp_endpoint(), "--mission", "rec"],
         work / "up.log", 900)
    original_path = work / "mission" / "latest" / "mission.mcap"
    ep = free_tcp_endpoint()
    router = Bus(BusSettings(mission="again", listen=(ep,), mode="router"), "router", "bench")
    again_path = work / "again.mcap"
    again_path.unlink(missing_ok=True)
    monitor = subprocess.Popen([*PY, "service", "monitor", "--record", str(again_path), "--connect", ep,
                                "--mission", "again"], stdout=(work / "monitor.log").open("wb"),
                               stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 60
        while not router.live_instances("monitor", "main", 0.5):
            if time.monotonic() > deadline:
                raise RuntimeError((work / "monitor.log").read_text())
        t_rep = time.monotonic()
        rc = _run(["replay", str(original_path), "--connect", ep, "--mission", "again", "--speed", f"{a.speed:g}"],
                  work / "replay.log", 900)
        replay_wall = time.monotonic() - t_rep
        monitor.wait(30)  # it stops on the replayed mission end, after its linger
    finally:
        if monitor.poll() is None:
            monitor.terminate()
            monitor.wait(10)
        router.close()
    original = list(read_recording(original_path))
    again = [r for r in read_recording(again_path) if r[2] != "marvel/again/heartbeat/monitor/main"]
    same_keys = [k.replace("marvel/rec/", "marvel/again/", 1) for _, _, k, _ in original] == [k for _, _, k, _ in again]
    same_bytes = len(original) == len(again) and all(x[3] == y[3] for x, y in zip(original, again, strict=True))
    span = (original[-1][0] - original[0][0]) / 1e9
    span_again = (again[-1][0] - again[0][0]) / 1e9 if again else 0.0
    worst = max((abs((y[0] - again[0][0]) / 1e9 - (x[0] - original[0][0]) / 1e9 / a.speed)
                 for x, y in zip(original, again, strict=False)), default=None)
    with original_path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    res = {"map": a.map, "agents": a.agents, "mission_speed": a.mission_speed, "speed": a.speed, "replay_rc": rc,
           "messages_original": len(original), "messages_replayed": len(again), "same_keys_in_order": same_keys,
           "same_bytes": same_bytes, "recorded_span_s": span, "replayed_span_s": span_again,
           "pace": span / span_again if span_again else None, "worst_offset_s": worst,
           "target_span_s": span / a.speed, "span_error": abs(span_again - span / a.speed) / (span / a.speed),
           "replay_wall_s": replay_wall, "file_bytes": original_path.stat().st_size,
           "mcap": {"messages": summary.statistics.message_count, "channels": len(summary.channels),
                    "schemas": len(summary.schemas), "chunks": len(summary.chunk_indexes)},
           "wall_time_s": time.monotonic() - t0, "cpus": os.cpu_count()}
    (out / "replay.json").write_text(json.dumps(res, indent=1))
    lines = [f"# Replay of a recorded {a.agents}-drone mission at {a.speed:g}x into a fresh router ({a.map})", "",
             (f"`python -m services.bench.replay_bench --map {a.map} --agents {a.agents} --mission-speed "
              f"{a.mission_speed:g} --speed {a.speed:g}`"), "",
             f"{res['wall_time_s']:.0f} s wall time on {os.cpu_count()} CPUs.", "",
             (f"* messages: {len(original)} recorded, {len(again)} recorded again from the replay; same keys in the "
              f"same order: {same_keys}; same bytes: {same_bytes}"),
             (f"* timing: recorded over {span:.2f} s, replayed over {span_again:.2f} s (x{res['pace']:.3f}; "
              f"{100 * res['span_error']:.2f} % from 1/{a.speed:g} of the original, target 10 %); worst message "
              f"{1e3 * (worst or 0):.0f} ms from its scheduled time"),
             (f"* the original file: {res['file_bytes'] / 1e6:.1f} MB; the mcap library reads "
              f"{res['mcap']['messages']} messages on {res['mcap']['channels']} channels, {res['mcap']['schemas']} "
              f"schemas, {res['mcap']['chunks']} chunks")]
    (out / "replay.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0 if same_keys and same_bytes and res["span_error"] <= 0.1 else 1


if __name__ == "__main__":
    raise SystemExit(main())
