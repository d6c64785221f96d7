"""Confidential messages: every body sealed with ChaCha20-Poly1305 under its stream's key.

A sealed message is an ordinary :mod:`mtd.wire` envelope whose body is ``{"c": nonce || ciphertext}``:

- ``plaintext = canonical msgpack of the real body || 0x80 || 0x00 ...`` padded to a multiple of
  :data:`PAD_BLOCK` bytes (ISO/IEC 7816-4 padding), so a body's size moves only in whole blocks and
  never with the numbers it carries;
- ``ad = msgpack [v, t, src, seq, k, e]``: the header is the associated data, so a ciphertext cannot
  be moved under another header;
- ``nonce = HMAC-SHA-256(aead_key, "mtd/seal/nonce\\0" || ad || plaintext)[:12]`` (a synthetic IV);
- ``c = nonce || ChaCha20Poly1305(aead_key).encrypt(nonce, plaintext, ad)``;
- the envelope's HMAC tag (the stream's MAC key) covers header and ``c`` as before.

Why a synthetic nonce: a nonce repeats under a key only when header *and* plaintext repeat, and then
the ciphertext is the same bytes, so no keystream ever covers two different plaintexts, whatever a
sender's counters or clock do across a restart (a restarted sender that reuses a ``seq`` with another
body gets another nonce). It also makes a standby scheduler's commands byte-identical to the
primary's, which receivers drop as duplicates. The cost is one HMAC over the plaintext per seal.

Two keys per stream: the MAC key lets a holder check who sent a message and which step it is for
(the header), the AEAD key lets it read the body. A ``verify`` grant (:mod:`mtd.keys`) holds the
first only: the scheduler learns the plant's step from ``plant/input`` but never the input.

Rejections raise :class:`mtd.wire.WireError` (reasons ``field`` for a body that is not the sealed
form, ``decrypt`` for a ciphertext that does not open under the key and header or whose padding is
wrong, then the body checks of :func:`mtd.wire.decode` on the plaintext: ``malformed``, ``field``,
``shape``, ``nonfinite``).
"""

from __future__ import annotations

import hashlib
import hmac
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import msgpack
from cryptography.exceptions import InvalidTag
from cryptography.hazmat.primitives.ciphers.aead import ChaCha20Poly1305

from . import wire
from .memo import active
from .wire import Envelope, MacKey, WireError
from .wire import codec as _codec
from .wire.envelope import trusted_envelope

__all__ = ["PAD_BLOCK", "SealKey", "seal", "open_sealed", "verify_header", "associated_data", "padded_size"]

#: Sealed plaintexts are padded to a multiple of this many bytes.
PAD_BLOCK = 64
NONCE_SIZE = 12
AEAD_TAG_SIZE = 16
_NONCE_LABEL = b"mtd/seal/nonce\x00"


@dataclass(frozen=True, eq=False)
class SealKey:
    """A stream's keys, with the cipher and the nonce HMAC prepared once (``repr`` shows no keys).

    Parameters
    ----------
    mac : bytes
        MAC key (at least 16 bytes).
    aead : bytes or None
        32-byte AEAD key; None for a header-only (``verify``) key, which cannot seal or open.
    plaintext : bool, optional
        INSECURE, for measuring what sealing costs only: :func:`seal` sends the body in the clear
        (tagged, not encrypted) and :func:`open_sealed` accepts only such bodies. Never a default;
        the services turn it on only under ``MTD_INSECURE_PLAINTEXT=1`` and say so in their log.
    """

    mac: bytes = field(repr=False)
    aead: bytes | None = field(repr=False, default=None)
    plaintext: bool = False
    _cipher: Any = field(init=False, repr=False, default=None)
    _nonce_mac: Any = field(init=False, repr=False, default=None)
    #: the MAC key prepared once (tags of every message under this stream key)
    mac_key: MacKey = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not isinstance(self.mac, bytes) or len(self.mac) < 16:
            raise TypeError("mac must be bytes of at least 16 bytes")
        object.__setattr__(self, "mac_key", MacKey(self.mac))
        if self.aead is not None:
            if not isinstance(self.aead, bytes) or len(self.aead) != 32:
                raise TypeError("aead must be 32 bytes")
            object.__setattr__(self, "_cipher", ChaCha20Poly1305(self.aead))
            object.__setattr__(self, "_nonce_mac", hmac.new(self.aead, _NONCE_LABEL, hashlib.sha256))

    @classmethod
    def of(cls, grant: Any) -> SealKey:
        """From an :class:`mtd.keys.Grant` (anything with ``mac`` and ``aead``)."""
        return cls(grant.mac, grant.aead)

    def nonce(self, ad: bytes, plaintext: bytes) -> bytes:
        """The synthetic nonce of one message."""
        h = self._nonce_mac.copy()
        h.update(ad)
        h.update(plaintext)
        result: bytes = h.digest()[:NONCE_SIZE]
        return result


