"""Mission recordings in MCAP: every message of a mission with its key and its bytes as received, plus views that
Foxglove and Lichtblick show without plugins.

Layout of a `mission.mcap` (written by `Recorder`, read by `RecordingReader`):

* one channel per key (`marvel/<mission>/agent/cf1/state`), message encoding `msgpack`, the bytes exactly as the
  recorder received them (valid or not), under the schema of the key's stream: the JSON schema that pydantic
  generates from the stream's model (`jsonschema` encoding; bytes fields described as the msgpack bin values the
  payloads carry, `BINARY_FIELD`), so any MCAP tool sees what each channel holds and the payloads validate;
* `log_time` is the recorder's wall clock at receipt [ns] and `publish_time` its monotonic clock at receipt [ns]
  (the second keeps a replay's timing exact across a wall-clock step); the `marvel.recording` metadata record
  says so;
* the views (`services.monitor.foxglove`): `/foxglove/map` (`foxglove.Grid`), `/foxglove/scene`
  (`foxglove.SceneUpdate`: drones, FoV wedges, goals, trails) and `/foxglove/coverage`, JSON-encoded; a replay
  never publishes them.

Chunks are small (64 KiB) and uncompressed, each with its CRC: a damaged chunk is found by its CRC, and the reader
reports each record in it that no longer decodes (file offset, key) and goes on with the rest of the file. The
first recording format (a bare msgpack stream, `mission.rec`) is read too, and `convert_legacy` rewrites it.
"""

from __future__ import annotations

import contextlib
import errno
import io
import json
import logging
import os
import struct
import threading
import time
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO, cast

import msgpack
from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.exceptions import McapError
from mcap.records import Channel, Chunk, DataEnd, Footer, Message, Schema
from mcap.writer import CompressionType, Writer
from pydantic import BaseModel

from shared.bus.streams import Streams
from shared.errors import SwarmError
from shared.msgs.codec import decode

log = logging.getLogger("marvel.recording")
MAGIC = b"\x89MCAP0\r\n"
RAW_ENCODING = "msgpack"
"""Message encoding of the channels that hold the mission's own messages."""
CHUNK_BYTES = 64 * 1024
_OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK, _OP_DATA_END, _OP_FOOTER = 0x03, 0x04, 0x05, 0x06, 0x0F, 0x02
_OPCODES = set(range(0x01, 0x10))


@dataclass(frozen=True)
class Sample:
    """One recorded message: receipt times [ns], key, and the payload as received."""

    t_mono_ns: int
    t_wall_ns: int
    key: str
    payload: bytes


@dataclass(frozen=True)
class Problem:
    """Damage found while reading: where (byte offset in the file), which key (if known) and what."""

    offset: int
    key: str
    what: str

    def __str__(self) -> str:
        return f"offset {self.offset}: {self.key or '?'}: {self.what}"


BINARY_FIELD = {"contentMediaType": "application/octet-stream",
                "description": "raw bytes: a MessagePack bin value in this channel's msgpack payload (JSON has no "
                               "bytes type, so no JSON type is given)"}
"""How a bytes field is described in a recorded schema: pydantic says `{"type": "string", "format": "binary"}`, which
the payloads' msgpack bin values (bytes once decoded) would fail."""


def model_schema(model: type[BaseModel]) -> bytes:
    """The JSON schema of a message model, as an MCAP schema record holds it: pydantic's, with each bytes field
    described as what the msgpack payload carries (`BINARY_FIELD`), so the payloads validate against it."""
    return json.dumps(_bytes_as_bin(model.model_json_schema(mode="serialization")), sort_keys=True).encode()


def _bytes_as_bin(node: Any) -> Any:
    """`node` with every `{"type": "string", "format": "binary"}` subschema replaced by `BINARY_FIELD`."""
    if isinstance(node, dict):
        if node.get("type") == "string" and node.get("format") == "binary":
            return {**({"title": node["title"]} if "title" in node else {}), **BINARY_FIELD}
        return {k: _bytes_as_bin(v) for k, v in node.items()}
    if isinstance(node, list):
        return [_bytes_as_bin(v) for v in node]
    return node


