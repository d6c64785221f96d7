"""Messages on the wire: msgpack envelopes, HMAC tags, sealed switching commands, replay windows.

Every message is one msgpack map with the keys, in this order::

    {"v": version, "t": type, "src": source, "seq": seq, "k": step, "e": epoch, "b": body, "tag": tag}

The body is a map with string keys; numpy arrays (and numpy scalars) anywhere in it travel as
``{"__nd__": 1, "data": <little-endian bytes>, "dtype": "<f8", "shape": [..]}``. The encoding is
canonical (header keys in the order above, every other map's keys sorted, msgpack's shortest form for
each value, ``use_bin_type=True``), so one :class:`Envelope` always gives the same bytes and
:func:`decode` refuses any other spelling of the same content. ``tag`` is HMAC-SHA-256 (32 bytes) of
the canonical encoding of the map without ``tag``.

:func:`decode` is the only door from the network into the library: it rejects anything it cannot fully
vouch for and raises nothing but :class:`WireError`, whose ``reason`` is one of :data:`REASONS` so that
receivers can count rejections (:class:`RejectCounter`). The order of the checks is: size, msgpack,
header, version, type, source key, canonical form, tag, then the body (arrays, shapes, finiteness), so
no array is decoded from a message whose tag has not been verified.

Switching commands (type ``"switch"``) carry the mode encrypted with ChaCha20-Poly1305 and the header
as associated data (:func:`seal_switch`, :func:`open_switch`); see ``docs/wire.md``.

Exceptions
----------
::

    ValueError
    └── WireError        .reason in REASONS; every rejection by decode, ReplayGuard, open_switch
"""

from __future__ import annotations

import hashlib
import hmac
import math
import threading
from collections import Counter, deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import msgpack
import numpy as np
from cryptography.exceptions import InvalidTag
from cryptography.hazmat.primitives.ciphers.aead import ChaCha20Poly1305

__all__ = [
    "VERSION",
    "MESSAGE_TYPES",
    "REASONS",
    "TAG_SIZE",
    "NONCE_SIZE",
    "WireError",
    "Envelope",
    "encode",
    "decode",
    "ReplayGuard",
    "RejectCounter",
    "seal_switch",
    "open_switch",
    "switch_associated_data",
]

VERSION = 1
MESSAGE_TYPES = frozenset(
    {"reading", "tampered", "input", "estimate", "fused", "event", "switch", "admin", "query"}
)
REASONS = frozenset(
    {
        "oversize",
        "malformed",
        "version",
        "type",
        "field",
        "shape",
        "nonfinite",
        "tag",
        "unknown_source",
        "replay",
        "duplicate",
        "epoch_old",
        "epoch_future",
        "decrypt",
    }
)
TAG_SIZE = 32
NONCE_SIZE = 12
MAX_SOURCE_LEN = 64
MAX_DEPTH = 16
MAX_NDIM = 32
DUPLICATE_WINDOW = 64

HEADER_KEYS = ("v", "t", "src", "seq", "k", "e", "b", "tag")
ND_KEY = "__nd__"
ND_KEYS = (ND_KEY, "data", "dtype", "shape")  # sorted, as the canonical encoding writes them
# numpy dtype.str of the allowed dtypes, all little-endian (or byte-sized).
DTYPES = {"<f8": np.dtype("<f8"), "<i8": np.dtype("<i8"), "|b1": np.dtype("?"), "|u1": np.dtype("u1")}

INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1
UINT64_MAX = 2**64 - 1
MODE_MAX = 2**32 - 1

_NONCE_LABEL = b"mtd/switch/nonce\x00"


class WireError(ValueError):
    """A message was rejected; ``reason`` says why in one word from :data:`REASONS`.

    Parameters
    ----------
    reason : str
        One of :data:`REASONS`.
    detail : str, optional
        What exactly was wrong, for logs.
    """

    def __init__(self, reason: str, detail: str = "") -> None:
        if reason not in REASONS:
            raise ValueError(f"unknown WireError reason {reason!r}")
        self.reason = reason
        self.detail = detail
        super().__init__(f"{reason}: {detail}" if detail else reason)


def _is_int(x: object) -> bool:
    """True for a Python int that is not a bool."""
    return isinstance(x, int) and not isinstance(x, bool)


