"""The mission's event log (services/monitor/events.py): message sequences in, deduplicated events out; the
launcher's restart records (services/launcher/children.py) and the report's Events section."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from services.monitor.events import Event, EventLog
from shared.msgs.codec import encode
from shared.msgs.models import AgentState, EStop, Goal, Header, Heartbeat, LandAll, Mission, MissionEnd

S = 1_000_000_000
"""One second [ns]."""


def hdr(sender: str, seq: int, t_s: float = 0.0) -> Header:
    return Header(sender=sender, seq=seq, t_mono_ns=int(t_s * S), t_wall_ns=0)


def state(agent: str, mode: str, seq: int) -> AgentState:
    return AgentState(hdr=hdr("bridge-sim", seq), agent=agent, x_m=0, y_m=0, z_m=1, yaw_rad=0, mode=mode)  # type: ignore[arg-type]


def hb(sender: str, seq: int, role: str = "planner", errors: int = 0, decisions: int = 0) -> Heartbeat:
    return Heartbeat(hdr=hdr(sender, seq), role=role, errors=errors, decisions=decisions)


def goal(agent: str, seq: int, land: bool = False, reason: str = "") -> Goal:
    return Goal(hdr=hdr("arbiter-main", seq), agent=agent, goal_id=seq, x_m=0, y_m=0, z_m=1, yaw_rad=0,
                intent_seq=0, land=land, hold=land, reason=reason)


def kinds(events: list[Event]) -> list[tuple[str, str]]:
    return [(e.kind, e.who) for e in events]


def test_that_a_drones_modes_make_one_event_per_change_that_matters() -> None:
    log = EventLog()
    modes = (["idle"] * 3 + ["takeoff"] * 2 + ["flying"] * 10 + ["lost"] * 40 + ["flying"] * 5 + ["landing"] * 3
             + ["landed"] * 20 + ["takeoff", "flying", "flying", "estop", "estop"])
    for i, mode in enumerate(modes):
        log.feed(state("cf1", mode, i + 1), 10 * S + i * S // 20)  # 20 Hz from t = 10 s
    events = log.events(10 * S)
    assert kinds(events) == [("took_off", "cf1"), ("link_lost", "cf1"), ("link_back", "cf1"), ("landed", "cf1"),
                             ("took_off_again", "cf1"), ("estopped", "cf1")]
    assert events[0].t_s == 3 / 20 and events[1].t_s == 15 / 20  # since t0, at the first message of the change
    assert events[1].detail == "mode lost (was flying)" and events[3].detail == "was landing"
    assert log.modes() == {"cf1": "estop"}


def test_that_a_monitor_that_joins_a_flying_mission_reports_no_take_off() -> None:
    log = EventLog()
    log.feed(state("cf2", "flying", 1), S)
    log.feed(state("cf2", "landing", 2), 2 * S)
    log.feed(state("cf2", "landed", 3), 3 * S)
    assert kinds(log.events(0)) == [("landed", "cf2")]


def test_that_repeated_and_relayed_estops_and_land_alls_are_one_event_each_with_their_sender() -> None:
    log = EventLog()
    for i in range(3):
        log.feed(EStop(hdr=hdr("estop-cli", i + 1), reason="operator"), (5 + i) * S // 10)
    for i in range(20):  # the arbiter relays the latched stop every 0.5 s
        log.feed(EStop(hdr=hdr("arbiter-main", i + 1), reason="relay: operator"), S + i * S // 2)
    log.feed(LandAll(hdr=hdr("launcher-local", 1), reason="mission end: coverage"), 20 * S)
    log.feed(LandAll(hdr=hdr("launcher-local", 2), reason="mission end: coverage"), 21 * S)
    events = log.events(0)
    assert [(e.t_s, e.kind, e.who, e.detail) for e in events] == [
        (0.5, "estop", "estop-cli", "operator (and 2 repeats)"),
        (1.0, "estop", "arbiter-main", "relay: operator (and 19 repeats)"),
        (20.0, "land_all", "launcher-local", "mission end: coverage (and 1 repeats)")]


def test_that_an_orphan_landing_is_one_event_until_the_drone_gets_another_goal() -> None:
    log = EventLog()
    log.feed(goal("cf2", 1), 1 * S)
    for i in range(3):
        log.feed(goal("cf2", 2 + i, land=True, reason="planner lost (no heartbeat)"), (2 + i) * S)
    log.feed(goal("cf2", 9), 10 * S)  # its planner came back
    log.feed(goal("cf2", 10, land=True, reason="planner lost again"), 12 * S)
    events = log.events(0)
    assert [(e.t_s, e.kind, e.who) for e in events] == [(2.0, "orphan_landing", "cf2"),
                                                         (12.0, "orphan_landing", "cf2")]
    assert events[0].detail == "planner lost (no heartbeat) (by arbiter-main)"


def test_that_an_orphan_landed_drone_ordered_off_again_is_an_order_and_a_take_off_again() -> None:
    log = EventLog()
    modes = ["idle", "takeoff", "flying", "landing", "landed", "landed", "takeoff", "flying"]
    for i, mode in enumerate(modes):
        log.feed(state("cf2", mode, i + 1), i * S)
        if mode == "flying" and i == 2:
            log.feed(goal("cf2", 1, land=True, reason="orphan landing: planner lost"), i * S + 1)
        if mode == "landed" and i == 5:
            for seq in (2, 3):  # repeated until the drone is up
                log.feed(Goal(hdr=hdr("arbiter-main", seq), agent="cf2", goal_id=seq, x_m=0, y_m=0, z_m=1,
                              yaw_rad=0, intent_seq=0, takeoff=True, reason="re-take-off: planner back"), i * S + seq)
    assert kinds(log.events(0)) == [("took_off", "cf2"), ("orphan_landing", "cf2"), ("landed", "cf2"),
                                    ("takeoff_order", "cf2"), ("took_off_again", "cf2")]
    assert log.events(0)[3].detail == "re-take-off: planner back (by arbiter-main)"


def test_that_a_rising_error_count_is_one_event_per_rise_at_most_every_5_s_and_the_last_count_is_listed() -> None:
    log = EventLog(error_every_s=5.0)
    counts = [0, 0, 1, 1, 2, 3, 3, 3]  # heartbeats every 0.5 s
    for i, e in enumerate(counts):
        log.feed(hb("planner-cf1", i + 1, errors=e, decisions=10 * i), i * S // 2)
    log.feed(hb("planner-cf1", 20, errors=5, decisions=100), 10 * S)  # 5 s after the first report
    log.feed(hb("planner-cf1", 21, errors=6, decisions=101), 11 * S)  # within 5 s of it: listed at the end
    events = log.events(0)
    assert [(e.t_s, e.kind, e.who, e.detail) for e in events] == [
        (1.0, "errors", "planner-cf1", "1 errors in 20 decisions"),
        (10.0, "errors", "planner-cf1", "5 errors in 100 decisions"),
        (11.0, "errors", "planner-cf1", "6 errors in 101 decisions")]
    assert log.events(0) == events  # reading them changes nothing


def test_that_a_silent_service_is_one_event_and_its_return_or_new_process_another() -> None:
    log = EventLog(silent_s=2.5)
    t = 0
    for seq in range(1, 11):  # map server and planner at 2 Hz for 5 s
        t = seq * S // 2
        log.feed(hb("map-server-main", seq, role="map-server"), t)
        log.feed(hb("planner-cf1", seq), t + 1)
    for i in range(1, 13):  # the map server goes on; the planner hangs for 6 s
        log.feed(hb("map-server-main", 10 + i, role="map-server"), t + i * S // 2)
    log.feed(hb("planner-cf1", 11), t + 6 * S)  # it comes back (the same process)
    log.feed(hb("map-server-main", 1, role="map-server"), t + 6 * S + S // 2)  # a new map-server process at once
    events = log.events(0)
    assert [(e.kind, e.who) for e in events] == [("service_silent", "planner-cf1"), ("service_back", "planner-cf1"),
                                                 ("service_back", "map-server-main")]
    assert events[0].t_s == (t + 1) / S + 2.5  # when its silence passed the timeout
    assert events[1].detail == "heard again after 6.0 s"
    assert events[2].detail == "a new process after 0.5 s"


def test_that_a_planner_that_returns_as_a_standby_goes_quiet_is_a_standby_takeover() -> None:
    log = EventLog()
    for seq in range(1, 5):
        log.feed(hb("planner-cf2", 100 + seq), seq * S // 2)
        log.feed(hb("planner-standby-4242", seq), seq * S // 2 + 1)
    # planner-cf2 is killed at 2 s; the standby takes cf2 over: its standby session ends, and planner-cf2 is back
    log.feed(hb("planner-cf2", 1), 2 * S + S // 3)
    for seq in range(2, 6):
        log.feed(hb("planner-cf2", seq), 2 * S + seq * S // 2)
    events = log.events(0)
    assert kinds(events) == [("standby_joined", "planner-standby-4242"), ("standby_takeover", "planner-cf2")]
    assert events[1].detail.startswith("planner-standby-4242 took its drone over (a new process")


def test_that_a_restarted_planner_with_no_standby_about_is_a_return_not_a_takeover() -> None:
    log = EventLog()
    log.feed(hb("planner-cf2", 50), S)
    log.feed(hb("planner-cf2", 1), 2 * S)
    assert kinds(log.events(0)) == [("service_back", "planner-cf2")]


def test_that_services_stopping_after_the_mission_end_are_no_news() -> None:
    log = EventLog(silent_s=2.5)
    log.feed(hb("planner-cf1", 1), S)
    log.feed(MissionEnd(hdr=hdr("launcher-local", 1), run_id="r1", reason="coverage"), 2 * S)
    log.feed(MissionEnd(hdr=hdr("launcher-local", 2), run_id="r1", reason="coverage"), 2 * S + S // 5)
    for i in range(50):  # the drones land; no heartbeat any more
        log.feed(state("cf1", "landing" if i < 40 else "landed", i + 1), 3 * S + i * S // 5)
    assert kinds(log.events(0)) == [("mission_end", "launcher-local"), ("landed", "cf1")]


def test_that_the_mission_state_changes_are_events() -> None:
    log = EventLog()
    for i, (st, cov) in enumerate([("starting", 0.0), ("running", 0.01), ("running", 0.5), ("complete", 0.995)]):
        log.feed(Mission(hdr=hdr("map-server-main", i + 1), rev=i, coverage=cov, state=st), i * S)  # type: ignore[arg-type]
    assert [(e.kind, e.detail) for e in log.events(0)] == [("mission", "running (coverage 1.0 %)"),
                                                           ("mission", "complete (coverage 99.5 %)")]


def test_that_the_log_keeps_at_most_its_cap_and_counts_the_rest() -> None:
    log = EventLog(cap=4)
    for i in range(10):
        log.feed(state("cf1", "lost" if i % 2 else "flying", i + 1), i * S)
    assert len(log.events(0)) == 4 and log.dropped == 5


def test_that_the_view_feeds_its_event_log_from_admitted_messages_only() -> None:
    from services.monitor.view import MissionView

    v = MissionView()
    v.feed("marvel/m/agent/cf1/state", encode(state("cf1", "idle", 1)), 10 * S)
    v.feed("marvel/m/agent/cf1/state", encode(state("cf1", "takeoff", 2)), 11 * S)
    v.feed("marvel/m/agent/cf2/state", encode(state("cf1", "lost", 3)), 12 * S)  # on another drone's key: refused
    v.feed("marvel/m/estop", encode(EStop(hdr=hdr("dashboard-main", 1), reason="button")), 13 * S)
    assert [(e.t_s, e.kind, e.who) for e in v.event_list()] == [(1.0, "took_off", "cf1"),
                                                                 (3.0, "estop", "dashboard-main")]
    assert v.summary()["final_modes"] == {"cf1": "takeoff"}
    assert "estop dashboard-main" in v.render(14 * S)


class FakeProc:
    """A child process whose exit code the test sets (`returncode`; None: running)."""

    def __init__(self, code: int | None = None) -> None:
        self.returncode = code

    def poll(self) -> int | None:
        return self.returncode


def test_that_children_record_each_restart_with_its_time_and_exit_code_and_each_exit_for_good_once(
        tmp_path: Path, monkeypatch: Any) -> None:
    from services.launcher.children import ChildExit, Children

    ch = Children(tmp_path)
    started: list[str] = []

    def fake_start(name: str, args: list[str], nice: int = 0, command: str = "service",
                   env: dict[str, str] | None = None) -> None:
        ch.specs[name] = (args, nice, command)
        ch.procs[name] = FakeProc()  # type: ignore[assignment]
        started.append(name)

    monkeypatch.setattr(ch, "start", fake_start)
    ch.start("map-server", ["map-server"])
    ch.start("planner-cf2", ["planner"])
    ch.procs["map-server"].returncode = -9
    ch.procs["planner-cf2"].returncode = 1
    assert ch.supervise(100.0, max_restarts=1, delay_s=1.0) == []
    assert ch.supervise(101.2, max_restarts=1, delay_s=1.0) == []  # both restarted
    ch.procs["planner-cf2"].returncode = -15
    assert ch.supervise(150.0, max_restarts=1, delay_s=1.0) == ["planner-cf2"]
    assert ch.supervise(150.2, max_restarts=1, delay_s=1.0) == ["planner-cf2"]  # still gone: recorded once
    assert ch.restarts == {"map-server": 1, "planner-cf2": 1}  # the counts as before
    assert ch.exits == [ChildExit("map-server", 100.0, -9, 101.2, 1), ChildExit("planner-cf2", 100.0, 1, 101.2, 1),
                        ChildExit("planner-cf2", 150.0, -15, None, 1)]


def test_that_the_report_has_an_events_table_final_modes_and_the_launchers_restarts(tmp_path: Path) -> None:
    from services.launcher.children import ChildExit
    from services.launcher.report import event_lines, write_report
    from services.monitor.view import MissionView

    v = MissionView()
    for i, mode in enumerate(["idle", "takeoff", "flying", "lost"]):
        v.feed("marvel/m/agent/cf1/state", encode(state("cf1", mode, i + 1)), (100 + i) * S)
    v.feed("marvel/m/agent/cf2/goal", encode(goal("cf2", 1, land=True, reason="planner lost | gone")), 105 * S)
    v.feed("marvel/m/mission/end", encode(MissionEnd(hdr=hdr("launcher-local", 1), run_id="r", reason="x")),
           130 * S)
    exits = [ChildExit("map-server", 110.25, -9, 111.5, 1), ChildExit("planner-cf3", 120.0, 1, None, 2)]
    figures = write_report(tmp_path, v, None, None, {"mission": "m", "end_reason": "estop", "restarts": {
        "map-server": 1, "planner-cf3": 2}, "exit_codes": {"map-server": 0, "planner-cf3": 1}}, child_exits=exits)
    md = (tmp_path / "report.md").read_text()
    assert "## Events" in md and "| time [s] | event | who | detail |" in md
    assert "| 1.0 | took_off | cf1 | was idle |" in md and "| 3.0 | link_lost | cf1 |" in md
    assert "| 5.0 | orphan_landing | cf2 | planner lost \\| gone (by arbiter-main) |" in md
    assert "| 10.2 | exited | map-server | code -9 (SIGKILL); restarted 1.2 s later |" in md
    assert "| 11.5 | restarted | map-server | restart 1 (it had exited with code -9 (SIGKILL)) |" in md
    assert "| 20.0 | exited_for_good | planner-cf3 | code 1; not restarted (restarts so far: 2) |" in md
    assert "| 30.0 | end | launcher | estop |" in md  # at the mission end heard, whatever the reason
    assert "* final modes (the last state each bridge published): cf1 lost" in md
    assert "* restarts: map-server 1, planner-cf3 2" in md
    assert "* exit codes at the end: planner-cf3 code 1" in md
    saved = json.loads((tmp_path / "report.json").read_text())
    assert saved["events"] == figures["events"] and saved["final_modes"] == {"cf1": "lost"}
    assert [e["kind"] for e in saved["events"]] == ["took_off", "link_lost", "orphan_landing", "exited",
                                                    "restarted", "exited_for_good", "mission_end", "end"]
    many = [Event(float(i), "landed", f"cf{i}") for i in range(305)]
    lines = event_lines(many, not_kept=7)
    assert len([ln for ln in lines if ln.startswith("| ") and "landed" in ln]) == 300
    assert lines[-1] == "and 12 more events (report.json lists 305; 7 were not kept)"
