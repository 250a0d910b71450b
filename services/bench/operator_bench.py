"""What an operator's command and a killed launcher cost: real `marvel up` missions on the default one-host bus.

    python -m services.bench.operator_bench --runs 3 --out deploy/results/operator

Each round runs three 4-drone missions (generated:0, 5x) and, once the team has explored 15 % of the map:

* `estop`: `marvel estop --mission M` from another process: each drone's confirmation as `marvel estop` prints it,
  and the time from the command to the launcher's exit, with its end reason and exit code;
* `land`: the same with `marvel estop --land`;
* `kill`: SIGKILL of the launcher: the time until the last of its services has ended.

Before the `estop` run's command, another local user (`nobody`, `services.bench.other_user`) attacks the bus: an
e-stop, a forged goal, a forged land goal, forged service tokens; a subscriber of the mission's user counts what of
it arrives. Needs root (to become `nobody`).

Writes `operator.json` and `operator.md` (every run, then min / median / max per figure).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from services.bench.procs import group_pids
from shared.bus.local import local_endpoint, runtime_dir
from shared.bus.streams import Streams
from shared.bus.zenoh_bus import Bus, BusSettings
from shared.errors import SwarmError

PY = [sys.executable, "-m", "services.cli"]
CONFIRMED = re.compile(r"^(?:e-stop|land-all): (\w+): confirmed \w+ after (\d+) ms$", re.MULTILINE)


def _wait_coverage(endpoint: str, mission: str, target: float, timeout_s: float) -> None:
    """Wait until the mission's coverage passes `target`."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            bus = Bus(BusSettings(mission=mission, connect=(endpoint,), connect_timeout_ms=1000), "bench", "watch")
            break
        except SwarmError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.3)
    cov = [0.0]
    bus.subscribe(Streams.MISSION, lambda m, _k: cov.__setitem__(0, m.coverage))
    try:
        while cov[0] < target:
            if time.monotonic() > deadline:
                raise TimeoutError(f"coverage {cov[0]:.2f} < {target} after {timeout_s} s")
            time.sleep(0.1)
    finally:
        bus.close()


def one_run(kind: str, work: Path, mission: str) -> dict[str, Any]:
    """One mission ended by `kind` (`estop`, `land` or `kill`); its figures."""
    work.mkdir(parents=True, exist_ok=True)
    log = (work / "up.log").open("wb")
    proc = subprocess.Popen([*PY, "up", "--agents", "4", "--map", "generated:0", "--speed", "5", "--mission",
                             mission, "--no-monitor", "--out", str(work), "--max-time", "300"], stdout=log,
                            stderr=subprocess.STDOUT, start_new_session=True)
    log.close()
    try:
        _wait_coverage(local_endpoint(mission, create=False), mission, 0.15, 200)
        if kind == "kill":
            children = [p for p in group_pids(proc.pid) if p != proc.pid]
            t0 = time.monotonic()
            os.kill(proc.pid, signal.SIGKILL)
            while any(p in group_pids(proc.pid) for p in children):
                if time.monotonic() - t0 > 30:
                    break
                time.sleep(0.02)
            return {"kind": kind, "children": len(children), "orphans_gone_s": time.monotonic() - t0,
                    "left": len(group_pids(proc.pid))}
        attack = _attack(local_endpoint(mission, create=False), mission) if kind == "estop" else None
        t0 = time.monotonic()
        r = subprocess.run([*PY, "estop", "--mission", mission, *(["--land"] if kind == "land" else [])],
                           capture_output=True, text=True, timeout=60, check=False)
        t_cmd = time.monotonic() - t0
        code = proc.wait(120)
        exit_s = time.monotonic() - t0
        report = json.loads((work / "latest" / "report.json").read_text())
        return {"kind": kind, "estop_exit_code": r.returncode, "command_s": t_cmd,
                "confirmed_ms": {a: int(ms) for a, ms in CONFIRMED.findall(r.stdout)},
                "launcher_exit_s": exit_s, "end_reason": report["end_reason"], "exit_code": code,
                "sender": (report.get("operator_command") or {}).get("sender"), "attack": attack}
    finally:
        for p in group_pids(proc.pid):
            os.kill(p, signal.SIGKILL)
        proc.wait(10)


