"""Property tests for mtd.wire: round trips, decode raising only WireError on any input, and agreement
with a frozen copy of the first implementation (the REFERENCE section at the end): the same bytes from
encode, the same verdict, body and WireError from decode, the same replay decisions."""

from __future__ import annotations

import collections
import hashlib
import hmac
import math
import re
import struct
import threading
import types
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any

import msgpack
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from mtd import wire
from mtd.wire import Envelope, WireError

KEY = bytes(range(32))
KEYS = {"sensor-0": KEY, "scheduler": KEY}
SETTINGS = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# ----------------------------------------------------------------------------- strategies

int64 = st.integers(min_value=-(2**63), max_value=2**63 - 1)
finite = st.floats(allow_nan=False, allow_infinity=False)
shapes = hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=4)
arrays = st.one_of(
    hnp.arrays(np.float64, shapes, elements=finite),
    hnp.arrays(np.int64, shapes),
    hnp.arrays(np.bool_, shapes),
    hnp.arrays(np.uint8, shapes),
)
text = st.text(st.characters(codec="utf-8"), max_size=20)
keys_ = text.filter(lambda k: k != "__nd__")
leaves = st.one_of(st.none(), st.booleans(), int64, finite, text, st.binary(max_size=20), arrays)
values = st.recursive(
    leaves,
    lambda inner: st.one_of(st.lists(inner, max_size=4), st.dictionaries(keys_, inner, max_size=4)),
    max_leaves=12,
)
bodies = st.dictionaries(keys_, values, max_size=5)

# Arbitrary msgpack values, including what encode never writes (ext types, float32 is covered by
# mutations, non-str keys).
msgpack_leaves = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(2**63), max_value=2**64 - 1),
    st.floats(),
    text,
    st.binary(max_size=40),
    st.builds(msgpack.ExtType, st.integers(0, 127), st.binary(max_size=8)),
)
msgpack_values = st.recursive(
    msgpack_leaves,
    lambda inner: st.one_of(
        st.lists(inner, max_size=4),
        st.dictionaries(st.one_of(text, st.binary(max_size=4)), inner, max_size=4),
    ),
    max_leaves=15,
)
array_maps = st.fixed_dictionaries(
    {
        "__nd__": st.one_of(st.just(1), msgpack_leaves),
        "data": st.one_of(st.binary(max_size=64), msgpack_leaves),
        "dtype": st.one_of(st.sampled_from(["<f8", "<i8", "|b1", "|u1", "<f4", ">f8", "|O"]), msgpack_leaves),
        "shape": st.one_of(st.lists(st.integers(-2, 2**63), max_size=4), msgpack_values),
    }
)
header_values = st.fixed_dictionaries(
    {
        "v": st.one_of(st.just(1), msgpack_leaves),
        "t": st.one_of(st.sampled_from(sorted(wire.MESSAGE_TYPES)), msgpack_leaves),
        "src": st.one_of(st.sampled_from(["sensor-0", "scheduler", "nobody"]), msgpack_leaves),
        "seq": st.one_of(st.integers(0, 10), msgpack_leaves),
        "k": st.one_of(st.integers(0, 10), msgpack_leaves),
        "e": st.one_of(st.integers(0, 10), msgpack_leaves),
        "b": st.one_of(
            st.dictionaries(text, st.one_of(array_maps, msgpack_values), max_size=3), msgpack_values
        ),
    }
)


def assert_same(a: Any, b: Any) -> None:
    """Deep equality where arrays must match in dtype, shape and values; tuples compare as lists."""
    if isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray) and b.dtype == a.dtype and b.shape == a.shape
        np.testing.assert_array_equal(a, b)
    elif isinstance(a, dict):
        assert isinstance(b, dict) and sorted(a) == sorted(b)
        for k in a:
            assert_same(a[k], b[k])
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            assert_same(x, y)
    else:
        assert type(a) is type(b) and a == b


def decode_or_wire_error(payload: bytes) -> Envelope | None:
    """Decode, returning None on WireError; any other exception fails the test."""
    try:
        return wire.decode(payload, KEYS)
    except WireError as err:
        assert err.reason in wire.REASONS
        return None


# ----------------------------------------------------------------------------- properties


@SETTINGS
@given(
    body=bodies,
    msg_type=st.sampled_from(sorted(wire.MESSAGE_TYPES)),
    seq=st.integers(0, 2**63 - 1),
    step=st.integers(0, 2**63 - 1),
    epoch=st.integers(0, 2**63 - 1),
)
def test_round_trip(body: dict[str, Any], msg_type: str, seq: int, step: int, epoch: int) -> None:
    """Any supported body survives encode and decode, and re-encoding gives the same bytes."""
    env = Envelope(msg_type, "sensor-0", seq, step, epoch, body)
    payload = wire.encode(env, KEY)
    out = wire.decode(payload, KEYS, expect_type=msg_type, max_size=len(payload))
    assert (out.type, out.seq, out.step, out.epoch) == (msg_type, seq, step, epoch)
    assert_same(body, out.body)
    assert wire.encode(out, KEY) == payload


@SETTINGS
@given(st.binary(max_size=300))
def test_random_bytes_raise_only_wire_error(payload: bytes) -> None:
    """Arbitrary bytes are rejected with WireError and nothing else."""
    decode_or_wire_error(payload)


@SETTINGS
@given(msgpack_values)
def test_random_msgpack_values_raise_only_wire_error(value: Any) -> None:
    """Any msgpack value that is not a valid message is rejected with WireError."""
    assert decode_or_wire_error(msgpack.packb(value, use_bin_type=True)) is None


