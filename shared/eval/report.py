"""Benchmark reports: statistics per planner and setting, markdown tables in the paper's format (with the paper's
numbers beside ours), and plots (box plots, coverage curves, planner / oracle ratios, decision times).
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any

import numpy as np

from shared.eval.paper import paper_value

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

Key = tuple[str, int, float, float]
"""(planner, agents, FoV [deg], range [m])."""


def _ms(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"mean": None, "std": None, "median": None, "n": 0}
    a = np.asarray(values, dtype=np.float64)
    return {"mean": float(a.mean()), "std": float(a.std()), "median": float(np.median(a)), "n": int(a.size)}


def _pct(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


def _key(e: dict[str, Any]) -> Key:
    return (e["planner"], int(e["n_agents"]), float(e["fov_deg"]), float(e["range_m"]))


def _tail_m(e: dict[str, Any], mark: float = 0.95) -> float | None:
    """Longest-path growth after the explored rate first passed `mark` (the end-game) [m]."""
    h = np.asarray(e["explored_history"])
    idx = np.flatnonzero(h > mark)
    if idx.size == 0:
        return None
    return float(e["max_length_history"][-1] - e["max_length_history"][int(idx[0])])


def summarise(episodes: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Statistics per (planner, agents, FoV, range).

    Trajectory length is reported over all episodes (failures at their final length, as the reference prints it)
    and over successes; the 90 % distance excludes episodes that never reached 90 %; the overlap ratio is
    step-weighted over all steps of all episodes (as the reference) and also as a mean of episode means. Where an
    `oracle` episode exists for the same map, seed and setting, the per-map ratio planner / oracle is given, and
    every episode's ratio to its start state's lower bound.
    """
    groups: dict[Key, list[dict[str, Any]]] = defaultdict(list)
    for e in episodes:
        groups[_key(e)].append(e)
    oracle: dict[tuple, float] = {}
    for e in episodes:
        if e["planner"].split(":")[0] == "oracle":
            oracle[(e["n_agents"], e["fov_deg"], e["range_m"], e["map_name"], e["seed_index"])] = e[
                "trajectory_length_m"]
    rows = []
    for key in sorted(groups, key=lambda k: (k[1], k[2], k[3], k[0])):
        planner, n, fov, rng = key
        eps = groups[key]
        ok = [e for e in eps if e["success"]]
        overlaps = [v for e in eps for v in e["overlap_history"]]
        decision = [v for e in eps for v in e["decision_ms"]]
        update = [v for e in eps for v in e["world_update_ms"]]
        ratios = [e["trajectory_length_m"] / oracle[(n, fov, rng, e["map_name"], e["seed_index"])]
                  for e in eps if (n, fov, rng, e["map_name"], e["seed_index"]) in oracle]
        bound_ratio = [e["trajectory_length_m"] / e["lower_bound_m"] for e in eps if e.get("lower_bound_m", 0) > 0]
        rows.append({
            "planner": planner, "n_agents": n, "fov_deg": fov, "range_m": rng, "episodes": len(eps),
            "success_rate": len(ok) / len(eps),
            "trajectory_length_m": _ms([e["trajectory_length_m"] for e in eps]),
            "trajectory_length_success_m": _ms([e["trajectory_length_m"] for e in ok]),
            "dist_to_90_m": _ms([e["dist_to_90_m"] for e in eps if e["dist_to_90_m"] is not None]),
            "tail_after_95_m": _ms([t for e in eps if (t := _tail_m(e)) is not None]),
            "overlap_ratio": _ms(overlaps),
            "overlap_ratio_episode_mean": _ms([e["mean_overlap"] for e in eps]),
            "sum_length_m": _ms([e["sum_length_m"] for e in eps]),
            "steps": _ms([e["steps"] for e in eps]),
            "explored_rate": _ms([e["explored_rate"] for e in eps]),
            "wall_time_s": _ms([e["wall_time_s"] for e in eps]),
            "lower_bound_m": _ms([e["lower_bound_m"] for e in eps if "lower_bound_m" in e]),
            "ratio_to_oracle": _ms(ratios),
            "ratio_to_bound": _ms(bound_ratio),
            "decision_ms_p50": _pct(decision, 50), "decision_ms_p95": _pct(decision, 95),
            "world_update_ms_p50": _pct(update, 50), "world_update_ms_p95": _pct(update, 95),
            "end_reasons": {r: sum(e["end_reason"] == r for e in eps) for r in sorted({e["end_reason"] for e in eps})},
        })
    return rows


