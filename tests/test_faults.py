"""The message fault layer (tests only) and the order every subscriber restores (stale and duplicate drops)."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import pytest
from helpers import sentinel_round_trip, wait_until

from shared.bus.faults import RESTART_WINDOW_S, Arrivals, FaultInjector, FaultSettings
from shared.bus.streams import Streams
from shared.bus.zenoh_bus import Bus, BusSettings, free_tcp_endpoint
from shared.errors import ConfigError
from shared.msgs.codec import encode
from shared.msgs.models import AgentState, Header, Observation


def hdr(seq: int, t_s: float, sender: str = "bridge-sim", wall_s: float = 0.0) -> Header:
    return Header(sender=sender, seq=seq, t_mono_ns=int(t_s * 1e9), t_wall_ns=int(wall_s * 1e9))


def test_that_a_fault_spec_parses_and_bad_ones_are_named() -> None:
    f = FaultSettings.parse("drop=0.05,duplicate=0.05,reorder=0.1,delay_ms=5,seed=3,streams=state+goal")
    assert (f.drop, f.duplicate, f.reorder, f.delay_ms, f.seed, f.streams) == (0.05, 0.05, 0.1, 5.0, 3,
                                                                              ("state", "goal"))
    assert f.applies_to("goal") and not f.applies_to("observation")
    assert FaultSettings.parse("drop=0.1").applies_to("observation")
    with pytest.raises(ConfigError, match="lose"):
        FaultSettings.parse("lose=0.1")
    with pytest.raises(ConfigError, match="probability"):
        FaultSettings.parse("drop=1.5")
    with pytest.raises(ConfigError, match="bad value"):
        FaultSettings.parse("seed=x")


def test_that_injected_faults_happen_at_their_rates_and_repeat_with_the_seed() -> None:
    s = FaultSettings(drop=0.05, duplicate=0.05, reorder=0.1, seed=7)
    a, b = FaultInjector(s, "cf1/state"), FaultInjector(s, "cf1/state")
    n = 20_000
    runs = [[a.deliveries(b"x") for _ in range(n)], [b.deliveries(b"x") for _ in range(n)]]
    assert runs[0] == runs[1]  # same seed and subscription: the same faults
    assert abs(a.counts["dropped"] / n - 0.05) < 0.01
    assert abs(a.counts["duplicated"] / (n - a.counts["dropped"]) - 0.05) < 0.01
    assert abs(a.counts["reordered"] / (n - a.counts["dropped"]) - 0.1) < 0.01
    assert all(d >= 0.03 for out in runs[0] for d, _ in out[:1] if len(out) and d > 0.02)
    other = FaultInjector(s, "cf2/state")  # another subscriber gets faults of its own
    assert [other.deliveries(b"x") for _ in range(200)] != runs[0][:200]


def test_that_a_latest_stream_drops_older_and_repeated_messages_but_takes_a_restarted_sender() -> None:
    arr = Arrivals(latest=True)
    key = "marvel/m/agent/cf1/state"
    assert arr.accept(hdr(2, 100.0), key) is None
    assert arr.accept(hdr(2, 100.0), key) == "duplicate"
    assert arr.accept(hdr(1, 99.9), key) == "stale"  # overtaken
    assert arr.accept(hdr(1, 99.9), "marvel/m/agent/cf2/state") is None  # another key has its own newest
    assert arr.accept(hdr(3, 100.1), key) is None
    assert arr.accept(hdr(1, 100.1 - RESTART_WINDOW_S - 1), key) is None  # a restart on another clock
    every = Arrivals(latest=False)
    assert every.accept(hdr(5, 1.0), key) is None and every.accept(hdr(4, 0.9), key) is None  # order kept
    assert every.accept(hdr(5, 1.0), key) == "duplicate"


def test_that_subscribers_over_real_zenoh_see_each_message_once_and_never_an_older_state_after_a_newer() -> None:
    ep = free_tcp_endpoint()
    with Bus(BusSettings(mission="flt", listen=(ep,), mode="router"), "router", "t"):
        faults = "duplicate=0.5,reorder=0.3,reorder_ms=20,seed=2"
        sub = Bus(BusSettings(mission="flt", connect=(ep,), faults=faults), "arbiter", "main")
        pub = Bus(BusSettings(mission="flt", connect=(ep,)), "bridge", "sim")
        states: list[int] = []
        obs: list[int] = []
        lock = threading.Lock()

        def on_state(m: AgentState, _k: str) -> None:
            with lock:
                states.append(m.hdr.seq)

        def on_obs(m: Observation, _k: str) -> None:
            with lock:
                obs.append(m.hdr.seq)

        sub.subscribe(Streams.STATE, on_state)
        sub.subscribe(Streams.OBSERVATION, on_obs)
        sentinel_round_trip(sub, pub)
        n = 300
        for _ in range(n):
            h = pub.stamp()
            pub.publish(Streams.STATE, AgentState(hdr=h, agent="cf1", x_m=0, y_m=0, z_m=1, yaw_rad=0),
                        agent="cf1")
            pub.publish(Streams.OBSERVATION, Observation(hdr=h, agent="cf1", cells=b"", values=b""), agent="cf1")
            time.sleep(0.002)
        sentinel_round_trip(sub, pub)  # every put above has arrived; the reorder fault may still hold some back

        def settled() -> bool:
            with lock:
                return len(obs) == n and len(states) + sub.rejections.snapshot().get("stale", 0) == n

        wait_until(settled, 5.0)
        with lock:
            got_states, got_obs = list(states), list(obs)
        rej = sub.rejections.snapshot()
        sub.close()
        pub.close()
    assert got_states == sorted(got_states) and len(set(got_states)) == len(got_states)  # newest only, once
    assert sorted(got_obs) == list(range(1, n + 1))  # every observation exactly once, in some order
    assert got_obs != sorted(got_obs)  # (the reorder happened)
    assert rej.get("duplicate", 0) > 0.3 * n and rej.get("stale", 0) > 0
    assert len(got_states) + rej.get("stale", 0) == n  # every state delivered or counted stale


def test_that_a_replayed_old_message_stays_stale_while_a_restarted_sender_is_taken() -> None:
    arr = Arrivals(latest=True)
    key = "marvel/m/agent/cf1/state"
    assert arr.accept(hdr(500, 100.0, wall_s=5000.0), key) is None
    # a copy of a message recorded 30 s ago (the hostile flood's replay): old by both clocks
    assert arr.accept(hdr(20, 70.0, wall_s=4970.0), key) == "stale"
    # the sender restarted (a new process: its monotonic clock and seq start anew, its wall clock goes on)
    assert arr.accept(hdr(1, 3.0, wall_s=5000.5), key) is None
    assert arr.accept(hdr(2, 3.05, wall_s=5000.55), key) is None


def test_that_a_drones_message_on_another_drones_key_is_refused_and_counted() -> None:
    ep = free_tcp_endpoint()
    router = Bus(BusSettings(mission="wk", listen=(ep,), mode="router"), "router", "t")
    sub = Bus(BusSettings(mission="wk", connect=(ep,)), "monitor", "t")
    pub = Bus(BusSettings(mission="wk", connect=(ep,)), "bridge", "sim")
    try:
        got: list[tuple[str, str]] = []
        sub.subscribe(Streams.STATE, lambda m, k: got.append((m.agent, k)))
        sentinel_round_trip(sub, pub)
        st = AgentState(hdr=pub.stamp(), agent="cf1", x_m=0.0, y_m=0.0, z_m=1.0, yaw_rad=0.0, mode="flying")
        pub.put_raw(pub.keys.of(Streams.STATE, agent="cf3"), encode(st))  # cf1's state on cf3's key
        pub.publish(Streams.STATE, st.model_copy(update={"hdr": pub.stamp()}), agent="cf1")
        sentinel_round_trip(sub, pub)  # both puts have arrived
        assert got == [("cf1", "marvel/wk/agent/cf1/state")]
        assert sub.rejections.snapshot().get("wrong_key") == 1
    finally:
        for b in (pub, sub, router):
            b.close()


def test_that_a_goal_past_its_lifespan_is_expired() -> None:
    from shared.msgs.models import Goal, goal_expired

    g = Goal(hdr=Header(sender="arbiter-main", seq=1, t_mono_ns=0, t_wall_ns=10**12), agent="cf1", goal_id=1,
             x_m=0, y_m=0, z_m=1, yaw_rad=0, intent_seq=1, lifespan_s=2.0)
    assert not goal_expired(g, 10**12 + int(1.9e9))
    assert goal_expired(g, 10**12 + int(2.1e9))


def check_duplicates_change_nothing(recording: Path, map_spec: str) -> None:
    """RL-04 (docs/reliability.md §5): a mission's recorded observations, each delivered twice (and neighbours swapped),
    through the subscriber's duplicate filter into a map server: the same final map, cell by cell, as each once. Without
    the filter the sticky-frontier pass counts would differ (the negative control)."""
    import random

    from services.map_server.service import MapServer, MapServerSettings
    from services.monitor.recording import read_recording
    from shared.msgs.codec import decode

    obs = [(key, o) for _t, _w, key, p in read_recording(recording)
           if key.endswith("/observation") and (o := decode(p, Observation)) is not None]
    assert len(obs) > 50
    rng = random.Random(0)
    doubled = [x for pair in obs for x in (pair, pair)]
    for i in range(0, len(doubled) - 1, 7):  # some neighbours swapped
        doubled[i], doubled[i + 1] = doubled[i + 1], doubled[i]
    rng.shuffle(doubled[-20:])

    def final_map(stream: list[tuple[str, Observation]], dedupe: bool) -> tuple[bytes, bytes]:
        bus = Bus(BusSettings(mission="dup", mode="peer"), "map-server", "main")
        try:
            srv = MapServer(MapServerSettings(map=map_spec), bus)
            arr = Arrivals(latest=False)
            for key, o in stream:
                if not dedupe or arr.accept(o.hdr, key) is None:
                    srv.on_observation(o)
            snap = srv.snapshot()
            return snap.data, snap.passes
        finally:
            bus.close()

    once = final_map(obs, dedupe=True)
    assert final_map(doubled, dedupe=True) == once
    assert final_map(doubled, dedupe=False) != once  # duplicates that got through would count passes twice


@pytest.mark.timeout(400)
def test_that_a_mission_with_lossy_links_everywhere_recovers_its_scans_and_keeps_its_invariants(
        tmp_path: Path) -> None:
    """RL-04 (docs/reliability.md §5) on one map: 5 % drops, 5 % duplicates and 10 % reorders on every stream of every
    service. The team reaches 99 %, the map server asks the sensor again for every scan it missed and gives none up, the
    recorded flight keeps the separation and the fence, and its observations merged twice give the same map (the
    campaign on val maps has the path-length figure)."""
    import re

    from helpers import start_up, stop
    from safety import assert_safe

    proc, _ep = start_up(tmp_path, "lossy", 4, "generated:0", "--speed", "20", "--max-time", "250",
                         "--faults", "drop=0.05,duplicate=0.05,reorder=0.1,seed=4")
    try:
        rc = proc.wait(300)
    finally:
        stop([proc])
    run = tmp_path / "latest"
    report = json.loads((run / "report.json").read_text())
    assert rc == 0 and report["end_reason"] == "coverage", (tmp_path / "up.log").read_text()[-2000:]
    log = (run / "logs" / "map-server.log").read_text()
    m = re.search(r"scans: (\d+) asked for again and merged, (\d+) given up, (\d+) copies ignored", log)
    assert m is not None, log[-2000:]
    recovered, lost, copies = (int(x) for x in m.groups())
    print(f"lossy mission: {recovered} scans recovered, {lost} given up, {copies} copies ignored; "
          f"longest path {report['max_path_m']:.1f} m")
    assert recovered > 0 and lost == 0
    # every map delta a planner missed was asked for again and published again; no planner re-synced its replica
    served = re.search(r"deltas: (\d+) published again when a planner asked, (\d+) asked for", log)
    assert served is not None and int(served.group(1)) > 0, log[-2000:]
    asked = resyncs = 0
    for planner_log in (run / "logs").glob("planner-*.log"):
        p = re.search(r"map deltas: (\d+) revisions asked for again, (\d+) snapshot re-syncs", planner_log.read_text())
        assert p is not None, planner_log.read_text()[-2000:]
        asked, resyncs = asked + int(p.group(1)), resyncs + int(p.group(2))
    print(f"map deltas: {asked} asked for again by the planners, {served.group(1)} published again, "
          f"{resyncs} re-syncs")
    assert asked > 0 and resyncs == 0
    assert_safe(run, "generated:0", 4)
    check_duplicates_change_nothing(run / "mission.mcap", "generated:0")
