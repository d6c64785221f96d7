"""Unit tests for mtd.seal: sealed bodies, synthetic nonces, padding, header binding, switching commands."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
from cryptography.hazmat.primitives.ciphers.aead import ChaCha20Poly1305

from mtd import seal, wire
from mtd.seal import SealKey
from mtd.wire import Envelope, WireError

KEY = SealKey(bytes(range(32)), b"\xa5" * 32)
OTHER = SealKey(bytes(range(32)), b"\x5a" * 32)   # same MAC key, another AEAD key
RING = {"plant": KEY}


def env(**kw) -> Envelope:
    fields = dict(type="input", source="plant", seq=7, step=40, epoch=4, body={"has_u": True, "u": np.arange(3.0)})
    fields.update(kw)
    return Envelope(**fields)


def reason(payload: bytes, keys=RING, **kw) -> str:
    with pytest.raises(WireError) as info:
        seal.open_sealed(payload, keys, **kw)
    return info.value.reason


def test_round_trip_and_no_plaintext_on_the_wire() -> None:
    """A sealed message opens to its body; neither the numbers nor the field names appear in the bytes."""
    body = {"has_u": True, "u": np.array([1.25, -3.5, 1e-7])}
    payload = seal.seal(env(body=body), KEY)
    got = seal.open_sealed(payload, RING, expect_type="input", shapes={"u": (3,)})
    assert got.body["has_u"] is True and np.array_equal(got.body["u"], body["u"])
    assert (got.type, got.source, got.seq, got.step, got.epoch) == ("input", "plant", 7, 40, 4)
    assert body["u"].tobytes() not in payload and b"has_u" not in payload and b"__nd__" not in payload
    outer = msgpack.unpackb(payload, raw=False)
    assert set(outer["b"]) == {"c"}


def test_a_flipped_ciphertext_bit_is_rejected_as_decrypt() -> None:
    """With a valid tag (the MAC key is held) a changed ciphertext fails the AEAD: reason ``decrypt``."""
    payload = seal.seal(env(), KEY)
    doc = msgpack.unpackb(payload, raw=False)
    c = bytearray(doc["b"]["c"])
    for i in (0, 12, len(c) // 2, len(c) - 1):          # nonce, ciphertext, middle, Poly1305 tag
        flipped = bytearray(c)
        flipped[i] ^= 0x10
        retagged = wire.encode(Envelope("input", "plant", 7, 40, 4, {"c": bytes(flipped)}), KEY.mac)
        assert reason(retagged) == "decrypt"
    assert reason(payload, {"plant": OTHER}) == "decrypt"    # another stream's AEAD key


@pytest.mark.parametrize("change", [{"step": 41}, {"epoch": 5}, {"seq": 8}, {"type": "reading"}])
def test_ciphertext_is_bound_to_the_header(change: dict) -> None:
    """The sealed body moved under another header (re-tagged by a MAC key holder) does not open."""
    payload = seal.seal(env(), KEY)
    c = msgpack.unpackb(payload, raw=False)["b"]["c"]
    moved = wire.encode(env(body={"c": c}, **change), KEY.mac)
    assert reason(moved) == "decrypt"


def test_tag_is_checked_before_decryption() -> None:
    """A message tagged with a foreign MAC key is ``tag``, whatever its body."""
    payload = seal.seal(env(), SealKey(b"\x01" * 32, KEY.aead))
    assert reason(payload) == "tag"


def test_a_plaintext_body_is_refused() -> None:
    """An authentic envelope whose body is not the sealed form is refused (``field``): no plaintext path."""
    plain = wire.encode(env(), KEY.mac)
    assert reason(plain) == "field"


def test_synthetic_nonce_is_deterministic_and_changes_with_header_or_body() -> None:
    """Same header and body: byte-identical (standby schedulers dedupe); any change: a new nonce."""
    a, b = seal.seal(env(), KEY), seal.seal(env(), KEY)
    assert a == b
    nonce = lambda p: msgpack.unpackb(p, raw=False)["b"]["c"][:12]
    others = [env(seq=8), env(step=41), env(body={"has_u": False, "u": np.zeros(3)}), env(source="fusion")]
    nonces = {nonce(a)} | {nonce(seal.seal(e, KEY)) for e in others}
    assert len(nonces) == 1 + len(others)


def test_nonce_is_the_documented_hmac() -> None:
    """nonce = HMAC-SHA-256(aead key, label || ad || padded plaintext)[:12], and c decrypts with it."""
    import hashlib
    import hmac

    e = env()
    payload = seal.seal(e, KEY)
    c = msgpack.unpackb(payload, raw=False)["b"]["c"]
    ad = seal.associated_data(e.version, e.type, e.source, e.seq, e.step, e.epoch)
    plaintext = ChaCha20Poly1305(KEY.aead).decrypt(c[:12], c[12:], ad)
    expect = hmac.new(KEY.aead, b"mtd/seal/nonce\x00" + ad + plaintext, hashlib.sha256).digest()[:12]
    assert c[:12] == expect
    assert len(plaintext) % seal.PAD_BLOCK == 0 and plaintext.rstrip(b"\x00").endswith(b"\x80")


def test_sizes_depend_only_on_the_padded_length() -> None:
    """Bodies of one stream with different numbers have the same size; padding adds at least one byte."""
    sizes = {len(seal.seal(env(body={"has_u": True, "u": np.random.default_rng(i).normal(size=3) * 10**i}), KEY))
             for i in range(8)}
    assert len(sizes) == 1
    assert [seal.padded_size(n) for n in (0, 63, 64, 127)] == [64, 64, 128, 128]


def test_body_checks_apply_after_opening() -> None:
    """Shapes and the expected type are checked on the opened body, as on a plain decode."""
    payload = seal.seal(env(), KEY)
    assert reason(payload, shapes={"u": (4,)}) == "shape"
    assert reason(payload, expect_type="reading") == "type"
    assert reason(payload, shapes={"x": (3,)}) == "field"


def test_verify_header_leaves_the_body_sealed() -> None:
    """A header-only key checks the tag and sees k and e, never the body; it cannot seal."""
    payload = seal.seal(env(), KEY)
    verify_only = SealKey(KEY.mac)
    got = seal.verify_header(payload, {"plant": verify_only}, expect_type="input")
    assert got.step == 40 and set(got.body) == {"c"}
    with pytest.raises(TypeError, match="header-only"):
        seal.open_sealed(payload, {"plant": verify_only})
    with pytest.raises(TypeError, match="cannot seal"):
        seal.seal(env(), verify_only)


def test_switch_round_trip_and_validation() -> None:
    """A switching command opens to its mode and epoch length; bad arguments and bodies are refused."""
    cmd = seal.seal_switch(epoch=4, mode=2, start_step=40, epoch_length=10, key=KEY)
    opened = seal.open_sealed(cmd, {"scheduler": KEY}, expect_type="switch")
    assert seal.switch_mode(opened) == (2, 10) and (opened.seq, opened.step, opened.epoch) == (4, 40, 4)
    assert cmd == seal.seal_switch(epoch=4, mode=2, start_step=40, epoch_length=10, key=KEY)
    sizes = {len(seal.seal_switch(epoch=4, mode=j, start_step=40, epoch_length=10, key=KEY)) for j in range(200)}
    assert len(sizes) == 1, "the mode must not show in the size"
    for bad in ({"mode": -1}, {"mode": True}, {"epoch_length": 0}):
        with pytest.raises(ValueError):
            seal.seal_switch(**{"epoch": 1, "mode": 0, "start_step": 10, "epoch_length": 10, "key": KEY, **bad})
    with pytest.raises(WireError, match="type"):
        seal.switch_mode(Envelope("event", "scheduler", 1, 0, 0, {"mode": 1, "n": 1}))
    with pytest.raises(WireError, match="field"):
        seal.switch_mode(Envelope("switch", "scheduler", 1, 0, 0, {"mode": 1}))


def test_insecure_plaintext_keys_send_the_body_in_the_clear() -> None:
    """The benchmark-only plaintext kind tags without encrypting; a sealing receiver refuses its messages."""
    plain_key = SealKey(KEY.mac, KEY.aead, plaintext=True)
    payload = seal.seal(env(), plain_key)
    assert b"has_u" in payload
    assert seal.open_sealed(payload, {"plant": plain_key}, shapes={"u": (3,)}).body["has_u"] is True
    assert reason(payload, {"plant": plain_key}, shapes={"u": (4,)}) == "shape"
    assert reason(payload) == "field"     # a normal receiver: not the sealed form