def _attack(endpoint: str, mission: str) -> dict[str, Any]:
    """Another user's attacks on the mission's bus: attempts, how many joined it, how many messages arrived."""
    bus = Bus(BusSettings(mission=mission, connect=(endpoint,)), "bench", "attackwatch")
    arrived: list[str] = []
    bus.subscribe(Streams.ESTOP, lambda m, _k: arrived.append("estop"))
    bus.subscribe(Streams.GOAL, lambda m, _k: arrived.append("goal") if m.reason == "attack" else None)
    bus.watch_alive(lambda key, alive: arrived.append("token") if alive and "/attacker/" in key else None)
    try:
        r = subprocess.run([*PY[:1], "-m", "services.bench.other_user", endpoint, mission], capture_output=True,
                           text=True, timeout=120, check=False)
        time.sleep(1.0)
    finally:
        bus.close()
    results = json.loads(r.stdout.strip().splitlines()[-1])["results"]
    return {"attempts": len(results), "joined": sum(x["sent"] for x in results.values()), "delivered": len(arrived)}


def _spread(values: list[float]) -> str:
    return f"{min(values):.2f} / {statistics.median(values):.2f} / {max(values):.2f}" if values else "-"


def write(out: Path, runs: list[dict[str, Any]], wall_s: float) -> None:
    """`operator.json` and `operator.md`."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "operator.json").write_text(json.dumps({"runs": runs, "wall_s": wall_s}, indent=1))
    lines = ["# Operator commands and a killed launcher", "",
             (f"`python -m services.bench.operator_bench --runs {len(runs) // 3} --out {out}` "
             f"({len(runs)} missions, {wall_s:.0f} s wall): 4 drones, generated:0, 5x, the default one-host bus."), "",
             "| run | command | confirmations [ms] | launcher exit after [s] | end | exit code |",
             "|---:|---|---|---:|---|---:|"]
    for i, r in enumerate(runs):
        if r["kind"] == "kill":
            lines.append(f"| {i + 1} | SIGKILL of the launcher | - | last of {r['children']} services gone after "
                         f"{r['orphans_gone_s']:.2f} | - | - |")
        else:
            conf = ", ".join(f"{a} {ms}" for a, ms in sorted(r["confirmed_ms"].items()))
            lines.append(f"| {i + 1} | `marvel estop{' --land' if r['kind'] == 'land' else ''}` (exit "
                         f"{r['estop_exit_code']}) | {conf} | {r['launcher_exit_s']:.2f} | {r['end_reason']} | "
                         f"{r['exit_code']} |")
    est = [r for r in runs if r["kind"] == "estop"]
    land = [r for r in runs if r["kind"] == "land"]
    kill = [r for r in runs if r["kind"] == "kill"]
    attacks = [r["attack"] for r in est if r.get("attack")]
    lines += ["", ("Another local user's attacks on the bus (before each e-stop run): "
              f"{sum(a['attempts'] for a in attacks)} attempts, {sum(a['joined'] for a in attacks)} joined the bus, "
              f"{sum(a['delivered'] for a in attacks)} messages delivered."),
              "", "min / median / max:", "",
              (f"* e-stop confirmation per drone [ms]: "
              f"{_spread([float(v) for r in est for v in r['confirmed_ms'].values()])}"),
              f"* e-stop -> launcher exit [s]: {_spread([r['launcher_exit_s'] for r in est])}",
              f"* land-all -> launcher exit [s]: {_spread([r['launcher_exit_s'] for r in land])}",
              f"* SIGKILLed launcher -> last service gone [s]: {_spread([r['orphans_gone_s'] for r in kill])}"]
    (out / "operator.md").write_text("\n".join(lines) + "\n")


def main(argv: list[str] | None = None) -> int:
    """Run the rounds; print and write the figures."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", type=int, default=3, help="rounds of (estop, land, kill)")
    p.add_argument("--out", default="deploy/results/operator")
    a = p.parse_args(argv)
    t0 = time.monotonic()
    runs = []
    with tempfile.TemporaryDirectory(prefix="mvb", dir="/tmp") as d:
        os.environ["MARVEL_RUNTIME_DIR"] = str(Path(d) / "rt")  # short socket paths, nobody else's missions
        runtime_dir()
        for i in range(a.runs):
            for kind in ("estop", "land", "kill"):
                r = one_run(kind, Path(d) / f"{kind}{i}", f"ob{i}{kind[0]}")
                print(json.dumps(r), flush=True)
                runs.append(r)
    write(Path(a.out), runs, time.monotonic() - t0)
    print((Path(a.out) / "operator.md").read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
