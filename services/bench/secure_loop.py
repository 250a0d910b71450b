"""What the secure profile costs the decision loop: the same `marvel up` missions with plain TCP and with
`--security` (mutual TLS on every link, the router in its own process enforcing the access-control list),
alternated on generated maps; the decision loop (arrival state -> approved goal, minus planning) pooled per variant.

    python -m services.bench.secure_loop --missions 3 --out deploy/results/security
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from services.launcher.settings import UpSettings
from services.launcher.up import up


def main(argv: list[str] | None = None) -> int:
    """Run the missions and write `secure_loop.json` / `.md`."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--missions", type=int, default=3, help="missions per variant")
    p.add_argument("--speed", type=float, default=10.0)
    p.add_argument("--work", default="/tmp/marvel-secure-loop")
    p.add_argument("--out", default="deploy/results/security")
    a = p.parse_args(argv)
    t0 = time.monotonic()
    work = Path(a.work)
    sec = work / "sec"
    if not sec.exists():
        subprocess.run([sys.executable, "-m", "services.cli", "security", "init", str(sec)], check=True,
                       capture_output=True)
    load_before = os.getloadavg()
    samples: dict[str, list[float]] = {"tcp": [], "tls": []}
    missions: list[dict[str, object]] = []
    for i in range(a.missions):
        for variant in ("tcp", "tls"):
            s = UpSettings(map=f"generated:{i + 1}", time_scale=a.speed, mission=f"sl{i}{variant}",
                           out=str(work / variant), monitor=False, record=False,
                           security=str(sec) if variant == "tls" else None)
            res = up(s)
            loop = [float(x) for x in res.figures["samples"]["loop_ms"]]
            samples[variant] += loop
            missions.append({"variant": variant, "map": s.map, "end_reason": res.end_reason,
                             "coverage": res.coverage, "decisions": len(loop),
                             "loop_ms_p50": float(np.percentile(loop, 50)) if loop else None,
                             "loop_ms_p99": float(np.percentile(loop, 99)) if loop else None})
            print(missions[-1], flush=True)
    fig = {v: {"n": len(x), "p50": float(np.percentile(x, 50)), "p99": float(np.percentile(x, 99))}
           for v, x in samples.items() if x}
    result = {"missions": missions, "pooled_loop_ms": fig, "speed": a.speed, "load_before": load_before,
              "load_after": os.getloadavg(), "cpus": os.cpu_count(), "wall_time_s": time.monotonic() - t0}
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "secure_loop.json").write_text(json.dumps(result, indent=1))
    lines = ["# Decision loop with and without the secure profile", "",
             (f"`marvel up`, 4 drones, explorer, generated maps 1-{a.missions}, --speed {a.speed:g}, tcp and tls "
             f"alternated; {result['wall_time_s']:.0f} s wall time on {os.cpu_count()} CPUs, load average before "
             f"{load_before[0]:.2f}."), "",
             "| variant | decisions | loop p50 [ms] | loop p99 [ms] |", "|---|---|---|---|"]
    for v, f in fig.items():
        lines.append(f"| {'plain tcp' if v == 'tcp' else 'secure profile (mTLS + ACL)'} | {f['n']} | "
                     f"{f['p50']:.1f} | {f['p99']:.1f} |")
    lines += ["", "| variant | map | end | coverage | decisions | p50 [ms] | p99 [ms] |",
              "|---|---|---|---|---|---|---|"]
    for m in missions:
        lines.append(f"| {m['variant']} | {m['map']} | {m['end_reason']} | {100 * float(str(m['coverage'])):.2f} % | "
                     f"{m['decisions']} | {m['loop_ms_p50']:.1f} | {m['loop_ms_p99']:.1f} |")
    (out / "secure_loop.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