@SETTINGS
@given(header_values, st.booleans())
def test_authenticated_garbage_raises_only_wire_error(fields: dict[str, Any], valid_tag: bool) -> None:
    """Header-shaped maps with random contents, correctly tagged or not, never crash decode."""
    untagged = msgpack.packb(fields, use_bin_type=True)
    tag = hmac.new(KEY, untagged, hashlib.sha256).digest() if valid_tag else bytes(32)
    out = decode_or_wire_error(msgpack.packb({**fields, "tag": tag}, use_bin_type=True))
    if out is not None:
        assert valid_tag and out.source in KEYS


@st.composite
def mutations(draw: st.DrawFn) -> tuple[bytes, bytes]:
    body = draw(bodies)
    payload = wire.encode(Envelope("estimate", "sensor-0", 1, 2, 3, body), KEY)
    kind = draw(st.sampled_from(["flip", "set", "insert", "delete", "truncate", "append"]))
    data = bytearray(payload)
    i = draw(st.integers(0, len(data) - 1))
    if kind == "flip":
        data[i] ^= 1 << draw(st.integers(0, 7))
    elif kind == "set":
        data[i] = draw(st.integers(0, 255))
    elif kind == "insert":
        data[i:i] = draw(st.binary(min_size=1, max_size=4))
    elif kind == "delete":
        del data[i : i + draw(st.integers(1, 4))]
    elif kind == "truncate":
        del data[i:]
    else:
        data += draw(st.binary(min_size=1, max_size=4))
    return payload, bytes(data)


@SETTINGS
@given(mutations())
def test_mutated_messages_are_rejected_with_wire_error(case: tuple[bytes, bytes]) -> None:
    """Every change to a valid message's bytes is rejected, and only with WireError."""
    original, mutated = case
    out = decode_or_wire_error(mutated)
    assert out is None or mutated == original


@settings(max_examples=100, deadline=None)


# ============================================================================= agreement with the reference
#
# mtd.wire is checked against REFERENCE on inputs well beyond what the services send: odd Python and
# numpy values for encode, and for decode mutated messages, hand-built maps (tagged or not) with bad
# arrays, non-finite numbers, unsorted keys, wrong header order and nesting around MAX_DEPTH.


def _detail(detail: str) -> str:
    # numpy words its refusal of an impossible shape differently in np.frombuffer(...).reshape (the
    # reference) and np.ndarray (mtd.wire); the reason and the location of the error are the same.
    return re.sub(r"(: shape \([^)]*\)): .*$", r"\1: <numpy>", detail)


def _comparable(value: Any) -> Any:
    """A decoded value in a form that == compares exactly: arrays by dtype, shape, bytes and
    writability, floats by their bits, maps with their key order."""
    if isinstance(value, np.ndarray):
        return ("ndarray", value.dtype.str, value.shape, value.tobytes(), value.flags.writeable)
    if isinstance(value, dict):
        return ("dict", [(k, _comparable(v)) for k, v in value.items()])
    if isinstance(value, list):
        return ("list", [_comparable(v) for v in value])
    if isinstance(value, float):
        return ("float", struct.pack("<d", value))
    return (type(value).__name__, value)


def _outcome(call: Any) -> tuple[Any, ...]:
    """What a call did: its result, or the WireError (reason and detail) or other exception it raised."""
    try:
        return ("ok", call())
    except WireError as err:
        return ("WireError", err.reason, _detail(err.detail))
    except Exception as exc:  # noqa: BLE001 - whatever it is, both implementations must raise it
        return (type(exc).__name__, str(exc))


def encode_outcome(impl: Any, env: Envelope) -> tuple[Any, ...]:
    return _outcome(lambda: impl.encode(env, KEY))


def decode_outcome(impl: Any, payload: bytes, **kwargs: Any) -> tuple[Any, ...]:
    def call() -> tuple[Any, ...]:
        env = impl.decode(payload, KEYS, **kwargs)
        fields = (env.type, env.source, env.seq, env.step, env.epoch, env.version)
        return (*fields, _comparable(env.body))

    return _outcome(call)


def assert_decode_agrees(payload: bytes, **kwargs: Any) -> None:
    new = decode_outcome(wire, payload, **kwargs)
    assert new == decode_outcome(REFERENCE, payload, **kwargs)
    if new[0] == "ok":
        assert type(wire.decode(payload, KEYS, **kwargs)) is Envelope


class _Int(int):
    pass


class _Float(float):
    pass


class _Str(str):
    pass


class _Bytes(bytes):
    pass


@st.composite
def deep(draw: st.DrawFn, leaves: st.SearchStrategy[Any], low: int = 11, high: int = 18) -> Any:
    """A leaf under ``low..high`` levels of lists and one-key maps, around the MAX_DEPTH limit."""
    value = draw(leaves)
    for _ in range(draw(st.integers(low, high))):
        value = [value] if draw(st.booleans()) else {draw(keys_): value}
    return value


