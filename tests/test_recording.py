"""Mission recordings in MCAP: a real mission recorded by `marvel up`, read back by the mcap library with every
message validated against the schema recorded with it; replayed at 4x into a fresh router and recorded again
(same messages, same order, same bytes, a quarter of the time); a damaged recording read past its damage."""

from __future__ import annotations

import json
import re
import subprocess
import time
from collections import Counter
from pathlib import Path

import jsonschema
import msgpack
import pytest
from helpers import client, spawn, stop
from mcap.reader import make_reader

from services.monitor.foxglove import MAP_TOPIC, SCENE_TOPIC
from services.monitor.recording import RAW_ENCODING, Recorder, RecordingReader, read_recording
from services.monitor.view import MissionView
from shared.bus.zenoh_bus import Bus, BusSettings, free_tcp_endpoint
from shared.msgs.codec import encode
from shared.msgs.models import AgentState, Header


def _validator(schema: dict) -> jsonschema.Draft202012Validator:
    """A plain validator: the recorded schemas describe bytes fields as what the msgpack payloads carry."""
    return jsonschema.Draft202012Validator(schema)


def test_that_the_mcap_library_reads_the_recording_and_every_message_fits_its_recorded_schema(
        mission_mcap: Path) -> None:
    with mission_mcap.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None and summary.chunk_indexes
        validators = {sid: _validator(json.loads(s.data)) for sid, s in summary.schemas.items()
                      if s.encoding == "jsonschema"}
        per_encoding: Counter[str] = Counter()
        for schema, channel, message in reader.iter_messages():
            per_encoding[channel.message_encoding] += 1
            assert schema is not None, channel.topic  # every channel, the mission's and the views, has a schema
            doc = msgpack.unpackb(message.data, raw=False) if channel.message_encoding == RAW_ENCODING \
                else json.loads(message.data)
            validators[schema.id].validate(doc)
        topics = {c.topic for c in summary.channels.values()}
    assert summary.statistics.message_count == sum(per_encoding.values())
    assert per_encoding[RAW_ENCODING] > 500 and per_encoding["json"] > 10
    assert {MAP_TOPIC, SCENE_TOPIC} <= topics and "marvel/rec/map/info" in topics
    assert any(t.endswith("/state") for t in topics) and any(t.endswith("/map/delta") for t in topics)
    print(f"{mission_mcap.stat().st_size / 1e6:.1f} MB, {dict(per_encoding)}, {len(topics)} channels")


