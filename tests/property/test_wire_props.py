"""Property tests for mtd.wire: round trips, and decode raising only WireError on any input."""

from __future__ import annotations

import hashlib
import hmac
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
@given(
    epoch=st.integers(0, 2**40),
    mode=st.integers(0, 2**32 - 1),
    start=st.integers(0, 2**40),
    n=st.integers(1, 10_000),
)
def test_switch_round_trip(epoch: int, mode: int, start: int, n: int) -> None:
    """Any sealed switching command decodes and opens to its mode."""
    aead = b"\x07" * 32
    payload = wire.seal_switch(
        epoch=epoch, mode=mode, start_step=start, epoch_length=n, mac_key=KEY, aead_key=aead
    )
    env = wire.decode(payload, KEYS, expect_type="switch")
    assert (env.epoch, env.seq, env.step, env.body["n"]) == (epoch, epoch, start, n)
    assert wire.open_switch(env, aead) == mode
