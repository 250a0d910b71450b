"""The `predictive` planner against `explorer`, its prior-mean ablation and `oracle` on held-out maps.

    python -m services.bench.predictive_val [--maps ../shared/maps/marvel_val] [--workers 2] \
        [--stages table1,ablation,oracle,tables23] [--out runs/predictive_val] [--results deploy/results/predictive/val]

Stages (each resumable: episodes already in `--out/episodes/` are kept, so the command goes on where a stopped
run was; the order runs map by map, so a partial stage already compares the planners on the same maps):

- `table1`: `explorer` and `predictive` (the learned predictor) at 2 / 4 / 8 agents, 120 deg / 10 m;
- `ablation`: `predictive:predictor=prior,p_free=P`, the same planner with every unknown cell "free with the prior mean"
  (the training data's free fraction of unknown cells), on the same episodes;
- `oracle`: the clairvoyant planner on the same episodes, for the per-map ratio to it;
- `tables23`: `explorer` and `predictive` at 4 agents with FoV 90 / 180 deg and range 12 / 15 m.

Every planner gets the same start state of a map (the episode seed depends on the map and seed number only).
Writes to `--results`: `val.md` (longest path per setting and planner, success, per-map ratios to explorer and to
oracle, maps won, the phase breakdown of the gap to oracle, the maps with the largest gap), `val.json` and
`episodes.csv` (one row per episode: what the tables are computed from).
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from shared.eval.bench import Job, kept_episode, run_jobs
from shared.world.config import WorldConfig
from shared.world.mapspec import resolve_maps

LEARNED = "predictive"
PRIOR = "predictive:predictor=prior"
"""The ablation's spec without its P(free); `prior_spec` adds the learned predictor's prior mean."""
TABLE1 = ((2, 120.0, 10.0), (4, 120.0, 10.0), (8, 120.0, 10.0))
TABLES23 = ((4, 90.0, 10.0), (4, 180.0, 10.0), (4, 120.0, 12.0), (4, 120.0, 15.0))
STAGES: dict[str, tuple[tuple[str, ...], tuple[tuple[int, float, float], ...]]] = {
    "table1": (("explorer", LEARNED), TABLE1),
    "ablation": ((PRIOR,), TABLE1),
    "oracle": (("oracle",), TABLE1),
    "tables23": (("explorer", LEARNED), TABLES23),
}
PHASES = (0.25, 0.5, 0.75, 0.9, 0.99)
"""Explored rates at which the phase breakdown reads the longest path so far."""


def prior_spec(weights: str | None = None) -> str:
    """The ablation: `predictive` with every unknown cell free with the learned predictor's prior mean (the
    training data's free fraction of unknown cells), read from its weights file."""
    from shared.planning.predictive import PredictiveSettings
    from shared.policy.predictor import load_predictor

    path = PredictiveSettings(weights=weights).weights_path() if weights else PredictiveSettings().weights_path()
    return f"{PRIOR},p_free={load_predictor(path).p_free_prior:.4f}"


def stage_jobs(stage: str, maps: str, limit: int | None, prior: str = PRIOR, learned: str = LEARNED) -> list[Job]:
    """The jobs of a stage, map by map (every planner and setting of a map before the next map); `prior` and
    `learned` are the specs of the ablation and of the learned planner."""
    planners, combos = STAGES[stage]
    planners = tuple({PRIOR: prior, LEARNED: learned}.get(p, p) for p in planners)
    sticky = WorldConfig().sticky_frontier_passes  # the world of `marvel bench`, so its episodes are the same
    return [Job(p, src, n, fov, rng, 0, sticky) for src in resolve_maps(maps, limit) for (n, fov, rng) in combos
            for p in planners]


def path_at(ep: dict[str, Any], rate: float) -> float:
    """Longest path [m] when the explored rate first reached `rate` (the episode's end if it never did)."""
    explored = np.asarray(ep["explored_history"], dtype=float)
    longest = np.asarray(ep["max_length_history"], dtype=float)
    hit = np.flatnonzero(explored >= rate)
    return float(longest[hit[0]] if hit.size else longest[-1])


