"""Fuzzed input (RL-07, docs/reliability.md §6): property-based tests of every decoder and of the message handlers
of the pure cores.

Decoders: `shared.msgs.codec.decode` for every model of the `Message` union, the cell lists of `shared.msgs.cells`,
and the decode boundaries of `Bus.subscribe` and `Bus.query` on a real Zenoh session. They get arbitrary bytes,
valid msgpack of the wrong shape, deep nesting, oversized payloads, out-of-range numbers (NaN, inf, huge ints,
negative sequence numbers), wrong `kind` tags and mutated valid messages (strategies built from the pydantic models'
own fields and constraints). Property: nothing raises; the answer is a valid model, or None with exactly one
rejection counted, under the reason of the stage that refused it.

Handlers: the map server's merge, the planner core, the arbiter core and the fleet core get decoded-but-hostile
content (every message below passed the decoder). Property: no exception escapes except the documented ones (the
planner's `on_delta` raises ValueError, which its service loop catches and counts), and the state stays consistent
(the map never regresses, every replica following the deltas holds the server's map, reservations keep the
separation and the fence, the drones fly only finite goals inside the arena).

Examples per test come from the Hypothesis profile (tests/conftest.py): `ci` by default, `campaign` (10,000 per
test) in deploy/campaigns/fuzz.sh. The crashes found are at the end, as regression tests (all fixed since; a crash
found and not fixed yet goes there as a strict xfail test).
"""

from __future__ import annotations

import copy
import logging
import math
import threading
import time
import typing
import zlib
from collections.abc import Iterator
from pathlib import Path
from types import UnionType
from typing import Annotated, Any, Literal, Union

import msgpack
import numpy as np
import pytest
from helpers import queryable_ready, sentinel_round_trip
from hypothesis import assume, event, example, given
from hypothesis import strategies as st
from pydantic import BaseModel, TypeAdapter, ValidationError
from pydantic.fields import FieldInfo

from services.bridge_cf.fleet import load_fleet
from services.fleet.core import FleetCore
from services.fleet.fsm import CommandKind
from services.map_server.service import MapServer, MapServerSettings
from services.planner.drone import DronePlanner
from services.planner.settings import PlannerSettings
from shared.bus.streams import Stream, Streams
from shared.bus.zenoh_bus import Bus, BusSettings
from shared.coord.arbiter import Arbiter, ArbiterSettings
from shared.msgs.cells import MAX_CELLS, pack_cells, pack_values, unpack_cells, unpack_values
from shared.msgs.codec import MAX_PAYLOAD, HeaderStamper, Rejections, decode, encode
from shared.msgs.models import (
    AgentState,
    Goal,
    Header,
    Intent,
    MapDelta,
    MapInfo,
    MapSnapshot,
    Message,
    Observation,
)
from shared.planning.registry import make_planner
from shared.world.belief import Belief
from shared.world.cells import FREE, OCCUPIED, UNKNOWN
from shared.world.config import WorldConfig
from shared.world.mapgen import generate_map
from shared.world.replica import MapReplica, reach_cells

MODELS: tuple[type[BaseModel], ...] = typing.get_args(typing.get_args(Message)[0])
"""Every model of the `Message` union (a model added to the union is fuzzed without touching this file)."""
KINDS = [m.model_fields["kind"].default for m in MODELS]
MESSAGE_ADAPTER: TypeAdapter[Any] = TypeAdapter(Message)
REASONS = {"oversize", "msgpack", "schema", "unexpected"}
FLEET_FILE = Path(__file__).parents[1] / "deploy" / "crazyflies.yaml"


@pytest.fixture(autouse=True, scope="module")
def _quiet_service_logs() -> Iterator[None]:
    """The services log every input they refuse, with its exception; pytest's log capture keeps every record of a
    test, and with it the exception's traceback and the frames' arrays (a 4 MiB bomb each): 10,000 examples of them
    ran a campaign out of memory (23 GB). Warnings are off here; errors still show."""
    root = logging.getLogger("marvel")
    level = root.level
    root.setLevel(logging.ERROR)
    yield
    root.setLevel(level)


# ---------------------------------------------------------------------------------------------------- strategies

SPECIAL = [math.nan, math.inf, -math.inf, -0.0, 0.0, 1e308, -1e308, 5e-324, 2**63 - 1, -(2**63), 2**64 - 1, -1, 0, 1,
           "", "A" * 300, "cf1\n", "CF1", "é", b"\x00", [], {}, True, False, None]
"""Values that break naive validators: NaN, infinities, -0, extreme floats and ints, bad strings, empty containers."""

msgpack_ints = st.integers(-(2**63), 2**64 - 1)
"""Every integer msgpack can carry."""


def _scalars() -> st.SearchStrategy[Any]:
    return st.one_of(st.none(), st.booleans(), msgpack_ints, st.floats(), st.text(max_size=24),
                     st.binary(max_size=24), st.sampled_from(SPECIAL), st.sampled_from(KINDS))


field_names = st.sampled_from(sorted({n for m in MODELS for n in m.model_fields} | {"hdr", "kind"}))
msgpack_values: st.SearchStrategy[Any] = st.recursive(
    _scalars(),
    lambda inner: st.one_of(
        st.lists(inner, max_size=5),
        st.dictionaries(st.one_of(st.text(max_size=12), field_names), inner, max_size=5),
        st.dictionaries(st.one_of(msgpack_ints, st.binary(max_size=4), st.none(), st.booleans()), inner,
                        max_size=3),  # non-str keys
        st.builds(msgpack.ExtType, st.integers(0, 127), st.binary(max_size=16)),
        st.builds(msgpack.Timestamp, st.integers(-(2**63), 2**63 - 1), st.integers(0, 999_999_999)),
    ),
    max_leaves=24,
)
"""Any value msgpack can encode: wrong shapes for every model."""