def _check_utf8(text: str, where: str) -> str:
    try:
        text.encode("utf-8")
    except UnicodeEncodeError as exc:
        raise WireError("field", f"{where}: string is not valid UTF-8 ({exc.reason})") from exc
    return text


def _check_header_int(name: str, value: object) -> int:
    if not _is_int(value):
        raise WireError("field", f"{name} must be an int, got {type(value).__name__}")
    assert isinstance(value, int)
    if not 0 <= value <= INT64_MAX:
        raise WireError("field", f"{name} must be in [0, 2**63 - 1], got {value}")
    return value


@dataclass(frozen=True)
class Envelope:
    """One message: header fields and a body.

    Parameters
    ----------
    type : str
        One of :data:`MESSAGE_TYPES`.
    source : str
        Node id of the sender; selects the key that verifies the tag.
    seq : int
        Per-source sequence number, strictly increasing across everything the source sends
        (including across restarts of the sender); ``0 <= seq < 2**63``.
    step : int
        Time step k the message refers to, ``>= 0``.
    epoch : int
        Schedule epoch the message refers to, ``>= 0``.
    body : Mapping[str, Any]
        String keys; values None, bool, int, finite float, str, bytes, lists/tuples, nested mappings,
        numpy arrays or scalars of dtype float64, int64, bool or uint8. Tuples come back as lists and
        numpy scalars as 0-d arrays.
    version : int, optional
        Wire format version; only :data:`VERSION` can be encoded.

    Raises
    ------
    WireError
        ``reason="field"`` if a header field has the wrong type or range.
    """

    type: str
    source: str
    seq: int
    step: int
    epoch: int
    body: Mapping[str, Any] = field(repr=False)
    version: int = VERSION

    def __post_init__(self) -> None:
        if not isinstance(self.type, str):
            raise WireError("field", f"type must be a str, got {type(self.type).__name__}")
        if not isinstance(self.source, str) or not 0 < len(self.source) <= MAX_SOURCE_LEN:
            raise WireError("field", f"source must be a str of 1..{MAX_SOURCE_LEN} characters")
        _check_utf8(self.source, "source")
        _check_utf8(self.type, "type")
        for name in ("seq", "step", "epoch"):
            _check_header_int(name, getattr(self, name))
        if not _is_int(self.version):
            raise WireError("field", "version must be an int")
        if not isinstance(self.body, Mapping):
            raise WireError("field", f"body must be a mapping, got {type(self.body).__name__}")


# --------------------------------------------------------------------------- canonical encoding


def _pack(obj: Any) -> bytes:
    """Msgpack with the options the canonical encoding uses (maps keep the order they are given)."""
    return msgpack.packb(obj, use_bin_type=True)


def _array_to_wire(a: np.ndarray, where: str) -> dict[str, Any]:
    dt = a.dtype.newbyteorder("<") if a.dtype.byteorder == ">" else a.dtype
    if dt.str not in DTYPES:
        raise WireError("field", f"{where}: dtype {a.dtype} not allowed (float64, int64, bool, uint8)")
    if dt.kind == "f" and not np.all(np.isfinite(a)):
        raise WireError("nonfinite", f"{where}: array has NaN or Inf")
    data = np.ascontiguousarray(a, dtype=dt).tobytes()
    return {ND_KEY: 1, "data": data, "dtype": dt.str, "shape": list(a.shape)}


def _to_wire(obj: Any, where: str, depth: int) -> Any:
    """Turn a body value into plain msgpack objects in canonical form, checking it on the way."""
    if depth > MAX_DEPTH:
        raise WireError("field", f"{where}: nested deeper than {MAX_DEPTH}")
    if obj is None or isinstance(obj, (bool, bytes)):
        return obj
    if isinstance(obj, str):
        return _check_utf8(obj, where)
    if isinstance(obj, (np.ndarray, np.generic)):  # before float: np.float64 subclasses float
        return _array_to_wire(np.asarray(obj), where)
    if isinstance(obj, int):
        if not INT64_MIN <= obj <= UINT64_MAX:
            raise WireError("field", f"{where}: int {obj} does not fit msgpack")
        return int(obj)
    if isinstance(obj, float):
        if not math.isfinite(obj):
            raise WireError("nonfinite", f"{where}: float {obj}")
        return float(obj)
    if isinstance(obj, (bytearray, memoryview)):
        return bytes(obj)
    if isinstance(obj, (list, tuple)):
        return [_to_wire(x, f"{where}[{i}]", depth + 1) for i, x in enumerate(obj)]
    if isinstance(obj, Mapping):
        for key in obj:
            if not isinstance(key, str):
                raise WireError("field", f"{where}: map key {key!r} is not a str")
            _check_utf8(key, where)
        if ND_KEY in obj:
            raise WireError("field", f"{where}: key {ND_KEY!r} is reserved for arrays")
        return {key: _to_wire(obj[key], f"{where}.{key}", depth + 1) for key in sorted(obj)}
    raise WireError("field", f"{where}: cannot encode {type(obj).__name__}")


