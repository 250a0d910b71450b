"""The arbiter's decisions between messages (`shared.coord.arbiter_loop.ArbiterLoop`), with the time passed in: the
start-up gate, the e-stop / land-all latch and relay, the orphan landing and the cut-off planning host."""

from __future__ import annotations

import itertools

from shared.coord.arbiter_loop import ArbiterLoop
from shared.coord.orphans import LAND_REASON
from shared.msgs.models import AgentState, EStop, Header, Intent, LandAll

SENDER = "arbiter-main"


def make_loop(**kw: float) -> ArbiterLoop:
    seq = itertools.count(1)
    return ArbiterLoop(lambda: Header(sender=SENDER, seq=next(seq), t_mono_ns=0, t_wall_ns=0), SENDER, **kw)


def hdr(sender: str = "planner-cf1") -> Header:
    return Header(sender=sender, seq=7, t_mono_ns=0, t_wall_ns=0)


def state(agent: str, x: float, y: float, mode: str = "flying", goal_id: int = -1) -> AgentState:
    return AgentState(hdr=hdr(f"bridge-{agent}"), agent=agent, x_m=x, y_m=y, z_m=1.0, yaw_rad=0.0, mode=mode,
                      goal_id=goal_id)


def intent(agent: str, x: float, y: float) -> Intent:
    return Intent(hdr=hdr(f"planner-{agent}"), agent=agent, x_m=x, y_m=y, yaw_rad=0.0)


def test_that_intents_before_the_gate_opens_wait_and_only_the_newest_per_drone_is_answered() -> None:
    loop = make_loop(settle_s=1.0)
    loop.on_state(state("cf1", 0.0, 0.0), t_s=10.0, now_s=10.0)
    loop.on_state(state("cf2", 8.0, 0.0), t_s=10.0, now_s=10.0)
    assert loop.on_intent(intent("cf1", 2.0, 0.0), now_s=10.2) == []
    assert loop.on_intent(intent("cf1", 3.0, 0.0), now_s=10.3) == []  # replaces the first
    assert loop.tick(10.4, {}, True).goals == []  # still settling
    out = loop.tick(11.1, {}, True)
    assert [(g.agent, g.x_m, g.hold) for g in out.goals] == [("cf1", 3.0, False)]
    assert out.infos and "1 waiting intents" in out.infos[0]
    assert [(g.agent, g.hold) for g in loop.on_intent(intent("cf2", 8.0, 4.0), now_s=11.2)] == [("cf2", False)]


def test_that_an_operators_estop_latches_holds_every_goal_and_is_relayed_every_period_and_never_replaced() -> None:
    loop = make_loop(settle_s=0.0, relay_every_s=1.0)
    loop.on_state(state("cf1", 0.0, 0.0), t_s=0.0, now_s=0.0)
    loop.on_command(EStop(hdr=hdr("operator-cli"), reason="button"))
    loop.on_command(LandAll(hdr=hdr("operator-cli"), reason="later"))  # an e-stop is final
    first = loop.tick(0.0, {}, True).commands
    assert [(type(c).__name__, c.reason, c.hdr.sender) for c in first] == [("EStop", "relay: button", SENDER)]
    assert loop.tick(0.5, {}, True).commands == []
    assert [c.reason for c in loop.tick(1.0, {}, True).commands] == ["relay: button"]
    loop.on_command(first[0])  # its own relay heard back: changes nothing
    assert isinstance(loop.latched, EStop) and loop.latched.reason == "button"
    (g,) = loop.on_intent(intent("cf1", 2.0, 0.0), now_s=1.1)
    assert g.hold and g.reason


def test_that_a_land_all_is_relayed_as_a_land_all() -> None:
    loop = make_loop(settle_s=0.0)
    loop.on_command(LandAll(hdr=hdr("operator-cli"), reason="done"))
    assert [type(c).__name__ for c in loop.tick(0.0, {}, True).commands] == ["LandAll"]


def test_that_a_drone_whose_planner_is_lost_is_landed_after_the_delay_but_not_while_no_planner_is_heard() -> None:
    loop = make_loop(settle_s=0.0, orphan_land_s=2.0)
    for a, x in (("cf1", 0.0), ("cf2", 8.0)):
        loop.on_state(state(a, x, 0.0), t_s=0.0, now_s=0.0)
    lost = {"cf2": "no heartbeat"}
    out = loop.tick(0.0, lost, any_planner=True)
    assert out.goals == [] and any("cf2: its planner is lost" in w for w in out.warnings)
    out = loop.tick(2.1, lost, any_planner=True)
    assert [(g.agent, g.land, g.x_m, g.z_m) for g in out.goals] == [("cf2", True, 8.0, 0.0)]
    assert out.goals[0].reason.startswith(LAND_REASON)
    # the planning host cut off: nobody heard, nobody landed
    cut = make_loop(settle_s=0.0, orphan_land_s=2.0)
    cut.on_state(state("cf1", 0.0, 0.0), t_s=0.0, now_s=0.0)
    assert cut.tick(0.0, {"cf1": "no heartbeat"}, any_planner=False).goals == []
    assert cut.tick(5.0, {"cf1": "no heartbeat"}, any_planner=False).goals == []
