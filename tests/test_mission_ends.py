"""The launcher's end conditions (`MissionEnds`), decided on an injected clock."""

from __future__ import annotations

from services.launcher.ending import CommandEnd, MissionEnds

TEAM = ["cf1", "cf2"]


def ends(leads: bool = True) -> MissionEnds:
    return MissionEnds(leads=leads, done_coverage=0.99, stall_s=60.0, max_time_s=1800.0, lead_lost_s=30.0,
                       t_start_s=100.0, operator=CommandEnd(me="launcher-main"))


def check(e: MissionEnds, now: float, **kw: object) -> str | None:
    args: dict[str, object] = {"stopped": False, "lead_end": None, "lead_gone_s": 0.0, "coverage": 0.5,
                               "modes": {"cf1": "flying", "cf2": "flying"}, "team": TEAM}
    args.update(kw)
    end = e.check(now, **args)  # type: ignore[arg-type]
    return None if end is None else end.reason


def test_that_ctrl_c_wins_over_everything_and_the_leads_end_over_coverage() -> None:
    e = ends()
    assert check(e, 101.0, stopped=True, coverage=1.0, lead_end=("launcher-base", "coverage")) == "interrupted"
    end = e.check(101.0, stopped=False, lead_end=("launcher-base", "estop"), lead_gone_s=0.0, coverage=1.0,
                  modes={}, team=TEAM)
    assert end is not None and end.reason == "estop" and end.message == "mission ended by launcher-base: estop"


def test_that_only_the_lead_ends_on_coverage_and_only_another_host_on_a_lost_lead() -> None:
    assert check(ends(leads=True), 101.0, coverage=0.995) == "coverage"
    assert check(ends(leads=False), 101.0, coverage=0.995) is None
    assert check(ends(leads=False), 101.0, lead_gone_s=31.0) == "lead lost"
    assert check(ends(leads=True), 101.0, lead_gone_s=31.0) is None


def test_that_a_mission_with_no_progress_stalls_and_a_long_one_hits_the_time_limit() -> None:
    e = ends()
    assert check(e, 130.0, coverage=0.5) is None
    assert check(e, 150.0, coverage=0.6) is None  # progress: the stall clock starts again
    assert check(e, 209.0, coverage=0.6) is None
    assert check(e, 211.0, coverage=0.6) == "stalled"
    assert check(ends(leads=False), 500.0, coverage=0.6) is None  # another host does not decide a stall
    assert check(ends(leads=False), 1901.0, coverage=0.6) == "time_limit"


def test_that_an_operators_e_stop_ends_the_mission_once_every_drone_confirmed_and_stops_the_stall_clock() -> None:
    e = ends()
    e.operator.on_command("estop", "operator-cli", "test", 10.0)  # 10 s after the start
    assert check(e, 110.5, modes={"cf1": "estop", "cf2": "flying"}) is None
    assert check(e, 111.0, modes={"cf1": "estop", "cf2": "estop"}) is None  # the linger for watchers
    end = e.check(112.1, stopped=False, lead_end=None, lead_gone_s=0.0, coverage=0.5,
                  modes={"cf1": "estop", "cf2": "estop"}, team=TEAM)
    assert end is not None and end.reason == "estop"
    assert end.message == "mission ended by operator-cli's estop ('test')"
    stuck = ends()
    stuck.operator.on_command("land", "dashboard-main", "", 10.0)
    # 65 s without progress, but a land-all is under way (its wait: 60 s + the linger)
    assert check(stuck, 165.0, coverage=0.5, modes={"cf1": "landed", "cf2": "flying"}) is None
    assert check(stuck, 171.5, coverage=0.5, modes={"cf1": "landed", "cf2": "flying"}) == "land-all"