class _Output:
    """The recording file as the MCAP writer sees it: every write is whole records (the writer's flushes), written
    in full or the error raised; remembers where the last complete write ended (`good`) and where the data
    section ended (`data_end`, once the writer wrote its DataEnd record), so a failed file can be cut back there."""

    def __init__(self, f: BinaryIO) -> None:
        self.f = f
        self.pos = 0
        self.good = 0
        self.data_end: int | None = None

    def write(self, data: bytes) -> int:
        """Write all of `data` (a short write goes on with the rest); raises OSError as the file does."""
        view = memoryview(data)
        while view:
            n = self.f.write(view)
            if n is None:  # a non-blocking file that would block: never for a regular file
                raise OSError(errno.EAGAIN, os.strerror(errno.EAGAIN))
            self.pos += n
            view = view[n:]
        if data[:1] == bytes([_OP_DATA_END]):
            self.data_end = self.pos
        self.good = self.pos
        return len(data)

    def tell(self) -> int:
        """Bytes written so far (the writer's record offsets)."""
        return self.pos


def _end_records(data_ended: bool) -> bytes:
    """What makes a file cut at a record boundary a complete MCAP without a summary: DataEnd (unless the data
    section ended already), a Footer with no summary, and the closing magic."""
    b = RecordBuilder()
    if not data_ended:
        DataEnd(0).write(b)
    Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(b)
    return b.end() + MAGIC