# --- what a caller might put in a body
other_dtypes = st.sampled_from([np.dtype(d) for d in (">f8", ">i8", "<f4", "<i4", "<u2", "<c16", "|i1")])
odd_arrays = st.one_of(
    arrays,
    hnp.arrays(np.float64, shapes),  # NaN and Inf included
    hnp.arrays(other_dtypes, shapes),  # big-endian (allowed) and not allowed
    arrays.map(lambda a: a.T),
    arrays.map(np.asfortranarray),
    arrays.map(lambda a: a.reshape(-1)[::2]),
    st.just(np.array(["x"])),
    st.just(np.array([None], dtype=object)),
)
numpy_scalars = st.one_of(
    st.builds(np.float64, st.floats()),
    st.builds(np.int64, int64),
    st.builds(np.bool_, st.booleans()),
    st.builds(np.uint8, st.integers(0, 255)),
    st.builds(np.float32, finite.filter(lambda x: abs(x) < 1e38)),
    st.builds(np.str_, text),
    st.builds(np.bytes_, st.binary(max_size=4)),
)
odd_leaves = st.one_of(
    leaves,
    st.floats(),
    st.integers(-(2**63) - 3, -(2**63) + 3),
    st.integers(2**64 - 3, 2**64 + 3),
    st.sampled_from(["\ud800", "a\udfffb", "é", "\u2603"]),
    st.builds(bytearray, st.binary(max_size=8)),
    st.builds(memoryview, st.binary(max_size=8)),
    st.builds(_Int, int64),
    st.builds(_Float, st.floats()),
    st.builds(_Str, text),
    st.builds(_Bytes, st.binary(max_size=4)),
    odd_arrays,
    numpy_scalars,
    st.sampled_from([object(), {1, 2}, 1j, Ellipsis]),
)
odd_keys = st.one_of(keys_, st.just("__nd__"), st.integers(-2, 2), st.binary(max_size=2), st.just("\udc80"))


def _mappings(inner: st.SearchStrategy[Any]) -> st.SearchStrategy[Any]:
    plain = st.dictionaries(st.one_of(keys_, keys_, odd_keys), inner, max_size=4)
    return st.one_of(plain, plain.map(collections.OrderedDict), plain.map(types.MappingProxyType))


odd_values = st.recursive(
    odd_leaves,
    lambda inner: st.one_of(
        st.lists(inner, max_size=4), st.lists(inner, max_size=4).map(tuple), _mappings(inner)
    ),
    max_leaves=12,
)
odd_bodies = st.one_of(
    st.dictionaries(st.one_of(keys_, odd_keys), st.one_of(odd_values, deep(odd_leaves)), max_size=5),
    st.dictionaries(keys_, odd_values, max_size=5).map(types.MappingProxyType),
)
odd_envelopes = st.builds(
    Envelope,
    type=st.sampled_from([*sorted(wire.MESSAGE_TYPES), "bogus"]),
    source=st.sampled_from(["sensor-0", "scheduler", "s" * 64, "é"]),
    seq=st.integers(0, 2**63 - 1),
    step=st.integers(0, 2**63 - 1),
    epoch=st.integers(0, 2**63 - 1),
    body=odd_bodies,
    version=st.sampled_from([1] * 9 + [2]),
)


@SETTINGS
@given(odd_envelopes)
def test_encode_agrees_with_reference(env: Envelope) -> None:
    """encode gives the reference's bytes, or the same WireError, for any envelope."""
    assert encode_outcome(wire, env) == encode_outcome(REFERENCE, env)


# --- what a receiver might get
def _wire_form(a: np.ndarray) -> dict[str, Any]:
    return {"__nd__": 1, "data": a.tobytes(), "dtype": a.dtype.str, "shape": list(a.shape)}


special_floats = st.sampled_from(
    [math.nan, math.inf, -math.inf, 0.0, -0.0, 1.5, 2.0**1020, -(2.0**1023), 5e-324, 1.7976931348623157e308]
)
wire_arrays = st.one_of(
    array_maps,  # anything in the four fields
    arrays.map(_wire_form),  # valid
    # NaN, Inf and huge finite values
    st.lists(special_floats, max_size=6).map(lambda v: _wire_form(np.array(v, dtype="<f8"))),
    st.lists(st.integers(0, 2**64 - 1), max_size=4).map(  # any float64 bit patterns
        lambda bits: _wire_form(np.array(bits, dtype="<u8").view("<f8"))
    ),
    st.fixed_dictionaries(  # laid out right, but the data need not fit the shape (or be 0/1 for bools)
        {
            "__nd__": st.just(1),
            "data": st.binary(max_size=40),
            "dtype": st.sampled_from(["<f8", "<i8", "|b1", "|u1"]),
            "shape": st.lists(st.one_of(st.integers(0, 3), st.integers(0, 3), msgpack_values), max_size=3),
        }
    ),
)
clean_leaves = st.one_of(st.none(), st.booleans(), int64, st.floats(), text, st.binary(max_size=20))
wire_leaves = st.one_of(clean_leaves, clean_leaves, wire_arrays, wire_arrays, msgpack_leaves)


def _mostly_sorted(maps: st.SearchStrategy[dict[Any, Any]]) -> st.SearchStrategy[dict[Any, Any]]:
    """Maps with their keys in canonical order three times in four (when the keys are all str)."""

    def order(case: tuple[dict[Any, Any], int]) -> dict[Any, Any]:
        d, coin = case
        if coin and all(isinstance(k, str) for k in d):
            return dict(sorted(d.items()))
        return d

    return st.tuples(maps, st.integers(0, 3)).map(order)


wire_values = st.recursive(
    wire_leaves,
    lambda inner: st.one_of(
        st.lists(inner, max_size=4),
        _mostly_sorted(
            st.dictionaries(st.one_of(text, text, text, st.binary(max_size=2)), inner, max_size=4)
        ),
    ),
    max_leaves=15,
)
wire_body_maps = _mostly_sorted(
    st.dictionaries(text, st.one_of(wire_values, wire_values, deep(wire_leaves, 12, 17)), max_size=5)
)


@st.composite
def wire_bodies(draw: st.DrawFn) -> Any:
    """Mostly maps (of anything, or of array maps); now and then an array map (which decode must refuse
    as a body) or any value."""
    kind = draw(st.sampled_from(["map"] * 5 + ["arrays"] * 3 + ["array", "value"]))
    strategy = {
        "map": wire_body_maps,
        "arrays": _mostly_sorted(st.dictionaries(text, wire_arrays, min_size=1, max_size=4)),
        "array": wire_arrays,
        "value": wire_values,
    }[kind]
    return draw(strategy)


