"""The monitor's model: figures computed from messages alone (latency matching, sizes, paths, rejections)."""

from __future__ import annotations

from pathlib import Path

from shared.msgs.codec import encode
from shared.msgs.models import AgentState, Goal, Header, Intent, MapDelta, Mission

K = "marvel/m"


def hdr(sender: str, seq: int, t_ms: float) -> Header:
    return Header(sender=sender, seq=seq, t_mono_ns=int(t_ms * 1e6), t_wall_ns=0)


def test_that_the_view_matches_goals_to_intents_and_their_triggers() -> None:
    from services.monitor.view import MissionView, stream_of

    v = MissionView()
    st = AgentState(hdr=hdr("bridge-sim", 1, 100.0), agent="cf1", x_m=0, y_m=0, z_m=1, yaw_rad=0, at_goal=True,
                    goal_id=0, path_m=12.5)
    v.feed(f"{K}/agent/cf1/state", encode(st), int(100.5e6))
    it = Intent(hdr=hdr("planner-cf1", 7, 110.0), agent="cf1", x_m=4, y_m=0, yaw_rad=0, trigger_t_mono_ns=int(100e6),
                plan_ms=6.0)
    v.feed(f"{K}/agent/cf1/intent", encode(it), int(110.2e6))
    g = Goal(hdr=hdr("arbiter-main", 1, 111.0), agent="cf1", goal_id=1, x_m=4, y_m=0, z_m=1, yaw_rad=0, intent_seq=7)
    v.feed(f"{K}/agent/cf1/goal", encode(g), int(112e6))
    d = encode(MapDelta(hdr=hdr("map-server-main", 1, 1.0), rev=1, base_rev=0, cells=b"x" * 100, values=b""))
    v.feed(f"{K}/map/delta", d, int(113e6))
    v.feed(f"{K}/mission", encode(Mission(hdr=hdr("map-server-main", 2, 1.0), rev=1, coverage=0.5,
                                          state="running")), int(114e6))
    v.feed(f"{K}/agent/cf1/state", b"\xc1", int(115e6))
    s = v.summary()
    assert s["loop_total_ms_p50"] == 12.0 and s["loop_ms_p50"] == 6.0  # 112 - 100 ms, minus 6 ms planning
    assert abs(s["arbiter_ms_p99"] - 1.0) < 1e-9
    assert s["delta_bytes_median"] == len(d) and s["path_lengths_m"] == {"cf1": 12.5} and s["coverage"] == 0.5
    assert s["rejected"] == {"msgpack": 1} and s["intents"] == 1
    assert stream_of(f"{K}/agent/cf1/state") == "state" and stream_of(f"{K}/map/delta") == "map/delta"
    assert "cf1" in v.render(int(120e6))


def _one_decision(v: object, shift_ms: float) -> None:
    """The first test's arrival, intent and goal, received `shift_ms` after their stamps' clock says."""
    st = AgentState(hdr=hdr("bridge-sim", 1, 100.0), agent="cf1", x_m=0, y_m=0, z_m=1, yaw_rad=0, at_goal=True,
                    goal_id=0)
    it = Intent(hdr=hdr("planner-cf1", 7, 110.0), agent="cf1", x_m=4, y_m=0, yaw_rad=0, trigger_t_mono_ns=int(100e6),
                plan_ms=6.0)
    g = Goal(hdr=hdr("arbiter-main", 1, 111.0), agent="cf1", goal_id=1, x_m=4, y_m=0, z_m=1, yaw_rad=0, intent_seq=7)
    for key, msg, t_ms in (("state", st, 100.5), ("intent", it, 110.2), ("goal", g, 112.0)):
        v.feed(f"{K}/agent/cf1/{key}", encode(msg), int((t_ms + shift_ms) * 1e6))  # type: ignore[attr-defined]


def test_that_stamps_of_another_clock_give_the_loop_to_the_goals_stamp_not_a_clock_difference() -> None:
    from services.monitor.view import MissionView

    replayed = MissionView()  # a replay's token seen first, its messages delivered 40 ms "early" on this clock
    replayed.set_alive(f"{K}/alive/replay/main/0123abcd", True)
    _one_decision(replayed, -40.0)
    skewed = MissionView()  # another host's clock, 3 hours apart, no token
    _one_decision(skewed, 3 * 3600e3)
    for v, why in ((replayed, "a replay"), (skewed, "stamps +10800 s off this clock")):
        s = v.summary()
        assert v.foreign_stamps == why and s["loop_ends_at"] == "goal stamped"
        assert s["loop_total_ms_p50"] == 11.0 and s["loop_ms_p50"] == 5.0  # 111 - 100 ms, minus 6 ms planning
        assert f"(to the goal's stamp: {why})" in v.render(int(120e6))
    same = MissionView()  # the same clock: the loop ends where the goal is received here
    _one_decision(same, 0.0)
    assert same.foreign_stamps is None and same.summary()["loop_total_ms_p50"] == 12.0


