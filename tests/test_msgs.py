"""Message models and the decode boundary: round trips, and every kind of bad input refused and counted."""

from __future__ import annotations

import msgpack
import pytest

from shared.msgs.codec import HeaderStamper, Rejections, decode, encode
from shared.msgs.models import AgentState, EStop, Goal, Header, Intent, MapDelta, Mission, Observation

HDR = Header(sender="bridge-sim", seq=3, t_mono_ns=10, t_wall_ns=20)
SAMPLES = [
    AgentState(hdr=HDR, agent="cf1", x_m=1.0, y_m=-2.5, z_m=0.5, yaw_rad=0.3, mode="flying", goal_id=4, at_goal=True),
    Intent(hdr=HDR, agent="cf2", x_m=4.0, y_m=8.0, yaw_rad=1.2, goal_x_m=12.0, goal_y_m=8.0, planner="explorer"),
    Goal(hdr=HDR, agent="cf2", goal_id=7, x_m=4.0, y_m=8.0, z_m=1.0, yaw_rad=1.2, intent_seq=9),
    Observation(hdr=HDR, agent="cf1", cells=b"\x01\x00\x00\x00", values=b"\xff"),
    MapDelta(hdr=HDR, rev=5, base_rev=4, cells=b"", values=b""),
    Mission(hdr=HDR, rev=5, coverage=0.42, state="running"),
    EStop(hdr=HDR, reason="operator"),
]


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda m: m.kind)
def test_that_every_message_round_trips(msg) -> None:
    assert decode(encode(msg)) == msg


def test_that_headers_count_up_with_injected_clocks() -> None:
    t = iter(range(100, 200))
    sut = HeaderStamper("planner-cf1", mono_ns=lambda: next(t), wall_ns=lambda: 7)
    a, b = sut(), sut()
    assert (a.seq, b.seq) == (1, 2) and (a.t_mono_ns, b.t_mono_ns) == (100, 101) and a.t_wall_ns == 7


def _raw(**changes) -> bytes:
    d = SAMPLES[0].model_dump(mode="python")
    d.update(changes)
    return msgpack.packb(d, use_bin_type=True)


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"\xc1", "msgpack"),  # never-used msgpack byte
        (b"", "msgpack"),
        (b"\x92\x01", "msgpack"),  # truncated array
        (msgpack.packb([1, 2, 3]), "schema"),
        (_raw(x_m="far"), "schema"),  # wrong type
        (_raw(x_m=float("nan")), "schema"),
        (_raw(extra=1), "schema"),  # extra field
        (_raw(kind="agent_state_v2"), "schema"),  # unknown version
        (_raw(agent="CF 1"), "schema"),  # invalid id
        (_raw(goal_id=-5), "schema"),
        (b"\x91" * 100_000, "msgpack"),  # deep nesting
        (b"\x00" * (5 * 1024 * 1024), "oversize"),
    ],
)
def test_that_bad_payloads_are_refused_and_counted(payload: bytes, reason: str) -> None:
    counts = Rejections()
    assert decode(payload, rejections=counts) is None
    assert counts.snapshot() == {reason: 1}


def test_that_a_valid_message_of_the_wrong_kind_is_refused_on_a_typed_stream() -> None:
    counts = Rejections()
    assert decode(encode(SAMPLES[2]), AgentState, counts) is None
    assert decode(encode(SAMPLES[0]), AgentState, counts) == SAMPLES[0]
    assert counts.snapshot() == {"unexpected": 1} and counts.total == 1