def _header(env: Envelope, body: Any) -> dict[str, Any]:
    return {
        "v": env.version,
        "t": env.type,
        "src": env.source,
        "seq": env.seq,
        "k": env.step,
        "e": env.epoch,
        "b": body,
    }


def _tag(key: bytes, untagged: bytes) -> bytes:
    return hmac.new(key, untagged, hashlib.sha256).digest()


def _check_key(key: object, name: str) -> bytes:
    if not isinstance(key, bytes) or len(key) < 16:
        raise TypeError(f"{name} must be bytes of at least 16 bytes")
    return key


def encode(env: Envelope, key: bytes) -> bytes:
    """Encode and tag a message.

    Parameters
    ----------
    env : Envelope
        The message; ``env.version`` must be :data:`VERSION` and ``env.type`` in :data:`MESSAGE_TYPES`.
    key : bytes
        The sender's MAC key (at least 16 bytes; :func:`mtd.keys.mac_key` gives 32).

    Returns
    -------
    bytes
        The canonical msgpack map including the 32-byte tag. Equal envelopes give equal bytes.

    Raises
    ------
    WireError
        ``"version"``, ``"type"``, ``"field"`` (unsupported body value) or ``"nonfinite"``.
    """
    _check_key(key, "key")
    if env.version != VERSION:
        raise WireError("version", f"can only encode version {VERSION}, got {env.version}")
    if env.type not in MESSAGE_TYPES:
        raise WireError("type", f"unknown message type {env.type!r}")
    header = _header(env, _to_wire(env.body, "body", 0))
    tag = _tag(key, _pack(header))
    return _pack({**header, "tag": tag})


# --------------------------------------------------------------------------- decoding


def _check_plain(obj: Any, where: str, depth: int) -> None:
    """Check that parsed msgpack holds only what :func:`encode` writes, in canonical key order."""
    if depth > MAX_DEPTH:
        raise WireError("field", f"{where}: nested deeper than {MAX_DEPTH}")
    if obj is None or isinstance(obj, (bool, int, float, str, bytes)):
        return
    if isinstance(obj, list):
        for i, x in enumerate(obj):
            _check_plain(x, f"{where}[{i}]", depth + 1)
        return
    if isinstance(obj, dict):
        keys = list(obj)
        if not all(isinstance(k, str) for k in keys):
            raise WireError("field", f"{where}: map keys must be str")
        if keys != sorted(keys):
            raise WireError("malformed", f"{where}: map keys not in canonical (sorted) order")
        for k in keys:
            _check_plain(obj[k], f"{where}.{k}", depth + 1)
        return
    raise WireError("field", f"{where}: unsupported msgpack value {type(obj).__name__}")


def _array_from_wire(obj: dict[str, Any], where: str) -> np.ndarray:
    if tuple(obj) != ND_KEYS or not _is_int(obj[ND_KEY]) or obj[ND_KEY] != 1:
        raise WireError("shape", f"{where}: array map must have exactly the keys {ND_KEYS} and __nd__ 1")
    dtype_str, shape, data = obj["dtype"], obj["shape"], obj["data"]
    if not isinstance(dtype_str, str) or dtype_str not in DTYPES:
        raise WireError(
            "shape", f"{where}: dtype {dtype_str!r} not allowed, expected one of {sorted(DTYPES)}"
        )
    if (
        not isinstance(shape, list)
        or len(shape) > MAX_NDIM
        or not all(_is_int(d) and 0 <= d <= INT64_MAX for d in shape)
    ):
        raise WireError("shape", f"{where}: shape must be a list of at most {MAX_NDIM} ints >= 0")
    if not isinstance(data, bytes):
        raise WireError("shape", f"{where}: data must be bytes")
    dtype = DTYPES[dtype_str]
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