def _fmt(stat: dict[str, float | None], digits: int = 1) -> str:
    if stat["mean"] is None:
        return "-"
    return f"{stat['mean']:.{digits}f} ± {stat['std']:.{digits}f}"


def _paper(v: tuple[float, float] | float | None, digits: int) -> str:
    if v is None:
        return "-"
    return f"{v[0]:.{digits}f} ± {v[1]:.{digits}f}" if isinstance(v, tuple) else f"{v:g}"


_METRICS = (
    ("trajectory length (m)", "length", lambda r: _fmt(r["trajectory_length_m"]), 2),
    ("90 % coverage (m)", "dist90", lambda r: _fmt(r["dist_to_90_m"]), 2),
    ("overlap ratio", "overlap", lambda r: _fmt(r["overlap_ratio"], 3), 3),
    ("success (%)", "success", lambda r: f"{100 * r['success_rate']:.0f}", 0),
)


def _block(title: str, rows: list[dict[str, Any]], setting_of: Any, label: str) -> list[str]:
    """One table: a block of metric rows per setting, one column per planner plus the paper's values."""
    planners = sorted({r["planner"] for r in rows})
    settings = sorted({setting_of(r) for r in rows})
    out = [f"### {title}", "", f"| {label} | metric | " + " | ".join(planners) + " | paper: " +
           " / ".join(planners) + " |", "|---|---|" + "---|" * len(planners) + "---|"]
    for st in settings:
        cell = {r["planner"]: r for r in rows if setting_of(r) == st}
        for name, key, fn, digits in _METRICS:
            vals = [fn(cell[p]) if p in cell else "-" for p in planners]
            any_row = next(iter(cell.values()))
            ref = [_paper(paper_value(any_row["n_agents"], any_row["fov_deg"], any_row["range_m"], p, key), digits)
                   for p in planners]
            out.append(f"| {st:g} | {name} | " + " | ".join(vals) + " | " + " / ".join(ref) + " |")
        extra = [("episodes", lambda r: str(r["episodes"])),
                 ("longest path / oracle", lambda r: _ratio(r["ratio_to_oracle"])),
                 ("longest path / lower bound", lambda r: _ratio(r["ratio_to_bound"])),
                 ("path after 95 % (m)", lambda r: _fmt(r["tail_after_95_m"])),
                 ("steps", lambda r: _fmt(r["steps"])),
                 ("decision ms p50 / p95", lambda r: f"{r['decision_ms_p50']:.1f} / {r['decision_ms_p95']:.1f}")]
        for name, fn in extra:
            out.append(f"| {st:g} | {name} | " + " | ".join(fn(cell[p]) if p in cell else "-" for p in planners)
                       + " | |")
    return [*out, ""]


def _ratio(stat: dict[str, float | None]) -> str:
    if stat["mean"] is None:
        return "-"
    return f"{stat['mean']:.2f} (median {stat['median']:.2f})"