class Recorder:
    """Appends samples to a `mission.mcap` (thread-safe); `views` adds the Foxglove channels.

    A recorder never raises on a write fault (disk full, quota, I/O error) and never loses the file written so
    far: at the first OSError it stops writing (`failed` says why, `failed_at_s` when), cuts the file back to the
    last complete record, closes it as a valid MCAP without a summary (readable by `marvel recording check` and
    MCAP tools), logs one line, and from then on only counts the messages it was given (`dropped`, with those of
    the chunk that could not be written). `count` is the messages in the file.

    Args:
        path: File to write (its folder is made).
        views: Factory of the Foxglove view builder (None: raw channels only).
        file: A binary file to write instead of opening `path` (tests: a file that fails).
    """

    def __init__(self, path: str | Path, views: Callable[[], Any] | None = None,
                 file: BinaryIO | None = None) -> None:
        self.path = Path(path)
        self._lock = threading.Lock()
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self._views = views() if views is not None else None
        self.opened_s = time.monotonic()
        """When the recorder was opened (monotonic clock) [s]."""
        self.count = 0
        """Messages in the file (after a fault: those in the chunks written before it)."""
        self.dropped = 0
        """Messages given to the recorder that are not in the file (after a fault)."""
        self.failed: str | None = None
        """Why the recording stopped before its end (`No space left on device`), None while it writes."""
        self.failed_at_s: float | None = None
        """When it stopped, seconds after the recorder was opened."""
        self.closed = False
        self._saved = 0  # messages in the chunks written so far
        self._flushed_at = 0  # the file's end at the last `_note_flush`
        self._out: _Output | None = None
        try:
            if file is None:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                file = cast(BinaryIO, self.path.open("wb", buffering=0))
            self._out = _Output(file)
            self._w = Writer(cast(BinaryIO, self._out), chunk_size=CHUNK_BYTES, compression=CompressionType.NONE)
            self._w.start(profile="marvel", library="marvel-swarm")
            self._w.add_metadata("marvel.recording", {
                "format": "1", "log_time": "recorder wall clock at receipt [ns]",
                "publish_time": "recorder monotonic clock at receipt [ns]",
                "raw_channels": f"message encoding {RAW_ENCODING}: the bytes as received, on their own key"})
            self._flushed_at = self._out.good
        except OSError as e:
            self._fail(e)

    def _schema(self, name: str, encoding: str, data: bytes) -> int:
        sid = self._schemas.get(name)
        if sid is None:
            sid = self._schemas[name] = self._w.register_schema(name, encoding, data)
        return sid

    def _channel(self, topic: str, encoding: str, schema_id: int) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            cid = self._channels[topic] = self._w.register_channel(topic, encoding, schema_id)
        return cid

    def _add(self, cid: int, t_wall_ns: int, t_mono_ns: int, data: bytes) -> None:
        seq = self._seq.get(cid, 0)
        self._seq[cid] = seq + 1
        self._w.add_message(cid, log_time=t_wall_ns, data=data, publish_time=t_mono_ns, sequence=seq)

    def write(self, t_mono_ns: int, t_wall_ns: int, key: str, payload: bytes) -> None:
        """Record one sample (its key's stream gives the channel's schema; an unknown key has none); after a write
        fault, only count it as dropped."""
        with self._lock:
            if self.failed is not None:
                self.dropped += 1
                return
            if self.closed:
                return
            assert self._out is not None
            try:
                cid = self._channels.get(key)
                if cid is None:
                    stream = Streams.for_key(key)
                    sid = 0 if stream is None else self._schema(f"marvel.{stream.model.__name__}", "jsonschema",
                                                                   model_schema(stream.model))
                    cid = self._channel(key, RAW_ENCODING, sid)
                    self._note_flush()  # a new channel can end the chunk before this message is in it
                self.count += 1
                self._add(cid, t_wall_ns, t_mono_ns, payload)
                self._note_flush()
                if self._views is not None:
                    for topic, (schema_name, schema), data in self._views.feed(key, payload, t_wall_ns):
                        vid = self._channel(topic, "json", self._schema(schema_name, "jsonschema", schema))
                        self._add(vid, t_wall_ns, t_mono_ns, data)
                    self._note_flush()
            except OSError as e:
                self._note_flush()  # the chunk went out and a later record (its index) failed: its messages count
                self._fail(e)

    def _note_flush(self) -> None:
        """After a writer call: if a chunk reached the file, every message counted so far is in it."""
        assert self._out is not None
        if self._out.good != self._flushed_at:
            self._flushed_at = self._out.good
            self._saved = self.count

    def _fail(self, e: OSError) -> None:
        """Stop writing after the write fault `e`: cut the file back to its last complete record, end it as a valid
        MCAP, close it, and log one line."""
        seen = self.count
        self.failed = e.strerror or str(e) or type(e).__name__
        self.failed_at_s = time.monotonic() - self.opened_s
        self.count = self._saved
        self.dropped += max(0, seen - self._saved)
        self.closed = True
        out = self._out
        if out is not None:
            try:
                self._salvage(out)
            except OSError as e2:
                log.error("recording %s: could not end the file after the fault (%s): it ends in a partial "
                          "record that readers report and skip", self.path, e2.strerror or e2)
        log.error("recording %s stopped %.1f s after it opened: %s; the %d messages written so far stay readable, "
                  "later ones are counted, not recorded", self.path, self.failed_at_s, self.failed, self.count)

    @staticmethod
    def _salvage(out: _Output) -> None:
        """Cut the file after its last complete record (or its data section's end) and append the records that
        end an MCAP without a summary; the file is closed whatever happens."""
        f = out.f
        try:
            at = out.data_end if out.data_end is not None else out.good
            f.flush()
            f.truncate(at)
            f.seek(at)
            tail = _end_records(out.data_end is not None)
            try:
                out.pos = at
                out.write(tail)
            except OSError:
                f.truncate(at)  # no room for the end records: the file ends at a record boundary still
                raise
        finally:
            with contextlib.suppress(OSError):
                f.close()

    def status(self) -> dict[str, Any]:
        """The recording's outcome for the mission report: file, messages in it, and (after a write fault) why and
        when it stopped and how many messages were not recorded."""
        with self._lock:
            return {"file": str(self.path), "messages": self.count, "failed": self.failed,
                    "stopped_at_s": None if self.failed_at_s is None else round(self.failed_at_s, 1),
                    "dropped": self.dropped}

    def problem(self) -> str | None:
        """One line on a recording that stopped early (`recording stopped at 12.3 s: No space left on device;
        4567 messages not recorded`), None if it did not."""
        st = self.status()
        if st["failed"] is None:
            return None
        return (f"recording stopped at {st['stopped_at_s']:.1f} s: {st['failed']}; {st['dropped']} messages not "
                f"recorded ({st['messages']} recorded in {self.path.name})")

    def close(self) -> None:
        """Write the summary (index, statistics) and close the file; never raises (a fault here is handled as in
        `write`: the file ends at its last complete record)."""
        with self._lock:
            if self.closed:
                return
            self.closed = True
            assert self._out is not None
            try:
                self._w.finish()
                self._saved = self.count
                self._out.f.close()
            except OSError as e:
                self._note_flush()  # the last chunk went out (a later record failed): its messages too
                self._fail(e)