@st.composite
def hand_built(draw: st.DrawFn) -> bytes:
    """A map laid out like a message by hand: any body, now and then an odd header field, header fields
    in or out of order, extra or missing, and a correct, zero or short tag."""
    fields: dict[Any, Any] = {"v": 1, "t": "estimate", "src": "sensor-0", "seq": 1, "k": 2, "e": 3}
    if draw(st.sampled_from([False] * 5 + [True])):
        name = draw(st.sampled_from(sorted(fields)))
        fields[name] = draw(header_values)[name]
    fields["b"] = draw(wire_bodies())
    order = list(fields)
    if draw(st.sampled_from([False] * 9 + [True])):
        order = draw(st.permutations(order))
    fields = {k: fields[k] for k in order}
    untagged = msgpack.packb(fields, use_bin_type=True)
    good = hmac.new(KEY, untagged, hashlib.sha256).digest()
    tag = draw(st.sampled_from([good, good, good, bytes(32), bytes(16)]))
    tagged = {**fields, "tag": tag}
    edit = draw(st.sampled_from([None] * 12 + ["delete", "extra", "tag first"]))
    if edit == "delete":
        del tagged[draw(st.sampled_from(sorted(tagged)))]
    elif edit == "extra":
        tagged["x"] = 1
    elif edit == "tag first":
        tagged = {"tag": tag, **fields}
    return msgpack.packb(tagged, use_bin_type=True)


decode_options = st.fixed_dictionaries(
    {},
    optional={
        "expect_type": st.sampled_from(["estimate", "reading"]),
        "shapes": st.dictionaries(
            st.sampled_from(["a", "x", "", "__nd__"]), st.tuples(st.integers(0, 3)), max_size=2
        ),
        "max_size": st.integers(0, 5000),
    },
)


@SETTINGS
@given(hand_built(), decode_options)
def test_decode_agrees_with_reference_on_hand_built_maps(payload: bytes, options: dict[str, Any]) -> None:
    """On maps built by hand, decode accepts what the reference accepts, with the same body, and
    otherwise fails with the same reason and detail."""
    assert_decode_agrees(payload, **options)


@SETTINGS
@given(mutations(), decode_options)
def test_decode_agrees_with_reference_on_mutations(
    case: tuple[bytes, bytes], options: dict[str, Any]
) -> None:
    """On mutated valid messages (and the originals), decode agrees with the reference."""
    original, mutated = case
    assert_decode_agrees(original, **options)
    assert_decode_agrees(mutated, **options)


@SETTINGS
@given(st.one_of(st.binary(max_size=300), msgpack_values.map(lambda v: msgpack.packb(v, use_bin_type=True))))
def test_decode_agrees_with_reference_on_garbage(payload: bytes) -> None:
    """On random bytes and random msgpack values, decode fails as the reference does."""
    assert_decode_agrees(payload)


@SETTINGS
@given(odd_envelopes)
def test_decode_agrees_with_reference_on_what_encode_writes(env: Envelope) -> None:
    """Whatever encode writes (arrays of every layout, numpy scalars, deep nesting), decode reads back
    as the reference does."""
    try:
        payload = wire.encode(env, KEY)
    except WireError:
        return
    assert_decode_agrees(payload)


EDGE_ARRAYS = [
    np.float64(math.nan),
    np.array(-math.inf),
    np.array([1.0, math.nan]).reshape(2, 1)[::-1],
    np.array(2.0**1023, dtype=">f8"),
    np.zeros((0, 3)),
    np.ones((1,) * 32),
    np.ones((1,) * 33),
    np.asfortranarray(np.arange(6.0).reshape(2, 3)),
    np.arange(12, dtype=">i8").reshape(3, 4)[:, ::2],
    np.array([True, False]),
    np.bool_(True),
    np.uint8(7),
    np.array([1], dtype=np.float32),
]


def _nd(shape: Any, data: bytes = b"", dtype: str = "<f8") -> dict[str, Any]:
    return {"__nd__": 1, "data": data, "dtype": dtype, "shape": shape}


EDGE_ARRAY_MAPS = [
    _nd([1] * 32, bytes(8)),
    _nd([1] * 33, bytes(8)),
    _nd([], bytes(8)),
    _nd([], b""),
    _nd([2**63], b""),
    _nd([0, 2**63]),
    _nd([0, 2**64 - 1]),
    _nd([0, 2**63 - 1]),
    _nd([0, 2**62, 2**62]),
    _nd([2**40, 2**40, 0]),
    _nd([-1]),
    _nd([True]),
    _nd([1.0], bytes(8)),
    _nd("x"),
    _nd([2], b"\x00\x02", "|b1"),
    _nd([2], b"\x01\x00", "|b1"),
    _nd([1], bytes(8), "<i8"),
    _nd([1], b"\x00" * 6 + b"\xf0\x7f"),  # +Inf
    _nd([1], b"\x00" * 6 + b"\xf0\x7e"),  # finite, top byte 0x7E
    _nd([1], b"\x01" + b"\x00" * 5 + b"\xf0\xff"),  # a NaN
    {"__nd__": True, "data": b"", "dtype": "<f8", "shape": [0]},
    {"__nd__": 1, "data": b"", "dtype": "<f8", "shape": [0], "x": 1},
    {"__nd__": 1, "data": b"", "dtype": "<f8"},
]


def _nest(leaf: Any, levels: int, pattern: str) -> Any:
    """``leaf`` under ``levels`` containers: all lists, all one-key maps, or alternating."""
    value = leaf
    for level in range(levels):
        as_list = pattern == "list" or (pattern != "map" and (level % 2 == 0) == (pattern == "alt0"))
        value = [value] if as_list else {"k": value}
    return value