def _from_wire(obj: Any, where: str) -> Any:
    """Inverse of :func:`_to_wire` on checked input: arrays back to ndarrays, floats checked finite."""
    if isinstance(obj, float):
        if not math.isfinite(obj):
            raise WireError("nonfinite", f"{where}: float {obj}")
        return obj
    if isinstance(obj, list):
        return [_from_wire(x, f"{where}[{i}]") for i, x in enumerate(obj)]
    if isinstance(obj, dict):
        if ND_KEY in obj:
            return _array_from_wire(obj, where)
        return {k: _from_wire(v, f"{where}.{k}") for k, v in obj.items()}
    return obj


def _lookup_key(keys: Mapping[str, bytes] | Callable[[str], bytes | None], source: str) -> bytes:
    key = keys.get(source) if isinstance(keys, Mapping) else keys(source)
    if key is None:
        raise WireError("unknown_source", f"no key for source {source!r}")
    return _check_key(key, f"key for {source!r}")


def decode(
    payload: bytes,
    keys: Mapping[str, bytes] | Callable[[str], bytes | None],
    *,
    expect_type: str | None = None,
    shapes: Mapping[str, tuple[int, ...]] | None = None,
    max_size: int = 65536,
) -> Envelope:
    """Parse, authenticate and check one message.

    Parameters
    ----------
    payload : bytes
        The received bytes.
    keys : Mapping[str, bytes] or Callable[[str], bytes or None]
        MAC key of each source this receiver accepts (e.g. :meth:`mtd.keys.NodeKeys.keyring`).
    expect_type : str, optional
        If given, any other message type is rejected with ``"type"``.
    shapes : Mapping[str, tuple of int], optional
        Expected shape of top-level body fields; each named field must be present (``"field"``) and be
        an array of exactly that shape (``"shape"``).
    max_size : int, optional
        Payloads longer than this are rejected with ``"oversize"`` before parsing.

    Returns
    -------
    Envelope
        With arrays as read-only ndarrays.

    Raises
    ------
    WireError
        For every defect of the payload, and for nothing else; ``reason`` says which check failed.
    TypeError
        If the keyring gives a key that is not bytes of at least 16 bytes (a caller's bug).
    """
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
    if not _is_int(obj["v"]) or obj["v"] != VERSION:
        raise WireError("version", f"unsupported version {obj['v']!r:.40}, this is version {VERSION}")
    if set(obj) != set(HEADER_KEYS):
        missing = sorted(set(HEADER_KEYS) - set(obj))
        extra = sorted(map(repr, set(obj) - set(HEADER_KEYS)))
        raise WireError("field", f"header fields missing {missing}, unexpected {extra}")
    msg_type, source, body, tag = obj["t"], obj["src"], obj["b"], obj["tag"]
    if not isinstance(msg_type, str):
        raise WireError("field", "type 't' must be a str")
    if not isinstance(source, str) or not 0 < len(source) <= MAX_SOURCE_LEN:
        raise WireError("field", f"source 'src' must be a str of 1..{MAX_SOURCE_LEN} characters")
    seq, step, epoch = (_check_header_int(name, obj[name]) for name in ("seq", "k", "e"))
    if not isinstance(body, dict):
        raise WireError("field", "body 'b' must be a map")
    if not isinstance(tag, bytes):
        raise WireError("field", "tag must be bytes")
    if msg_type not in MESSAGE_TYPES:
        raise WireError("type", f"unknown message type {msg_type!r}")
    if expect_type is not None and msg_type != expect_type:
        raise WireError("type", f"expected type {expect_type!r}, got {msg_type!r}")
    key = _lookup_key(keys, source)

    # Canonical form: only one spelling of each message is valid, so byte-identity means identity.
    if tuple(obj) != HEADER_KEYS:
        raise WireError("malformed", "header keys not in canonical order")
    _check_plain(body, "body", 0)
    if _pack(obj) != payload:
        raise WireError("malformed", "not in canonical msgpack form")

    if len(tag) != TAG_SIZE:
        raise WireError("tag", f"tag must be {TAG_SIZE} bytes, got {len(tag)}")
    untagged = _pack({k: obj[k] for k in HEADER_KEYS[:-1]})
    if not hmac.compare_digest(_tag(key, untagged), tag):
        raise WireError("tag", f"bad tag for source {source!r}")

    decoded = _from_wire(body, "body")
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
    return Envelope(type=msg_type, source=source, seq=seq, step=step, epoch=epoch, body=decoded)