@dataclass
class RecordingReader:
    """Reads a recording (MCAP, or the first msgpack format) and lists the damage it finds in `problems`.

    Reading never raises on damage: a record that cannot be parsed, a chunk whose CRC fails or a message in such
    a chunk that no longer decodes is reported (`Problem`: offset, key, what) and skipped, and reading goes on
    with the next record the file still frames.
    """

    path: Path
    problems: list[Problem] = field(default_factory=list)
    channels: dict[int, Channel] = field(default_factory=dict)
    schemas: dict[int, Schema] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.path = Path(self.path)

    def is_mcap(self) -> bool:
        """True for an MCAP file (False: the first, msgpack format)."""
        with self.path.open("rb") as f:
            return f.read(len(MAGIC)) == MAGIC

    def samples(self) -> Iterator[Sample]:
        """The mission's own messages in recorded order (the views are left out)."""
        if not self.is_mcap():
            yield from _legacy_samples(self.path, self.problems)
            return
        for ch, m, _ in self.messages():
            if ch.message_encoding == RAW_ENCODING:
                yield Sample(m.publish_time, m.log_time, ch.topic, m.data)

    def messages(self) -> Iterator[tuple[Channel, Message, int]]:
        """Every message record with its channel and file offset, views included."""
        data = self.path.read_bytes()
        if not data.startswith(MAGIC):
            self.problems.append(Problem(0, "", "not an MCAP file"))
            return
        pos = len(MAGIC)
        while pos < len(data):
            if pos + 9 > len(data):
                self.problems.append(Problem(pos, "", "truncated record header at the end of the file"))
                return
            op, length = data[pos], struct.unpack_from("<Q", data, pos + 1)[0]
            body_at, end = pos + 9, pos + 9 + length
            if op not in _OPCODES or end > len(data):
                nxt = _next_record(data, pos + 1)
                self.problems.append(Problem(pos, "", f"unreadable record (opcode {op}, length {length}); "
                                                       + ("skipped to the next record at offset "
                                                          f"{nxt}" if nxt is not None else "nothing after it")))
                if nxt is None:
                    return
                pos = nxt
                continue
            if op in (_OP_DATA_END, _OP_FOOTER):
                return
            body = data[body_at:end]
            try:
                yield from self._record(op, body, body_at)
            except (struct.error, UnicodeDecodeError, ValueError, McapError, zlib.error) as e:
                self.problems.append(Problem(pos, "", f"record (opcode {op}) does not parse: {e!r}"))
            pos = end

    def _record(self, op: int, body: bytes, at: int) -> Iterator[tuple[Channel, Message, int]]:
        stream = ReadDataStream(io.BytesIO(body))
        if op == _OP_SCHEMA:
            s = Schema.read(stream)
            self.schemas[s.id] = s
        elif op == _OP_CHANNEL:
            c = Channel.read(stream)
            self.channels[c.id] = c
        elif op == 0x0C:  # metadata
            name = stream.read_prefixed_string()
            n = stream.read4()
            end, md = stream.count + n, {}
            while stream.count < end:
                k = stream.read_prefixed_string()
                md[k] = stream.read_prefixed_string()
            self.metadata[name] = md
        elif op == _OP_MESSAGE:
            m = Message.read(stream, len(body))
            ch = self.channels.get(m.channel_id)
            if ch is None:
                self.problems.append(Problem(at - 9, "", f"message on unknown channel {m.channel_id}"))
            else:
                yield ch, m, at - 9
        elif op == _OP_CHUNK:
            yield from self._chunk(Chunk.read(stream), at - 9)

    def _chunk(self, chunk: Chunk, at: int) -> Iterator[tuple[Channel, Message, int]]:
        if chunk.compression not in ("", "none"):
            self.problems.append(Problem(at, "", f"chunk compressed with {chunk.compression!r} (not written by "
                                                 "marvel): skipped"))
            return
        records = chunk.data
        damaged = chunk.uncompressed_crc != 0 and zlib.crc32(records) != chunk.uncompressed_crc
        if damaged:
            self.problems.append(Problem(at, "", "chunk CRC mismatch: its records are checked one by one"))
        base = at + 9 + 8 + 8 + 8 + 4 + 4 + len(chunk.compression) + 8  # file offset of the chunk's records
        pos = 0
        while pos < len(records):
            if pos + 9 > len(records):
                self.problems.append(Problem(base + pos, "", "truncated record in a chunk"))
                return
            op, length = records[pos], struct.unpack_from("<Q", records, pos + 1)[0]
            if op not in (_OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE) or pos + 9 + length > len(records):
                self.problems.append(Problem(base + pos, "", f"unreadable record in a chunk (opcode {op}): the "
                                                             "rest of the chunk is skipped"))
                return
            body = records[pos + 9: pos + 9 + length]
            try:
                for ch, m, off in self._record(op, body, base + pos + 9):
                    why = _damage(ch, m) if damaged else None
                    if why is None:
                        yield ch, m, off
                    else:
                        self.problems.append(Problem(off, ch.topic, why))
            except (struct.error, UnicodeDecodeError, ValueError, McapError) as e:
                self.problems.append(Problem(base + pos, "", f"record in a chunk does not parse: {e!r}"))
            pos += 9 + length


