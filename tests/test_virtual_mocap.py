"""The virtual motion-capture system (`services.virtual_mocap`): a VRPN server that the real mocap client (the
`motioncapture` package, libmotioncapture's bindings) reads; rigid bodies cut and the system paused as faults."""

from __future__ import annotations

import math
import socket
import threading
import time
from collections import Counter

import pytest

from services.virtual_mocap import vrpn
from services.virtual_mocap.server import Pose, VirtualMocap


class Bodies:
    """Two rigid bodies: cf1 moving along x at 0.5 m/s and turning at 0.5 rad/s, cf2 still; `cut` hides bodies."""

    def __init__(self) -> None:
        self.t0 = time.monotonic()
        self.cut: set[str] = set()

    def now(self) -> dict[str, Pose]:
        t = time.monotonic() - self.t0
        yaw = 0.5 * t
        out = {"cf1": ((1.0 + 0.5 * t, 2.0, 0.5), (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))),
               "cf2": ((-1.0, 0.25, 1.0), (0.0, 0.0, 0.0, 1.0))}
        return {k: v for k, v in out.items() if k not in self.cut}


def _frames(mc: object, seconds: float) -> list[dict[str, tuple[tuple[float, ...], tuple[float, ...]]]]:
    out = []
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        mc.waitForNextFrame()  # type: ignore[attr-defined]
        out.append({name: (tuple(float(v) for v in rb.position),
                           (rb.rotation.x, rb.rotation.y, rb.rotation.z, rb.rotation.w))
                    for name, rb in mc.rigidBodies.items()})  # type: ignore[attr-defined]
    return out


@pytest.mark.timeout(60)
def test_that_the_real_mocap_client_reads_every_body_cut_ones_disappear_and_a_pause_stops_all() -> None:
    import motioncapture

    bodies = Bodies()
    with VirtualMocap(("cf1", "cf2"), bodies.now, rate_hz=100.0) as mocap:
        mc = motioncapture.connect("vrpn", {"hostname": mocap.address})
        _frames(mc, 0.5)  # the connection and the trackers settle
        seen = _frames(mc, 1.0)
        truth = bodies.now()
        bodies.cut = {"cf2"}
        time.sleep(0.1)
        cut = _frames(mc, 0.5)
        bodies.cut = set()
        mocap.paused.set()
        time.sleep(0.1)
        paused = _frames(mc, 0.5)
        mocap.paused.clear()
        back = _frames(mc, 0.5)
        counters = mocap.counters
    per_body = Counter(name for f in seen for name in f)
    print(f"{len(seen)} client frames in 1 s; frames with each body {dict(per_body)}; {counters}")
    # every body, at the server's rate (the client reads at its own 100 Hz, so a frame may miss a message)
    assert per_body["cf1"] >= 60 and per_body["cf2"] >= 60 and counters.connected_back == 1
    # the pose as sent: cf1 a moment ago (it moves), cf2 exactly (float32 in the client)
    last = next(f for f in reversed(seen) if "cf2" in f and "cf1" in f)
    assert last["cf2"][0] == pytest.approx(truth["cf2"][0], abs=1e-6) and last["cf2"][1] == (0.0, 0.0, 0.0, 1.0)
    (x, y, z), (qx, qy, qz, qw) = last["cf1"]
    assert abs(x - truth["cf1"][0][0]) < 0.05 and (y, z) == pytest.approx((2.0, 0.5), abs=1e-6)
    assert abs(2 * math.atan2(qz, qw) - (x - 1.0)) < 1e-3 and abs(qx) + abs(qy) < 1e-6  # one message: yaw = x - 1
    # a cut body is gone while the other streams on; a paused system shows nothing; then everything is back
    assert not any("cf2" in f for f in cut[5:]) and sum("cf1" in f for f in cut) >= 25
    assert not any(f for f in paused[5:])
    assert sum("cf2" in f for f in back) >= 25


def _read_until(sock: socket.socket, buf: bytearray, want: int, timeout_s: float = 3.0) -> list[vrpn.Message]:
    got: list[vrpn.Message] = []
    deadline = time.monotonic() + timeout_s
    sock.settimeout(0.2)
    while len(got) < want and time.monotonic() < deadline:
        try:
            buf += sock.recv(65536)
        except TimeoutError:
            continue
        got += vrpn.read_messages(buf)
    return got