def test_that_the_view_takes_no_replayed_or_misplaced_state() -> None:
    from services.monitor.view import MissionView
    from shared.msgs.codec import encode
    from shared.msgs.models import AgentState, Header

    def st(seq: int, t_s: float, x: float) -> bytes:
        return encode(AgentState(hdr=Header(sender="bridge-sim", seq=seq, t_mono_ns=int(t_s * 1e9),
                                            t_wall_ns=int((1000 + t_s) * 1e9)),
                                 agent="cf1", x_m=x, y_m=0.0, z_m=1.0, yaw_rad=0.0, mode="flying", path_m=x))
    v = MissionView()
    v.feed("marvel/m/agent/cf1/state", st(1, 10.0, 1.0))
    v.feed("marvel/m/agent/cf1/state", st(500, 40.0, 9.0))
    v.feed("marvel/m/agent/cf1/state", st(1, 10.0, 1.0))  # the first one replayed 30 s later
    v.feed("marvel/m/agent/cf2/state", st(501, 40.1, 2.0))  # cf1's state on cf2's key
    v.feed("marvel/m/agent/cf1/goal", st(502, 40.2, 3.0))  # a state on a goal key
    row = v.agents["cf1"].state
    assert row is not None and row.x_m == 9.0 and v.path_lengths_m() == {"cf1": 9.0}
    assert v.rejections.snapshot() == {"duplicate": 1, "wrong_key": 1, "unexpected": 1}


def test_that_the_view_keeps_every_ping_of_each_link_and_the_report_gives_p50_p95_per_drone(tmp_path: Path) -> None:
    from services.launcher.report import write_report
    from services.monitor.view import MissionView
    from shared.msgs.models import LinkStats

    # Fixture: cf1's bridge reports two seconds of its link, then its link closed; cf2 flies without link stats
    v = MissionView()
    for seq, name in ((1, "cf1"), (2, "cf2")):
        v.feed(f"{K}/agent/{name}/state", encode(AgentState(hdr=hdr("bridge-crazyflie", seq, 1.0), agent=name,
                                                            x_m=0, y_m=0, z_m=0.5, yaw_rad=0)), int(1e9))
    reports = [LinkStats(hdr=hdr("bridge-crazyflie", 3, 1000.0), agent="cf1", rtt_ms=[1.0, 2.0, 3.0],
                         latency_p50_ms=2.0, latency_p95_ms=2.9, telemetry_hz=20.0, rx_hz=30.0, tx_hz=11.0),
               LinkStats(hdr=hdr("bridge-crazyflie", 4, 2000.0), agent="cf1", rtt_ms=[4.0, 5.0],
                         latency_p50_ms=3.0, latency_p95_ms=4.8, telemetry_hz=18.0, rx_hz=28.0, tx_hz=10.0,
                         reconnects=1)]
    for r in reports:
        v.feed(f"{K}/agent/cf1/link", encode(r), int(r.hdr.t_mono_ns))
    live = v.render(int(2.1e9))
    v.feed(f"{K}/agent/cf1/link", encode(LinkStats(hdr=hdr("bridge-crazyflie", 5, 3000.0), agent="cf1", up=False,
                                                   reconnects=1)), int(3e9))
    # Test
    figures = write_report(tmp_path, v, None, None, {"mission": "m"})
    # Assert: p50 / p95 over all five pings (not the last window's), medians of the rates, the live cells
    cf1 = figures["link"]["cf1"]
    assert (cf1["latency_ms_p50"], cf1["latency_ms_p95"], cf1["latency_ms_max"], cf1["pings"]) == (3.0, 4.8, 5.0, 5)
    assert cf1["telemetry_hz_median"] == 18.0 and cf1["reconnects"] == 1 and set(figures["link"]) == {"cf1"}
    assert figures["samples"]["link_rtt_ms"] == {"cf1": [1.0, 2.0, 3.0, 4.0, 5.0]}
    assert "link_ms" in live and " 3/5 " in live and "down" in v.render(int(3.1e9))
    md = (tmp_path / "report.md").read_text()
    assert "cf1: 3.0 / 4.8 / 5.0 ms over 5 pings; telemetry 18 packets/s" in md and "reconnects 1" in md