NEST_PATTERNS = ("list", "map", "alt0", "alt1")
NEST_LEVELS = range(11, 19)


def test_depth_limit_agrees_with_reference_on_encode() -> None:
    """Every kind of value nested to just inside and just beyond MAX_DEPTH encodes as the reference."""
    leaves = [
        *(1, 1.5, math.nan, True, None, "s", b"b", [], {}, (), [1, 2.5], {"a": 1, "b": 2.0}, 2**64, object()),
        *(np.ones(1), np.float64(2), np.ones((1, 1)), *EDGE_ARRAYS),
    ]
    for leaf in leaves:
        for levels in NEST_LEVELS:
            for pattern in NEST_PATTERNS:
                env = Envelope("estimate", "sensor-0", 1, 2, 3, {"a": _nest(leaf, levels, pattern)})
                assert encode_outcome(wire, env) == encode_outcome(REFERENCE, env), (leaf, levels, pattern)


def test_depth_limit_agrees_with_reference_on_decode() -> None:
    """Every kind of parsed value nested to just inside and just beyond MAX_DEPTH, in a correctly tagged
    map, decodes as the reference decodes it."""
    leaves = [
        *(1, 1.5, math.nan, True, None, "s", b"b", [], {}, [1, math.inf]),
        *({"a": 1, "b": 2.0}, {"b": 1, "a": 2}),
        *(_wire_form(np.ones(1)), _wire_form(np.array([math.nan])), _wire_form(np.ones((1, 1)))),
        _nd([msgpack.ExtType(1, b"")]),
        _nd([[0]]),
        msgpack.ExtType(1, b"x"),
        *EDGE_ARRAY_MAPS,
    ]
    for leaf in leaves:
        for levels in NEST_LEVELS:
            for pattern in NEST_PATTERNS:
                fields = {"v": 1, "t": "estimate", "src": "sensor-0", "seq": 1, "k": 2, "e": 3,
                          "b": {"a": _nest(leaf, levels, pattern)}}
                untagged = msgpack.packb(fields, use_bin_type=True)
                tag = hmac.new(KEY, untagged, hashlib.sha256).digest()
                payload = msgpack.packb({**fields, "tag": tag}, use_bin_type=True)
                expected = decode_outcome(REFERENCE, payload)
                assert decode_outcome(wire, payload) == expected, (leaf, levels, pattern)


@settings(max_examples=200, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.sampled_from(["check", "check", "epoch"]),
            st.sampled_from(["a", "b"]),
            st.one_of(st.just(0), st.just(0), st.integers(1, 70)),  # 0: the next seq; n: n back
            st.booleans(),  # a byte-identical copy, or other bytes
            st.integers(-2, 3),  # current epoch, relative
            st.integers(0, 3),  # max_ahead
        ),
        max_size=300,
    )
)
def test_replay_guard_agrees_with_reference(ops: list[tuple[str, str, int, bool, int, int]]) -> None:
    """Over long runs of new, replayed and copied messages and commands (past the duplicate window),
    ReplayGuard accepts and rejects exactly as the reference."""
    new, ref = wire.ReplayGuard(), REFERENCE.ReplayGuard()
    counters: dict[tuple[str, str], int] = collections.defaultdict(int)
    for kind, source, back, copy, current, ahead in ops:
        if back == 0:
            counters[kind, source] += 1
        n = max(counters[kind, source] - back, 0)
        payload = f"{kind}/{source}/{n}/{'' if copy or back == 0 else 'other'}".encode()
        if kind == "check":
            env = Envelope("reading", source, n, 0, 0, {})
            outcomes = [_outcome(lambda g=g, e=env, p=payload: g.check(e, p)) for g in (new, ref)]
        else:
            command = payload if copy else None
            outcomes = [
                _outcome(lambda g=g, s=source, n=n, back=n - current, a=ahead, c=command: g.check_epoch(s, n, back, a, payload=c))
                for g in (new, ref)
            ]
        assert outcomes[0] == outcomes[1]


# ----------------------------------------------------------------------------- internals


@SETTINGS
@given(st.binary(min_size=16, max_size=200), st.binary(max_size=600))
def test_tag_is_hmac_sha256(key: bytes, message: bytes) -> None:
    """A tag, under raw bytes or a prepared MacKey (used once or twice), equals hmac.new(key, message,
    sha256) for keys shorter and longer than a block, and verify accepts exactly it."""
    ref = hmac.new(key, message, hashlib.sha256).digest()
    prepared = wire.MacKey(key)
    assert wire.tags.tag(key, message) == ref
    assert wire.tags.tag(prepared, message) == ref and wire.tags.tag(prepared, message + b"x") != ref
    assert wire.tags.tag(prepared, message) == ref  # the prototype is copied, never consumed
    assert wire.tags.verify(prepared, message, ref) and not wire.tags.verify(key, message, bytes(32))


@SETTINGS
@given(
    st.lists(
        st.one_of(
            st.integers(0, 2**64 - 1),
            # Inf, -Inf, a NaN, the largest finite value, finite values with a top byte like NaN's
            st.sampled_from([0x7FF0 << 48, 0xFFF0 << 48, 0x7FF8 << 48, 0x7FEF_FFFF_FFFF_FFFF, 0x7F00 << 48]),
        ),
        max_size=40,
    )
)
def test_finite_check_agrees_with_numpy(bits: list[int]) -> None:
    """The byte scan for NaN/Inf agrees with np.isfinite on any float64 bit patterns."""
    data = np.array(bits, dtype="<u8").tobytes()
    assert wire.codec._finite_f8(data) == bool(np.isfinite(np.frombuffer(data, dtype="<f8")).all())


