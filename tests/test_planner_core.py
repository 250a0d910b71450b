"""The per-drone planner's state machine on a real map replica: arrival waits for the arrival scan, deadlocks are
broken by detours, refused targets are avoided, teammates' flights are claimed."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from services.planner.drone import DronePlanner, TeammateViews
from services.planner.settings import PlannerSettings
from shared.msgs.models import AgentState, Goal, Header, MapDelta, MapInfo, MapSnapshot
from shared.planning.registry import make_planner
from shared.world.belief import Belief
from shared.world.cells import FREE
from shared.world.config import WorldConfig
from shared.world.mapgen import generate_map
from shared.world.replica import MapFrame, MapReplica, reach_cells
from shared.world.view import Decision


def hdr(seq: int = 1) -> Header:
    return Header(sender="test", seq=seq, t_mono_ns=seq, t_wall_ns=0)


def setup(team: tuple[str, ...] = ("cf1", "cf2")) -> tuple[DronePlanner, MapFrame]:
    grid = generate_map(0)
    cfg = WorldConfig()
    sensor = Belief(grid.gt, reach_cells(cfg))
    rep = MapReplica(*grid.shape, cfg)
    written, passed = sensor.footprint(grid.start_cell, 0.0, 360.0, cfg.range_cells)
    rep.apply(rep.interior(written), sensor.gt_pad.ravel()[written], rep.interior(passed))
    data, passes = rep.snapshot_bytes()
    h, w = grid.shape
    info = MapInfo(hdr=hdr(), name=grid.name, height=h, width=w, cell_m=cfg.cell_size_m,
                   start_col=grid.start_cell[0], start_row=grid.start_cell[1], n_free=grid.n_free)
    core = DronePlanner(PlannerSettings(agent="cf1", team=team, planner="explorer"), info, make_planner("explorer"))
    core.sync.load_snapshot(MapSnapshot(hdr=hdr(), rev=1, height=h, width=w, data=data, passes=passes))
    return core, MapFrame(grid.start_cell, cfg.cell_size_m)


def state(agent: str, x: float, y: float, goal: int = -1, at: bool = True, seq: int = 1) -> AgentState:
    return AgentState(hdr=hdr(seq), agent=agent, x_m=x, y_m=y, z_m=1.0, yaw_rad=math.radians(270), goal_id=goal,
                      at_goal=at)


def cf1_at_start_and_a_neighbour() -> tuple[DronePlanner, int, tuple[float, float]]:
    """cf1's core with cf1 at the start, a neighbour node of cf1's node, and that node's map position [m]."""
    core, frame = setup()
    core.on_state(state("cf1", 0.0, 0.0), now=0.0)
    v = core.view()
    nb = int(v.graph.neighbours(v.node)[0])
    return core, nb, frame.to_m(v.graph.xy[nb])


def test_that_the_first_decision_waits_for_the_drones_own_scan() -> None:
    core, _ = setup()
    core.on_state(state("cf1", 0.0, 0.0), now=0.0)
    assert not core.ready(now=0.1)
    core.sync.on_delta(MapDelta(hdr=hdr(), rev=2, base_rev=1, cells=b"", values=b"", source="cf1"))
    assert core.ready(now=0.2)
    it = core.decide(lambda: hdr(5), now=0.2)
    assert it is not None and core.phase == "wait_goal" and it.trigger_t_mono_ns == 0  # first: not traced


def test_that_after_arrival_it_waits_for_the_arrival_scan_then_decides() -> None:
    core, _ = setup()
    core.on_state(state("cf1", 0.0, 0.0), now=0.0)
    core.sync.on_delta(MapDelta(hdr=hdr(), rev=2, base_rev=1, cells=b"", values=b"", source="cf1"))
    it = core.decide(lambda: hdr(5), now=0.0)
    assert it is not None
    core.on_goal(Goal(hdr=hdr(), agent="cf1", goal_id=0, x_m=it.x_m, y_m=it.y_m, z_m=1, yaw_rad=it.yaw_rad,
                      intent_seq=5), now=0.0)
    assert core.phase == "flying" and not core.ready(now=0.5)
    core.on_state(state("cf1", it.x_m, it.y_m, goal=0, at=True, seq=9), now=1.0)
    assert core.phase == "arrived" and not core.ready(now=1.01)
    core.sync.on_delta(MapDelta(hdr=hdr(), rev=3, base_rev=2, cells=b"", values=b"", source="cf1", arrival_goal_id=0))
    assert core.ready(now=1.02)
    it2 = core.decide(lambda: hdr(6), now=1.02)
    assert it2 is not None and it2.trigger_t_mono_ns == 9  # traced from the arrival state