def episode_row(ep: dict[str, Any]) -> dict[str, Any]:
    """One CSV row of an episode."""
    dec = np.asarray(ep.get("decision_ms", []) or [0.0], dtype=float)
    row = {"planner": ep["planner"], "agents": ep["n_agents"], "fov_deg": ep["fov_deg"], "range_m": ep["range_m"],
           "map": ep["map_name"], "seed": ep["seed"], "success": int(bool(ep["success"])),
           "longest_path_m": round(float(ep["trajectory_length_m"]), 3), "steps": ep["steps"],
           "decision_ms_p50": round(float(np.percentile(dec, 50)), 2),
           "decision_ms_p95": round(float(np.percentile(dec, 95)), 2)}
    for rate in PHASES:
        row[f"path_at_{round(rate * 100)}_m"] = round(path_at(ep, rate), 3)
    return row


def analyse(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Per setting and planner: episodes, success, mean longest path; per-map ratios to explorer and oracle on
    the maps both ran; the phase breakdown; the maps with the largest gap to oracle."""
    by: dict[tuple[int, float, float], dict[str, dict[str, dict[str, Any]]]] = defaultdict(lambda: defaultdict(dict))
    for r in rows:
        by[(int(r["agents"]), float(r["fov_deg"]), float(r["range_m"]))][r["planner"]][r["map"]] = r
    out: dict[str, Any] = {"settings": []}
    for setting in sorted(by):
        planners = by[setting]
        entry: dict[str, Any] = {"agents": setting[0], "fov_deg": setting[1], "range_m": setting[2], "planners": {}}
        for name, maps in planners.items():
            lengths = np.array([m["longest_path_m"] for m in maps.values()])
            success = float(np.mean([m["success"] for m in maps.values()]))
            e: dict[str, Any] = {"episodes": len(maps), "success": success,
                                 "longest_path_m": float(lengths.mean()), "std_m": float(lengths.std()),
                                 "decision_ms_p95": float(np.median([m["decision_ms_p95"] for m in maps.values()]))}
            for ref in ("explorer", "oracle"):
                if ref in planners and ref != name:
                    common = sorted(set(maps) & set(planners[ref]))
                    if common:
                        ratio = [maps[k]["longest_path_m"] / planners[ref][k]["longest_path_m"] for k in common]
                        e[f"ratio_to_{ref}"] = float(np.mean(ratio))
                        e[f"maps_vs_{ref}"] = len(common)
                        e[f"mean_{ref}_same_maps_m"] = float(np.mean([planners[ref][k]["longest_path_m"]
                                                                       for k in common]))
                        e[f"mean_same_maps_vs_{ref}_m"] = float(np.mean([maps[k]["longest_path_m"] for k in common]))
                        if ref == "explorer":
                            e["maps_shorter_than_explorer"] = int(sum(x < 1.0 for x in ratio))
            if "oracle" in planners and name != "oracle":
                common = sorted(set(maps) & set(planners["oracle"]))
                if common:
                    e["phases_vs_oracle_m"] = {
                        f"{round(rate * 100)}%": float(np.mean([maps[k][f"path_at_{round(rate * 100)}_m"] -
                                                                planners["oracle"][k][f"path_at_{round(rate * 100)}_m"]
                                                                for k in common])) for rate in PHASES}
                    gaps = sorted(((maps[k]["longest_path_m"] / planners["oracle"][k]["longest_path_m"], k)
                                   for k in common), reverse=True)
                    e["largest_gap_maps"] = [{"map": k, "ratio_to_oracle": round(g, 3)} for g, k in gaps[:5]]
            entry["planners"][name] = e
        out["settings"].append(entry)
    return out


def markdown(result: dict[str, Any]) -> str:
    """The tables of `analyse` as markdown (planners in the order explorer, predictive, its ablation, oracle)."""
    names = {n for s in result["settings"] for n in s["planners"]}
    order = ["explorer", *sorted(n for n in names if n.startswith(LEARNED) and not n.startswith(PRIOR)),
             *sorted(n for n in names if n.startswith(PRIOR)), "oracle"]
    order += sorted(names - set(order))
    lines = [("| agents | FoV | range | planner | episodes | success | longest path (m) | / explorer (per map) | "
             "maps shorter | / oracle (per map) | decision ms p95 (median over episodes) |"),
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for s in result["settings"]:
        for name in order:
            e = s["planners"].get(name)
            if e is None:
                continue
            rx = f"{e['ratio_to_explorer']:.3f}" if "ratio_to_explorer" in e else "-"
            wins = f"{e['maps_shorter_than_explorer']}/{e['maps_vs_explorer']}" if "maps_vs_explorer" in e else "-"
            ro = f"{e['ratio_to_oracle']:.3f}" if "ratio_to_oracle" in e else "-"
            lines.append(f"| {s['agents']} | {s['fov_deg']:g} | {s['range_m']:g} | {name} | {e['episodes']} | "
                         f"{e['success'] * 100:.0f} % | {e['longest_path_m']:.1f} ± {e['std_m']:.1f} | {rx} | {wins} | "
                         f"{ro} | {e['decision_ms_p95']:.1f} |")
    phase_lines = []
    for s in result["settings"]:
        for name in order:
            e = s["planners"].get(name)
            if e is None or "phases_vs_oracle_m" not in e:
                continue
            ph = e["phases_vs_oracle_m"]
            worst = ", ".join(f"{g['map']} ({g['ratio_to_oracle']:.2f})" for g in e["largest_gap_maps"])
            phase_lines.append(f"| {s['agents']} | {s['fov_deg']:g} | {s['range_m']:g} | {name} | "
                               + " | ".join(f"{ph[k]:+.1f}" for k in ph) + f" | {worst} |")
    if phase_lines:
        lines += ["", ("Where the gap to oracle sits: mean over maps of (longest path when the explored rate first "
                  "reaches each level) minus oracle's on the same map [m]; and the maps with the largest ratio "
                  "to oracle."), "",
                  "| agents | FoV | range | planner | " + " | ".join(f"{round(r * 100)} %" for r in PHASES)
                  + " | largest gap (ratio to oracle) |", "|---|---|---|---|" + "---|" * len(PHASES) + "---|",
                  *phase_lines]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    """Command line (see the module docstring)."""
    p = argparse.ArgumentParser(prog="python -m services.bench.predictive_val", description=__doc__.split("\n")[0])
    p.add_argument("--maps", default="../shared/maps/marvel_val")
    p.add_argument("--limit", type=int, default=None, help="first N maps only")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--stages", default=",".join(STAGES), help=f"comma-separated, of: {', '.join(STAGES)}")
    p.add_argument("--out", default="runs/predictive_val", help="episodes folder (resumed)")
    p.add_argument("--results", default="deploy/results/predictive/val")
    p.add_argument("--weights", default=None, help="the learned predictor (default: the shipped one); its prior mean "
                   "is the ablation's P(free)")
    p.add_argument("--analyse-only", action="store_true", help="no new episodes: tables from what --out holds")
    p.add_argument("--quiet", action="store_true")
    a = p.parse_args(argv)
    stages = [s.strip() for s in a.stages.split(",") if s.strip()]
    unknown = [s for s in stages if s not in STAGES]
    if unknown:
        print(f"predictive_val: unknown stage(s) {', '.join(unknown)}; known: {', '.join(STAGES)}", file=sys.stderr)
        return 2
    out = Path(a.out)
    t0 = time.monotonic()
    prior = prior_spec(a.weights) if "ablation" in stages else PRIOR
    learned = f"{LEARNED}:predictor=learned,weights={a.weights}" if a.weights else LEARNED
    episodes: list[dict[str, Any]] = []
    for stage in stages:
        jobs = stage_jobs(stage, a.maps, a.limit, prior, learned)
        if a.analyse_only:
            episodes += [d for d in (kept_episode(out, j) for j in jobs) if d is not None]
        else:
            print(f"stage {stage}: {len(jobs)} episodes", file=sys.stderr)
            episodes += run_jobs(jobs, out, a.workers, resume=True, progress=not a.quiet)
    rows = [episode_row(ep) for ep in episodes]
    result = {"maps": a.maps, "limit": a.limit, "stages": stages, "wall_s": time.monotonic() - t0,
              **analyse(rows)}
    res = Path(a.results)
    res.mkdir(parents=True, exist_ok=True)
    (res / "val.json").write_text(json.dumps(result, indent=1))
    (res / "val.md").write_text(markdown(result))
    with (res / "episodes.csv").open("w", newline="") as f:
        if rows:
            w = csv.DictWriter(f, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
    print(markdown(result))
    return 0


if __name__ == "__main__":  # pragma: no cover - command line
    sys.exit(main())
