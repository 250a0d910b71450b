"""The live Foxglove view (`marvel up --foxglove-port`): a WebSocket client speaking Foxglove's protocol watches a
real mission, and every view message it decodes is valid against Foxglove's own JSON schemas; a client that
joins late gets the map at once; the server is read-only (no capability, a client's publish reaches nothing)."""

from __future__ import annotations

import asyncio
import base64
import json
import socket
import struct
import time
from pathlib import Path
from typing import Any

import jsonschema
import pytest
import websockets
from helpers import start_up, stop

from services.monitor.foxglove import COVERAGE_TOPIC, GRID_SCHEMA, MAP_TOPIC, SCENE_SCHEMA, SCENE_TOPIC

SUBPROTOCOL = "foxglove.sdk.v1"
"""The subprotocol of Foxglove's WebSocket protocol that the SDK's server speaks (Foxglove, Lichtblick 2026)."""
MESSAGE_DATA = 0x01
"""Opcode of a server's binary message-data frame: u8 opcode, u32 subscription id, u64 log time [ns], payload."""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Watcher:
    """One Foxglove WebSocket client: connects, reads the server's info and adverts, subscribes to topics."""

    def __init__(self, ws: Any) -> None:
        self.ws = ws
        self.info: dict[str, Any] = {}
        self.channels: dict[str, dict[str, Any]] = {}
        self.topic_of: dict[int, str] = {}
        self.texts: list[dict[str, Any]] = []

    @classmethod
    async def join(cls, port: int, deadline_s: float) -> Watcher:
        while True:
            try:
                ws = await websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL], max_size=None)
                break
            except OSError:
                assert time.monotonic() < deadline_s, "the live view never served"
                await asyncio.sleep(0.3)
        w = cls(ws)
        while len(w.channels) < 3:
            msg = json.loads(await asyncio.wait_for(ws.recv(), 10))
            if msg["op"] == "serverInfo":
                w.info = msg
            elif msg["op"] == "advertise":
                w.channels.update({c["topic"]: c for c in msg["channels"]})
        return w

    async def subscribe(self, *topics: str) -> None:
        subs = [{"id": 100 + i, "channelId": self.channels[t]["id"]} for i, t in enumerate(topics)]
        self.topic_of.update({s["id"]: t for s, t in zip(subs, topics, strict=True)})
        await self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    async def next(self, timeout_s: float) -> tuple[str, int, dict[str, Any]] | None:
        """The next message on a subscription (topic, log time, JSON); None when the server closes."""
        while True:
            try:
                frame = await asyncio.wait_for(self.ws.recv(), timeout_s)
            except websockets.ConnectionClosed:
                return None
            if isinstance(frame, str):
                self.texts.append(json.loads(frame))
                continue
            op, sub, t_ns = struct.unpack_from("<BIQ", frame)
            assert op == MESSAGE_DATA
            return self.topic_of[sub], t_ns, json.loads(frame[13:])


def _known_cells(grid: dict[str, Any]) -> int:
    data = base64.b64decode(grid["data"])
    return sum(1 for v in data if v in (1, 255))  # free or obstacle (127 unknown, 0 outside the map)


async def _watch(port: int, out: dict[str, Any]) -> None:
    deadline = time.monotonic() + 90
    first = await Watcher.join(port, deadline)
    out["info"], out["channels"] = first.info, first.channels
    await first.subscribe(MAP_TOPIC, SCENE_TOPIC, COVERAGE_TOPIC)
    # a client's publish: advertise a channel on the mission's e-stop key and send a message on it
    await first.ws.send(json.dumps({"op": "advertise", "channels": [
        {"id": 1, "topic": "marvel/fxl/estop", "encoding": "json", "schemaName": "marvel.EStop"}]}))
    await first.ws.send(struct.pack("<BI", 0x01, 1) + json.dumps({"reason": "attacker"}).encode())
    got: list[tuple[str, int, dict[str, Any]]] = []
    late: dict[str, Any] = {}
    while (m := await first.next(30)) is not None:
        got.append(m)
        if not late and sum(t == MAP_TOPIC for t, _, _ in got) >= 3:
            second = await Watcher.join(port, deadline)
            t0 = time.monotonic()
            await second.subscribe(MAP_TOPIC)
            m2 = await second.next(5)
            late = {"after_s": time.monotonic() - t0, "message": m2}
            await second.ws.close()
    out["got"], out["late"], out["texts"] = got, late, first.texts