def test_that_a_pending_intent_is_sent_again_as_soon_as_states_come_back_after_a_gap() -> None:
    core, _ = setup()
    core.on_state(state("cf1", 0.0, 0.0), now=0.0)
    core.sync.on_delta(MapDelta(hdr=hdr(), rev=2, base_rev=1, cells=b"", values=b"", source="cf1"))
    it = core.decide(lambda: hdr(5), now=0.0)
    assert it is not None and core.phase == "wait_goal"
    core.on_state(state("cf1", 0.0, 0.0, seq=2), now=0.5)  # no gap: still waiting out goal_timeout_s
    assert not core.ready(now=0.6)
    core.on_state(state("cf1", 0.0, 0.0, seq=3), now=0.5 + core.s.link_gap_s + 0.2)  # link was down
    t = 0.5 + core.s.link_gap_s + 0.21
    assert t - 0.0 < core.s.goal_timeout_s and core.ready(now=t)
    again = core.decide(lambda: hdr(6), now=t)
    assert again is not None and (again.x_m, again.y_m) == (it.x_m, it.y_m) and again.hdr.seq == 6


def test_that_a_goal_the_drone_never_took_up_is_asked_for_again() -> None:
    core, _ = setup()
    core.on_state(state("cf1", 0.0, 0.0), now=0.0)
    core.sync.on_delta(MapDelta(hdr=hdr(), rev=2, base_rev=1, cells=b"", values=b"", source="cf1"))
    it = core.decide(lambda: hdr(5), now=0.0)
    assert it is not None
    core.on_goal(Goal(hdr=hdr(), agent="cf1", goal_id=4, x_m=it.x_m, y_m=it.y_m, z_m=1, yaw_rad=it.yaw_rad,
                      intent_seq=5), now=0.1)
    core.on_state(state("cf1", 0.0, 0.0, goal=3, seq=2), now=0.1 + core.s.goal_timeout_s / 2)
    assert core.phase == "flying"  # the goal may still be on its way
    core.on_state(state("cf1", 0.0, 0.0, goal=3, seq=3), now=0.2 + core.s.goal_timeout_s)
    assert core.phase == "wait_goal" and core.ready(now=0.3 + core.s.goal_timeout_s)
    assert core.decide(lambda: hdr(7), now=0.3 + core.s.goal_timeout_s) is not None


def test_that_a_target_where_a_teammate_stands_is_replaced_by_a_free_neighbour() -> None:
    core, frame = setup()
    core.on_state(state("cf1", 0.0, 0.0), now=0.0)
    v = core.view()
    nbrs = v.graph.neighbours(v.node)
    assert nbrs.size >= 2
    taken = int(nbrs[0])
    x, y = frame.to_m(v.graph.xy[taken])
    core.on_state(state("cf2", x, y), now=0.0)
    v = core.view()
    assert taken in core.blocked_nodes(v)
    d = core._detour(v, Decision(taken, 90.0, taken))
    assert d.target_node != taken and d.target_node in set(nbrs.tolist())
    free = core._detour(v, Decision(int(nbrs[1]), 90.0, None))
    assert free.target_node == int(nbrs[1]) or int(nbrs[1]) in core.blocked_nodes(v)


def test_that_a_refused_target_is_avoided_for_the_next_decisions() -> None:
    core, _ = setup()
    core.on_state(state("cf1", 0.0, 0.0), now=0.0)
    core.sync.on_delta(MapDelta(hdr=hdr(), rev=2, base_rev=1, cells=b"", values=b"", source="cf1"))
    it = core.decide(lambda: hdr(5), now=0.0)
    assert it is not None
    target = core.sent_node
    core.on_goal(Goal(hdr=hdr(), agent="cf1", goal_id=0, x_m=0.0, y_m=0.0, z_m=1, yaw_rad=0.0, intent_seq=5,
                      hold=True, reason="crossing"), now=0.0)
    assert target in core.blocked_nodes(core.view())