def markdown_table(rows: list[dict[str, Any]]) -> str:
    """The report tables: the paper's Tables 1-3 where the settings match, then any other settings."""
    out: list[str] = []
    used: set[int] = set()
    t1 = [i for i, r in enumerate(rows) if r["fov_deg"] == 120 and r["range_m"] == 10]
    t2 = [i for i, r in enumerate(rows) if r["n_agents"] == 4 and r["range_m"] == 10 and r["fov_deg"] != 120]
    t3 = [i for i, r in enumerate(rows) if r["n_agents"] == 4 and r["fov_deg"] == 120 and r["range_m"] != 10]
    if t1:
        out += _block("Table 1: team size (FoV 120°, range 10 m)", [rows[i] for i in t1],
                      lambda r: r["n_agents"], "agents")
        used.update(t1)
    if t2:
        out += _block("Table 2: field of view (4 agents, range 10 m)", [rows[i] for i in t2],
                      lambda r: r["fov_deg"], "FoV (°)")
        used.update(t2)
    if t3:
        out += _block("Table 3: sensor range (4 agents, FoV 120°)", [rows[i] for i in t3],
                      lambda r: r["range_m"], "range (m)")
        used.update(t3)
    rest = [r for i, r in enumerate(rows) if i not in used]
    for (fov, rng) in sorted({(r["fov_deg"], r["range_m"]) for r in rest}):
        out += _block(f"FoV {fov:g}°, range {rng:g} m", [r for r in rest if (r["fov_deg"], r["range_m"]) == (fov, rng)],
                      lambda r: r["n_agents"], "agents")
    return "\n".join(out)


# ---------------------------------------------------------------------- plots
def _plt() -> ModuleType:
    """`matplotlib.pyplot` on the Agg backend, imported on first use."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _settings(episodes: list[dict[str, Any]]) -> list[tuple[int, float, float]]:
    return sorted({(int(e["n_agents"]), float(e["fov_deg"]), float(e["range_m"])) for e in episodes})


def _label(s: tuple[int, float, float]) -> str:
    return f"{s[0]} agents, {s[1]:g}°, {s[2]:g} m"


def _grid(n: int) -> tuple[ModuleType, Figure, list[Axes]]:
    plt = _plt()
    cols = min(n, 3)
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(5.2 * cols, 3.8 * rows), squeeze=False)
    flat: list[Axes] = list(axes.ravel())
    for ax in flat[n:]:
        ax.set_visible(False)
    return plt, fig, flat


def coverage_curves(episodes: list[dict[str, Any]], path: Path) -> Path:
    """Mean explored rate against the team's longest path, one panel per setting, one line per planner."""
    settings = _settings(episodes)
    plt, fig, axes = _grid(len(settings))
    for ax, st in zip(axes, settings, strict=False):
        eps = [e for e in episodes if (e["n_agents"], e["fov_deg"], e["range_m"]) == st]
        top = max(max(e["max_length_history"]) for e in eps)
        grid = np.linspace(0.0, top, 200)
        for planner in sorted({e["planner"] for e in eps}):
            mine = [e for e in eps if e["planner"] == planner]
            curves = [np.interp(grid, e["max_length_history"], e["explored_history"]) for e in mine]
            ax.plot(grid, 100 * np.mean(curves, axis=0), label=f"{planner} ({len(mine)})")
        ax.axhline(99, color="grey", lw=0.8, ls="--")
        ax.set_title(_label(st), fontsize=10)
        ax.set_xlabel("longest agent path (m)")
        ax.set_ylabel("explored (%)")
        ax.set_ylim(0, 101)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    return _save(plt, fig, path)


def box_plots(episodes: list[dict[str, Any]], path: Path) -> Path:
    """Trajectory length per planner (box plots), one panel per setting."""
    settings = _settings(episodes)
    plt, fig, axes = _grid(len(settings))
    for ax, st in zip(axes, settings, strict=False):
        eps = [e for e in episodes if (e["n_agents"], e["fov_deg"], e["range_m"]) == st]
        planners = sorted({e["planner"] for e in eps})
        ax.boxplot([[e["trajectory_length_m"] for e in eps if e["planner"] == p] for p in planners],
                   tick_labels=planners, showfliers=True)
        ax.set_title(_label(st), fontsize=10)
        ax.set_ylabel("longest agent path (m)")
        ax.tick_params(axis="x", labelrotation=30, labelsize=8)
        ax.grid(alpha=0.3, axis="y")
    return _save(plt, fig, path)