def _damage(ch: Channel, m: Message) -> str | None:
    """Why a message of a damaged chunk cannot be trusted (None: it decodes as its channel's model)."""
    if ch.message_encoding == RAW_ENCODING:
        stream = Streams.for_key(ch.topic)
        if stream is not None and decode(m.data, stream.model) is None:
            return "damaged: the payload no longer decodes as its stream's message"
        return None
    try:
        json.loads(m.data)
    except ValueError:
        return "damaged: the view no longer parses as JSON"
    return None


def _next_record(data: bytes, start: int) -> int | None:
    """Offset of the next plausible chunk record after damage (its opcode, a length that fits and a known
    compression name), None if there is none."""
    pos = start
    while True:
        pos = data.find(bytes([_OP_CHUNK]), pos)
        if pos < 0 or pos + 9 + 40 > len(data):
            return None
        length = struct.unpack_from("<Q", data, pos + 1)[0]
        if pos + 9 + length <= len(data):
            clen = struct.unpack_from("<I", data, pos + 9 + 28)[0]
            if clen == 0 or data[pos + 9 + 32: pos + 9 + 32 + clen] in (b"zstd", b"lz4"):
                return pos
        pos += 1


def _legacy_samples(path: Path, problems: list[Problem]) -> Iterator[Sample]:
    """Samples of a first-format recording (`[t_mono_ns, t_wall_ns, key, payload]` msgpack arrays)."""
    with path.open("rb") as f:
        unpacker = msgpack.Unpacker(f, raw=False, max_buffer_size=64 * 1024 * 1024)
        try:
            for rec in unpacker:
                if isinstance(rec, list) and len(rec) == 4:
                    yield Sample(int(rec[0]), int(rec[1]), str(rec[2]), bytes(rec[3]))
        except (msgpack.UnpackException, ValueError) as e:
            problems.append(Problem(unpacker.tell(), "", f"the old format cannot resync after damage: {e!r}"))


def read_recording(path: str | Path, problems: list[Problem] | None = None) -> Iterator[tuple[int, int, str, bytes]]:
    """`(t_mono_ns, t_wall_ns, key, payload)` of every recorded message in order (either format); damage is
    appended to `problems` (if given) and skipped."""
    reader = RecordingReader(Path(path))
    try:
        for s in reader.samples():
            yield s.t_mono_ns, s.t_wall_ns, s.key, s.payload
    finally:
        if problems is not None:
            problems.extend(reader.problems)


def convert_legacy(src: str | Path, dst: str | Path, views: Callable[[], Any] | None = None) -> int:
    """Rewrite a first-format recording (`mission.rec`) as MCAP; returns the messages written.

    Raises:
        SwarmError: `dst` could not be written to its end (disk full, ...): what it holds is readable, and the
            message says how many messages are missing.
    """
    rec = Recorder(dst, views)
    try:
        for t_mono, t_wall, key, payload in read_recording(src):
            rec.write(t_mono, t_wall, key, payload)
    finally:
        rec.close()
    problem = rec.problem()
    if problem is not None:
        raise SwarmError(f"{dst}: {problem}")
    return rec.count
