"""Unit tests for mtd.wire: envelope codec, tags, strict decoding, replay windows, switch commands."""

from __future__ import annotations

import hashlib
import hmac
import threading
from dataclasses import replace
from typing import Any

import msgpack
import numpy as np
import pytest

from mtd import wire
from mtd.wire import Envelope, WireError

KEY = bytes(range(32))
OTHER_KEY = bytes(range(1, 33))
KEYS = {"sensor-0": KEY, "scheduler": KEY}


def body_with_arrays() -> dict[str, Any]:
    return {
        "x": np.array([1.0, -2.5, 3e-300]),
        "P": np.eye(2),
        "count": np.int64(7),
        "mask": np.array([True, False, True]),
        "raw": np.arange(5, dtype=np.uint8),
        "ids": np.array([[1, 2], [3, 4]], dtype=np.int64),
        "nested": {"list": [1, 2.5, "s", b"b", None, True, np.zeros((0, 3))]},
        "empty": {},
    }


def assert_same(a: Any, b: Any) -> None:
    """Deep equality where arrays must match in dtype, shape and values; tuples compare as lists."""
    if isinstance(a, (np.ndarray, np.generic)):
        a = np.asarray(a)
        assert isinstance(b, np.ndarray) and b.dtype == a.dtype and b.shape == a.shape
        np.testing.assert_array_equal(a, b)
    elif isinstance(a, dict):
        assert isinstance(b, dict) and sorted(a) == sorted(b)
        for k in a:
            assert_same(a[k], b[k])
    elif isinstance(a, (list, tuple)):
        assert isinstance(b, list) and len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            assert_same(x, y)
    else:
        assert type(a) is type(b) and a == b


def raw_message(fields: dict[str, Any], key: bytes = KEY, tag: bytes | None = None) -> bytes:
    """A message built by hand from the documented format: msgpack map in the given order, HMAC tag."""
    untagged = msgpack.packb(fields, use_bin_type=True)
    if tag is None:
        tag = hmac.new(key, untagged, hashlib.sha256).digest()
    return msgpack.packb({**fields, "tag": tag}, use_bin_type=True)


def header(**overrides: Any) -> dict[str, Any]:
    fields = {"v": 1, "t": "estimate", "src": "sensor-0", "seq": 1, "k": 0, "e": 0, "b": {}}
    fields.update(overrides)
    return fields


def nd(dtype: str, shape: list[int], data: bytes) -> dict[str, Any]:
    return {"__nd__": 1, "data": data, "dtype": dtype, "shape": shape}


def reason_of(payload: bytes, **kwargs: Any) -> str:
    with pytest.raises(WireError) as info:
        wire.decode(payload, KEYS, **kwargs)
    return info.value.reason


# --------------------------------------------------------------------------- encode / decode


@pytest.mark.parametrize("msg_type", sorted(wire.MESSAGE_TYPES))
def test_round_trip_every_type(msg_type: str) -> None:
    """Every message type with arrays, numpy scalars and nested values decodes to what was encoded."""
    env = Envelope(type=msg_type, source="sensor-0", seq=3, step=10, epoch=2, body=body_with_arrays())
    out = wire.decode(wire.encode(env, KEY), KEYS, expect_type=msg_type)
    assert (out.type, out.source, out.seq, out.step, out.epoch, out.version) == (
        msg_type,
        "sensor-0",
        3,
        10,
        2,
        1,
    )
    assert_same(body_with_arrays(), out.body)


def test_encoding_is_deterministic() -> None:
    """The same envelope gives the same bytes whatever the insertion order of its body maps."""
    a = Envelope("fused", "sensor-0", 1, 2, 3, {"b": 1, "a": {"y": np.ones(2), "x": 2}})
    b = Envelope("fused", "sensor-0", 1, 2, 3, {"a": {"x": 2, "y": np.ones(2)}, "b": 1})
    assert wire.encode(a, KEY) == wire.encode(b, KEY)