def associated_data(version: int, msg_type: str, source: str, seq: int, step: int, epoch: int) -> bytes:
    """The header bytes a body's ciphertext is bound to: msgpack ``[v, t, src, seq, k, e]``."""
    result: bytes = msgpack.packb([version, msg_type, source, seq, step, epoch], use_bin_type=True)
    return result


def padded_size(n: int) -> int:
    """Plaintext length after padding a body of ``n`` bytes (at least one padding byte)."""
    return (n // PAD_BLOCK + 1) * PAD_BLOCK


def _pad(body: bytes) -> bytes:
    return body + b"\x80" + bytes(padded_size(len(body)) - len(body) - 1)


def _unpad(plaintext: bytes) -> bytes:
    end = len(plaintext.rstrip(b"\x00"))
    if end == 0 or plaintext[end - 1] != 0x80 or len(plaintext) % PAD_BLOCK:
        raise WireError("decrypt", "bad padding")
    return plaintext[: end - 1]


def seal(env: Envelope, key: SealKey) -> bytes:
    """Encode ``env`` with its body sealed under ``key`` and the envelope tagged with ``key.mac``.

    Raises
    ------
    WireError
        As :func:`mtd.wire.encode` for a body it cannot encode (``field``, ``nonfinite``, ...).
    TypeError
        If ``key`` holds no AEAD key.
    """
    if key.aead is None:
        raise TypeError("a header-only (verify) key cannot seal")
    if key.plaintext:
        return wire.encode(env, key.mac_key)
    if env.version != wire.VERSION or env.type not in wire.MESSAGE_TYPES:
        raise WireError("version" if env.version != wire.VERSION else "type",
                        f"cannot seal version {env.version} type {env.type!r}")
    body = _codec.pack(_codec.to_wire(env.body, None, 0))
    plaintext = _pad(body)
    ad = associated_data(env.version, env.type, env.source, env.seq, env.step, env.epoch)
    nonce = key.nonce(ad, plaintext)
    # The envelope around it: the same header, the body {"c": bytes} already canonical.
    return _codec.tagged(env, {"c": nonce + key._cipher.encrypt(nonce, plaintext, ad)}, key.mac_key)


def _sealed_part(env: Envelope) -> bytes:
    body = env.body
    c = body.get("c") if len(body) == 1 else None
    if type(c) is not bytes or len(c) < NONCE_SIZE + AEAD_TAG_SIZE + PAD_BLOCK:
        raise WireError("field", "body must be the sealed form {'c': nonce || ciphertext}")
    return c


def verify_header(
    payload: bytes,
    keys: Mapping[str, SealKey] | Callable[[str], SealKey | None],
    *,
    expect_type: str | None = None,
    max_size: int = 65536,
) -> Envelope:
    """Check the tag and header of a sealed message without opening its body (a ``verify`` grant).

    Returns the envelope with the sealed body ``{"c": ...}``.
    """
    env = wire.decode(payload, _mac_lookup(keys), expect_type=expect_type, max_size=max_size)
    key = (keys.get if isinstance(keys, Mapping) else keys)(env.source)
    if key is None or not key.plaintext:
        _sealed_part(env)
    return env


def _mac_lookup(keys: Mapping[str, SealKey] | Callable[[str], SealKey | None]) -> Callable[[str], MacKey | None]:
    get = keys.get if isinstance(keys, Mapping) else keys

    def mac(source: str) -> MacKey | None:
        key = get(source)
        return None if key is None else key.mac_key

    return mac


def open_sealed(
    payload: bytes,
    keys: Mapping[str, SealKey] | Callable[[str], SealKey | None],
    *,
    expect_type: str | None = None,
    shapes: Mapping[str, tuple[int, ...]] | None = None,
    max_size: int = 65536,
) -> Envelope:
    """Authenticate, decrypt and check one sealed message.

    Parameters
    ----------
    payload : bytes
        The received bytes.
    keys : Mapping[str, SealKey] or Callable
        Source id -> the stream key that source seals with.
    expect_type, shapes, max_size
        As :func:`mtd.wire.decode`; ``shapes`` applies to the opened body.

    Returns
    -------
    Envelope
        With the opened body (arrays as read-only ndarrays).

    Raises
    ------
    WireError
        Every check of :func:`mtd.wire.decode` on the envelope, then ``field`` (not sealed),
        ``decrypt``, and the body checks on the plaintext.
    TypeError
        If the key of the source cannot open (a ``verify`` key: a caller's bug).

    Inside a :class:`mtd.memo.Memo` block (the deterministic simulator), a message opened before
    with the same key bytes, type, shapes and size limit is not opened again (``keys`` a mapping).
    """
    memo = active()
    if memo is not None and isinstance(keys, Mapping) and type(payload) is bytes:
        held = tuple((src, k.mac, k.aead, k.plaintext) for src, k in keys.items())
        key = ("open", payload, held, expect_type, None if shapes is None else tuple(shapes.items()), max_size)
        # (decode makes the body's arrays read-only already)
        return memo.get(key, lambda: _open_sealed(payload, keys, expect_type, shapes, max_size), freeze=False)
    return _open_sealed(payload, keys, expect_type, shapes, max_size)


def _open_sealed(payload: bytes, keys: Mapping[str, SealKey] | Callable[[str], SealKey | None],
                 expect_type: str | None, shapes: Mapping[str, tuple[int, ...]] | None, max_size: int) -> Envelope:
    get = keys.get if isinstance(keys, Mapping) else keys
    env = wire.decode(payload, _mac_lookup(keys), expect_type=expect_type, max_size=max_size)
    key = get(env.source)
    assert key is not None  # decode found its MAC key
    if key.aead is None:
        raise TypeError(f"the key for {env.source!r} is header-only; use verify_header")
    if key.plaintext:
        _codec.finish_body([env.body], [], shapes)  # the shape checks only: decode converted the rest
        return env
    c = _sealed_part(env)
    ad = associated_data(env.version, env.type, env.source, env.seq, env.step, env.epoch)
    try:
        plaintext = key._cipher.decrypt(c[:NONCE_SIZE], c[NONCE_SIZE:], ad)
    except InvalidTag as exc:
        raise WireError("decrypt", f"{env.type} from {env.source!r} does not open under this stream's key") from exc
    raw = _unpad(plaintext)
    try:
        body = msgpack.unpackb(raw, raw=False, use_list=True, strict_map_key=True)
    except Exception as exc:  # msgpack documents that unpackb may raise more than UnpackException
        raise WireError("malformed", f"sealed body is not msgpack: {type(exc).__name__}") from exc
    if type(body) is not dict:
        raise WireError("field", "sealed body must be a map")
    root, later = _codec.plain_body(body)
    if _codec.pack(body) != raw:
        raise WireError("malformed", "sealed body not in canonical msgpack form")
    decoded = _codec.finish_body(root, later, shapes)
    return trusted_envelope(env.type, env.source, env.seq, env.step, env.epoch, decoded)


# --------------------------------------------------------------------------- switching commands


def seal_switch(*, epoch: int, mode: int, start_step: int, epoch_length: int, key: SealKey,
                source: str = "scheduler") -> bytes:
    """The sealed switching command for one epoch: type ``switch``, ``seq = e = epoch``,
    ``k = start_step``, body ``{"mode": mode, "n": epoch_length}``.

    Deterministic bytes (the nonce is synthetic), so a standby scheduler's copy equals the primary's.
    """
    if isinstance(mode, bool) or not isinstance(mode, int) or not 0 <= mode < 2**32:
        raise ValueError(f"mode must be an int in [0, 2**32 - 1], got {mode!r}")
    if isinstance(epoch_length, bool) or not isinstance(epoch_length, int) or epoch_length < 1:
        raise ValueError(f"epoch_length must be an int >= 1, got {epoch_length!r}")
    env = Envelope("switch", source, epoch, start_step, epoch, {"mode": mode, "n": epoch_length})
    return seal(env, key)


def switch_mode(env: Envelope) -> tuple[int, int]:
    """``(mode, epoch_length)`` of an opened switching command.

    Raises
    ------
    WireError
        ``type`` if ``env`` is not a switching command, ``field`` if its body is not
        ``{"mode": int >= 0, "n": int >= 1}``.
    """
    if env.type != "switch":
        raise WireError("type", f"expected a switch command, got {env.type!r}")
    body = env.body
    mode, n = body.get("mode"), body.get("n")
    if set(body) != {"mode", "n"} or type(mode) is not int or type(n) is not int or mode < 0 or n < 1:
        raise WireError("field", f"switch body must be {{mode: int >= 0, n: int >= 1}}, got keys {sorted(body)}")
    return mode, n
