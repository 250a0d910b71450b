"""The mission report `marvel up` writes: figures (JSON, markdown), the coverage curve and the final map."""

from __future__ import annotations

import json
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from services.monitor.view import MissionView
from shared.msgs.models import MapInfo, MapSnapshot
from shared.world.cells import FREE, OCCUPIED, UNKNOWN


def write_report(out: Path, view: MissionView, info: MapInfo | None, snap: MapSnapshot | None,
                 extra: dict[str, Any]) -> dict[str, Any]:
    """Write report.json, report.md, coverage.png and map.png into `out`; returns the figures."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    rtt = {a: [round(v, 3) for v in values] for a, values in sorted(view.link_rtt_ms.items())}
    figures = {**extra, **view.summary(), "coverage_curve": view.coverage,
               "samples": {"loop_ms": view.loop_ms, "loop_total_ms": view.loop_total_ms, "plan_ms": view.plan_ms,
                           "delta_bytes": view.delta_bytes, "link_rtt_ms": rtt}}
    (out / "report.json").write_text(json.dumps(figures, indent=1, default=float))
    if view.coverage:
        t, c = zip(*view.coverage, strict=True)
        fig, ax = plt.subplots(figsize=(6, 3.5))
        ax.plot(t, np.asarray(c) * 100)
        ax.set_xlabel("wall time [s]")
        ax.set_ylabel("coverage [%]")
        ax.set_ylim(0, 101)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(out / "coverage.png", dpi=100)
        plt.close(fig)
    if info is not None and snap is not None:
        grid = np.frombuffer(zlib.decompress(snap.data), dtype=np.uint8).reshape(snap.height, snap.width)
        img = np.full((*grid.shape, 3), 0.62, dtype=np.float32)
        img[grid == FREE] = 1.0
        img[grid == OCCUPIED] = 0.1
        img[grid == UNKNOWN] = (0.62, 0.62, 0.62)
        fig, ax = plt.subplots(figsize=(7, 7))
        ax.imshow(img, interpolation="nearest")
        cmap = plt.get_cmap("tab10")
        for i, (a, row) in enumerate(sorted(view.agents.items())):
            if not row.track:
                continue
            pts = np.asarray(row.track) / info.cell_m + np.array([info.start_col, info.start_row])
            ln = row.state.path_m if row.state else 0.0
            ax.plot(pts[:, 0], pts[:, 1], "-", color=cmap(i % 10), lw=1.3, label=f"{a}: {ln:.0f} m")
            ax.plot(pts[0, 0], pts[0, 1], "o", color=cmap(i % 10), ms=6)
            ax.plot(pts[-1, 0], pts[-1, 1], "^", color=cmap(i % 10), ms=8)
        ax.plot(info.start_col, info.start_row, "k*", ms=10)
        ax.set_title(f"{info.name}: coverage {100 * figures['coverage']:.1f} %, longest path "
                     f"{figures['max_path_m']:.0f} m")
        ax.legend(loc="lower left", fontsize=7)
        ax.set_axis_off()
        fig.tight_layout()
        fig.savefig(out / "map.png", dpi=110)
        plt.close(fig)
    lines = [f"# Mission {extra.get('mission', '')}", "",
             (f"map {extra.get('map', '')}, {extra.get('agents', '')} drones, planner {extra.get('planner', '')}, "
              f"end: {extra.get('end_reason', '')}"), "",
             f"run {extra.get('run_id', '')}, "
             + (f"resumed from {extra['resumed_from']}" if extra.get("resumed_from") else "from an empty belief"),
             "",
             f"* coverage {100 * float(figures['coverage']):.2f} % after {figures['duration_s']:.1f} s wall",
             f"* longest path {figures['max_path_m']:.1f} m, total {figures['sum_path_m']:.1f} m",
             *(f"  * {a}: {v:.1f} m" for a, v in figures["path_lengths_m"].items()),
             f"* intents {figures['intents']}, holds {figures['holds']}",
             (f"* state -> approved goal minus planning: p50 {_ms(figures['loop_ms_p50'])} ms, "
              f"p99 {_ms(figures['loop_ms_p99'])} ms"),
             f"* planner decision p50 {_ms(figures['plan_ms_p50'])} ms, p95 {_ms(figures['plan_ms_p95'])} ms",
             f"* map delta median {figures['delta_bytes_median']} B over {figures['n_deltas']} deltas",
             f"* rejected at the monitor: {figures['rejected']}; by services: {figures['service_rejections']}",
             f"* planner failures (errors / decisions): {figures.get('planner_errors', {})}",
             *_link_lines(figures.get("link", {})), ""]
    (out / "report.md").write_text("\n".join(lines))
    return figures


def _ms(v: object) -> str:
    """A latency for the report: one decimal, or "n/a" when nothing was measured."""
    return f"{float(v):.1f}" if isinstance(v, (int, float)) else "n/a"


def _link_lines(link: dict[str, dict[str, Any]]) -> list[str]:
    """The report's radio-link lines, one per drone (none without link statistics: the simulated bridge)."""
    if not link:
        return []
    head = ("* radio links (round trip of cflib's latency pings over the mission, p50 / p95 / max; medians of the "
            "per-second rates the bridge saw):")
    lines = [head]
    for a, f in link.items():
        radio = ""
        if f.get("link_quality_pct_median") is not None:
            radio = (f", link quality {f['link_quality_pct_median']:.0f} %, radio up "
                     f"{_rate(f.get('uplink_rate_hz_median'))} / down {_rate(f.get('downlink_rate_hz_median'))} "
                     "packets/s")
        lines.append(f"  * {a}: {_ms(f['latency_ms_p50'])} / {_ms(f['latency_ms_p95'])} / {_ms(f['latency_ms_max'])} "
                     f"ms over {f['pings']} pings; telemetry {_rate(f.get('telemetry_hz_median'))} packets/s, "
                     f"received {_rate(f.get('rx_hz_median'))} / sent {_rate(f.get('tx_hz_median'))} packets/s"
                     f"{radio}; reconnects {f['reconnects']}")
    return lines


def _rate(v: object) -> str:
    """A rate for the report: no decimals, or "n/a"."""
    return f"{float(v):.0f}" if isinstance(v, (int, float)) else "n/a"