def test_layout_matches_documented_format() -> None:
    """The bytes are one map with the header keys in order and arrays as dtype, shape and LE bytes."""
    env = Envelope("reading", "sensor-0", 5, 6, 7, {"y": np.array([1.5, 2.0])})
    raw = msgpack.unpackb(wire.encode(env, KEY))
    assert list(raw) == ["v", "t", "src", "seq", "k", "e", "b", "tag"]
    assert raw["b"]["y"] == nd("<f8", [2], np.array([1.5, 2.0], dtype="<f8").tobytes())
    untagged = msgpack.packb({k: raw[k] for k in list(raw)[:-1]}, use_bin_type=True)
    assert raw["tag"] == hmac.new(KEY, untagged, hashlib.sha256).digest()


def test_big_endian_array_travels_little_endian() -> None:
    """A big-endian float64 array is sent as '<f8' and comes back with the same values."""
    a = np.array([1.0, 2.0], dtype=">f8")
    raw = msgpack.unpackb(wire.encode(Envelope("reading", "sensor-0", 1, 0, 0, {"a": a}), KEY))
    assert raw["b"]["a"]["dtype"] == "<f8"
    out = wire.decode(wire.encode(Envelope("reading", "sensor-0", 1, 0, 0, {"a": a}), KEY), KEYS)
    np.testing.assert_array_equal(out.body["a"], a)


def test_message_is_the_untagged_map_plus_the_tag() -> None:
    """The message is the 7-entry untagged map with its header raised to 8 entries and the tag entry
    appended, which is what encode and decode rely on to pack once and to tag a slice."""
    payload = wire.encode(Envelope("estimate", "sensor-0", 1, 2, 3, body_with_arrays()), KEY)
    raw = msgpack.unpackb(payload)
    untagged = msgpack.packb({k: raw[k] for k in list(raw)[:-1]}, use_bin_type=True)
    assert payload == b"\x88" + untagged[1:] + b"\xa3tag\xc4\x20" + raw["tag"]
    assert untagged[0] == 0x87


def test_decoded_envelope_is_a_plain_envelope() -> None:
    """decode builds its Envelope without re-checking the header, but it is an ordinary Envelope: equal
    to the one encoded, and dataclasses.replace still validates."""
    env = Envelope("reading", "sensor-0", 2**63 - 1, 5, 6, {"y": 1.5, "ok": True, "n": [1, 2]})
    out = wire.decode(wire.encode(env, KEY), KEYS)
    assert type(out) is Envelope and out == env and out.version == wire.VERSION
    with pytest.raises(WireError, match="seq"):
        replace(out, seq=-1)


@pytest.mark.parametrize("kind", [bytearray, memoryview])
def test_decode_accepts_bytes_like_payloads(kind: type) -> None:
    """A bytearray or memoryview payload decodes like the bytes."""
    payload = wire.encode(Envelope("reading", "sensor-0", 1, 0, 0, {"a": np.ones(2)}), KEY)
    np.testing.assert_array_equal(wire.decode(kind(payload), KEYS).body["a"], np.ones(2))


@pytest.mark.parametrize("length", [16, 31, 64, 65, 200])
def test_tags_verify_for_keys_of_any_length(length: int) -> None:
    """Keys shorter and longer than the SHA-256 block tag and verify as hmac.new does."""
    key = bytes((7 * i + 1) % 256 for i in range(length))
    payload = wire.encode(Envelope("estimate", "sensor-0", 1, 2, 0, {"z": np.array([0.5])}), key)
    raw = msgpack.unpackb(payload)
    untagged = msgpack.packb({k: raw[k] for k in list(raw)[:-1]}, use_bin_type=True)
    assert raw["tag"] == hmac.new(key, untagged, hashlib.sha256).digest()
    assert wire.decode(payload, {"sensor-0": key}).seq == 1
    assert wire.decode(raw_message(header(), key=key), {"sensor-0": key}).seq == 1
    with pytest.raises(WireError, match="tag"):
        wire.decode(payload, {"sensor-0": key[:-1] + bytes([key[-1] ^ 1])})


