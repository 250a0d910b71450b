"""What the secure profile costs in latency: the round trip of a small intent through a router, plain TCP against
mutual TLS + user/password + the router's access-control list.

    python -m services.bench.tls_latency --out deploy/results/security

Per variant, a real `marvel router` process (`--security DIR` for the secured ones), an echo process (identity
`arbiter/main`: every `agent/cf1/intent` it receives is answered with a `Goal` on `agent/cf1/goal`) and this
process (identity `planner/cf1`) sending one msgpack `Intent` (about 220 bytes) at a time and waiting for its goal;
a round trip is publish -> goal received [us], after `--warmup` unrecorded ones. Variants:

* `tcp`: plain `tcp/` links, no security (what `marvel up` uses on one host);
* `tls_acl`: the secure profile as `marvel router --security` runs it: mTLS, credentials, ACL, and the router's
  default log filter, which writes a TRACE line per ACL decision (the denial log);
* `tls_acl_quiet`: the same with `RUST_LOG=error` on the router (no decision log): the cost of the log alone.

The variants alternate `--rounds` times so drift on a shared machine spreads over all of them. The result files
(`tls_latency.json` and `.md` in `--out`) record the percentiles, payload sizes, wall time, CPUs and load.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import queue
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from shared.bus.security import default_instances, make_authority
from shared.bus.streams import Streams
from shared.bus.zenoh_bus import Bus, BusSettings, free_tcp_endpoint
from shared.msgs.codec import encode
from shared.msgs.models import Goal, Intent

ROOT = Path(__file__).resolve().parents[2]
MISSION = "bench"
VARIANTS = ("tcp", "tls_acl", "tls_acl_quiet")
PLANNER_NAME = "explorer"


def _settings(endpoint: str, security: str | None) -> BusSettings:
    return BusSettings(mission=MISSION, connect=(endpoint,), security=security)


def echo(endpoint: str, security: str | None) -> int:
    """The echo side: answer every intent of cf1 with a goal until stdin closes."""
    with Bus(_settings(endpoint, security), "arbiter", "main") as bus:
        def on_intent(msg: Intent, _key: str) -> None:
            bus.publish(Streams.GOAL, Goal(hdr=bus.stamp(), agent="cf1", goal_id=msg.hdr.seq, x_m=msg.x_m,
                                           y_m=msg.y_m, z_m=0.5, yaw_rad=msg.yaw_rad, intent_seq=msg.hdr.seq),
                        agent="cf1")

        bus.subscribe(Streams.INTENT, on_intent, agent="cf1")
        print("ready", flush=True)
        sys.stdin.read()
    return 0


class _Proc:
    """A child process with its output in a log file; ended by its own pid."""

    def __init__(self, args: list[str], log: Path, env: dict[str, str], ready: str, stdin: bool = False) -> None:
        self.log = log
        with log.open("w") as out:
            self.p = subprocess.Popen(args, cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT,
                                      stdin=subprocess.PIPE if stdin else subprocess.DEVNULL)
        deadline = time.monotonic() + 30
        while ready not in log.read_text(errors="replace"):
            if self.p.poll() is not None or time.monotonic() > deadline:
                self.stop()
                raise RuntimeError(f"{args[3:5]} did not start: {log.read_text(errors='replace')[-2000:]}")
            time.sleep(0.05)

    def stop(self) -> None:
        if self.p.stdin is not None:
            self.p.stdin.close()  # the echo side exits when its stdin closes
        elif self.p.poll() is None:
            self.p.terminate()
        try:
            self.p.wait(5)
        except subprocess.TimeoutExpired:
            self.p.terminate()
            try:
                self.p.wait(5)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait()


def _round_trips(endpoint: str, security: str | None, n: int, warmup: int) -> tuple[list[float], dict[str, int]]:
    """`n` recorded round trips [us] after `warmup` unrecorded ones, and the payload sizes [bytes]."""
    replies: queue.Queue[int] = queue.Queue()
    sizes: dict[str, int] = {}
    with Bus(_settings(endpoint, security), "planner", "cf1") as bus:
        def on_goal(msg: Goal, _key: str) -> None:
            replies.put(msg.intent_seq)

        bus.subscribe(Streams.GOAL, on_goal, agent="cf1")
        out: list[float] = []
        deadline = time.monotonic() + 20
        first = True
        while len(out) < n:
            intent = Intent(hdr=bus.stamp(), agent="cf1", x_m=12.25, y_m=3.5, yaw_rad=1.57, planner=PLANNER_NAME,
                            trigger_t_mono_ns=time.monotonic_ns(), plan_ms=1.5)  # about 220 B of msgpack
            t0 = time.perf_counter_ns()
            sizes["intent"] = bus.publish(Streams.INTENT, intent, agent="cf1")
            try:
                while replies.get(timeout=0.5 if first else 2.0) != intent.hdr.seq:
                    pass
            except queue.Empty:
                if first and time.monotonic() < deadline:
                    continue  # the echo's subscription is still on its way
                raise RuntimeError("the echo side stopped answering") from None
            dt_us = (time.perf_counter_ns() - t0) / 1e3
            if first:
                first = False
            elif warmup > 0:
                warmup -= 1
            else:
                out.append(dt_us)
    sizes["goal"] = len(encode(Goal(hdr=bus.stamp(), agent="cf1", goal_id=1, x_m=12.25, y_m=3.5, z_m=0.5,
                                    yaw_rad=1.57, intent_seq=1)))
    return out, sizes


def run_variant(variant: str, sec: Path, tmp: Path, n: int, warmup: int) -> tuple[list[float], dict[str, int]]:
    """One variant: start its router and echo, measure, stop them."""
    secured = variant != "tcp"
    endpoint = free_tcp_endpoint().replace("tcp/", "tls/" if secured else "tcp/")
    env = {k: v for k, v in os.environ.items() if k != "RUST_LOG"}
    if variant == "tls_acl_quiet":
        env["RUST_LOG"] = "error"
    sec_args = ["--security", str(sec)] if secured else []
    router = _Proc([sys.executable, "-m", "services.cli", "router", "--listen", endpoint, "--mission", MISSION,
                    *sec_args], tmp / f"router-{variant}.log", env, "zenoh router listening")
    try:
        echo_p = _Proc([sys.executable, "-m", "services.bench.tls_latency", "--echo", "--connect", endpoint,
                        *sec_args], tmp / f"echo-{variant}.log",
                       {k: v for k, v in os.environ.items() if k != "RUST_LOG"}, "ready", stdin=True)
        try:
            return _round_trips(endpoint, str(sec) if secured else None, n, warmup)
        finally:
            echo_p.stop()
    finally:
        router.stop()


def _stats(samples: list[float]) -> dict[str, float]:
    a = np.asarray(samples)
    return {"n": int(a.size), "p50_us": round(float(np.percentile(a, 50)), 1),
            "p90_us": round(float(np.percentile(a, 90)), 1), "p99_us": round(float(np.percentile(a, 99)), 1),
            "mean_us": round(float(a.mean()), 1), "max_us": round(float(a.max()), 1)}


def _markdown(res: dict[str, Any]) -> str:
    s, size = res["settings"], res["payload_bytes"]
    command = (f"`python -m services.bench.tls_latency --out {s['out']} --n {s['n']} --warmup {s['warmup']} "
               f"--rounds {s['rounds']}`; zenoh {res['zenoh']}, Python {res['python']}, {res['cpu_count']} CPUs, "
               f"load average {res['loadavg_before'][0]:.2f} before / {res['loadavg_after'][0]:.2f} after; "
               f"wall time {res['wall_time_s']:.1f} s.")
    setup = ("One `marvel router` process, an echo client process (`arbiter/main`) and the pinging client "
             "(`planner/cf1`) on loopback; a round trip is a msgpack `Intent` on `agent/cf1/intent` -> the echo's "
             f"`Goal` on `agent/cf1/goal` ({size['intent']} B and {size['goal']} B), {s['n']} recorded per variant "
             f"and round after {s['warmup']} warm-up ones, {s['rounds']} rounds alternating the variants.")
    secured = ("* `tls_acl`: `marvel router --security DIR` as shipped: mutual TLS, user/password, default-deny "
               "ACL, and the router's default log filter (a TRACE line per ACL decision: the denial log).")
    rounds = "; ".join(f"{v} " + ", ".join(f"{p:.0f}" for p in ps) for v, ps in res["per_round_p50_us"].items())
    lines = ["# Round-trip latency: plain TCP vs the secure profile (mTLS + credentials + ACL)", "", command, "",
             setup, "", "| variant | round trips | p50 [us] | p90 [us] | p99 [us] | mean [us] | max [us] |",
             "|---|---:|---:|---:|---:|---:|---:|"]
    for v, st in res["variants"].items():
        lines.append(f"| {v} | {st['n']} | {st['p50_us']} | {st['p90_us']} | {st['p99_us']} | {st['mean_us']} | "
                     f"{st['max_us']} |")
    lines += ["", "* `tcp`: plain links, no security.", secured,
              "* `tls_acl_quiet`: the same with `RUST_LOG=error` on the router (no decision log).", "",
              f"Per round, p50 [us]: {rounds}.", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Command line: measure and write the result files (or, with --echo, be the echo side)."""
    p = argparse.ArgumentParser(prog="python -m services.bench.tls_latency", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="deploy/results/security", help="folder for tls_latency.json and .md")
    p.add_argument("--n", type=int, default=2000, help="recorded round trips per variant and round")
    p.add_argument("--warmup", type=int, default=200, help="unrecorded round trips first")
    p.add_argument("--rounds", type=int, default=2, help="times the variants alternate")
    p.add_argument("--echo", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--connect", default=None, help=argparse.SUPPRESS)
    p.add_argument("--security", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.echo:
        return echo(args.connect, args.security)
    from importlib.metadata import version

    t0 = time.monotonic()
    load0 = os.getloadavg()
    samples: dict[str, list[float]] = {v: [] for v in VARIANTS}
    per_round: dict[str, list[float]] = {v: [] for v in VARIANTS}
    sizes: dict[str, int] = {}
    with tempfile.TemporaryDirectory(prefix="tls-latency-") as tmp_s:
        tmp = Path(tmp_s)
        sec = make_authority(tmp / "sec", default_instances(["cf1"]))
        for r in range(args.rounds):
            for v in VARIANTS:
                got, sizes = run_variant(v, sec, tmp, args.n, args.warmup)
                samples[v] += got
                per_round[v].append(float(np.percentile(got, 50)))
                print(f"round {r + 1}/{args.rounds} {v}: p50 {np.percentile(got, 50):.0f} us, "
                      f"p99 {np.percentile(got, 99):.0f} us ({len(got)} round trips)", flush=True)
    res: dict[str, Any] = {
        "settings": {"out": args.out, "n": args.n, "warmup": args.warmup, "rounds": args.rounds,
                     "mission": MISSION},
        "zenoh": version("eclipse-zenoh"), "python": platform.python_version(), "cpu_count": os.cpu_count(),
        "loadavg_before": load0, "loadavg_after": os.getloadavg(), "wall_time_s": round(time.monotonic() - t0, 2),
        "payload_bytes": sizes, "variants": {v: _stats(s) for v, s in samples.items()},
        "per_round_p50_us": {v: [round(x, 1) for x in ps] for v, ps in per_round.items()},
    }
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "tls_latency.json").write_text(json.dumps(res, indent=1) + "\n")
    (out / "tls_latency.md").write_text(_markdown(res))
    print(_markdown(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