def test_that_every_view_message_is_valid_against_foxgloves_own_schemas(mission_mcap: Path) -> None:
    """The views against the pinned copy of `@foxglove/schemas` (a plain JSON Schema validator: no leniency)."""
    from importlib.resources import files

    official = files("services.monitor") / "foxglove_schemas"
    validators = {MAP_TOPIC: jsonschema.Draft202012Validator(json.loads((official / "Grid.json").read_text())),
                  SCENE_TOPIC: jsonschema.Draft202012Validator(json.loads((official / "SceneUpdate.json").read_text()))}
    checked: Counter[str] = Counter()
    failures: Counter[str] = Counter()
    with mission_mcap.open("rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(topics=list(validators)):
            assert schema is not None and schema.data == (official / (
                "Grid.json" if channel.topic == MAP_TOPIC else "SceneUpdate.json")).read_bytes()  # recorded as is
            checked[channel.topic] += 1
            errors = list(validators[channel.topic].iter_errors(json.loads(message.data)))
            failures[channel.topic] += bool(errors)
            assert not errors, (channel.topic, [e.message for e in errors[:5]])
    print(f"checked per channel {dict(checked)}, failures {dict(failures)}")
    assert checked[MAP_TOPIC] >= 3 and checked[SCENE_TOPIC] >= 10, checked


@pytest.mark.timeout(240)
def test_that_a_replay_at_4x_into_a_fresh_router_is_the_same_messages_in_order_in_a_quarter_of_the_time(
        mission_mcap: Path, tmp_path: Path) -> None:
    ep = free_tcp_endpoint()
    router = Bus(BusSettings(mission="again", listen=(ep,), mode="router"), "router", "test")
    procs: list[subprocess.Popen[bytes]] = []
    try:
        out = tmp_path / "again.mcap"
        procs.append(spawn("service", "monitor", "--record", str(out), "--connect", ep, "--mission", "again",
                           log=tmp_path / "monitor.log"))
        watcher = client(ep, "again")
        deadline = time.monotonic() + 60
        while not watcher.live_instances("monitor", "main", 0.5):
            assert time.monotonic() < deadline, (tmp_path / "monitor.log").read_text()
        watcher.close()
        t0 = time.monotonic()
        rep = spawn("replay", str(mission_mcap), "--connect", ep, "--mission", "again", "--speed", "4",
                    log=tmp_path / "replay.log")
        assert rep.wait(120) == 0, (tmp_path / "replay.log").read_text()
        print((tmp_path / "replay.log").read_text().strip(), f"({time.monotonic() - t0:.1f} s with start-up)")
        time.sleep(1.0)
    finally:
        stop(procs)
        router.close()
    original = list(read_recording(mission_mcap))
    again = [r for r in read_recording(out) if r[2] != "marvel/again/heartbeat/monitor/main"]  # the recorder's own
    # the recorder also keeps the map info it asked for (the replay answers the map queries as a map server does):
    # one map info more than the original, where the two key sequences first part
    keys = [k.replace("marvel/rec/", "marvel/again/") for _, _, k, _ in original]
    at = next((i for i, r in enumerate(again) if i >= len(keys) or r[2] != keys[i]), None)
    if len(again) == len(original) + 1 and at is not None and again[at][2] == "marvel/again/map/info":
        del again[at]
    # Assert: the same messages (keys under the new mission id, bytes equal) in the same order
    assert len(again) == len(original)
    assert [k.replace("marvel/rec/", "marvel/again/") for _, _, k, _ in original] == [k for _, _, k, _ in again]
    assert all(a[3] == b[3] for a, b in zip(original, again, strict=True))
    # Assert: the timing, a quarter of the original's, within 10 %
    span = (original[-1][0] - original[0][0]) / 1e9
    span_again = (again[-1][0] - again[0][0]) / 1e9
    worst = max(abs((b[0] - again[0][0]) / 1e9 - (a[0] - original[0][0]) / 1e9 / 4)
                for a, b in zip(original, again, strict=True))
    print(f"{len(again)} messages; recorded over {span:.2f} s, replayed over {span_again:.2f} s "
          f"(x{span / span_again:.2f}); worst offset {worst * 1e3:.0f} ms")
    assert abs(span_again - span / 4) <= 0.1 * span / 4
    assert worst <= 0.1 * span / 4
    # Assert: the monitor on the replay gives the recorded mission's loop latency (from the recorded stamps), not
    # the time between the recording and the replay
    recorded = MissionView()
    for smp in RecordingReader(mission_mcap).samples():
        recorded.feed(smp.key, smp.payload, smp.t_mono_ns)
    was = recorded.summary()["loop_ms_p50"]
    line = [s for s in (tmp_path / "monitor.log").read_text().splitlines() if s.startswith("latency  state->goal")][-1]
    seen = re.search(r"p50 ([0-9.]+) ", line)
    print(f"recorded loop p50 {was:.1f} ms; the monitor on the replay: {line}")
    assert "(to the goal's stamp: a replay)" in line and seen is not None
    assert abs(float(seen.group(1)) - was) <= 5.0 + 0.2 * was


def test_that_a_damaged_record_in_the_middle_is_reported_with_its_place_and_key_and_reading_goes_on(
        tmp_path: Path) -> None:
    # Fixture: 3,000 states in a recording, then 30 bytes in the middle of the file overwritten
    path = tmp_path / "m.mcap"
    rec = Recorder(path)
    for i in range(3000):
        st = AgentState(hdr=Header(sender="bridge-sim", seq=i, t_mono_ns=i, t_wall_ns=i), agent="cf1",
                        x_m=0.01 * i, y_m=0.0, z_m=1.0, yaw_rad=0.0)
        rec.write(10 + i, 20 + i, "marvel/m/agent/cf1/state", encode(st))
    rec.close()
    data = bytearray(path.read_bytes())
    middle = len(data) // 2
    data[middle:middle + 30] = b"\xc1" * 30  # 0xc1 is never valid msgpack
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    # Test
    reader = RecordingReader(bad)
    got = list(reader.samples())
    # Assert: the damaged record is named (where, which key), every other message is still read
    damaged = [p for p in reader.problems if p.key]
    assert len(damaged) == 1 and damaged[0].key == "marvel/m/agent/cf1/state"
    assert abs(damaged[0].offset - middle) < 200
    assert len(got) == 2999 and got[-1].t_mono_ns == 10 + 2999
    assert any("CRC" in p.what for p in reader.problems)
    # and a header destroyed: the reader resyncs on the next chunk
    data[middle - 8000:middle - 7000] = b"\xff" * 1000
    bad.write_bytes(bytes(data))
    reader = RecordingReader(bad)
    got = list(reader.samples())
    assert reader.problems and 2000 < len(got) < 2999 and got[-1].t_mono_ns == 10 + 2999
    print([str(p) for p in reader.problems])


def test_that_a_first_format_recording_converts_to_mcap(tmp_path: Path) -> None:
    st = AgentState(hdr=Header(sender="bridge-sim", seq=1, t_mono_ns=1, t_wall_ns=1), agent="cf1",
                    x_m=1.0, y_m=2.0, z_m=1.0, yaw_rad=0.0)
    old = tmp_path / "mission.rec"
    old.write_bytes(b"".join(msgpack.packb([5 + i, 6 + i, "marvel/m/agent/cf1/state", encode(st)],
                                           use_bin_type=True) for i in range(3)))
    r = subprocess.run([*_marvel(), "recording", "convert", str(old), "--out", str(tmp_path / "m.mcap")],
                       capture_output=True, text=True, check=False)
    assert r.returncode == 0, r.stderr
    assert [(a, b) for a, b, _, _ in read_recording(tmp_path / "m.mcap")] == [(5, 6), (6, 7), (7, 8)]
    check = subprocess.run([*_marvel(), "recording", "check", str(tmp_path / "m.mcap")], capture_output=True,
                           text=True, check=False)
    assert check.returncode == 0 and "(3 of the mission, " in check.stdout and "0 problems" in check.stdout, \
        check.stdout


def _marvel() -> list[str]:
    import sys

    return [sys.executable, "-m", "services.cli"]


def test_that_every_stream_key_maps_back_to_its_stream_and_other_keys_to_none() -> None:
    from shared.bus.keys import Keys
    from shared.bus.streams import Streams

    keys = Keys("m1")
    for stream in Streams.all():
        parts = dict.fromkeys(stream.parts, "cf1")
        assert Streams.for_key(keys.of(stream, **parts)) is stream, stream.name
    for key in ("marvel/m1/alive/planner/cf1/abc", "marvel/m1/agent/cf1", "other/m1/mission", "marvel", ""):
        assert Streams.for_key(key) is None, key


def test_that_a_replay_retargets_keys_to_its_mission_and_refuses_a_stranger() -> None:
    from services.monitor.replay import retarget
    from shared.errors import SwarmError

    assert retarget("marvel/rec/agent/cf1/state", "again") == "marvel/again/agent/cf1/state"
    with pytest.raises(SwarmError, match="not a mission key"):
        retarget("zenoh/admin", "again")
