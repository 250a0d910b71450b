"""The mission report `marvel up` writes: figures (JSON, markdown), the events of the mission (what happened,
when, to whom), the coverage curve and the final map."""

from __future__ import annotations

import json
import signal
import zlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from services.launcher.children import ChildExit
from services.monitor.events import Event
from services.monitor.view import MissionView
from shared.msgs.models import MapInfo, MapSnapshot
from shared.world.cells import FREE, OCCUPIED, UNKNOWN

MD_EVENT_ROWS = 300
"""report.md lists this many events at most (report.json has every one)."""


def write_report(out: Path, view: MissionView, info: MapInfo | None, snap: MapSnapshot | None,
                 extra: dict[str, Any], child_exits: Sequence[ChildExit] = ()) -> dict[str, Any]:
    """Write report.json, report.md, coverage.png and map.png into `out`; returns the figures. The events are the
    view's and the launcher's (`child_exits`: restarts and exits for good, and the end, `extra["end_reason"]`)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    rtt = {a: [round(v, 3) for v in values] for a, values in sorted(view.link_rtt_ms.items())}
    figures = {**extra, **view.summary(), "coverage_curve": view.coverage,
               "samples": {"loop_ms": view.loop_ms, "loop_total_ms": view.loop_total_ms, "plan_ms": view.plan_ms,
                           "delta_bytes": view.delta_bytes, "link_rtt_ms": rtt}}
    events = mission_events(view, child_exits, str(extra.get("end_reason", "")))
    figures["events"] = [e.as_dict() for e in events]
    figures["events_not_kept"] = view.events.dropped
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
             (f"map {extra.get('map', '')}, {extra.get('agents', '')} drones, planner {extra.get('planner', '')}"
              f"{_processes(extra.get('planner_processes'))}, end: {extra.get('end_reason', '')}"), "",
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
             f"* final modes (the last state each bridge published): {_modes_line(figures.get('final_modes', {}))}",
             f"* restarts: {_restarts_line(extra.get('restarts', {}))}",
             f"* exit codes at the end: {_codes_line(extra.get('exit_codes', {}))}",
             *(f"* fault: {f['what']}" for f in extra.get("faults", [])),  # a recording that stopped, ...
             *_link_lines(figures.get("link", {})), "", *event_lines(events, view.events.dropped), ""]
    (out / "report.md").write_text("\n".join(lines))
    return figures


def launcher_events(exits: Sequence[ChildExit], t0_ns: int) -> list[Event]:
    """The launcher's events of its children's exits (`Children.exits`): each restart as `exited` (when it was
    seen, with its exit code) and `restarted`, and each exit for good as `exited_for_good`; times since `t0_ns`
    (the monotonic clock of the view's receive times)."""
    out = []
    for x in exits:
        t_s = x.t_s - t0_ns / 1e9
        if x.restart_t_s is None:
            out.append(Event(t_s, "exited_for_good", x.name,
                             f"{exit_text(x.code)}; not restarted (restarts so far: {x.restarts})"))
        else:
            out.append(Event(t_s, "exited", x.name,
                             f"{exit_text(x.code)}; restarted {x.restart_t_s - x.t_s:.1f} s later"))
            out.append(Event(x.restart_t_s - t0_ns / 1e9, "restarted", x.name,
                             f"restart {x.restarts} (it had exited with {exit_text(x.code)})"))
    return out


def mission_events(view: MissionView, exits: Sequence[ChildExit], end_reason: str) -> list[Event]:
    """Every event of the mission in time order: the view's, the launcher's (`launcher_events`) and its `end`
    (when the mission end was first heard, else at the last message), with `end_reason` as its detail."""
    t0 = view.t0_ns or 0
    events = view.event_list() + launcher_events(exits, t0)
    if end_reason:
        heard = [e.t_s for e in events if e.kind == "mission_end"]
        t_end = heard[0] if heard else ((view.last_ns or t0) - t0) / 1e9
        events.append(Event(t_end, "end", "launcher", end_reason))
    return sorted(events, key=lambda e: e.t_s)


def event_lines(events: Sequence[Event], not_kept: int = 0, cap: int = MD_EVENT_ROWS) -> list[str]:
    """The report's "Events" section: a markdown table of the first `cap` events and a count of the rest."""
    lines = ["## Events", ""]
    if not events:
        return [*lines, "no events"]
    lines += ["| time [s] | event | who | detail |", "|---:|---|---|---|"]
    lines += [f"| {e.t_s:.1f} | {e.kind} | {_cell(e.who)} | {_cell(e.detail)} |" for e in events[:cap]]
    rest = len(events) - min(len(events), cap) + not_kept
    if rest:
        kept = f"report.json lists all {len(events)}" if not not_kept else (
            f"report.json lists {len(events)}; {not_kept} were not kept")
        lines += ["", f"and {rest} more events ({kept})"]
    return lines


def exit_text(code: int | None) -> str:
    """An exit code for the report: `code 1`, `code -9 (SIGKILL)`, or `no exit code`."""
    if code is None:
        return "no exit code"
    if code < 0:
        try:
            return f"code {code} ({signal.Signals(-code).name})"
        except ValueError:
            pass
    return f"code {code}"


def _cell(text: str) -> str:
    """Text for a markdown table cell (no bars, no line breaks)."""
    return text.replace("|", "\\|").replace("\n", " ")


def _processes(groups: list[list[str]] | None) -> str:
    """`` in N planner processes (cf1-cf4, ...)`` when a process plans for several drones; nothing otherwise."""
    if not groups or all(len(g) == 1 for g in groups):
        return ""
    names = [g[0] if len(g) == 1 else f"{g[0]}-{g[-1]}" for g in groups]
    return f" in {len(groups)} planner processes ({', '.join(names)})"


def _modes_line(modes: dict[str, str]) -> str:
    return ", ".join(f"{a} {m}" for a, m in modes.items()) or "no drone seen"


def _restarts_line(restarts: dict[str, int]) -> str:
    return ", ".join(f"{n} {k}" for n, k in sorted(restarts.items()) if k) or "none"


def _codes_line(codes: dict[str, int | None]) -> str:
    if not codes:
        return "none recorded"
    bad = [f"{n} {exit_text(c)}" for n, c in sorted(codes.items()) if c != 0]
    return ", ".join(bad) if bad else "all 0"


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