# --------------------------------------------------------------------------- replay and counters


@dataclass
class _SourceState:
    highest: int | None = None
    recent: deque[bytes] = field(default_factory=lambda: deque(maxlen=DUPLICATE_WINDOW))


class ReplayGuard:
    """Per-source replay window for a receiver.

    Keeps, per source, the highest accepted ``seq`` (and, separately, the highest accepted switching
    epoch) and the SHA-256 digests of the last :data:`DUPLICATE_WINDOW` accepted payloads, so that an
    identical copy of an accepted message (a standby scheduler's command, a redelivery) is told apart
    from a replay. Thread-safe. Call it only with messages that :func:`decode` accepted.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._seq: dict[str, _SourceState] = {}
        self._epoch: dict[str, _SourceState] = {}

    def check(self, env: Envelope, payload: bytes) -> None:
        """Accept and record ``env`` if its ``seq`` is newer than all accepted from its source.

        Parameters
        ----------
        env : Envelope
            The decoded message.
        payload : bytes
            The bytes it was decoded from.

        Raises
        ------
        WireError
            ``"duplicate"`` for a byte-identical copy of a recently accepted message (drop it
            silently); ``"replay"`` for any other message whose ``seq`` is not newer.
        """
        digest = hashlib.sha256(payload).digest()
        with self._lock:
            state = self._seq.setdefault(env.source, _SourceState())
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
        """Accept and record a switching command for ``epoch`` from ``source``.

        Parameters
        ----------
        source : str
            Sender of the command.
        epoch : int
            Epoch the command is for.
        current_epoch : int
            The receiver's current epoch.
        max_ahead : int
            How many epochs ahead of ``current_epoch`` a command may be announced.
        payload : bytes, optional
            The command's bytes; with them an identical copy of an accepted command is reported as
            ``"duplicate"`` instead of ``"epoch_old"``.

        Raises
        ------
        WireError
            ``"duplicate"``; ``"epoch_old"`` if ``epoch`` is not newer than the last accepted from
            ``source`` or older than ``current_epoch`` (so a restarted receiver does not take a
            replayed old command); ``"epoch_future"`` if ``epoch > current_epoch + max_ahead``.
        """
        digest = hashlib.sha256(payload).digest() if payload is not None else None
        with self._lock:
            state = self._epoch.setdefault(source, _SourceState())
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


class RejectCounter:
    """Thread-safe count of rejected messages by reason."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._counts: Counter[str] = Counter()

    def add(self, reason: str) -> None:
        """Count one rejection for ``reason`` (usually a :attr:`WireError.reason`)."""
        with self._lock:
            self._counts[reason] += 1

    def as_dict(self) -> dict[str, int]:
        """Snapshot of the counts, reasons sorted."""
        with self._lock:
            return dict(sorted(self._counts.items()))

    @property
    def total(self) -> int:
        """Number of rejections counted so far."""
        with self._lock:
            return sum(self._counts.values())


# --------------------------------------------------------------------------- switching commands


def switch_associated_data(
    *, version: int, source: str, seq: int, step: int, epoch: int, epoch_length: int
) -> bytes:
    """Header bytes that a switching command's ciphertext is bound to (AEAD associated data)."""
    return _pack([version, "switch", source, seq, step, epoch, epoch_length])


def _mode_plaintext(mode: int) -> bytes:
    # msgpack uint32, always 5 bytes, so the ciphertext length does not depend on the mode.
    return b"\xce" + mode.to_bytes(4, "big")


