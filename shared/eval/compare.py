"""One table from several benchmark summaries (`summary.json` of `marvel bench` / `marvel report`), for planners
benchmarked in separate campaigns on the same maps and start states (episode seeds depend only on the map and
seed number, so the same map gives every planner the same start).

    python -m shared.eval.compare runs/a/summary.json runs/b/summary.json --out comparison.md
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

Setting = tuple[int, float, float]


def load_rows(paths: list[Path]) -> dict[Setting, dict[str, dict[str, Any]]]:
    """(agents, fov_deg, range_m) -> planner -> summary row; a later file wins for the same planner and setting."""
    table: dict[Setting, dict[str, dict[str, Any]]] = {}
    for p in paths:
        for r in json.loads(p.read_text())["rows"]:
            key = (int(r["n_agents"]), float(r["fov_deg"]), float(r["range_m"]))
            table.setdefault(key, {})[r["planner"]] = r
    return table


def markdown(table: dict[Setting, dict[str, dict[str, Any]]], order: list[str]) -> str:
    """Longest path mean ± std (success %, episodes) per setting and planner."""
    planners = [p for p in order if any(p in row for row in table.values())]
    planners += sorted({p for row in table.values() for p in row} - set(planners))
    lines = ["| agents | FoV | range | " + " | ".join(planners) + " |", "|---|---|---|" + "---|" * len(planners)]
    for (n, fov, rng) in sorted(table, key=lambda k: (k[1] != 120.0 or k[2] != 10.0, k)):
        cells = []
        for p in planners:
            r = table[(n, fov, rng)].get(p)
            if r is None:
                cells.append("-")
                continue
            t = r["trajectory_length_m"]
            cells.append(f"{t['mean']:.1f} ± {t['std']:.1f} ({100 * r['success_rate']:.0f} %, {r['episodes']})")
        lines.append(f"| {n} | {fov:g}° | {rng:g} m | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    """Write the merged table."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("summaries", nargs="+", type=Path)
    p.add_argument("--order", default="nearest,mmpf,nbvp,explorer,learnt-greedy,marvel,oracle")
    p.add_argument("--title", default="Longest path (m), mean ± std (success, episodes)")
    p.add_argument("--out", type=Path, default=None)
    p.add_argument("--fov", type=float, default=None, help="keep only settings with this FoV [deg]")
    p.add_argument("--range", type=float, default=None, help="keep only settings with this range [m]")
    args = p.parse_args(argv)
    text = f"# {args.title}\n\nFrom: " + ", ".join(f"`{s}`" for s in args.summaries) + "\n\n"
    rows = {k: v for k, v in load_rows(args.summaries).items()
            if (args.fov is None or k[1] == args.fov) and (args.range is None or k[2] == args.range)}
    text += markdown(rows, args.order.split(","))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