def oracle_ratios(episodes: list[dict[str, Any]], path: Path) -> Path | None:
    """Per-map ratio planner / oracle (box plots), one panel per setting; None without oracle episodes."""
    oracle = {(e["n_agents"], e["fov_deg"], e["range_m"], e["map_name"], e["seed_index"]): e["trajectory_length_m"]
              for e in episodes if e["planner"].split(":")[0] == "oracle"}
    if not oracle:
        return None
    settings = [s for s in _settings(episodes) if any(k[:3] == s for k in oracle)]
    plt, fig, axes = _grid(len(settings))
    for ax, st in zip(axes, settings, strict=False):
        eps = [e for e in episodes if (e["n_agents"], e["fov_deg"], e["range_m"]) == st
               and e["planner"].split(":")[0] != "oracle"]
        planners = sorted({e["planner"] for e in eps})
        data = [[e["trajectory_length_m"] / oracle[k] for e in eps if e["planner"] == p
                 and (k := (e["n_agents"], e["fov_deg"], e["range_m"], e["map_name"], e["seed_index"])) in oracle]
                for p in planners]
        if planners:
            ax.boxplot(data, tick_labels=planners)
        ax.axhline(1.0, color="grey", lw=0.8, ls="--")
        ax.set_title(_label(st), fontsize=10)
        ax.set_ylabel("longest path / oracle (per map)")
        ax.tick_params(axis="x", labelrotation=30, labelsize=8)
        ax.grid(alpha=0.3, axis="y")
    return _save(plt, fig, path)


def decision_times(rows: list[dict[str, Any]], path: Path) -> Path:
    """p50 and p95 planner time per agent decision, per planner and team size (log scale)."""
    plt = _plt()
    rows = [r for r in rows if r["decision_ms_p50"] is not None]
    planners = sorted({r["planner"] for r in rows})
    agents = sorted({r["n_agents"] for r in rows})
    fig, ax = plt.subplots(figsize=(1.6 + 1.3 * len(planners) * len(agents) / 2, 4))
    width = 0.8 / max(len(agents), 1)
    for j, n in enumerate(agents):
        p50 = [next((r["decision_ms_p50"] for r in rows if r["planner"] == p and r["n_agents"] == n), np.nan)
               for p in planners]
        p95 = [next((r["decision_ms_p95"] for r in rows if r["planner"] == p and r["n_agents"] == n), np.nan)
               for p in planners]
        x = np.arange(len(planners)) + j * width
        ax.bar(x, p95, width, alpha=0.35, color=f"C{j}")
        ax.bar(x, p50, width, color=f"C{j}", label=f"{n} agents (p50 solid, p95 light)")
    ax.set_xticks(np.arange(len(planners)) + width * (len(agents) - 1) / 2, planners, rotation=20, fontsize=8)
    ax.set_yscale("log")
    ax.set_ylabel("ms per agent decision")
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=7)
    return _save(plt, fig, path)


def _save(plt: ModuleType, fig: Figure, path: Path) -> Path:
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_report(episodes: list[dict[str, Any]], out: Path, settings: dict[str, Any], **extra: Any
                 ) -> dict[str, Any]:
    """Write summary.json, report.md and the plots of a finished benchmark; returns the summary."""
    rows = summarise(episodes)
    summary = {"settings": settings, **extra, "rows": rows}
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    plots = [coverage_curves(episodes, out / "coverage.png"), box_plots(episodes, out / "box.png"),
             oracle_ratios(episodes, out / "oracle_ratio.png"), decision_times(rows, out / "decision_time.png")]
    pics = "\n".join(f"![{p.stem}]({p.name})" for p in plots if p is not None)
    planners = ", ".join(settings.get("planners", []))
    head = (f"# Benchmark: {planners} on {settings.get('maps')}\n\n"
            f"{len(episodes)} episodes, {extra.get('wall_time_s', 0):.0f} s wall time on {extra.get('cpu_count')} "
            "CPUs. Lengths in metres, mean ± std over episodes; the paper's numbers (its 100 test maps) are in "
            "the last column where the paper has the same planner and setting.\n\n")
    (out / "report.md").write_text(head + markdown_table(rows) + "\n" + pics + "\n")
    return summary
