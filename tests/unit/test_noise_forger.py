"""The noise attacker's Forger: one maker per kind, reproducible from its seed, and its forgeries fail."""

import types

import numpy as np
import pytest

import services.noise.__main__ as noise
from mtd import wire
from mtd.model import paper_model
from mtd.seal import SealKey, seal_switch
from services.protocol import Topics

KEY = bytes(range(32))


def _sample(key_expr: str, payload: bytes):
    return types.SimpleNamespace(key_expr=key_expr, payload=types.SimpleNamespace(to_bytes=lambda: payload))


def _forger(seed: int):
    model, topics = paper_model(0), Topics("demo")
    capture = noise.Capture()
    for stream, key_expr in noise.streams(topics, tuple(model.sensor_names)):
        typ, src = noise._STREAM_TYPES[stream]
        for i in range(5):
            env = wire.Envelope(typ, src or "sensor-0", i + 1, i, 0, {"y": float(i)})
            capture.callback(_sample(key_expr, wire.encode(env, KEY)))
    for e in range(3):
        capture.add_switch(seal_switch(epoch=e, mode=0, start_step=30 * e, epoch_length=30,
                                       key=SealKey(KEY, bytes(32))))
    return noise.Forger(np.random.default_rng(seed), model, capture, topics, 0.0), topics, model


def _all(forger, topics, model):
    return [(kind, stream, forger.make(kind, stream, key_expr))
            for stream, key_expr in noise.streams(topics, tuple(model.sensor_names))
            for kind in noise.KINDS if kind != "admin"]  # admin's seq is the clock


def test_every_kind_has_a_maker_and_an_unknown_kind_is_refused():
    """The dispatch table holds exactly the advertised kinds; any other name raises ValueError."""
    assert set(noise.Forger._MAKERS) == set(noise.KINDS)
    forger, _, _ = _forger(0)
    with pytest.raises(ValueError, match="unknown kind 'nope'"):
        forger.make("nope", "reading", "mtd/demo/plant/reading")


def test_the_same_seed_forges_the_same_bytes_and_another_seed_others():
    """Two forgers with one seed write identical payloads for every kind and stream; seed 1 differs."""
    a, b, c = (_all(*_forger(s)) for s in (0, 0, 1))
    assert a == b
    assert a != c
    assert all(p is not None for _, _, p in a)


@pytest.mark.parametrize("kind", ["garbage", "noncanonical", "version", "fields", "nonfinite", "oversize",
                                  "bad_tag"])
def test_malformed_kinds_never_decode_with_the_real_key(kind):
    """Payloads of the malformed kinds are refused by wire.decode even with the key that signed the captures."""
    forger, topics, model = _forger(3)
    for stream, key_expr in noise.streams(topics, tuple(model.sensor_names)):
        src = noise._STREAM_TYPES[stream][1] or "sensor-0"
        for _ in range(5):
            payload = forger.make(kind, stream, key_expr)
            with pytest.raises(wire.WireError):
                wire.decode(payload, {src: KEY})