def test_huge_finite_floats_are_not_taken_for_nan_or_inf() -> None:
    """Finite floats whose top byte looks like NaN's (|x| >= 2**1008) are accepted; NaN and Inf are not."""
    huge = np.array([2.0**1008, -(2.0**1020), np.finfo(np.float64).max, -np.finfo(np.float64).max])
    for a in (huge, huge.astype(">f8"), huge.reshape(2, 2).T):
        out = wire.decode(wire.encode(Envelope("reading", "sensor-0", 1, 0, 0, {"a": a}), KEY), KEYS)
        np.testing.assert_array_equal(out.body["a"], a)
    for bad in (np.nan, np.inf, -np.inf):
        with pytest.raises(WireError, match="nonfinite"):
            wire.encode(Envelope("reading", "sensor-0", 1, 0, 0, {"a": np.append(huge, bad)}), KEY)
        data = np.append(huge, bad).tobytes()
        assert reason_of(raw_message(header(b={"a": nd("<f8", [5], data)}))) == "nonfinite"


def test_array_layouts_travel_as_c_order_little_endian() -> None:
    """Fortran-order, strided and big-endian arrays are sent as C-order little-endian bytes."""
    base = np.arange(12, dtype=np.int64).reshape(3, 4)
    for a in (np.asfortranarray(base), base[:, ::2], base.T, base.astype(">i8")):
        raw = msgpack.unpackb(wire.encode(Envelope("reading", "sensor-0", 1, 0, 0, {"a": a}), KEY))
        assert raw["b"]["a"] == nd("<i8", list(a.shape), np.ascontiguousarray(a, dtype="<i8").tobytes())


def test_decoded_arrays_are_read_only() -> None:
    """Arrays in a decoded body cannot be written to."""
    out = wire.decode(wire.encode(Envelope("reading", "sensor-0", 1, 0, 0, {"a": np.ones(2)}), KEY), KEYS)
    with pytest.raises(ValueError):
        out.body["a"][0] = 5.0


@pytest.mark.parametrize(
    ("body", "reason"),
    [
        ({"a": np.ones(2, dtype=np.float32)}, "field"),
        ({"a": np.array(["x"])}, "field"),
        ({"a": object()}, "field"),
        ({1: 2}, "field"),
        ({"__nd__": 1}, "field"),
        ({"a": float("nan")}, "nonfinite"),
        ({"a": np.array([1.0, np.inf])}, "nonfinite"),
        ({"a": 2**64}, "field"),
        ({"a": "\ud800"}, "field"),
    ],
)
def test_encode_rejects_what_decode_would_refuse(body: dict[Any, Any], reason: str) -> None:
    """Encoding an unsupported or non-finite body value raises WireError with the right reason."""
    with pytest.raises(WireError) as info:
        wire.encode(Envelope("event", "sensor-0", 1, 0, 0, body), KEY)
    assert info.value.reason == reason


@pytest.mark.parametrize("field", ["seq", "step", "epoch"])
@pytest.mark.parametrize("value", [-1, True, 2**63, 1.0])
def test_envelope_rejects_bad_header_ints(field: str, value: Any) -> None:
    """Header ints must be non-negative int64 and not bools."""
    fields: dict[str, Any] = {"seq": 1, "step": 1, "epoch": 1, field: value}
    with pytest.raises(WireError, match=field):
        Envelope(type="event", source="sensor-0", body={}, **fields)


def test_wire_error_is_a_value_error_with_reason() -> None:
    """WireError subclasses ValueError, carries its reason, and refuses unknown reasons."""
    err = WireError("tag", "bad")
    assert isinstance(err, ValueError) and err.reason == "tag" and "bad" in str(err)
    with pytest.raises(ValueError, match="unknown"):
        WireError("nope")


# --------------------------------------------------------------------------- tags and keys


