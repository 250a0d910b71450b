"""The pure rules of motion capture (`services.fleet.mocap`): the mocap frame in the arena, jumps refused."""

from __future__ import annotations

import math
import time

import pytest

from services.fleet.mocap import BodyTrack, MocapFrame


def _yaw(q: tuple[float, float, float, float]) -> float:
    x, y, z, w = q
    return math.degrees(math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def test_that_the_mocap_frame_turns_and_shifts_positions_and_headings_into_the_arena() -> None:
    frame = MocapFrame(yaw_deg=90.0, offset_m=(1.0, -2.0, 0.1))
    h = math.radians(30.0)
    pos, quat = frame.to_arena((1.0, 0.0, 0.5), (0.0, 0.0, math.sin(h / 2), math.cos(h / 2)))
    assert pos == pytest.approx((1.0, -1.0, 0.6))  # x turned onto y, then shifted
    assert _yaw(quat) == pytest.approx(120.0) and math.hypot(*quat) == pytest.approx(1.0)
    tilt = (math.sin(0.1), 0.0, 0.0, math.cos(0.1))  # a roll stays a roll about the turned axis
    _, q2 = frame.to_arena((0.0, 0.0, 0.0), tilt)
    assert q2 == pytest.approx((math.sin(0.1) * math.cos(math.pi / 4), math.sin(0.1) * math.sin(math.pi / 4),
                                math.cos(0.1) * math.sin(math.pi / 4), math.cos(0.1) * math.cos(math.pi / 4)))
    assert MocapFrame().to_arena((1.0, 2.0, 3.0), (0.0, 0.0, 0.0, 1.0)) == ((1.0, 2.0, 3.0), (0.0, 0.0, 0.0, 1.0))


def test_that_a_jump_faster_than_possible_is_refused_and_counted_and_a_long_gap_allows_more() -> None:
    t = BodyTrack()
    assert t.unseen_s(0.0) == math.inf
    assert t.offer((0.0, 0.0, 0.5), 0.00, max_speed_m_s=2.0) == "ok"
    assert t.offer((0.01, 0.0, 0.5), 0.01, max_speed_m_s=2.0) == "ok"  # 1 m/s
    assert t.offer((1.0, 0.0, 0.5), 0.02, max_speed_m_s=2.0) == "jump"  # 99 m/s: a ghost or a swapped body
    assert (t.accepted, t.jumps, t.last_xyz_m) == (2, 1, (0.01, 0.0, 0.5))
    assert t.unseen_s(0.52) == pytest.approx(0.51)
    assert t.offer((1.0, 0.0, 0.5), 1.01, max_speed_m_s=2.0) == "ok"  # 1 m in 1 s after a gap: possible


def _settings(**kw: object) -> object:
    from services.fleet.mocap import MocapSettings

    base: dict[str, object] = {"system": "vrpn", "hostname": "h", "bodies": {"cf1": "CF1", "cf2": "CF2"},
                               "rate_hz": 50.0, "lost_s": 0.5, "system_lost_s": 1.0}
    return MocapSettings(**{**base, **kw})  # type: ignore[arg-type]


def test_that_the_watch_sends_at_its_rate_in_the_arena_frame_and_loses_each_body_once() -> None:
    from services.fleet.mocap import FIRST_POSE_S, MocapFrame, MocapWatch

    s = _settings(position_only=frozenset({"cf2"}), frame=MocapFrame(yaw_deg=90.0))
    w = MocapWatch(s, 0.0)  # type: ignore[arg-type]
    ident = (0.0, 0.0, 0.0, 1.0)
    sent: dict[str, int] = {"cf1": 0, "cf2": 0}
    for k in range(100):  # 1 s of frames at 100 Hz, cf2 only for the first half
        t = 0.01 * k
        bodies = {"CF1": ((1.0, 0.0, 0.5), ident), "stranger": ((0.0, 0.0, 0.0), ident)}
        if t < 0.5:
            bodies["CF2"] = ((0.0, 1.0, 0.5), ident)
        out = w.frame(bodies, t)
        for drone, pos, q in out.send:
            sent[drone] += 1
            if drone == "cf1":
                assert pos == pytest.approx((0.0, 1.0, 0.5)) and q is not None  # turned by the frame's 90 deg
            else:
                assert q is None  # position only
        assert out.lost == []  # cf2 unseen for at most 0.5 s within this second
    assert sent["cf1"] == 50 and sent["cf2"] == 25  # 50 Hz of the 100 Hz frames
    assert w.check(1.0) == ["cf2"] and w.check(1.1) == [] and not w.down  # unseen 0.5 s: lost, once
    assert w.frame({"CF2": ((0.0, 1.0, 0.5), ident)}, 1.2).send == []  # a lost drone gets no more poses
    assert w.check(2.3) == ["cf1"] and w.down  # the whole system silent for 1 s
    never = MocapWatch(s, 10.0)  # type: ignore[arg-type]
    assert never.check(10.0 + FIRST_POSE_S - 0.1) == [] and not never.down  # the first pose may take a while
    assert never.check(10.0 + FIRST_POSE_S + 0.1) == ["cf1", "cf2"] and never.down
    nan = MocapWatch(s, 0.0)  # type: ignore[arg-type]
    assert nan.frame({"CF1": ((math.nan, 0.0, 0.0), ident)}, 0.1).send == [] and nan.tracks["cf1"].accepted == 0


class _FakeClient:
    """The `motioncapture` client's surface: frames every 10 ms with what `bodies` holds."""

    def __init__(self) -> None:
        self.bodies: dict[str, tuple[tuple[float, float, float], tuple[float, float, float, float]]] = {}

    def waitForNextFrame(self) -> None:
        time.sleep(0.01)

    @property
    def rigidBodies(self) -> dict[str, object]:
        from types import SimpleNamespace as NS

        return {n: NS(position=list(p), rotation=NS(x=q[0], y=q[1], z=q[2], w=q[3]))
                for n, (p, q) in self.bodies.items()}


class _Link:
    def __init__(self) -> None:
        self.poses: list[tuple[float, ...]] = []

    def send_extpose(self, *v: float) -> None:
        self.poses.append(v)

    def send_extpos(self, *v: float) -> None:
        self.poses.append(v)


def test_that_the_feed_sends_refuses_jumps_and_says_when_a_body_or_the_system_is_gone() -> None:
    from services.bridge.server import MocapJump, MocapLost
    from services.bridge_cf.mocap import MocapFeed

    client, links, posted = _FakeClient(), {"cf1": _Link(), "cf2": _Link()}, []
    client.bodies = {"CF1": ((0.0, 0.0, 0.5), (0.0, 0.0, 0.0, 1.0)), "CF2": ((1.0, 0.0, 0.5), (0.0, 0.0, 0.0, 1.0))}
    feed = MocapFeed(_settings(), links, posted.append, connect=lambda _s, _h: client)  # type: ignore[arg-type]
    feed.start()
    time.sleep(0.3)
    assert feed.not_ready("cf1") is None and len(links["cf1"].poses) > 5
    assert links["cf1"].poses[-1] == (0.0, 0.0, 0.5, 0.0, 0.0, 0.0, 1.0)
    client.bodies["CF1"] = ((9.0, 0.0, 0.5), (0.0, 0.0, 0.0, 1.0))  # 9 m in 10 ms: refused
    time.sleep(0.1)
    assert any(isinstance(p, MocapJump) and p.name == "cf1" for p in posted)
    assert links["cf1"].poses[-1][0] == 0.0  # the jump was not sent
    client.bodies = {}  # the system sends empty frames
    time.sleep(1.3)
    feed.stop()
    lost = [p for p in posted if isinstance(p, MocapLost)]
    assert {p.name for p in lost} == {"cf1", "cf2", "*"} and len(lost) == 3, lost
    assert feed.not_ready("cf2") is not None and feed.counts()["cf1"][1] >= 1
    gone: list[object] = []

    def refuse(_s: str, _h: str) -> object:
        raise RuntimeError("connection refused")

    dead = MocapFeed(_settings(), links, gone.append, connect=refuse)  # type: ignore[arg-type]
    dead.start(timeout_s=1.0)
    dead.stop()
    assert gone == [MocapLost("*", "cannot connect to vrpn at h: connection refused")]
    assert dead.not_ready("cf1") == "no vrpn client at h"