def test_that_a_direct_tcp_client_is_told_the_bodies_and_gets_their_poses_and_a_bad_cookie_is_refused() -> None:
    bodies = Bodies()
    with VirtualMocap(("cf1", "cf2"), bodies.now, rate_hz=50.0) as mocap:
        bad = socket.create_connection(("127.0.0.1", mocap.port))
        bad.recv(vrpn.COOKIE_LEN)
        bad.sendall(b"HTTP/1.1 GET /\r\n".ljust(vrpn.COOKIE_LEN, b"\0"))  # not VRPN: the server closes it
        bad.settimeout(3.0)
        assert bad.recv(100) == b""
        bad.close()
        sock = socket.create_connection(("127.0.0.1", mocap.port))
        cookie = sock.recv(vrpn.COOKIE_LEN)
        sock.sendall(vrpn.COOKIE)
        msgs = _read_until(sock, bytearray(), 3 + 10)
        sock.close()
    assert vrpn.cookie_ok(cookie)
    types = {m.sender: m.name() for m in msgs if m.kind == vrpn.TYPE_DESCRIPTION}
    senders = {m.sender: m.name() for m in msgs if m.kind == vrpn.SENDER_DESCRIPTION}
    assert types == {0: vrpn.POS_QUAT} and senders == {0: "cf1", 1: "cf2"}
    poses = [(senders[m.sender], m.pose()) for m in msgs if m.kind == 0]
    assert {name for name, _ in poses} == {"cf1", "cf2"}
    assert next(p for name, p in poses if name == "cf2") == (0, (-1.0, 0.25, 1.0), (0.0, 0.0, 0.0, 1.0))
    assert mocap.counters.clients == 1  # the refused one is not counted


def test_that_the_wire_format_frames_pads_and_reads_back_and_refuses_a_short_length() -> None:
    m = vrpn.pos_quat(1234.5, 3, 7, (1.0, 2.0, 3.0), (0.0, 0.0, 0.0, 1.0))
    assert len(m) == 24 + 64 and m[:4] == (24 + 64).to_bytes(4, "big")  # header + 4 + 4 + 7 * 8 body bytes
    d = vrpn.description(1.0, vrpn.SENDER_DESCRIPTION, 2, "cf10")
    assert len(d) % 8 == 0 and int.from_bytes(d[:4], "big") == 24 + 4 + 5  # the length leaves the padding out
    buf = bytearray(m + d + m[:30])
    got = vrpn.read_messages(buf)
    assert [(x.sender, x.kind) for x in got] == [(3, 7), (2, vrpn.SENDER_DESCRIPTION)] and len(buf) == 30
    assert got[0].t_s == pytest.approx(1234.5) and got[1].name() == "cf10"
    assert got[0].pose() == (0, (1.0, 2.0, 3.0), (0.0, 0.0, 0.0, 1.0))
    with pytest.raises(ValueError, match="shorter than its header"):
        vrpn.read_messages(bytearray(b"\0\0\0\x04" + bytes(20)))
    assert vrpn.connect_back_request(b"127.0.0.1 51221\0") == ("127.0.0.1", 51221)
    assert vrpn.connect_back_request(b"127.0.0.1 99999\0") is None
    assert vrpn.connect_back_request(b"\xff\xfe garbage") is None


def test_that_a_pose_source_that_raises_stops_the_stream_without_stopping_the_server() -> None:
    calls = Counter[str]()
    fail = threading.Event()

    def poses() -> dict[str, Pose]:
        calls["n"] += 1
        if fail.is_set():
            raise RuntimeError("tracking lost")
        return {"cf1": ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))}

    with VirtualMocap(("cf1",), poses, rate_hz=100.0) as mocap:
        fail.set()
        time.sleep(0.3)
        frames_failing = mocap.counters.frames
        fail.clear()
        time.sleep(0.3)
        assert mocap.counters.frames > frames_failing and calls["n"] > 40