def test_every_single_byte_change_is_rejected() -> None:
    """Changing any one byte of a valid message makes decode raise WireError."""
    payload = wire.encode(Envelope("estimate", "sensor-0", 1, 2, 0, {"z": np.array([0.5]), "n": 3}), KEY)
    for i in range(len(payload)):
        mutated = bytearray(payload)
        mutated[i] ^= 0x01
        with pytest.raises(WireError):
            wire.decode(bytes(mutated), KEYS)


def test_tampered_body_or_tag_fails_the_tag_check() -> None:
    """A flipped bit in array data or in the tag is reported as a bad tag."""
    payload = wire.encode(Envelope("estimate", "sensor-0", 1, 2, 0, {"z": np.array([0.5])}), KEY)
    data_at = payload.index(np.array([0.5]).tobytes())
    for i in (data_at + 3, len(payload) - 1):
        mutated = bytearray(payload)
        mutated[i] ^= 0x80
        assert reason_of(bytes(mutated)) == "tag"


def test_wrong_key_is_rejected() -> None:
    """A message tagged with another key fails the tag check."""
    payload = wire.encode(Envelope("estimate", "sensor-0", 1, 2, 0, {}), OTHER_KEY)
    assert reason_of(payload) == "tag"


def test_unknown_source_is_rejected() -> None:
    """A source that the keyring does not know is rejected, for mappings and callables alike."""
    payload = wire.encode(Envelope("estimate", "sensor-9", 1, 2, 0, {}), KEY)
    assert reason_of(payload) == "unknown_source"
    with pytest.raises(WireError, match="unknown_source"):
        wire.decode(payload, lambda source: None)
    assert wire.decode(payload, lambda source: KEY).source == "sensor-9"


def test_tag_is_checked_before_arrays_are_decoded() -> None:
    """A forged message with a broken array is rejected for its tag, not its array."""
    fields = header(b={"a": nd("<f4", [1], b"\0\0\0\0")})
    assert reason_of(raw_message(fields, tag=b"\0" * 32)) == "tag"
    assert reason_of(raw_message(fields)) == "shape"


# --------------------------------------------------------------------------- strict decoding


def test_oversize_is_rejected_before_parsing() -> None:
    """A payload over max_size is rejected as oversize even if it is not msgpack."""
    assert reason_of(b"\xc1" * 70000) == "oversize"
    payload = wire.encode(Envelope("estimate", "sensor-0", 1, 2, 0, {"a": np.zeros(100)}), KEY)
    assert reason_of(payload, max_size=len(payload) - 1) == "oversize"


@pytest.mark.parametrize(
    "payload",
    [b"", b"\xc1", b"\x92\x01", msgpack.packb([1, 2]), msgpack.packb({"v": 1}) + b"\x00", b"\x88"],
)
def test_malformed_payloads_are_rejected(payload: bytes) -> None:
    """Bytes that are not exactly one msgpack map are malformed (or miss header fields)."""
    assert reason_of(payload) in {"malformed", "field"}


def test_non_canonical_encoding_is_rejected_even_with_a_valid_tag() -> None:
    """Unsorted body keys or a float32 where a float64 belongs are malformed, tag or not."""
    assert reason_of(raw_message(header(b={"b": 1, "a": 2}))) == "malformed"
    untagged = msgpack.packb(header(b={"x": 1.5}), use_bin_type=True, use_single_float=True)
    tag = hmac.new(KEY, untagged, hashlib.sha256).digest()
    payload = msgpack.packb({**header(b={"x": 1.5}), "tag": tag}, use_bin_type=True, use_single_float=True)
    assert reason_of(payload) == "malformed"


@pytest.mark.parametrize("version", [0, 2, "1", True])
def test_unknown_version_is_rejected(version: Any) -> None:
    """Only version 1 is accepted."""
    assert reason_of(raw_message(header(v=version))) == "version"


def test_unknown_or_unexpected_type_is_rejected() -> None:
    """An unknown type, or a type other than expect_type, is rejected as type."""
    assert reason_of(raw_message(header(t="bogus"))) == "type"
    payload = wire.encode(Envelope("estimate", "sensor-0", 1, 2, 0, {}), KEY)
    assert reason_of(payload, expect_type="reading") == "type"