@pytest.mark.timeout(240)
def test_that_a_foxglove_client_watches_a_live_mission_in_foxgloves_own_types_and_cannot_publish(
        tmp_path: Path) -> None:
    port = _free_port()
    proc, _ep = start_up(tmp_path, "fxl", 2, "generated:0", "--speed", "20", "--max-time", "12",
                         "--foxglove-port", str(port))
    out: dict[str, Any] = {}
    try:
        asyncio.run(asyncio.wait_for(_watch(port, out), 200))
        rc = proc.wait(60)
    finally:
        stop([proc])
    log = (tmp_path / "up.log").read_text()
    report = json.loads((tmp_path / "latest" / "report.json").read_text())
    counts = {t: sum(1 for tt, _, _ in out["got"] if tt == t) for t in (MAP_TOPIC, SCENE_TOPIC, COVERAGE_TOPIC)}
    print(counts, {k: v for k, v in out["late"].items() if k != "message"}, out["texts"][:3])
    # the mission flew its 12 s as without the view, and nobody could stop it through the view
    assert rc == 1 and report["end_reason"] == "time_limit", log[-3000:]  # (a time limit is exit code 1)
    assert report["exit_codes"].get("foxglove") == 0, report["exit_codes"]
    stops = [e for e in report["events"] if e["kind"] in ("estop", "estopped", "land_all")]
    assert all(e["kind"] == "land_all" and "mission end: time_limit" in e["detail"] for e in stops), stops
    # read-only: no capability advertised; the official schemas on the adverts
    assert out["info"]["capabilities"] == []
    assert any(t["op"] == "status" and "clientPublish" in t["message"] for t in out["texts"]), out["texts"]
    ch = out["channels"]
    assert (ch[MAP_TOPIC]["schemaName"], ch[MAP_TOPIC]["schema"].encode()) == GRID_SCHEMA
    assert (ch[SCENE_TOPIC]["schemaName"], ch[SCENE_TOPIC]["schema"].encode()) == SCENE_SCHEMA
    # every decoded message is valid against Foxglove's own schema of its type
    validators = {MAP_TOPIC: jsonschema.Draft202012Validator(json.loads(GRID_SCHEMA[1])),
                  SCENE_TOPIC: jsonschema.Draft202012Validator(json.loads(SCENE_SCHEMA[1]))}
    failures = {t: sum(1 for tt, _, m in out["got"] if tt == t and not v.is_valid(m)) for t, v in validators.items()}
    assert failures == {MAP_TOPIC: 0, SCENE_TOPIC: 0} and counts[MAP_TOPIC] >= 3 and counts[SCENE_TOPIC] >= 10
    grids = [m for t, _, m in out["got"] if t == MAP_TOPIC]
    assert _known_cells(grids[-1]) > _known_cells(grids[0]) > 0  # the map grows as the drones explore
    last_scene = [m for t, _, m in out["got"] if t == SCENE_TOPIC][-1]
    assert {e["id"] for e in last_scene["entities"]} == {"cf1", "cf2"}
    coverage = [m["coverage"] for t, _, m in out["got"] if t == COVERAGE_TOPIC]
    assert coverage and coverage[-1] > coverage[0] and coverage == sorted(coverage)
    # a client that joins late gets the map at once, not at the next change
    late = out["late"]
    assert late["message"] is not None and late["message"][0] == MAP_TOPIC and late["after_s"] < 1.0
    assert _known_cells(late["message"][2]) > 0