# ============================================================================= frozen reference
#
# The codec and replay window exactly as first written (mtd/wire.py before it was optimised), with the
# names prefixed and the long docstrings dropped. mtd.wire must agree with it: the same bytes from
# encode, and the same acceptance, body and WireError (reason and detail) from decode, for any input.
# Do not "fix" or speed up this copy: it is the specification the fast code is checked against.
# bench/wire.py imports it (REFERENCE) to measure the speed-up.

REF_VERSION = 1
# "control" was added with sealing (fusion's input for the plant on its own stream); the rest is frozen.
REF_MESSAGE_TYPES = frozenset(
    {"reading", "tampered", "input", "estimate", "control", "fused", "event", "switch", "admin", "query"}
)
REF_TAG_SIZE = 32
REF_MAX_SOURCE_LEN = 64
REF_MAX_DEPTH = 16
REF_MAX_NDIM = 32
REF_DUPLICATE_WINDOW = 64
REF_HEADER_KEYS = ("v", "t", "src", "seq", "k", "e", "b", "tag")
REF_ND_KEY = "__nd__"
REF_ND_KEYS = (REF_ND_KEY, "data", "dtype", "shape")
REF_DTYPES = {"<f8": np.dtype("<f8"), "<i8": np.dtype("<i8"), "|b1": np.dtype("?"), "|u1": np.dtype("u1")}
REF_INT64_MIN, REF_INT64_MAX = -(2**63), 2**63 - 1
REF_UINT64_MAX = 2**64 - 1


def _ref_is_int(x: object) -> bool:
    """True for a Python int that is not a bool."""
    return isinstance(x, int) and not isinstance(x, bool)


def _ref_check_utf8(text: str, where: str) -> str:
    try:
        text.encode("utf-8")
    except UnicodeEncodeError as exc:
        raise WireError("field", f"{where}: string is not valid UTF-8 ({exc.reason})") from exc
    return text


def _ref_check_header_int(name: str, value: object) -> int:
    if not _ref_is_int(value):
        raise WireError("field", f"{name} must be an int, got {type(value).__name__}")
    assert isinstance(value, int)
    if not 0 <= value <= REF_INT64_MAX:
        raise WireError("field", f"{name} must be in [0, 2**63 - 1], got {value}")
    return value


@dataclass(frozen=True)
class RefEnvelope:
    """The envelope as the reference builds it (same fields and checks as wire.Envelope)."""

    type: str
    source: str
    seq: int
    step: int
    epoch: int
    body: Mapping[str, Any] = field(repr=False)
    version: int = REF_VERSION

    def __post_init__(self) -> None:
        if not isinstance(self.type, str):
            raise WireError("field", f"type must be a str, got {type(self.type).__name__}")
        if not isinstance(self.source, str) or not 0 < len(self.source) <= REF_MAX_SOURCE_LEN:
            raise WireError("field", f"source must be a str of 1..{REF_MAX_SOURCE_LEN} characters")
        _ref_check_utf8(self.source, "source")
        _ref_check_utf8(self.type, "type")
        for name in ("seq", "step", "epoch"):
            _ref_check_header_int(name, getattr(self, name))
        if not _ref_is_int(self.version):
            raise WireError("field", "version must be an int")
        if not isinstance(self.body, Mapping):
            raise WireError("field", f"body must be a mapping, got {type(self.body).__name__}")


def _ref_pack(obj: Any) -> bytes:
    """Msgpack with the options the canonical encoding uses (maps keep the order they are given)."""
    return msgpack.packb(obj, use_bin_type=True)


def _ref_array_to_wire(a: np.ndarray, where: str) -> dict[str, Any]:
    dt = a.dtype.newbyteorder("<") if a.dtype.byteorder == ">" else a.dtype
    if dt.str not in REF_DTYPES:
        raise WireError("field", f"{where}: dtype {a.dtype} not allowed (float64, int64, bool, uint8)")
    if dt.kind == "f" and not np.all(np.isfinite(a)):
        raise WireError("nonfinite", f"{where}: array has NaN or Inf")
    data = np.ascontiguousarray(a, dtype=dt).tobytes()
    return {REF_ND_KEY: 1, "data": data, "dtype": dt.str, "shape": list(a.shape)}


def _ref_to_wire(obj: Any, where: str, depth: int) -> Any:
    """Turn a body value into plain msgpack objects in canonical form, checking it on the way."""
    if depth > REF_MAX_DEPTH:
        raise WireError("field", f"{where}: nested deeper than {REF_MAX_DEPTH}")
    if obj is None or isinstance(obj, (bool, bytes)):
        return obj
    if isinstance(obj, str):
        return _ref_check_utf8(obj, where)
    if isinstance(obj, (np.ndarray, np.generic)):  # before float: np.float64 subclasses float
        return _ref_array_to_wire(np.asarray(obj), where)
    if isinstance(obj, int):
        if not REF_INT64_MIN <= obj <= REF_UINT64_MAX:
            raise WireError("field", f"{where}: int {obj} does not fit msgpack")
        return int(obj)
    if isinstance(obj, float):
        if not math.isfinite(obj):
            raise WireError("nonfinite", f"{where}: float {obj}")
        return float(obj)
    if isinstance(obj, (bytearray, memoryview)):
        return bytes(obj)
    if isinstance(obj, (list, tuple)):
        return [_ref_to_wire(x, f"{where}[{i}]", depth + 1) for i, x in enumerate(obj)]
    if isinstance(obj, Mapping):
        for key in obj:
            if not isinstance(key, str):
                raise WireError("field", f"{where}: map key {key!r} is not a str")
            _ref_check_utf8(key, where)
        if REF_ND_KEY in obj:
            raise WireError("field", f"{where}: key {REF_ND_KEY!r} is reserved for arrays")
        return {key: _ref_to_wire(obj[key], f"{where}.{key}", depth + 1) for key in sorted(obj)}
    raise WireError("field", f"{where}: cannot encode {type(obj).__name__}")