@pytest.mark.parametrize(
    "fields",
    [
        {k: v for k, v in header().items() if k != "k"},
        {**header(), "x": 1},
        header(seq=True),
        header(seq=-1),
        header(e=2**63),
        header(k=1.0),
        header(src=""),
        header(src=3),
        header(t=1),
        header(b=[1]),
        header(b={"a": msgpack.ExtType(1, b"x")}),
        header(b={"a": [[[[[[[[[[[[[[[[[[1]]]]]]]]]]]]]]]]]]}),
    ],
)
def test_ill_formed_header_or_body_is_rejected_as_field(fields: dict[str, Any]) -> None:
    """Missing, extra or ill-typed header fields and unsupported body values are field errors."""
    assert reason_of(raw_message(fields)) == "field"


@pytest.mark.parametrize("name", ["seq", "k", "e"])
@pytest.mark.parametrize("value", [2**63, 2**64 - 1, -1, -(2**63), True, 1.0, "1", None])
def test_header_ints_must_be_int64_and_not_negative(name: str, value: Any) -> None:
    """Each of seq, k and e, out of [0, 2**63 - 1] or not an int, is a field error, tagged or not."""
    assert reason_of(raw_message(header(**{name: value}))) == "field"
    assert reason_of(raw_message(header(**{name: value}), tag=bytes(32))) == "field"


def test_tag_of_wrong_type_or_length_is_rejected() -> None:
    """The tag must be 32 bytes."""
    assert reason_of(raw_message(header(), tag=b"\0" * 16)) == "tag"
    assert reason_of(raw_message(header(), tag="x" * 32)) == "field"  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "array",
    [
        nd("<f4", [1], b"\0" * 4),
        nd(">f8", [1], b"\0" * 8),
        nd("<f8", [2], b"\0" * 8),
        nd("<f8", [-1], b""),
        nd("<f8", [True], b"\0" * 8),
        nd("<f8", "2", b"\0" * 16),  # type: ignore[arg-type]
        nd("|b1", [1], b"\x02"),
        {"__nd__": 1, "data": b"", "dtype": "<f8"},
        {"__nd__": 2, "data": b"", "dtype": "<f8", "shape": [0]},
        nd("<f8", [0, 2**62, 2**62], b""),
    ],
)
def test_bad_arrays_are_rejected_as_shape(array: dict[str, Any]) -> None:
    """Arrays with a bad dtype, shape or data length are rejected as shape errors."""
    assert reason_of(raw_message(header(b={"a": array}))) == "shape"


def test_configured_shapes_are_enforced() -> None:
    """A body field named in shapes must be present and be an array of exactly that shape."""
    payload = wire.encode(Envelope("estimate", "sensor-0", 1, 2, 0, {"x": np.zeros(3), "n": 1}), KEY)
    assert wire.decode(payload, KEYS, shapes={"x": (3,)}).body["x"].shape == (3,)
    with pytest.raises(WireError, match=r"expected shape \(2,\) but found \(3,\)"):
        wire.decode(payload, KEYS, shapes={"x": (2,)})
    assert reason_of(payload, shapes={"n": (1,)}) == "shape"
    assert reason_of(payload, shapes={"missing": (1,)}) == "field"


def test_non_finite_numbers_are_rejected() -> None:
    """NaN or Inf in an array or a float anywhere in the body is rejected as nonfinite."""
    nan = np.array([0.0, np.nan]).tobytes()
    assert reason_of(raw_message(header(b={"a": nd("<f8", [2], nan)}))) == "nonfinite"
    assert reason_of(raw_message(header(b={"a": [1, {"b": float("inf")}]}))) == "nonfinite"


# --------------------------------------------------------------------------- replay guard


def message(seq: int, source: str = "sensor-0", body: dict[str, Any] | None = None) -> tuple[Envelope, bytes]:
    env = Envelope("reading", source, seq, seq, 0, body or {})
    return env, wire.encode(env, KEY)