def test_that_a_flying_teammates_view_is_claimed() -> None:
    core, nb, (gx, gy) = cf1_at_start_and_a_neighbour()
    core.on_state(state("cf2", 0.0, 0.0, goal=3, at=False), now=0.0)
    core.on_goal(Goal(hdr=hdr(), agent="cf2", goal_id=3, x_m=gx, y_m=gy, z_m=1, yaw_rad=math.radians(90),
                      intent_seq=1), now=0.0)
    v = core.view()
    assert v.claimed_cells is not None and v.claimed_cells.size > 0
    assert v.team_nodes[1] == nb and np.isclose(v.team_headings_deg[1], 90.0) and 1 in v.claims


def test_that_a_teammates_expected_view_is_worked_out_once_per_goal_and_keeps_only_cells_still_unknown() -> None:
    # Fixture: cf2 flies to a neighbour of cf1's start; count the move-gains the view works out
    core, _nb, (gx, gy) = cf1_at_start_and_a_neighbour()
    computed: list[str] = []

    class Counting(TeammateViews):
        def cells(self, agent: str, g: Goal, compute: Callable[[], np.ndarray]) -> np.ndarray:
            def counted() -> np.ndarray:
                computed.append(agent)
                return compute()
            return super().cells(agent, g, counted)

    core.teammate_views = Counting()
    goal = Goal(hdr=hdr(), agent="cf2", goal_id=3, x_m=gx, y_m=gy, z_m=1, yaw_rad=math.radians(90), intent_seq=1)
    core.on_goal(goal, now=0.0)
    # Test: three decisions' views while cf2 flies on, then a new goal
    core.on_state(state("cf2", 0.0, 0.0, goal=3, at=False), now=0.0)
    first = core.view().claimed_cells
    core.on_state(state("cf2", gx / 2, gy / 2, goal=3, at=False, seq=2), now=0.5)
    assert first is not None and first.size > 0
    again = core.view().claimed_cells
    assert again is not None and np.array_equal(again, first) and computed == ["cf2"]  # once per goal
    flat = core.map.belief.belief_pad.ravel()
    flat[first[: first.size // 2]] = FREE  # half of them seen meanwhile
    left = core.view().claimed_cells
    assert left is not None and np.array_equal(left, first[first.size // 2:]) and computed == ["cf2"]
    core.on_goal(goal.model_copy(update={"goal_id": 4, "intent_seq": 2}), now=1.0)
    core.on_state(state("cf2", gx / 2, gy / 2, goal=4, at=False, seq=3), now=1.0)
    core.view()
    assert computed == ["cf2", "cf2"]  # a new goal: worked out again


def test_that_a_lost_teammate_blocks_its_last_pose_but_has_no_share_target_claim_or_view() -> None:
    # Fixture: cf2 flies to a neighbour of the start, then its link is lost on the way
    core, _nb, (gx, gy) = cf1_at_start_and_a_neighbour()
    core.on_goal(Goal(hdr=hdr(), agent="cf2", goal_id=3, x_m=gx, y_m=gy, z_m=1, yaw_rad=math.radians(90),
                      intent_seq=1), now=0.0)
    lost = state("cf2", 0.0, 0.0, goal=3, at=False).model_copy(update={"mode": "lost"})
    # Test
    core.on_state(lost, now=0.0)
    v = core.view()
    # Assert: cf2 is out of the team's plan (no share of the viewpoints, no claim, its flight reveals nothing for
    # cf1's gains), and where it was last seen (it may hover there) is no target for cf1
    assert v.n_agents == 1 and v.agent_id == 0 and not v.claims
    assert v.claimed_cells is not None and v.claimed_cells.size == 0
    assert v.node in core.blocked_nodes(v)


def test_that_orphaned_and_landed_teammates_get_no_share_and_a_landed_one_blocks_nothing() -> None:
    # Fixture: a team of three, cf2 and cf3 hovering at neighbours of cf1's node
    core, frame = setup(("cf1", "cf2", "cf3"))
    core.on_state(state("cf1", 0.0, 0.0), now=0.0)
    v = core.view()
    nbrs = [int(n) for n in v.graph.neighbours(v.node)[:2]]
    for a, node in zip(("cf2", "cf3"), nbrs, strict=True):
        x, y = frame.to_m(v.graph.xy[node])
        core.on_state(state(a, x, y), now=0.0)
    assert core.view().n_agents == 3 and set(nbrs) <= core.blocked_nodes(core.view())
    # Test: cf2's planner is lost (it still hovers), then cf3 lands
    core.set_orphans({"cf2"})
    orphaned = core.view()
    x, y = frame.to_m(v.graph.xy[nbrs[1]])
    core.on_state(state("cf3", x, y).model_copy(update={"mode": "landed"}), now=0.1)
    landed = core.view()
    # Assert: the plan is shared by the drones still exploring, cf2's hover point stays blocked, cf3's spot is free
    assert orphaned.n_agents == 2 and orphaned.agent_id == 0
    assert landed.n_agents == 1 and landed.agent_id == 0
    assert nbrs[0] in core.blocked_nodes(landed) and nbrs[1] not in core.blocked_nodes(landed)


def test_that_deltas_arriving_out_of_order_wait_for_the_missing_one_and_an_overflowing_gap_re_syncs() -> None:
    from services.planner.replica_sync import REORDER_WINDOW
    from shared.msgs.cells import pack_cells, pack_values

    core, _ = setup()
    cell = int(core.map.n_cells // 2)  # any cell index

    def delta(base: int, c: int) -> MapDelta:
        return MapDelta(hdr=hdr(base + 10), rev=base + 1, base_rev=base, cells=pack_cells(np.array([c])),
                        values=pack_values(np.array([255], dtype=np.uint8)), source="cf2")

    core.sync.on_delta(delta(2, cell + 1))  # early: rev 1 -> 2 has not come yet
    core.sync.on_delta(delta(3, cell + 2))
    assert core.map.rev == 1 and core.sync.synced
    core.sync.on_delta(delta(1, cell))  # the missing one: all three apply, in order
    assert core.map.rev == 4 and not core.sync.early
    core.sync.on_delta(delta(2, cell))  # a late copy of an applied one changes nothing
    assert core.map.rev == 4
    for i in range(REORDER_WINDOW + 1):  # rev 4 -> 5 is lost and more deltas wait than are held: re-sync
        core.sync.on_delta(delta(5 + i, cell))
    assert not core.sync.synced and core.sync.need_snapshot and core.sync.resyncs == 1


def test_that_a_lost_delta_is_asked_for_again_and_a_gap_that_stays_open_re_syncs() -> None:
    from shared.msgs.cells import pack_cells, pack_values

    core, _ = setup()
    r = core.s.delta_recovery
    cell = int(core.map.n_cells // 2)

    def delta(base: int) -> MapDelta:
        return MapDelta(hdr=hdr(base + 10), rev=base + 1, base_rev=base, cells=pack_cells(np.array([cell + base])),
                        values=pack_values(np.array([255], dtype=np.uint8)), source="cf2")

    # revisions 2 and 3 are lost, 4 and 5 arrive
    core.sync.on_delta(delta(3))
    core.sync.on_delta(delta(4))
    assert core.sync.missing_revs(0.0) == []  # noticed now; a reordered delta may still come
    assert core.sync.missing_revs(r.wait_s) == [2, 3]
    assert core.sync.missing_revs(r.wait_s + 0.01) == []  # asked already: again only after retry_s
    core.sync.on_delta(delta(1))  # the map server's answer for 2: the gap is partly filled
    assert core.map.rev == 2
    assert core.sync.missing_revs(r.wait_s + r.retry_s + 0.01) == [3]  # what is left, asked again
    core.sync.on_delta(delta(2))
    assert core.map.rev == 5 and core.sync.missing_revs(1.0) == [] and core.sync.revs_asked == 3
    # the newest delta lost and nothing after it: the mission's revision shows it
    core.sync.on_mission_rev(6)
    assert core.sync.missing_revs(2.0) == [] and core.sync.missing_revs(2.0 + r.wait_s + 1e-6) == [6]
    # never answered: a snapshot re-sync once the gap is older than give_up_s
    assert core.sync.missing_revs(2.0 + r.give_up_s + 0.01) == []
    assert not core.sync.synced and core.sync.need_snapshot and core.sync.resyncs == 1


def test_that_a_standby_takes_over_lost_planners_and_drones_no_planner_was_heard_of() -> None:
    from services.planner.standby import FLYING_RECENT_S, NO_PLANNER_GRACE_S, orphans

    team = ("cf1", "cf2", "cf3")
    flying = {"cf1": 10.0, "cf2": 10.0, "cf3": 10.0, "cf9": 10.0}
    now = 10.2
    # a planner seen and gone: at once
    assert orphans({"cf1": "liveliness token gone"}, flying, {"cf1", "cf2", "cf3"}, team, now, now - 0.5) == {
        "cf1": "liveliness token gone"}
    # a drone whose planner was never heard of (the standby started after it died): only after the grace, and
    # only if it has flown approved goals (else its planner may still be starting with the mission)
    every = {"cf1", "cf2", "cf3", "cf9"}
    assert orphans({}, flying, {"cf1", "cf2"}, team, now, now - NO_PLANNER_GRACE_S + 0.1, every) == {}
    late = orphans({}, flying, {"cf1", "cf2"}, team, now, now - NO_PLANNER_GRACE_S, every)
    assert list(late) == ["cf3"] and "none heard of" in late["cf3"]
    assert orphans({}, flying, {"cf1", "cf2"}, team, now, now - 100, {"cf1", "cf2"}) == {}
    # a drone outside the team, or not flying lately (landed by the arbiter), is left alone
    assert sorted(orphans({"cf9": "gone"}, flying, set(), team, now, now - 100, every)) == ["cf1", "cf2", "cf3"]
    landed = {"cf3": now - FLYING_RECENT_S}
    assert orphans({"cf3": "gone"}, landed, set(), team, now, now - 100) == {}
    # with an empty team, any drone
    assert list(orphans({"cf9": "gone"}, {"cf9": now}, {"cf9"}, (), now, now)) == ["cf9"]


def test_that_a_drone_flying_again_after_a_landing_starts_its_cycle_afresh_from_where_it_is() -> None:
    core, _ = setup()
    core.on_state(state("cf1", 0.0, 0.0), now=0.0)
    core.sync.on_delta(MapDelta(hdr=hdr(), rev=2, base_rev=1, cells=b"", values=b"", source="cf1"))
    it = core.decide(lambda: hdr(5), now=0.0)
    assert it is not None and core.phase == "wait_goal"
    # orphan-landed meanwhile (its planner was stopped), then taken off again by the arbiter
    for t, mode in ((1.0, "landing"), (2.0, "landed"), (9.0, "takeoff")):
        core.on_state(state("cf1", 0.5, 0.0).model_copy(update={"mode": mode}), now=t)
        if core.ready(now=t + 0.01):  # only the pending intent's re-send, as the service loop does
            assert core.phase == "resend" and core.decide(lambda: hdr(6), now=t + 0.01) is not None
    core.on_state(state("cf1", 0.5, 0.0).model_copy(update={"mode": "flying"}), now=9.5)
    assert core.phase == "start" and core.sent is None and core.flights == 1
    assert core.ready(now=9.5)  # decides at once, from where the drone is
    again = core.decide(lambda: hdr(9), now=9.5)
    assert again is not None and again.hdr.seq == 9 and core.phase == "wait_goal"


def test_that_a_standby_plans_for_a_flying_drone_or_one_landed_mid_mission_only() -> None:
    from services.planner.standby import wants_a_planner

    st = state("cf2", 0.0, 0.0)
    assert wants_a_planner(st, complete=False)
    landed = st.model_copy(update={"mode": "landed"})
    assert wants_a_planner(landed, complete=False) and not wants_a_planner(landed, complete=True)
    assert not wants_a_planner(st.model_copy(update={"mode": "estop"}), complete=False)