def _bounds(meta: list[Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for m in meta:
        for name in ("ge", "gt", "le", "lt", "max_length", "pattern", "allow_inf_nan"):
            if getattr(m, name, None) is not None:
                out[name] = getattr(m, name)
    return out


def value_strategy(annotation: Any, meta: list[Any]) -> st.SearchStrategy[Any]:
    """Wire values (as msgpack decodes them) valid for one field, from its annotation and pydantic constraints."""
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin is Annotated:
        extra = [x for a in args[1:] for x in (a.metadata if isinstance(a, FieldInfo) else [a])]
        return value_strategy(args[0], meta + extra)
    if origin in (Union, UnionType):
        return st.one_of(*(value_strategy(a, meta) for a in args))
    if origin is Literal:
        return st.sampled_from(args)
    b = _bounds(meta)
    if origin is list:
        return st.lists(value_strategy(args[0], []), max_size=min(b.get("max_length", 8), 8))
    if annotation is type(None):
        return st.none()
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return wire_dicts(annotation)
    if annotation is bool:
        return st.booleans()
    if annotation is int:
        lo = max(b.get("ge", -(2**63)), b["gt"] + 1 if "gt" in b else -(2**63))
        hi = min(b.get("le", 2**64 - 1), b["lt"] - 1 if "lt" in b else 2**64 - 1)
        return st.integers(lo, hi)
    if annotation is float:
        bounded = any(k in b for k in ("ge", "gt", "le", "lt"))
        finite = b.get("allow_inf_nan") is False
        lo = b.get("ge", b.get("gt"))
        hi = b.get("le", b.get("lt"))
        return st.floats(min_value=lo, max_value=hi, exclude_min="gt" in b, exclude_max="lt" in b,
                         allow_nan=not finite and not bounded, allow_infinity=not finite and not (lo is not None
                                                                                                  and hi is not None))
    if annotation is str:
        if "pattern" in b:
            return st.from_regex(b["pattern"].removeprefix("^").removesuffix("$"), fullmatch=True)
        return st.text(max_size=min(b.get("max_length", 40), 40))
    if annotation is bytes:
        return st.binary(max_size=64)
    raise NotImplementedError(f"no strategy for {annotation!r}: extend value_strategy")


def wire_dicts(model: type[BaseModel]) -> st.SearchStrategy[dict[str, Any]]:
    """Dicts shaped like a message of `model` on the wire (fields with defaults sometimes left out; `kind` always
    in, since the union is tagged by it)."""
    required: dict[str, st.SearchStrategy[Any]] = {}
    optional: dict[str, st.SearchStrategy[Any]] = {}
    for name, f in model.model_fields.items():
        s = value_strategy(f.annotation, list(f.metadata))
        (required if f.is_required() or name == "kind" else optional)[name] = s
    return st.fixed_dictionaries(required, optional=optional)


@st.composite
def valid_messages(draw: st.DrawFn, model: type[BaseModel] | None = None) -> BaseModel:
    """A valid message of `model` (any model if None)."""
    m = model if model is not None else draw(st.sampled_from(MODELS))
    raw = draw(wire_dicts(m))
    try:
        return m.model_validate(raw, strict=True)
    except ValidationError:  # the rare string where Python's regex and pydantic's Rust regex disagree
        assume(False)
        raise


def _paths(d: dict[str, Any], prefix: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    out: list[tuple[str, ...]] = []
    for k, v in d.items():
        out.append((*prefix, k))
        if isinstance(v, dict):
            out += _paths(v, (*prefix, k))
    return out


def _nested(depth: int, leaf: Any, as_map: bool) -> Any:
    v = leaf
    for _ in range(depth):
        v = {"a": v} if as_map else [v]
    return v


@st.composite
def mutated_payloads(draw: st.DrawFn) -> bytes:
    """A valid message's wire dict with 1-3 mutations (field dropped, retyped, set to a special value, nested, extra
    field, another `kind`, wrapped in a list), packed, then maybe truncated, extended or with a byte flipped."""
    raw: Any = draw(wire_dicts(draw(st.sampled_from(MODELS))))
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(["drop", "retype", "special", "nest", "extra", "kind", "wrap", "none"]))
        if op == "wrap":
            raw = [raw]
            continue
        if not isinstance(raw, dict):
            continue
        raw = copy.deepcopy(raw)
        if op == "kind":
            raw["kind"] = draw(st.one_of(st.sampled_from([*KINDS, "", "agent_state_v2", "AGENT_STATE_V1"]),
                                         st.text(max_size=20), msgpack_values))
            continue
        paths = _paths(raw)
        if not paths:
            continue
        path = draw(st.sampled_from(paths))
        parent = raw
        for k in path[:-1]:
            parent = parent[k]
        key = path[-1]
        if op == "drop":
            del parent[key]
        elif op == "retype":
            parent[key] = draw(msgpack_values)
        elif op == "special":
            parent[key] = draw(st.sampled_from(SPECIAL))
        elif op == "nest":  # msgpack's packer stops at 512 levels; deeper payloads: test_that_deep_nesting_...
            parent[key] = _nested(draw(st.integers(1, 400)), parent[key], draw(st.booleans()))
        elif op == "extra":
            parent[draw(st.text(max_size=12))] = draw(msgpack_values)
    payload = msgpack.packb(raw, use_bin_type=True)
    byte_op = draw(st.sampled_from(["none", "none", "truncate", "append", "flip"]))
    if byte_op == "truncate" and payload:
        payload = payload[: draw(st.integers(0, len(payload) - 1))]
    elif byte_op == "append":
        payload += draw(st.binary(min_size=1, max_size=8))
    elif byte_op == "flip" and payload:
        i = draw(st.integers(0, len(payload) - 1))
        payload = payload[:i] + bytes([payload[i] ^ draw(st.integers(1, 255))]) + payload[i + 1:]
    return payload


expects = st.one_of(st.none(), st.sampled_from(MODELS),
                    st.frozensets(st.sampled_from(MODELS), min_size=1, max_size=3).map(tuple))
"""What a subscriber expects: anything, one model, or a few."""

# ---------------------------------------------------------------------------------------------------- decode oracle


def expected_reason(payload: bytes, expect: Any, max_bytes: int) -> str | None:
    """Which stage must refuse a payload (None: none), computed stage by stage apart from `decode`."""
    if len(payload) > max_bytes:
        return "oversize"
    try:
        raw = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except (ValueError, TypeError, msgpack.UnpackException):
        return "msgpack"
    try:
        msg = MESSAGE_ADAPTER.validate_python(raw, strict=True)
    except ValidationError:
        return "schema"
    if expect is not None and not isinstance(msg, expect):
        return "unexpected"
    return None


def check_decode(payload: bytes, expect: Any = None, max_bytes: int = MAX_PAYLOAD) -> BaseModel | None:
    """The decode property: no exception; a valid model of `expect` and nothing counted, or None and exactly one
    rejection, under the reason of the stage that refused it; an accepted message re-encodes to itself."""
    rej = Rejections()
    msg = decode(payload, expect, rej, max_bytes)
    want = expected_reason(payload, expect, max_bytes)
    if msg is None:
        assert want in REASONS and rej.snapshot() == {want: 1}, (want, rej.snapshot())
    else:
        assert want is None and rej.total == 0
        assert isinstance(msg, expect if expect is not None else MODELS)
        assert decode(encode(msg), type(msg)) == msg
    return msg


# ---------------------------------------------------------------------------------------------------- decoders


@given(payload=st.binary(max_size=4096), expect=expects,
       max_bytes=st.one_of(st.just(MAX_PAYLOAD), st.integers(0, 64)))
@example(payload=b"\xd6\xff\x00\x00\x00\x00", expect=None, max_bytes=MAX_PAYLOAD)  # a timestamp ext, not a map
@example(payload=b"\xc7\x0c\xff" + b"\xff" * 12, expect=None, max_bytes=MAX_PAYLOAD)  # timestamp, nanoseconds > 1e9
@example(payload=b"\xdd\xff\xff\xff\xff", expect=AgentState, max_bytes=MAX_PAYLOAD)  # an array of 2^32-1 items
@example(payload=b"\x81\x01\x02", expect=None, max_bytes=MAX_PAYLOAD)  # an int map key
@example(payload=b"\xa2\xc3\x28", expect=None, max_bytes=MAX_PAYLOAD)  # a str that is not UTF-8
def test_that_arbitrary_bytes_decode_to_a_model_or_one_counted_rejection(payload: bytes, expect: Any,
                                                                         max_bytes: int) -> None:
    check_decode(payload, expect, max_bytes)


@given(value=msgpack_values, expect=expects)
def test_that_valid_msgpack_of_any_shape_decodes_to_a_model_or_one_counted_rejection(value: Any, expect: Any) -> None:
    check_decode(msgpack.packb(value, use_bin_type=True), expect)


@given(payload=mutated_payloads(), expect=expects)
def test_that_mutated_valid_messages_decode_to_a_model_or_one_counted_rejection(payload: bytes, expect: Any) -> None:
    check_decode(payload, expect)


@given(msg=valid_messages(), trailing=st.binary(min_size=1, max_size=16))
def test_that_every_valid_message_round_trips_and_every_truncation_or_trailing_byte_is_refused(
        msg: BaseModel, trailing: bytes) -> None:
    payload = encode(msg)
    assert check_decode(payload, type(msg)) == msg
    others = tuple(m for m in MODELS if m is not type(msg))
    assert check_decode(payload, others) is None  # another stream's message: `unexpected`
    for i in range(len(payload)):  # the msgpack map is incomplete at every byte
        rej = Rejections()
        assert decode(payload[:i], type(msg), rej) is None and rej.snapshot() == {"msgpack": 1}
    rej = Rejections()
    assert decode(payload + trailing, type(msg), rej) is None and rej.snapshot() == {"msgpack": 1}  # ExtraData


@given(depth=st.integers(1, 20_000), kind=st.sampled_from(["array", "map", "mixed"]), in_field=st.booleans(),
       expect=expects)
@example(depth=10_000, kind="array", in_field=False, expect=None)  # the card's 10^4 levels (msgpack StackError)
@example(depth=10_000, kind="map", in_field=True, expect=AgentState)
def test_that_deep_nesting_is_refused_without_raising(depth: int, kind: str, in_field: bool, expect: Any) -> None:
    levels = [b"\x91" if kind == "array" or (kind == "mixed" and i % 2) else b"\x81\xa1a" for i in range(depth)]
    body = b"".join(levels) + b"\xc0"
    payload = (b"\x82\xa4kind\xaeagent_state_v1\xa3hdr" + body) if in_field else body
    assert check_decode(payload, expect) is None


def test_that_oversized_payloads_are_refused_before_parsing_and_the_limit_is_exact() -> None:
    hdr = Header(sender="fuzz", seq=1, t_mono_ns=1, t_wall_ns=1)
    base = len(encode(Observation(hdr=hdr, agent="cf1", cells=b"x" * 70_000, values=b"")))
    at_limit = Observation(hdr=hdr, agent="cf1", cells=b"x" * (70_000 + MAX_PAYLOAD - base), values=b"")
    payload = encode(at_limit)
    assert len(payload) == MAX_PAYLOAD and check_decode(payload, Observation) == at_limit
    rej = Rejections()
    big = encode(Observation(hdr=hdr, agent="cf1", cells=b"x" * (MAX_PAYLOAD + 1 - base + 70_000), values=b""))
    assert len(big) == MAX_PAYLOAD + 1 and decode(big, Observation, rej) is None and rej.snapshot() == {"oversize": 1}
    ten_mib = b"\xc6" + (10 * 2**20).to_bytes(4, "big") + bytes(10 * 2**20)  # a 10 MiB bin: the card's case
    t0 = time.perf_counter()
    assert check_decode(ten_mib) is None
    assert time.perf_counter() - t0 < 0.05  # refused on its length, never parsed


# ---------------------------------------------------------------------------------------------------- cell lists

BOMBS = [zlib.compress(b"\x01\x00\x00\x00" * (MAX_CELLS + 1)), zlib.compress(bytes(64 * 2**20)),
         zlib.compress(b"\x01\x00\x00\x00" * MAX_CELLS)]
"""Compressed bombs: one cell past the limit, 64 MiB of zeros, exactly the limit (valid for a big enough map)."""


@st.composite
def cell_bytes(draw: st.DrawFn, n_cells: int) -> bytes:
    """Packed cell lists for a map of `n_cells`: valid ones (often), and empty, out of range, repeated, corrupt,
    compressed garbage, truncated and bombs."""
    kind = draw(st.sampled_from(["valid", "valid", "valid", "empty", "out_of_range", "garbage", "zlib_garbage",
                                 "repeated", "truncated", "bomb"]))
    if kind in ("valid", "truncated"):
        idx = draw(st.lists(st.integers(0, max(n_cells - 1, 0)), max_size=200, unique=True)) if n_cells else []
        data = pack_cells(np.asarray(idx, dtype=np.int64))
        return data[: draw(st.integers(0, max(len(data) - 1, 0)))] if kind == "truncated" else data
    if kind == "empty":
        return b""
    if kind == "out_of_range":
        idx = draw(st.lists(st.integers(n_cells, 2**32 - 1), min_size=1, max_size=5))
        return pack_cells(np.asarray(idx, dtype=np.int64))
    if kind == "garbage":
        return draw(st.binary(max_size=256))
    if kind == "zlib_garbage":
        return zlib.compress(draw(st.binary(max_size=256)))
    if kind == "repeated":
        return zlib.compress(np.asarray(draw(st.lists(st.integers(0, 3), max_size=20)), dtype=np.uint32).tobytes())
    return draw(st.sampled_from(BOMBS))


def n_of(data: bytes, n_cells: int) -> int | None:
    """How many cells a packed list holds, None if it is not valid for the map."""
    try:
        return int(unpack_cells(data, n_cells).size)
    except ValueError:
        return None


@st.composite
def value_bytes(draw: st.DrawFn, n: int | None) -> bytes:
    """Packed cell values for `n` cells: matching ones (often), wrong values, wrong lengths, garbage."""
    k = n if n is not None else draw(st.integers(0, 8))
    kind = draw(st.sampled_from(["match", "match", "match", "bad_value", "short", "long", "garbage", "zlib_garbage"]))
    if kind == "match":
        return pack_values(np.asarray(draw(st.lists(st.sampled_from([FREE, OCCUPIED]), min_size=k, max_size=k)),
                                      dtype=np.uint8))
    if kind == "bad_value":
        vals = draw(st.lists(st.sampled_from([FREE, OCCUPIED]), min_size=k, max_size=k))
        if vals:
            vals[draw(st.integers(0, k - 1))] = draw(st.sampled_from([0, 2, UNKNOWN, 254]))
        return pack_values(np.asarray(vals, dtype=np.uint8))
    if kind in ("short", "long"):
        m = max(0, k + (draw(st.integers(1, 5)) * (-1 if kind == "short" else 1)))
        return pack_values(np.full(m, FREE, dtype=np.uint8))
    if kind == "garbage":
        return draw(st.binary(max_size=64))
    return zlib.compress(draw(st.binary(max_size=64)))


@given(data=st.data(), n_cells=st.one_of(st.integers(0, 4096 * 4096), st.sampled_from([0, 1, MAX_CELLS, 250 * 250])))
def test_that_unpack_cells_gives_a_valid_cell_list_or_raises_value_error(data: st.DataObject, n_cells: int) -> None:
    raw = data.draw(st.one_of(cell_bytes(min(n_cells, 2**31)), st.binary(max_size=512)))
    try:
        idx = unpack_cells(raw, n_cells)
    except ValueError:
        return
    assert idx.dtype == np.int64 and idx.size <= MAX_CELLS
    assert np.all(np.diff(idx) > 0) and (idx.size == 0 or (idx[0] >= 0 and idx[-1] < n_cells))


@given(data=st.data(), n=st.integers(0, 1000))
def test_that_unpack_values_gives_exactly_n_values_or_raises_value_error(data: st.DataObject, n: int) -> None:
    raw = data.draw(st.one_of(value_bytes(n), value_bytes(None), st.binary(max_size=64), st.sampled_from(BOMBS)))
    try:
        vals = unpack_values(raw, n)
    except ValueError:
        return
    assert vals.dtype == np.uint8 and vals.size == n


@given(idx=st.lists(st.integers(0, 2**40), max_size=300), values=st.binary(max_size=300))
@example(idx=[0, 2**32 + 5], values=b"")  # a delta past uint32 used to wrap: [0, 5] came back
def test_that_cell_lists_and_values_round_trip_or_are_refused_when_packed(idx: list[int], values: bytes) -> None:
    arr = np.asarray(idx, dtype=np.int64)
    try:
        packed = pack_cells(arr)
    except ValueError:
        assert arr.size and arr.max() > np.iinfo(np.uint32).max  # refused only past the uint32 index range
        return
    assert np.array_equal(unpack_cells(packed, 2**32), np.unique(arr))
    v = np.frombuffer(values, dtype=np.uint8)
    assert np.array_equal(unpack_values(pack_values(v), v.size), v)


@pytest.mark.parametrize("bad", [[-1], [-(2**40), 3]])
def test_that_negative_cells_are_refused_when_packed(bad: list[int]) -> None:
    with pytest.raises(ValueError, match="non-negative"):
        pack_cells(np.asarray(bad, dtype=np.int64))


# ---------------------------------------------------------------------------------------------------- the bus

SUBSCRIBED = [s for s in vars(Streams).values() if isinstance(s, Stream) and not s.queryable]
"""Every published stream (the queryable ones, map info and snapshot, go through `Bus.query`'s same `decode`)."""


class Deliveries:
    """What a test bus's subscriptions handed over (from the Zenoh callback threads)."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.got: list[tuple[str, BaseModel, str]] = []

    def handler(self, stream: Stream[Any]) -> Any:
        def on_msg(msg: BaseModel, key: str) -> None:
            with self.cond:
                self.got.append((stream.name, msg, key))
                self.cond.notify_all()
        return on_msg


@pytest.fixture(scope="module")
def fuzz_bus() -> Iterator[tuple[Bus, Deliveries]]:
    """A real Zenoh session (a peer with no endpoints: its own puts reach its own subscriptions) subscribed to every
    published stream."""
    bus = Bus(BusSettings(mission="fuzz", mode="peer"), "tester", "fuzz")
    got = Deliveries()
    for s in SUBSCRIBED:
        bus.subscribe(s, got.handler(s))
    sentinel_round_trip(bus, bus)
    yield bus, got
    bus.close()


_sentinel_seq = [0]


@given(data=st.data(), stream=st.sampled_from(SUBSCRIBED))
def test_that_the_bus_delivers_a_valid_message_of_the_stream_or_counts_exactly_one_rejection(
        fuzz_bus: tuple[Bus, Deliveries], data: st.DataObject, stream: Stream[Any]) -> None:
    bus, got = fuzz_bus
    payload = data.draw(st.one_of(st.binary(max_size=2048), msgpack_values.map(msgpack.packb),
                                  mutated_payloads(), valid_messages().map(encode),
                                  valid_messages(stream.model).map(encode)))
    key = stream.key(bus.keys.root, **dict.fromkeys(stream.parts, "cf1"))
    # a sentinel after it, on the same key from the same session (delivered in order), shows the payload was handled
    _sentinel_seq[0] += 1
    own_key = {"agent": "cf1"} if "agent" in stream.model.model_fields else {}  # a drone's message on its own key
    sentinel = data.draw(valid_messages(stream.model)).model_copy(update={"hdr": Header(
        sender="zz-fuzz-sentinel", seq=_sentinel_seq[0], t_mono_ns=time.monotonic_ns(), t_wall_ns=time.time_ns()),
        **own_key})
    with got.cond:
        n0, r0 = len(got.got), bus.rejections.total
    bus.put_raw(key, payload)
    bus.put_raw(key, encode(sentinel))
    with got.cond:
        got.cond.wait_for(lambda: len(got.got) - n0 + bus.rejections.total - r0 >= 2, timeout=5.0)
        new = got.got[n0:]
    assert len(new) + bus.rejections.total - r0 == 2, "a sample was lost or counted twice"
    assert new and new[-1][1] == sentinel
    for name, msg, k in new:
        assert name == stream.name and isinstance(msg, stream.model) and k == key
    if len(new) == 2:  # the payload was delivered: it is what decode makes of it
        assert new[0][1] == decode(payload, stream.model)


QUERIED = [s for s in vars(Streams).values() if isinstance(s, Stream) and s.queryable]


@pytest.fixture(scope="module")
def fuzz_queryable() -> Iterator[tuple[Bus, list[bytes]]]:
    """A real Zenoh session whose queryables on the queried streams (map info, snapshot) answer whatever payload
    the test puts in the list (the raw-bytes counterpart of `Bus.serve`)."""
    bus = Bus(BusSettings(mission="fuzz", mode="peer"), "tester", "query")
    reply: list[bytes] = [b""]
    decls = [bus.session.declare_queryable(k, lambda q, k=k: q.reply(k, reply[0]))
             for k in (s.key(bus.keys.root) for s in QUERIED)]
    for s in QUERIED:
        queryable_ready(bus, s.key(bus.keys.root))
    yield bus, reply
    for d in decls:
        d.undeclare()
    bus.close()


@given(data=st.data(), stream=st.sampled_from(QUERIED))
def test_that_a_query_answer_is_a_valid_message_of_the_stream_or_one_counted_rejection(
        fuzz_queryable: tuple[Bus, list[bytes]], data: st.DataObject, stream: Stream[Any]) -> None:
    bus, reply = fuzz_queryable
    reply[0] = data.draw(st.one_of(st.binary(max_size=2048), msgpack_values.map(msgpack.packb), mutated_payloads(),
                                   valid_messages().map(encode), valid_messages(stream.model).map(encode)))
    r0 = bus.rejections.total
    got = bus.query(stream, timeout_s=5.0)
    want = decode(reply[0], stream.model)
    assert got == want and bus.rejections.total - r0 == (got is None)


# ---------------------------------------------------------------------------------------------------- handlers

ids = st.from_regex(r"[a-z0-9_-]{1,32}", fullmatch=True)
headers = st.builds(Header, sender=ids, seq=st.integers(0, 2**64 - 1), t_mono_ns=st.integers(0, 2**64 - 1),
                    t_wall_ns=st.integers(0, 2**64 - 1))
goal_ids = st.integers(-1, 2**63 - 1)


@pytest.fixture(scope="module")
def map_server() -> Iterator[MapServer]:
    """The map server's state on `generated:0`, with a real bus (a peer with no endpoints) for its counters."""
    bus = Bus(BusSettings(mission="fuzz", mode="peer"), "map-server", "main")
    yield MapServer(MapServerSettings(map="generated:0"), bus)
    bus.close()


@st.composite
def observations(draw: st.DrawFn, n_cells: int) -> Observation:
    """Observations that pass the decoder, with hostile cell lists for a map of `n_cells`."""
    cells = draw(cell_bytes(n_cells))
    return Observation(hdr=draw(headers), agent=draw(ids), cells=cells, values=draw(value_bytes(n_of(cells, n_cells))),
                       passed=draw(cell_bytes(n_cells)), arrival_goal_id=draw(goal_ids),
                       x_m=draw(st.floats(allow_nan=False, allow_infinity=False)))


@given(st.data())
def test_that_the_map_server_merge_never_raises_never_regresses_and_its_deltas_rebuild_its_map(
        map_server: MapServer, data: st.DataObject) -> None:
    srv = map_server
    srv.replica = MapReplica(srv.replica.height, srv.replica.width, srv.replica.cfg)  # a fresh belief per example
    r = srv.replica
    follower = MapReplica(r.height, r.width, r.cfg)  # a planner's replica, fed the published deltas
    for obs in data.draw(st.lists(observations(r.n_cells), min_size=1, max_size=6)):
        before, passes_before, rev = r.belief.belief.copy(), r.belief.passes_pad.copy(), r.rev
        content = srv.bus.rejections.snapshot().get("content", 0)
        delta = srv.on_observation(obs)
        after = r.belief.belief
        event("observation: " + ("merged" if delta is not None else "refused" if srv.bus.rejections.snapshot().get(
            "content", 0) > content else "nothing new"))
        assert np.all(after[before != UNKNOWN] != UNKNOWN)  # a known cell never becomes unknown
        if delta is None:
            assert r.rev == rev and np.array_equal(after, before)
            refused = srv.bus.rejections.snapshot().get("content", 0) - content
            assert refused in (0, 1)
            if refused:
                assert np.array_equal(r.belief.passes_pad, passes_before)  # refused whole, nothing half-merged
            continue
        assert (delta.base_rev, delta.rev, r.rev) == (rev, rev + 1, rev + 1)
        assert decode(encode(delta), MapDelta) == delta  # every peer accepts what the server publishes
        cells = unpack_cells(delta.cells, r.n_cells)
        assert np.array_equal(cells, np.flatnonzero((after != before).ravel()))
        follower.apply(cells, unpack_values(delta.values, int(cells.size)), unpack_cells(delta.passed, r.n_cells))
        assert np.array_equal(follower.belief.belief, after)
        assert np.array_equal(follower.belief.passes_pad, r.belief.passes_pad)
        assert 0.0 <= srv.mission().coverage <= 1.0


def delta_content_ok(d: MapDelta, n_cells: int) -> bool:
    """Whether a delta's cell lists unpack for the map and its values are FREE or OCCUPIED."""
    try:
        cells = unpack_cells(d.cells, n_cells)
        values = unpack_values(d.values, int(cells.size))
        unpack_cells(d.passed, n_cells)
    except ValueError:
        return False
    return bool(np.all((values == FREE) | (values == OCCUPIED)))


PlannerCores = tuple[DronePlanner, DronePlanner, tuple[float, float, float, float], MapSnapshot]


def _planner_cores() -> PlannerCores:
    """Two planner cores for cf1 of (cf1, cf2) on `generated:0`, seeded with the start scan as in
    tests/test_planner_core.py: one that has decided nothing yet, one waiting for the arbiter's answer to its first
    intent; the map's extent (x_min, y_min, x_max, y_max) [m, map frame]; the map server's snapshot."""
    grid = generate_map(0)
    cfg = WorldConfig()
    sensor = Belief(grid.gt, reach_cells(cfg))
    rep = MapReplica(*grid.shape, cfg)
    written, passed = sensor.footprint(grid.start_cell, 0.0, 360.0, cfg.range_cells)
    rep.apply(rep.interior(written), sensor.gt_pad.ravel()[written], rep.interior(passed))
    data, passes = rep.snapshot_bytes()
    h, w = grid.shape
    hdr = Header(sender="test", seq=1, t_mono_ns=1, t_wall_ns=0)
    info = MapInfo(hdr=hdr, name=grid.name, height=h, width=w, cell_m=cfg.cell_size_m, start_col=grid.start_cell[0],
                   start_row=grid.start_cell[1], n_free=grid.n_free)
    fresh = DronePlanner(PlannerSettings(agent="cf1", team=("cf1", "cf2"), planner="explorer"), info,
                         make_planner("explorer"))
    snap = MapSnapshot(hdr=hdr, rev=1, height=h, width=w, data=data, passes=passes)
    fresh.sync.load_snapshot(snap)
    waiting = copy.deepcopy(fresh)
    waiting.on_state(AgentState(hdr=hdr, agent="cf1", x_m=0.0, y_m=0.0, z_m=1.0, yaw_rad=0.0), now=0.0)
    waiting.sync.on_delta(MapDelta(hdr=hdr, rev=2, base_rev=1, cells=b"", values=b"", source="cf1"))
    assert waiting.decide(HeaderStamper("planner-cf1"), now=0.0) is not None
    sc, sr = grid.start_cell
    c = cfg.cell_size_m
    return fresh, waiting, (-sc * c, -sr * c, (w - 1 - sc) * c, (h - 1 - sr) * c), snap


@pytest.fixture(scope="module")
def planner_cores() -> PlannerCores:
    return _planner_cores()


def positions(extent: tuple[float, float, float, float]) -> tuple[st.SearchStrategy[float], st.SearchStrategy[float]]:
    """x and y [m]: inside the map's extent mostly (edges and the start included), just off it, or anywhere finite
    (off-map positions used to crash the planner, which refuses them now: the regression tests at the end)."""
    x0, y0, x1, y1 = extent
    anywhere = st.one_of(st.floats(allow_nan=False, allow_infinity=False),
                         st.sampled_from([1e300, -1e300, 7.2e307, -1.7976931348623157e308, 5e-324]))
    return (st.one_of(st.floats(x0, x1), st.floats(x0, x1), st.sampled_from([x0, x1, 0.0, -0.0, x0 - 3, x1 + 3]),
                      anywhere),
            st.one_of(st.floats(y0, y1), st.floats(y0, y1), st.sampled_from([y0, y1, 0.0, -0.0, y0 - 3, y1 + 3]),
                      anywhere))


@given(st.data())
def test_that_the_planner_core_takes_hostile_messages_without_crashing_or_forgetting_the_map(
        planner_cores: PlannerCores, data: st.DataObject) -> None:
    fresh, waiting, extent, snap = planner_cores
    core = copy.deepcopy(data.draw(st.sampled_from([fresh, waiting])))
    xs, ys = positions(extent)
    agents = st.one_of(st.sampled_from(["cf1", "cf1", "cf2", "cf2"]), ids)
    modes = st.one_of(st.just("flying"), st.sampled_from(typing.get_args(AgentState.model_fields["mode"].annotation)))
    often = st.integers(0, 9).map(bool)  # True 9 times in 10
    angles = st.floats(-1e6, 1e6)
    stamp = HeaderStamper("planner-cf1")
    sent: dict[int, MapDelta] = {}
    now = 1.0
    n = core.map.n_cells
    for _ in range(data.draw(st.integers(1, 10))):
        now += data.draw(st.floats(0.0, 3.0))
        what = data.draw(st.sampled_from(["delta", "delta", "state", "state", "goal", "intent"]))
        m = core.map
        before, passes, rev = m.belief.belief.copy(), m.belief.passes_pad.copy(), m.rev
        if what == "delta":  # in order (mostly), early (a reorder: buffered), or any revision
            when = data.draw(st.sampled_from(["next"] * 6 + ["early"] * 3 + ["any"]))
            base = m.rev + (when == "early") * data.draw(st.integers(1, 3)) if when != "any" else data.draw(
                st.integers(0, 2**63))
            cells = data.draw(cell_bytes(n))
            d = MapDelta(hdr=data.draw(headers), rev=base + data.draw(st.integers(1, 3)), base_rev=base, cells=cells,
                         values=data.draw(value_bytes(n_of(cells, n))), passed=data.draw(cell_bytes(n)),
                         source=data.draw(agents), arrival_goal_id=data.draw(goal_ids),
                         epoch=core.sync.epoch if data.draw(often) and core.sync.epoch is not None
                         else data.draw(st.integers(0, 2**63)))
            if core.sync.synced and d.rev > m.rev and d.epoch == core.sync.epoch:
                sent[d.base_rev] = d  # what the core applies now or buffers until its base revision is reached
            try:
                core.sync.on_delta(d)
                event("delta: " + ("applied" if m.rev > rev else "ignored, buffered or re-sync"))
            except ValueError:  # the service loop catches it and counts the delta as `content`
                event("delta: ValueError")
                # the replica stops right before a delta whose content is bad (the in-order ones before it, this
                # one or buffered ones, are applied), and is untouched when that is the first
                assert m.rev in sent and not delta_content_ok(sent[m.rev], n)
                if m.rev == rev:
                    assert np.array_equal(m.belief.belief, before) and np.array_equal(m.belief.passes_pad, passes)
        elif what == "state":
            mine = core.goal.goal_id if core.goal is not None and data.draw(st.booleans()) else None
            st_ = AgentState(hdr=data.draw(headers), agent=data.draw(agents), x_m=data.draw(xs), y_m=data.draw(ys),
                             z_m=data.draw(st.floats(-1e308, 1e308)), yaw_rad=data.draw(angles), mode=data.draw(modes),
                             goal_id=mine if mine is not None else data.draw(goal_ids),
                             at_goal=data.draw(st.booleans()), path_m=data.draw(st.floats(0, 1e308)))
            kept = dict(core.states)
            if not core.on_state(st_, now):  # refused (off the map, not of the team): nothing recorded
                event("planner: state refused")
                assert core.states == kept
        elif what == "goal":
            seq = core.sent.hdr.seq if core.sent is not None and data.draw(st.booleans()) else data.draw(
                st.integers(0, 2**64 - 1))
            kept_goals, phase = dict(core.goals), core.phase
            if not core.on_goal(Goal(hdr=data.draw(headers), agent=data.draw(agents), goal_id=data.draw(
                    st.integers(0, 2**63)), x_m=data.draw(xs), y_m=data.draw(ys), z_m=1.0, yaw_rad=data.draw(angles),
                    intent_seq=seq, hold=data.draw(st.booleans()), reason=data.draw(st.text(max_size=10))), now):
                assert core.goals == kept_goals and core.phase == phase
        else:
            gx = data.draw(st.one_of(st.none(), xs))
            kept_intents = dict(core.intents)
            if not core.on_intent(Intent(hdr=data.draw(headers), agent=data.draw(agents), x_m=data.draw(xs),
                                         y_m=data.draw(ys), yaw_rad=data.draw(angles), goal_x_m=gx,
                                         goal_y_m=None if gx is None else data.draw(ys))):
                assert core.intents == kept_intents
        assert np.all(core.map.belief.belief[before != UNKNOWN] != UNKNOWN)  # the map never regresses
        assert core.map.rev >= rev
        if core.sync.need_snapshot and data.draw(often):  # the service loop re-syncs from the map server's snapshot
            known = core.map.belief.belief != UNKNOWN
            core.sync.load_snapshot(snap)
            event("planner re-synced")
            assert np.all(core.map.belief.belief[known] != UNKNOWN)
        core.map.track_frontiers()  # the service loop's next steps: decide when ready, publish the intent
        if core.ready(now):
            it = core.decide(stamp, now)
            event(f"planner decided: {'intent' if it is not None else 'nothing left'}")
            if it is not None:
                assert decode(encode(it), Intent) == it
    assert core.errors == 0  # the policy never failed on what it was sent (a failure is caught and only counted)


FENCE = (-20.0, -15.0, 25.0, 30.0)


@st.composite
def coordinates(draw: st.DrawFn) -> float:
    """Positions where conflicts happen (a few metres around the drones, the fence's edges) and extreme ones."""
    return draw(st.one_of(st.floats(-6.0, 6.0), st.floats(-6.0, 6.0), st.sampled_from([*FENCE, 1e308, -1e308, 5e-324]),
                          st.floats(allow_nan=False, allow_infinity=False)))


TEAM4 = ("cf1", "cf2", "cf3", "cf4")
MODES = typing.get_args(AgentState.model_fields["mode"].annotation)


@given(ops=st.lists(st.tuples(st.sampled_from(["state"] * 8 + ["intent"] * 10 + ["latch"]),
                              st.sampled_from(TEAM4 * 4) | ids, coordinates(), coordinates(),
                              st.sampled_from(("flying", "hovering") * 4 + MODES), goal_ids, st.booleans(), headers),
                    min_size=1, max_size=60),
       start=st.lists(st.tuples(coordinates(), coordinates()), min_size=4, max_size=4),
       fence=st.sampled_from([FENCE, None]), sep=st.sampled_from([1.0, 0.5, 3.0]))
def test_that_the_arbiter_never_reserves_two_goals_closer_than_its_separation_or_outside_the_fence(
        ops: list[tuple[str, str, float, float, str, int, bool, Header]], start: list[tuple[float, float]],
        fence: tuple[float, float, float, float] | None, sep: float) -> None:
    core = Arbiter(ArbiterSettings(min_separation_m=sep, fence_m=fence))
    for a, (x, y) in zip(TEAM4, start, strict=True):  # four drones flying, then anything
        core.update_pose(a, x, y, 0.0, True)
    last_goal: dict[str, int] = {}
    for what, agent, x, y, mode, goal_id, flag, hdr in ops:
        if what == "state":  # as services/arbiter/service.py feeds it
            st_ = AgentState(hdr=hdr, agent=agent, x_m=x, y_m=y, z_m=1.0, yaw_rad=x, mode=mode, goal_id=goal_id,
                             at_goal=flag)
            core.update_pose(st_.agent, st_.x_m, st_.y_m, st_.yaw_rad, st_.mode in ("flying", "hovering"),
                             st_.goal_id if st_.at_goal else None, lost=st_.mode == "lost")
        elif what == "latch":
            core.latch("estop" if flag else "landing")
        else:
            it = Intent(hdr=hdr, agent=agent, x_m=x, y_m=y, yaw_rad=y)
            poses = {a: copy.copy(p) for a, p in core.poses.items()}
            v = core.decide(it.agent, it.x_m, it.y_m, it.yaw_rad)
            event(f"arbiter: {v.reason or 'approved'}")
            goal = Goal(hdr=hdr, agent=it.agent, goal_id=v.goal_id, x_m=v.x_m, y_m=v.y_m, z_m=1.0,
                        yaw_rad=v.yaw_rad, intent_seq=it.hdr.seq, hold=not v.approved, reason=v.reason)
            assert decode(encode(goal), Goal) == goal  # the arbiter can always publish its answer
            assert v.goal_id == last_goal.get(agent, -1) + 1
            last_goal[agent] = v.goal_id
            if v.approved:
                me = poses[agent]
                assert me.flying and not me.lost and not core.latched
                for other, p in poses.items():
                    if other != agent and p.flying:
                        assert math.hypot(x - p.x_m, y - p.y_m) >= sep
            elif agent in poses:
                assert (v.x_m, v.y_m) == (poses[agent].x_m, poses[agent].y_m)  # hold where it is
        targets = list(core.targets.items())
        for i, (a, (tx, ty)) in enumerate(targets):
            p = core.poses[a]
            assert p.flying and not p.lost
            if fence is not None:
                assert fence[0] <= tx <= fence[2] and fence[1] <= ty <= fence[3]
            for _b, (ux, uy) in targets[i + 1:]:
                assert math.hypot(tx - ux, ty - uy) >= sep
        if core.latched:
            assert not core.targets


f32 = st.floats(width=32)
"""Telemetry values: the Crazyflie logs float32 (NaN and infinities included: a bad estimate)."""


@given(ops=st.lists(st.tuples(st.sampled_from(["goal"] * 4 + ["sample"] * 4 + ["tick"] * 3 + ["lost", "land"]),
                              st.sampled_from(["cf1"] * 6 + ["cf2"]) | ids, coordinates(), coordinates(),
                              coordinates(), st.tuples(f32, f32, f32, f32), st.one_of(st.none(), f32),
                              st.integers(0, 2**63), st.floats(0.0, 5.0), st.booleans()),
                    min_size=1, max_size=30))
def test_that_the_fleet_core_flies_only_finite_goals_inside_the_arena_whatever_it_is_sent(
        ops: list[tuple[str, str, float, float, float, tuple[float, float, float, float], float | None, int, float,
                        bool]]) -> None:
    core = FleetCore(load_fleet(FLEET_FILE), ("cf1",))
    core.on_connected("cf1", 0.0)
    core.on_sample("cf1", 0.0, 0.0, 0.5, 0.0, 4.0, 0.1)
    now = core.fleet.flight.takeoff_s + 0.1
    core.on_sample("cf1", 0.0, 0.0, 0.5, 0.0, 4.0, now)
    core.tick(now)
    g, stamp = core.fleet.geofence, HeaderStamper("bridge-sim")
    for what, name, x, y, yaw, sample, vbat, goal_id, dt, flag in ops:
        now += dt
        cmds = []
        if what == "goal":  # what a decoded Goal carries: finite map-frame values, any agent id
            refused = core.drones["cf1"].refused
            reason = core.on_goal(name, x, y, yaw, goal_id, now)
            event(f"fleet goal: {reason.split(' by ')[0] or 'queued'}")
            if name not in core.drones:
                assert reason == "not this bridge's drone"
            else:
                assert core.drones["cf1"].refused == refused + (reason != "")
        elif what == "sample":  # the drone's estimate [arena frame]
            cmds = core.on_sample("cf1", *sample, vbat, now)
        elif what == "tick":
            cmds = core.tick(now).get("cf1", [])
        elif what == "lost":
            core.on_link_lost("cf1", "fuzz", now, closed=flag)
        else:
            cmds = core.land_all(now).get("cf1", [])
        for c in cmds:
            assert all(math.isfinite(v) for v in (c.x_m, c.y_m, c.z_m, c.yaw_rad, c.duration_s))
            if c.kind == CommandKind.GO_TO:
                assert g.x_min + g.margin_m <= c.x_m <= g.x_max - g.margin_m
                assert g.y_min + g.margin_m <= c.y_m <= g.y_max - g.margin_m and 0.0 < c.z_m <= g.z_max
        status = core.state_of("cf1", now)
        if status is not None:  # the bridge publishes it: it must be a valid AgentState
            assert decode(encode(status.agent_state(stamp())), AgentState) is not None


# ---------------------------------------------------------------------------------------------------- crashes found


def test_that_a_planner_refuses_a_teammate_state_of_absurd_size_and_decides_on(planner_cores: PlannerCores) -> None:
    # found by this file: a teammate state with |x_m| above ~3.7e18 m (any finite float passes the decoder) made
    # every other planner's next decide() raise OverflowError (DronePlanner.view -> _node_of -> MapFrame.to_cell ->
    # ViewpointGraph.node_at: a Python int too large for int64); the planner refuses off-map states now
    core = copy.deepcopy(planner_cores[0])
    hdr = Header(sender="bridge-sim", seq=2, t_mono_ns=2, t_wall_ns=2)
    core.on_state(AgentState(hdr=hdr, agent="cf1", x_m=0.0, y_m=0.0, z_m=1.0, yaw_rad=0.0), now=0.0)
    core.sync.on_delta(MapDelta(hdr=hdr, rev=2, base_rev=1, cells=b"", values=b"", source="cf1"))
    assert not core.on_state(AgentState(hdr=hdr, agent="cf2", x_m=1e300, y_m=0.0, z_m=1.0, yaw_rad=0.0), now=0.1)
    assert "cf2" not in core.states and core.ready(0.2)
    assert core.decide(HeaderStamper("planner-cf1"), 0.2) is not None


def test_that_a_planner_refuses_a_teammate_flying_off_the_map_and_decides_on(planner_cores: PlannerCores) -> None:
    # found by this file: a teammate flying to an approved goal from 2 m or more past the map's +y edge made every
    # other planner's next decide() raise IndexError (DronePlanner._teammates_view -> MoveGain ->
    # Belief.visible_unknown: the ray cast from an off-map cell reached past the padded belief; past the x edges it
    # wrapped into the next row silently); the planner refuses off-map states now
    core = copy.deepcopy(planner_cores[0])
    _x0, _y0, _x1, y1 = planner_cores[2]
    hdr = Header(sender="bridge-sim", seq=2, t_mono_ns=2, t_wall_ns=2)
    core.on_state(AgentState(hdr=hdr, agent="cf1", x_m=0.0, y_m=0.0, z_m=1.0, yaw_rad=0.0), now=0.0)
    core.sync.on_delta(MapDelta(hdr=hdr, rev=2, base_rev=1, cells=b"", values=b"", source="cf1"))
    assert not core.on_state(AgentState(hdr=hdr, agent="cf2", x_m=0.0, y_m=y1 + 3.0, z_m=1.0, yaw_rad=0.0,
                                        goal_id=3, at_goal=False), now=0.1)  # 3 m past the bottom edge
    assert core.on_goal(Goal(hdr=hdr, agent="cf2", goal_id=3, x_m=0.0, y_m=y1, z_m=1.0, yaw_rad=0.0, intent_seq=1),
                        now=0.1)  # flying back to the edge: a goal on the map is kept
    assert core.ready(0.2) and core.decide(HeaderStamper("planner-cf1"), 0.2) is not None


@pytest.mark.parametrize("handler", ["state", "goal", "intent"])
def test_that_a_planner_refuses_a_message_at_the_largest_finite_positions(planner_cores: PlannerCores,
                                                                          handler: str) -> None:
    # found by this file: the planner's first off-map check divided x_m above ~7.2e307 m by the cell size, got inf,
    # and round(inf) raised OverflowError out of on_state / on_goal / on_intent (MapFrame.to_cell)
    core = copy.deepcopy(planner_cores[0])
    hdr = Header(sender="bridge-sim", seq=2, t_mono_ns=2, t_wall_ns=2)
    far = 7.2e307  # finite: the decoder accepts it
    if handler == "state":
        assert not core.on_state(AgentState(hdr=hdr, agent="cf2", x_m=far, y_m=0.0, z_m=1.0, yaw_rad=0.0), now=0.1)
    elif handler == "goal":
        assert not core.on_goal(Goal(hdr=hdr, agent="cf2", goal_id=3, x_m=far, y_m=0.0, z_m=1.0, yaw_rad=0.0,
                                     intent_seq=1), now=0.1)
    else:
        assert not core.on_intent(Intent(hdr=hdr, agent="cf2", x_m=0.0, y_m=0.0, yaw_rad=0.0, goal_x_m=far,
                                         goal_y_m=0.0))


def test_that_a_map_info_with_an_infinite_cell_size_is_refused_at_the_decode_boundary(
        planner_cores: PlannerCores) -> None:
    """(Found here: `MapInfo.cell_m` accepted inf, and a planner built on it crashed in its first decision.)"""
    fresh, _waiting, _extent, snap = planner_cores
    hdr = Header(sender="map-server-main", seq=1, t_mono_ns=1, t_wall_ns=1)
    info = MapInfo(hdr=hdr, name="generated-0", height=snap.height, width=snap.width, cell_m=0.4,
                   start_col=fresh.map.start_cell[0], start_row=fresh.map.start_cell[1], n_free=1)
    raw = msgpack.unpackb(encode(info))
    raw["cell_m"] = math.inf
    rej = Rejections()
    assert decode(msgpack.packb(raw), MapInfo, rej) is None and rej.total == 1


@given(events=st.lists(st.tuples(st.sampled_from(["sensor-sim-main", "sensor-sim-b"]), st.integers(0, 3),
                                 st.integers(0, 2**40), st.floats(0.0, 100.0)), max_size=300))
def test_that_the_scan_gap_tracker_stays_bounded_and_never_takes_a_number_twice(
        events: list[tuple[str, int, int, float]]) -> None:
    from shared.bus.recovery import GapTracker, RecoverySettings

    s = RecoverySettings(max_gap=50, max_ask=8)
    g = GapTracker(s)
    taken: set[tuple[str, int, int]] = set()
    now = 0.0
    for sender, epoch, seq, dt in events:
        now += dt
        if g.on_seq(sender, epoch, seq, now):
            assert (sender, epoch, seq) not in taken  # a number is merged once at most
            taken.add((sender, epoch, seq))
        assert g.pending() <= 2 * s.max_gap  # two senders; hostile numbers cannot grow it without bound
        for asked in g.due(now).values():
            assert len(asked) <= s.max_ask