def test_replay_guard_accepts_increasing_and_rejects_older() -> None:
    """Strictly newer seqs are accepted; an older or equal seq with other bytes is a replay."""
    guard = wire.ReplayGuard()
    for seq in (1, 2, 5):
        guard.check(*message(seq))
    with pytest.raises(WireError, match="replay"):
        guard.check(*message(3))
    with pytest.raises(WireError, match="replay"):
        guard.check(*message(5, body={"other": 1}))
    guard.check(*message(1, source="sensor-1"))


def test_replay_guard_reports_identical_copies_as_duplicates() -> None:
    """A byte-identical copy of an accepted message, even not the latest, is a duplicate."""
    guard = wire.ReplayGuard()
    first, second = message(1), message(2)
    guard.check(*first)
    guard.check(*second)
    for copy in (second, first):
        with pytest.raises(WireError) as info:
            guard.check(*copy)
        assert info.value.reason == "duplicate"


def test_replay_guard_forgets_digests_beyond_its_window() -> None:
    """Copies older than the duplicate window are reported as replays."""
    guard = wire.ReplayGuard()
    old = message(0)
    guard.check(*old)
    for seq in range(1, wire.DUPLICATE_WINDOW + 1):
        guard.check(*message(seq))
    with pytest.raises(WireError, match="replay"):
        guard.check(*old)


def test_replay_guard_window_slides() -> None:
    """After many accepted messages, copies of the last DUPLICATE_WINDOW are duplicates and copies of
    older ones replays."""
    guard = wire.ReplayGuard()
    sent = [message(seq) for seq in range(wire.DUPLICATE_WINDOW + 40)]
    for env, payload in sent:
        guard.check(env, payload)
    for i, copy in enumerate(sent):
        with pytest.raises(WireError) as info:
            guard.check(*copy)
        assert info.value.reason == ("replay" if i < 40 else "duplicate")


def test_replay_guard_is_thread_safe() -> None:
    """Of many threads checking the same new message at once, exactly one is accepted."""
    guard = wire.ReplayGuard()
    env, payload = message(1)
    outcomes: list[str] = []
    barrier = threading.Barrier(8)

    def worker() -> None:
        barrier.wait()
        try:
            guard.check(env, payload)
            outcomes.append("ok")
        except WireError as err:
            outcomes.append(err.reason)

    threads = [threading.Thread(target=worker) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=10)
    assert sorted(outcomes) == ["duplicate"] * 7 + ["ok"]


def test_check_epoch_rules() -> None:
    """Old epochs, far-future epochs and identical copies of switching commands are rejected."""
    guard = wire.ReplayGuard()
    cmd = b"a command for epoch 3"
    guard.check_epoch("scheduler", 3, 3, 1, payload=cmd)
    with pytest.raises(WireError) as info:
        guard.check_epoch("scheduler", 3, 3, 1, payload=cmd)
    assert info.value.reason == "duplicate"
    with pytest.raises(WireError, match="epoch_old"):
        guard.check_epoch("scheduler", 3, 3, 1)
    with pytest.raises(WireError, match="epoch_old"):
        guard.check_epoch("scheduler", 2, 3, 1)
    with pytest.raises(WireError, match="epoch_future"):
        guard.check_epoch("scheduler", 6, 4, 1)
    guard.check_epoch("scheduler", 5, 4, 1)


def test_check_epoch_refuses_commands_older_than_the_current_epoch() -> None:
    """A receiver with no history still refuses a command for an epoch already past."""
    guard = wire.ReplayGuard()
    with pytest.raises(WireError, match="epoch_old"):
        guard.check_epoch("scheduler", 4, 5, 1)


def test_reject_counter_counts_by_reason() -> None:
    """The counter sums additions per reason and in total, across threads."""
    counter = wire.RejectCounter()

    def add_many() -> None:
        for _ in range(500):
            counter.add("tag")

    threads = [threading.Thread(target=add_many) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=10)
    counter.add("replay")
    assert counter.as_dict() == {"replay": 1, "tag": 2000}
    assert counter.total == 2001
