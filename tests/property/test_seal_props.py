"""Property tests of mtd.seal: round trip, nonce uniqueness (also across a sender restart), size independence."""

from __future__ import annotations

import msgpack
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from mtd import seal, wire
from mtd.seal import SealKey
from services.protocol import SeqSource

KEY = SealKey(b"\x11" * 32, b"\x22" * 32)

floats = st.floats(allow_nan=False, allow_infinity=False, width=64)
bodies = st.fixed_dictionaries({
    "y": floats,
    "z": floats,
    "updated": st.booleans(),
    "skipped": st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 10**6)).map(lambda t: sorted(t)), max_size=4),
    "zeta": st.lists(floats, min_size=1, max_size=8).map(np.array),
})
headers = st.fixed_dictionaries({
    "type": st.sampled_from(sorted(wire.MESSAGE_TYPES)),
    "source": st.sampled_from(["plant", "sensor-3", "fusion"]),
    "seq": st.integers(0, 2**63 - 1),
    "step": st.integers(0, 2**40),
    "epoch": st.integers(0, 2**40),
})


def nonce(payload: bytes) -> bytes:
    return msgpack.unpackb(payload, raw=False)["b"]["c"][:12]


@given(header=headers, body=bodies)
def test_round_trip(header: dict, body: dict) -> None:
    """Any body seals and opens to itself under its header."""
    env = wire.Envelope(body=body, **header)
    got = seal.open_sealed(seal.seal(env, KEY), {header["source"]: KEY})
    assert got.body["y"] == body["y"] and got.body["updated"] == body["updated"]
    assert got.body["skipped"] == [list(r) for r in body["skipped"]]
    assert np.array_equal(got.body["zeta"], body["zeta"])


@settings(max_examples=300)
@given(a=st.tuples(headers, bodies), b=st.tuples(headers, bodies))
def test_nonces_repeat_only_for_identical_messages(a: tuple, b: tuple) -> None:
    """Two messages under one key share a nonce only if they are the same message (then the same bytes)."""
    pa = seal.seal(wire.Envelope(body=a[1], **a[0]), KEY)
    pb = seal.seal(wire.Envelope(body=b[1], **b[0]), KEY)
    assert (nonce(pa) == nonce(pb)) == (pa == pb)


@settings(max_examples=50)
@given(values=st.lists(floats, min_size=20, max_size=40), restart_reuses_seq=st.booleans())
def test_no_nonce_repeats_across_a_sender_restart(values: list[float], restart_reuses_seq: bool) -> None:
    """A sender that restarts (a new SeqSource) never reuses a nonce; even one whose counter came back
    (a clock stepped back: the same seq numbers again) gets other nonces for other readings."""
    half = len(values) // 2
    first = SeqSource()
    before = [(first.next(), v) for v in values[:half]]
    second = SeqSource()
    after = [(seq, v + 1.0) for (seq, _), v in zip(before, values[half:], strict=False)] if restart_reuses_seq \
        else [(second.next(), v) for v in values[half:]]
    if not restart_reuses_seq:
        assert min(s for s, _ in after) > max(s for s, _ in before)
    payloads = [seal.seal(wire.Envelope("reading", "plant", s, k, 0, {"y": y}), KEY)
                for k, (s, y) in enumerate(before + after)]
    assert len({nonce(p) for p in payloads}) == len(payloads)


@settings(max_examples=100)
@given(x=st.lists(st.floats(-1e300, 1e300), min_size=15, max_size=15), mode_like=st.integers(0, 6))
def test_fixed_shape_bodies_have_one_size(x: list[float], mode_like: int) -> None:
    """A body of fixed shape has the same sealed size whatever its numbers (and whatever mode made them)."""
    body = {"x": np.array(x) * (mode_like + 1), "P": np.eye(15), "used": list(range(10)), "alarm": mode_like % 2 == 0}
    ref = {"x": np.zeros(15), "P": np.zeros((15, 15)), "used": list(range(10)), "alarm": False}
    size = len(seal.seal(wire.Envelope("fused", "fusion", 1, 1, 0, body), KEY))
    assert size == len(seal.seal(wire.Envelope("fused", "fusion", 1, 1, 0, ref), KEY))