def seal_switch(
    *,
    epoch: int,
    mode: int,
    start_step: int,
    epoch_length: int,
    mac_key: bytes,
    aead_key: bytes,
    source: str = "scheduler",
) -> bytes:
    """Build the tagged switching command for one epoch, with the mode encrypted.

    Parameters
    ----------
    epoch : int
        Epoch number, ``>= 0``; also the message's ``seq``.
    mode : int
        Mode index for the epoch, ``0 <= mode < 2**32``.
    start_step : int
        First step of the epoch; the message's ``step``.
    epoch_length : int
        Steps in the epoch (N), ``>= 1``; body field ``"n"``.
    mac_key : bytes
        The scheduler's MAC key.
    aead_key : bytes
        The 32-byte schedule AEAD key (:func:`mtd.keys.schedule_aead_key`).
    source : str, optional
        Sender id.

    Returns
    -------
    bytes
        An encoded ``"switch"`` message with body ``{"ct", "n", "nonce"}``.

    Notes
    -----
    ``ct = ChaCha20Poly1305(aead_key).encrypt(nonce, mode, ad)`` with ``ad`` from
    :func:`switch_associated_data`. The nonce is synthetic:
    ``HMAC-SHA-256(aead_key, label || ad || mode)[:12]``. It is deterministic, so a standby scheduler
    holding the same secrets publishes byte-identical commands, and it changes whenever the header or
    the mode does, so one nonce never encrypts two different (header, mode) pairs under the key.
    """
    if not _is_int(mode) or not 0 <= mode <= MODE_MAX:
        raise ValueError(f"mode must be an int in [0, 2**32 - 1], got {mode!r}")
    if not _is_int(epoch_length) or not 1 <= epoch_length <= INT64_MAX:
        raise ValueError(f"epoch_length must be an int >= 1, got {epoch_length!r}")
    if not isinstance(aead_key, bytes) or len(aead_key) != 32:
        raise TypeError("aead_key must be 32 bytes")
    header = Envelope(type="switch", source=source, seq=epoch, step=start_step, epoch=epoch, body={})
    ad = switch_associated_data(
        version=VERSION, source=source, seq=epoch, step=start_step, epoch=epoch, epoch_length=epoch_length
    )
    plaintext = _mode_plaintext(mode)
    nonce = hmac.new(aead_key, _NONCE_LABEL + ad + plaintext, hashlib.sha256).digest()[:NONCE_SIZE]
    ciphertext = ChaCha20Poly1305(aead_key).encrypt(nonce, plaintext, ad)
    body = {"n": epoch_length, "ct": ciphertext, "nonce": nonce}
    return encode(replace(header, body=body), mac_key)


def open_switch(env: Envelope, aead_key: bytes) -> int:
    """Decrypt the mode of a decoded switching command.

    Parameters
    ----------
    env : Envelope
        A ``"switch"`` message that :func:`decode` accepted.
    aead_key : bytes
        The 32-byte schedule AEAD key.

    Returns
    -------
    int
        The mode.

    Raises
    ------
    WireError
        ``"type"`` if ``env`` is not a switching command, ``"field"`` if its body is not
        ``{"ct": bytes, "n": int >= 1, "nonce": 12 bytes}``, ``"decrypt"`` if the ciphertext does not
        authenticate under ``aead_key`` with this header.
    """
    if not isinstance(aead_key, bytes) or len(aead_key) != 32:
        raise TypeError("aead_key must be 32 bytes")
    if env.type != "switch":
        raise WireError("type", f"expected a switch command, got {env.type!r}")
    body = env.body
    if set(body) != {"ct", "n", "nonce"}:
        raise WireError("field", f"switch body must have keys ct, n, nonce, got {sorted(body)}")
    ct, n, nonce = body["ct"], body["n"], body["nonce"]
    if not isinstance(ct, bytes) or not isinstance(nonce, bytes) or len(nonce) != NONCE_SIZE:
        raise WireError("field", "switch body: ct must be bytes and nonce 12 bytes")
    if not _is_int(n) or not 1 <= n <= INT64_MAX:
        raise WireError("field", f"switch body: n must be an int >= 1, got {n!r}")
    ad = switch_associated_data(
        version=env.version, source=env.source, seq=env.seq, step=env.step, epoch=env.epoch, epoch_length=n
    )
    try:
        plaintext = ChaCha20Poly1305(aead_key).decrypt(nonce, ct, ad)
    except InvalidTag as exc:
        raise WireError("decrypt", f"switch command for epoch {env.epoch} does not decrypt") from exc
    if len(plaintext) != 5 or plaintext[0] != 0xCE:
        raise WireError("decrypt", "switch plaintext is not a uint32 mode")
    return int.from_bytes(plaintext[1:], "big")
