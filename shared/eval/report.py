"""Benchmark summaries: statistics per planner and team size, a markdown table in the paper's format, plots."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from shared.eval.paper import PLANNER_TO_PAPER, TABLE1


def _ms(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"mean": None, "std": None, "n": 0}
    a = np.asarray(values, dtype=np.float64)
    return {"mean": float(a.mean()), "std": float(a.std()), "n": int(a.size)}


def _pct(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


def summarise(episodes: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Group episodes by (planner, agents, fov, range) and compute the reported statistics.

    Trajectory length is reported over all episodes (failures at their final length, as the reference prints it)
    and over successes; the 90 % distance excludes episodes that never reached 90 %; the overlap ratio is
    step-weighted over all steps of all episodes (as the reference) and also given as a mean of episode means.
    """
    groups: dict[tuple, list[dict[str, Any]]] = defaultdict(list)
    for e in episodes:
        groups[(e["planner"], e["n_agents"], e["fov_deg"], e["range_m"])].append(e)
    rows = []
    for (planner, n, fov, rng), eps in sorted(groups.items(), key=lambda kv: (kv[0][0], kv[0][1], kv[0][2], kv[0][3])):
        lengths = [e["trajectory_length_m"] for e in eps]
        ok = [e for e in eps if e["success"]]
        overlaps = [v for e in eps for v in e["overlap_history"]]
        decision = [v for e in eps for v in e["decision_ms"]]
        update = [v for e in eps for v in e["world_update_ms"]]
        rows.append({
            "planner": planner, "n_agents": n, "fov_deg": fov, "range_m": rng, "episodes": len(eps),
            "success_rate": len(ok) / len(eps),
            "trajectory_length_m": _ms(lengths),
            "trajectory_length_success_m": _ms([e["trajectory_length_m"] for e in ok]),
            "dist_to_90_m": _ms([e["dist_to_90_m"] for e in eps if e["dist_to_90_m"] is not None]),
            "overlap_ratio": _ms(overlaps),
            "overlap_ratio_episode_mean": _ms([e["mean_overlap"] for e in eps]),
            "sum_length_m": _ms([e["sum_length_m"] for e in eps]),
            "steps": _ms([e["steps"] for e in eps]),
            "explored_rate": _ms([e["explored_rate"] for e in eps]),
            "wall_time_s": _ms([e["wall_time_s"] for e in eps]),
            "decision_ms_p50": _pct(decision, 50), "decision_ms_p95": _pct(decision, 95),
            "world_update_ms_p50": _pct(update, 50), "world_update_ms_p95": _pct(update, 95),
            "end_reasons": {r: sum(e["end_reason"] == r for e in eps) for r in sorted({e["end_reason"] for e in eps})},
        })
    return rows


def _fmt(stat: dict[str, float | None], digits: int = 1) -> str:
    if stat["mean"] is None:
        return "-"
    return f"{stat['mean']:.{digits}f} ± {stat['std']:.{digits}f}"


def markdown_table(rows: list[dict[str, Any]]) -> str:
    """Paper-style table: one block per team size, one column per planner, the paper's row beside ours."""
    out = []
    by_setting: dict[tuple, list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        by_setting[(r["fov_deg"], r["range_m"])].append(r)
    for (fov, rng), rs in sorted(by_setting.items()):
        planners = sorted({r["planner"] for r in rs})
        agents = sorted({r["n_agents"] for r in rs})
        out.append(f"### FoV {fov:g}°, range {rng:g} m\n")
        out.append("| agents | metric | " + " | ".join(planners) + " | paper (same planner) |")
        out.append("|---|---|" + "---|" * len(planners) + "---|")
        for n in agents:
            cell = {r["planner"]: r for r in rs if r["n_agents"] == n}
            metrics = [
                ("trajectory length (m)", lambda r: _fmt(r["trajectory_length_m"]), "length", 2),
                ("90 % coverage (m)", lambda r: _fmt(r["dist_to_90_m"]), "dist90", 2),
                ("overlap ratio", lambda r: _fmt(r["overlap_ratio"], 3), "overlap", 3),
                ("success (%)", lambda r: f"{100 * r['success_rate']:.0f}", "success", 0),
                ("episodes", lambda r: str(r["episodes"]), None, 0),
            ]
            for label, fn, key, digits in metrics:
                vals = [fn(cell[p]) if p in cell else "-" for p in planners]
                ref = []
                if key and fov == 120 and rng == 10 and n in TABLE1:
                    for p in planners:
                        name = PLANNER_TO_PAPER.get(p)
                        if name and name in TABLE1[n]:
                            v = TABLE1[n][name][key]
                            ref.append(f"{name} {v[0]:.{digits}f} ± {v[1]:.{digits}f}" if isinstance(v, tuple)
                                       else f"{name} {v}")
                out.append(f"| {n} | {label} | " + " | ".join(vals) + f" | {'; '.join(ref) or '-'} |")
        out.append("")
    return "\n".join(out)


def coverage_curves(episodes: list[dict[str, Any]], path: Path) -> Path:
    """Plot mean explored rate against the team's longest path, one line per (planner, team size)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups: dict[tuple, list[dict[str, Any]]] = defaultdict(list)
    for e in episodes:
        groups[(e["planner"], e["n_agents"], e["fov_deg"], e["range_m"])].append(e)
    fig, ax = plt.subplots(figsize=(7, 4.5))
    top = max((max(e["max_length_history"]) for e in episodes), default=1.0)
    grid = np.linspace(0.0, top, 200)
    for (planner, n, fov, rng), eps in sorted(groups.items()):
        curves = [np.interp(grid, e["max_length_history"], e["explored_history"]) for e in eps]
        mean = np.mean(curves, axis=0)
        ax.plot(grid, 100 * mean, label=f"{planner}, {n} agents, {fov:g}°/{rng:g} m ({len(eps)} ep.)")
    ax.axhline(99, color="grey", lw=0.8, ls="--")
    ax.set_xlabel("longest agent path (m)")
    ax.set_ylabel("explored (%)")
    ax.set_ylim(0, 101)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