def _ref_header(env: RefEnvelope, body: Any) -> dict[str, Any]:
    return {
        "v": env.version,
        "t": env.type,
        "src": env.source,
        "seq": env.seq,
        "k": env.step,
        "e": env.epoch,
        "b": body,
    }


def _ref_tag(key: bytes, untagged: bytes) -> bytes:
    return hmac.new(key, untagged, hashlib.sha256).digest()


def _ref_check_key(key: object, name: str) -> bytes:
    if not isinstance(key, bytes) or len(key) < 16:
        raise TypeError(f"{name} must be bytes of at least 16 bytes")
    return key


def ref_encode(env: RefEnvelope, key: bytes) -> bytes:
    _ref_check_key(key, "key")
    if env.version != REF_VERSION:
        raise WireError("version", f"can only encode version {REF_VERSION}, got {env.version}")
    if env.type not in REF_MESSAGE_TYPES:
        raise WireError("type", f"unknown message type {env.type!r}")
    header = _ref_header(env, _ref_to_wire(env.body, "body", 0))
    tag = _ref_tag(key, _ref_pack(header))
    return _ref_pack({**header, "tag": tag})


def _ref_check_plain(obj: Any, where: str, depth: int) -> None:
    """Check that parsed msgpack holds only what :func:`ref_encode` writes, in canonical key order."""
    if depth > REF_MAX_DEPTH:
        raise WireError("field", f"{where}: nested deeper than {REF_MAX_DEPTH}")
    if obj is None or isinstance(obj, (bool, int, float, str, bytes)):
        return
    if isinstance(obj, list):
        for i, x in enumerate(obj):
            _ref_check_plain(x, f"{where}[{i}]", depth + 1)
        return
    if isinstance(obj, dict):
        keys = list(obj)
        if not all(isinstance(k, str) for k in keys):
            raise WireError("field", f"{where}: map keys must be str")
        if keys != sorted(keys):
            raise WireError("malformed", f"{where}: map keys not in canonical (sorted) order")
        for k in keys:
            _ref_check_plain(obj[k], f"{where}.{k}", depth + 1)
        return
    raise WireError("field", f"{where}: unsupported msgpack value {type(obj).__name__}")


def _ref_array_from_wire(obj: dict[str, Any], where: str) -> np.ndarray:
    if tuple(obj) != REF_ND_KEYS or not _ref_is_int(obj[REF_ND_KEY]) or obj[REF_ND_KEY] != 1:
        raise WireError("shape", f"{where}: array map must have exactly the keys {REF_ND_KEYS} and __nd__ 1")
    dtype_str, shape, data = obj["dtype"], obj["shape"], obj["data"]
    if not isinstance(dtype_str, str) or dtype_str not in REF_DTYPES:
        raise WireError(
            "shape", f"{where}: dtype {dtype_str!r} not allowed, expected one of {sorted(REF_DTYPES)}"
        )
    if (
        not isinstance(shape, list)
        or len(shape) > REF_MAX_NDIM
        or not all(_ref_is_int(d) and 0 <= d <= REF_INT64_MAX for d in shape)
    ):
        raise WireError("shape", f"{where}: shape must be a list of at most {REF_MAX_NDIM} ints >= 0")
    if not isinstance(data, bytes):
        raise WireError("shape", f"{where}: data must be bytes")
    dtype = REF_DTYPES[dtype_str]
    need = math.prod(shape) * dtype.itemsize
    if len(data) != need:
        raise WireError(
            "shape", f"{where}: shape {tuple(shape)} of {dtype_str} needs {need} bytes, got {len(data)}"
        )
    if dtype.kind == "b" and data.translate(None, b"\x00\x01"):
        raise WireError("shape", f"{where}: bool array bytes must be 0 or 1")
    try:
        array = np.frombuffer(data, dtype=dtype).reshape(shape)
    except ValueError as exc:  # e.g. dimensions too large for numpy even with a zero among them
        raise WireError("shape", f"{where}: shape {tuple(shape)}: {exc}") from exc
    if dtype.kind == "f" and not np.all(np.isfinite(array)):
        raise WireError("nonfinite", f"{where}: array has NaN or Inf")
    return array


def _ref_from_wire(obj: Any, where: str) -> Any:
    """Inverse of :func:`_ref_to_wire` on checked input: arrays back to ndarrays, floats checked finite."""
    if isinstance(obj, float):
        if not math.isfinite(obj):
            raise WireError("nonfinite", f"{where}: float {obj}")
        return obj
    if isinstance(obj, list):
        return [_ref_from_wire(x, f"{where}[{i}]") for i, x in enumerate(obj)]
    if isinstance(obj, dict):
        if REF_ND_KEY in obj:
            return _ref_array_from_wire(obj, where)
        return {k: _ref_from_wire(v, f"{where}.{k}") for k, v in obj.items()}
    return obj


def _ref_lookup_key(keys: Mapping[str, bytes] | Callable[[str], bytes | None], source: str) -> bytes:
    key = keys.get(source) if isinstance(keys, Mapping) else keys(source)
    if key is None:
        raise WireError("unknown_source", f"no key for source {source!r}")
    return _ref_check_key(key, f"key for {source!r}")


def ref_decode(  # noqa: C901 - the reference decoder: the spec's checks in order, in one place
    payload: bytes,
    keys: Mapping[str, bytes] | Callable[[str], bytes | None],
    *,
    expect_type: str | None = None,
    shapes: Mapping[str, tuple[int, ...]] | None = None,
    max_size: int = 65536,
) -> RefEnvelope:
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise WireError("malformed", f"payload must be bytes, got {type(payload).__name__}")
    payload = bytes(payload)
    if len(payload) > max_size:
        raise WireError("oversize", f"{len(payload)} bytes > max_size {max_size}")
    try:
        obj = msgpack.unpackb(payload, raw=False, use_list=True, strict_map_key=True)
    except Exception as exc:  # msgpack documents that unpackb may raise more than UnpackException
        raise WireError("malformed", f"not msgpack: {type(exc).__name__}: {exc}") from exc
    if not isinstance(obj, dict):
        raise WireError("malformed", f"message must be a msgpack map, got {type(obj).__name__}")

    # Version first: a later version may have a different header.
    if "v" not in obj:
        raise WireError("field", "missing header field 'v'")
    if not _ref_is_int(obj["v"]) or obj["v"] != REF_VERSION:
        raise WireError("version", f"unsupported version {obj['v']!r:.40}, this is version {REF_VERSION}")
    if set(obj) != set(REF_HEADER_KEYS):
        missing = sorted(set(REF_HEADER_KEYS) - set(obj))
        extra = sorted(map(repr, set(obj) - set(REF_HEADER_KEYS)))
        raise WireError("field", f"header fields missing {missing}, unexpected {extra}")
    msg_type, source, body, tag = obj["t"], obj["src"], obj["b"], obj["tag"]
    if not isinstance(msg_type, str):
        raise WireError("field", "type 't' must be a str")
    if not isinstance(source, str) or not 0 < len(source) <= REF_MAX_SOURCE_LEN:
        raise WireError("field", f"source 'src' must be a str of 1..{REF_MAX_SOURCE_LEN} characters")
    seq, step, epoch = (_ref_check_header_int(name, obj[name]) for name in ("seq", "k", "e"))
    if not isinstance(body, dict):
        raise WireError("field", "body 'b' must be a map")
    if not isinstance(tag, bytes):
        raise WireError("field", "tag must be bytes")
    if msg_type not in REF_MESSAGE_TYPES:
        raise WireError("type", f"unknown message type {msg_type!r}")
    if expect_type is not None and msg_type != expect_type:
        raise WireError("type", f"expected type {expect_type!r}, got {msg_type!r}")
    key = _ref_lookup_key(keys, source)

    # Canonical form: only one spelling of each message is valid, so byte-identity means identity.
    if tuple(obj) != REF_HEADER_KEYS:
        raise WireError("malformed", "header keys not in canonical order")
    _ref_check_plain(body, "body", 0)
    if _ref_pack(obj) != payload:
        raise WireError("malformed", "not in canonical msgpack form")

    if len(tag) != REF_TAG_SIZE:
        raise WireError("tag", f"tag must be {REF_TAG_SIZE} bytes, got {len(tag)}")
    untagged = _ref_pack({k: obj[k] for k in REF_HEADER_KEYS[:-1]})
    if not hmac.compare_digest(_ref_tag(key, untagged), tag):
        raise WireError("tag", f"bad tag for source {source!r}")

    decoded = _ref_from_wire(body, "body")
    for name, shape in (shapes or {}).items():
        if name not in decoded:
            raise WireError("field", f"body field {name!r} missing")
        value = decoded[name]
        if not isinstance(value, np.ndarray):
            raise WireError("shape", f"body field {name!r} must be an array of shape {tuple(shape)}")
        if value.shape != tuple(shape):
            raise WireError(
                "shape", f"body field {name!r}: expected shape {tuple(shape)} but found {value.shape}"
            )
    return RefEnvelope(type=msg_type, source=source, seq=seq, step=step, epoch=epoch, body=decoded)


@dataclass
class _RefSourceState:
    highest: int | None = None
    recent: deque[bytes] = field(default_factory=lambda: deque(maxlen=REF_DUPLICATE_WINDOW))


class RefReplayGuard:
    """The replay window as first written (per-source deque of digests, scanned linearly)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._seq: dict[str, _RefSourceState] = {}
        self._epoch: dict[str, _RefSourceState] = {}

    def check(self, env: RefEnvelope, payload: bytes) -> None:
        digest = hashlib.sha256(payload).digest()
        with self._lock:
            state = self._seq.setdefault(env.source, _RefSourceState())
            if digest in state.recent:
                raise WireError("duplicate", f"copy of accepted seq from {env.source!r}")
            if state.highest is not None and env.seq <= state.highest:
                raise WireError("replay", f"seq {env.seq} from {env.source!r} not above {state.highest}")
            state.highest = env.seq
            state.recent.append(digest)

    def check_epoch(
        self,
        source: str,
        epoch: int,
        current_epoch: int,
        max_ahead: int,
        *,
        payload: bytes | None = None,
    ) -> None:
        digest = hashlib.sha256(payload).digest() if payload is not None else None
        with self._lock:
            state = self._epoch.setdefault(source, _RefSourceState())
            if digest is not None and digest in state.recent:
                raise WireError("duplicate", f"copy of accepted command for epoch {epoch}")
            if state.highest is not None and epoch <= state.highest:
                raise WireError("epoch_old", f"epoch {epoch} not above last accepted {state.highest}")
            if epoch < current_epoch:
                raise WireError("epoch_old", f"epoch {epoch} is before current epoch {current_epoch}")
            if epoch > current_epoch + max_ahead:
                raise WireError(
                    "epoch_future", f"epoch {epoch} more than {max_ahead} ahead of current {current_epoch}"
                )
            state.highest = epoch
            if digest is not None:
                state.recent.append(digest)


REFERENCE = SimpleNamespace(
    Envelope=RefEnvelope, encode=ref_encode, decode=ref_decode, ReplayGuard=RefReplayGuard
)
