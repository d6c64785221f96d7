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
receivers can count rejections (:class:`RejectCounter`). The checks run in this order, and the first
that fails gives the reason: size, msgpack, version (a missing ``v`` is a header error), header
fields, type, source key, canonical form (header key order; the body's key order and value types,
depth first; then the whole map against its re-encoding), tag, then the body (arrays and non-finite
floats, depth first, then ``shapes``), so no array is decoded from a message whose tag has not been
verified.

Every body on the wire is sealed (:mod:`mtd.seal`): the services send ``{"c": nonce || ciphertext}``
bodies through this codec, and open them after :func:`decode` has checked the tag; see ``docs/wire.md``.

Speed (numbers in ``docs/wire.md``, "Cost"): a message is the 7-entry untagged map with its map
header raised to 8 entries and the tag entry appended, so :func:`encode` packs once and :func:`decode`
computes the tag over a slice of the payload once it is known canonical; the HMAC state of each key
is cached; the walks over a body dispatch on exact types and spell out an error's path only when
there is an error; the walk before the tag check notes the arrays and non-finite floats that the
conversion after it handles, in place. ``tests/property/test_wire_props.py`` checks all this against a
frozen copy of the first implementation: the same bytes, verdicts and reasons for any input.

Exceptions
----------
::

    ValueError
    └── WireError        .reason in REASONS; every rejection by decode, ReplayGuard, mtd.seal
"""

from __future__ import annotations

import hashlib
import hmac
import math
import threading
from collections import Counter, deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np

__all__ = [
    "VERSION",
    "MESSAGE_TYPES",
    "REASONS",
    "TAG_SIZE",
    "WireError",
    "Envelope",
    "encode",
    "decode",
    "ReplayGuard",
    "RejectCounter",
]

VERSION = 1
MESSAGE_TYPES = frozenset(
    {"reading", "tampered", "input", "estimate", "control", "fused", "event", "switch", "admin", "query"}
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
    if text.isascii():  # O(1) for the usual ASCII text, which is always valid UTF-8
        return text
    try:
        text.encode("utf-8")
    except UnicodeEncodeError as exc:
        raise WireError("field", f"{where}: string is not valid UTF-8 ({exc.reason})") from exc
    return text


def _check_header_int(name: str, value: object) -> int:
    if type(value) is int and 0 <= value <= INT64_MAX:  # the common case, without the isinstance calls
        return value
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
        _check_header_int("seq", self.seq)
        _check_header_int("step", self.step)
        _check_header_int("epoch", self.epoch)
        if not _is_int(self.version):
            raise WireError("field", "version must be an int")
        if type(self.body) is not dict and not isinstance(self.body, Mapping):
            raise WireError("field", f"body must be a mapping, got {type(self.body).__name__}")


def _trusted_envelope(msg_type: str, source: str, seq: int, step: int, epoch: int, body: Any) -> Envelope:
    """An :class:`Envelope` from fields that :func:`decode` has already checked, skipping
    ``__post_init__`` (the dataclass is frozen, so the fields go straight into the instance dict)."""
    env = object.__new__(Envelope)
    env.__dict__.update(
        type=msg_type, source=source, seq=seq, step=step, epoch=epoch, body=body, version=VERSION
    )
    return env


# --------------------------------------------------------------------------- locations
#
# The walks over a body do not format the path of every value they visit (that was a good part of
# their cost): each container passes its children a location ``(parent_location, key)``, ``None`` being
# the body itself, and the path is spelled out only for an error message.

_Location = tuple[Any, "str | int"] | None


def _where(at: _Location) -> str:
    """``body.a[2].b`` for a location."""
    parts: list[str] = []
    while at is not None:
        at, key = at
        parts.append(f"[{key}]" if type(key) is int else f".{key}")
    return "body" + "".join(reversed(parts))


def _finite_f8(data: bytes) -> bool:
    """Whether little-endian float64 ``data`` holds no NaN or Inf.

    A float64 is NaN or Inf exactly when its 11 exponent bits are all ones, so its top byte (sign and
    7 exponent bits, the last of its 8 little-endian bytes) is then 0x7F or 0xFF. Finite values with
    such a top byte have ``|x| >= 2**1008``, so one scan of the top bytes settles nearly every array
    without numpy; only the rest go through ``np.isfinite``.
    """
    top = data[7::8]
    if 0x7F not in top and 0xFF not in top:
        return True
    return bool(np.isfinite(np.frombuffer(data, dtype="<f8")).all())


# --------------------------------------------------------------------------- HMAC
#
# HMAC-SHA-256 (RFC 2104) is SHA-256(key ^ opad || SHA-256(key ^ ipad || msg)). The two padded-key
# states depend on the key only, so they are computed once per key and copied per message: that halves
# the cost of a tag for messages of a few hundred bytes. Equal to hmac.new(key, msg, "sha256").

_HMAC_BLOCK = 64
_HMAC_CACHE_MAX = 256  # keys; a receiver verifies a handful of sources
_hmac_states: dict[bytes, tuple[Any, Any]] = {}
_IPAD = bytes(x ^ 0x36 for x in range(256))
_OPAD = bytes(x ^ 0x5C for x in range(256))


def _hmac_pads(key: bytes) -> tuple[Any, Any]:
    states = _hmac_states.get(key)
    if states is None:
        block = hashlib.sha256(key).digest() if len(key) > _HMAC_BLOCK else key
        block = block.ljust(_HMAC_BLOCK, b"\x00")
        states = (hashlib.sha256(block.translate(_IPAD)), hashlib.sha256(block.translate(_OPAD)))
        if len(_hmac_states) >= _HMAC_CACHE_MAX:
            _hmac_states.clear()
        _hmac_states[key] = states
    return states


def _tag(key: bytes, untagged: bytes) -> bytes:
    inner_state, outer_state = _hmac_pads(key)
    inner = inner_state.copy()
    inner.update(untagged)
    outer = outer_state.copy()
    outer.update(inner.digest())
    return outer.digest()


# --------------------------------------------------------------------------- canonical encoding


_Packer = msgpack.Packer
_isfinite = math.isfinite


def _pack(obj: Any) -> bytes:
    """Msgpack with the options the canonical encoding uses (maps keep the order they are given)."""
    # A Packer per call, not a shared one: a Packer has a buffer and is not thread-safe, and building
    # one is cheaper than msgpack.packb's keyword handling.
    return _Packer(use_bin_type=True).pack(obj)


# The map header of the 8-entry message and of the 7-entry map the tag covers, and the bytes of the
# last entry up to the tag itself (fixstr "tag", bin 8 of length 32). A canonical message is therefore
# _MAP8 + entries + _TAG_ENTRY + tag, and the tag covers _MAP7 + entries.
_MAP8, _MAP7 = b"\x88", b"\x87"
_TAG_ENTRY = b"\xa3tag\xc4\x20"
_TAG_SUFFIX = len(_TAG_ENTRY) + TAG_SIZE

# Arrays whose dtype is one of these (native little-endian, or byte-sized) need no conversion.
_WIRE_DTYPES = {dt: dt.str for dt in DTYPES.values()}
_F8, _B1 = DTYPES["<f8"], DTYPES["|b1"]


def _array_to_wire(a: np.ndarray, at: _Location) -> dict[str, Any]:
    wire_dtype = _WIRE_DTYPES.get(a.dtype)
    if wire_dtype is not None:
        data = a.tobytes()  # C order, whatever a's strides
    else:
        dt = a.dtype.newbyteorder("<") if a.dtype.byteorder == ">" else a.dtype
        if dt.str not in DTYPES:
            raise WireError(
                "field", f"{_where(at)}: dtype {a.dtype} not allowed (float64, int64, bool, uint8)"
            )
        wire_dtype = dt.str
        data = np.ascontiguousarray(a, dtype=dt).tobytes()
    if wire_dtype == "<f8" and not _finite_f8(data):
        raise WireError("nonfinite", f"{_where(at)}: array has NaN or Inf")
    return {ND_KEY: 1, "data": data, "dtype": wire_dtype, "shape": list(a.shape)}


_PASS_THROUGH = frozenset({type(None), bool, bytes})


def _to_wire(obj: Any, at: _Location, depth: int) -> Any:
    """Turn a body value into plain msgpack objects in canonical form, checking it on the way.

    The exact builtin types (and ndarray) are dispatched on ``type(obj)``; anything else (subclasses,
    numpy scalars, other mappings and buffers) takes the general path, :func:`_to_wire_other`.
    """
    if depth > MAX_DEPTH:
        raise WireError("field", f"{_where(at)}: nested deeper than {MAX_DEPTH}")
    t = type(obj)
    if t is float:
        if not _isfinite(obj):
            raise WireError("nonfinite", f"{_where(at)}: float {obj}")
        return obj
    if t is np.ndarray:
        return _array_to_wire(obj, at)
    if t is dict:
        return _map_to_wire(obj, at, depth)
    if t is int:
        if not INT64_MIN <= obj <= UINT64_MAX:
            raise WireError("field", f"{_where(at)}: int {obj} does not fit msgpack")
        return obj
    if t in _PASS_THROUGH:
        return obj
    if t is str:
        return obj if obj.isascii() else _check_utf8(obj, _where(at))
    if t is list or t is tuple:
        return _list_to_wire(obj, at, depth)
    return _to_wire_other(obj, at, depth)


def _to_wire_other(obj: Any, at: _Location, depth: int) -> Any:
    """The general case of :func:`_to_wire`, by isinstance, in the order that decides ambiguous types
    (``np.float64`` is a float, ``np.str_`` a str and a numpy scalar, bool an int)."""
    if obj is None or isinstance(obj, (bool, bytes)):
        return obj
    if isinstance(obj, str):
        return _check_utf8(obj, _where(at))
    if isinstance(obj, (np.ndarray, np.generic)):  # before float: np.float64 subclasses float
        return _array_to_wire(np.asarray(obj), at)
    if isinstance(obj, int):
        if not INT64_MIN <= obj <= UINT64_MAX:
            raise WireError("field", f"{_where(at)}: int {obj} does not fit msgpack")
        return int(obj)
    if isinstance(obj, float):
        if not math.isfinite(obj):
            raise WireError("nonfinite", f"{_where(at)}: float {obj}")
        return float(obj)
    if isinstance(obj, (bytearray, memoryview)):
        return bytes(obj)
    if isinstance(obj, (list, tuple)):
        return _list_to_wire(obj, at, depth)
    if isinstance(obj, Mapping):
        return _map_to_wire(obj, at, depth)
    raise WireError("field", f"{_where(at)}: cannot encode {type(obj).__name__}")


def _is_plain_leaf(value: Any, t: type) -> bool:
    """Whether ``value`` (of exact type ``t``) is a bool, a finite float or an int that fits msgpack:
    a value that stands for itself on the wire and needs no call to :func:`_to_wire`."""
    if t is float:
        return _isfinite(value)
    if t is int:
        return INT64_MIN <= value <= UINT64_MAX
    return t is bool


def _list_to_wire(obj: list[Any] | tuple[Any, ...], at: _Location, depth: int) -> list[Any]:
    if depth >= MAX_DEPTH:  # the items are too deep: let _to_wire say so
        return [_to_wire(x, (at, i), depth + 1) for i, x in enumerate(obj)]
    return [x if _is_plain_leaf(x, type(x)) else _to_wire(x, (at, i), depth + 1) for i, x in enumerate(obj)]


def _map_to_wire(obj: Mapping[Any, Any], at: _Location, depth: int) -> dict[str, Any]:
    try:
        ascii_keys = "".join(obj).isascii()  # TypeError unless every key is a str
    except TypeError:
        ascii_keys = False
    if not ascii_keys:  # find the offending key, if any, in the order the keys come
        for key in obj:
            if not isinstance(key, str):
                raise WireError("field", f"{_where(at)}: map key {key!r} is not a str")
            _check_utf8(key, _where(at))
    if ND_KEY in obj:
        raise WireError("field", f"{_where(at)}: key {ND_KEY!r} is reserved for arrays")
    if depth >= MAX_DEPTH:  # the children are too deep: let _to_wire say so
        return {key: _to_wire(obj[key], (at, key), depth + 1) for key in sorted(obj)}
    out = {}
    for key in sorted(obj):
        value = obj[key]
        out[key] = value if _is_plain_leaf(value, type(value)) else _to_wire(value, (at, key), depth + 1)
    return out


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

    Notes
    -----
    The map is packed once, without the tag; the message is those bytes with the map header raised
    from 7 to 8 entries and the tag entry appended, which is exactly how msgpack packs the 8-entry map.
    """
    _check_key(key, "key")
    if env.version != VERSION:
        raise WireError("version", f"can only encode version {VERSION}, got {env.version}")
    if env.type not in MESSAGE_TYPES:
        raise WireError("type", f"unknown message type {env.type!r}")
    return _tagged(env, _to_wire(env.body, None, 0), key)


def _tagged(env: Envelope, wire_body: Any, key: bytes) -> bytes:
    """The tagged message of ``env``'s header with a body already in wire form (canonical)."""
    untagged = _pack(_header(env, wire_body))
    return b"".join((_MAP8, untagged[1:], _TAG_ENTRY, _tag(key, untagged)))


# --------------------------------------------------------------------------- decoding

# What msgpack gives for a scalar that encode writes (bool, not int, for true and false).
_PLAIN_SCALARS = frozenset({type(None), bool, int, str, bytes})

# A deferred body value: its container, its key there, its location, and for a valid array map its
# _array_spec (else None). The walk before the tag check notes, in depth-first order, every array map
# and every non-finite float outside array maps; after the tag check they are handled in that order,
# which is the order in which a depth-first conversion of the whole body would meet them, so the
# first error is the same.
_Deferred = tuple[Any, "str | int", _Location, Any]


def _check_plain(obj: Any, at: _Location, depth: int, later: list[_Deferred] | None) -> None:
    """Check that the parsed map or list ``obj`` holds only what :func:`encode` writes, with map keys
    in canonical order, depth first; note in ``later`` what the body conversion has to handle.

    ``obj`` is at ``depth <= MAX_DEPTH``. ``later`` is None inside an array map, whose contents
    :func:`_array_from_wire` checks itself (and the conversion does not look into). Values that cannot
    fail a check (scalars, valid array maps, lists of non-float scalars) are passed over without a call.
    """
    if type(obj) is dict:
        keys = list(obj)
        try:
            "".join(keys)  # raises TypeError unless every key is a str (msgpack keys are str or bytes)
        except TypeError:
            raise WireError("field", f"{_where(at)}: map keys must be str") from None
        if keys != sorted(keys):
            raise WireError("malformed", f"{_where(at)}: map keys not in canonical (sorted) order")
        items: Any = obj.items()
    else:
        items = enumerate(obj)
    if depth >= MAX_DEPTH:
        for k, _ in items:  # the first child is one level too deep
            raise WireError("field", f"{_where((at, k))}: nested deeper than {MAX_DEPTH}")
        return
    for k, v in items:
        t = type(v)
        if t in _PLAIN_SCALARS:
            continue
        if t is float:
            if later is not None and not _isfinite(v):
                later.append((obj, k, (at, k), None))
        elif t is dict:
            if later is not None and ND_KEY in v:
                # A valid array map (its shape list at depth + 3) has nothing for the walk to find;
                # its checked fields are kept for the conversion after the tag check.
                spec = _array_spec(v) if depth < MAX_DEPTH - 2 else None
                if spec is None:
                    _check_plain(v, (at, k), depth + 1, None)
                later.append((obj, k, (at, k), spec))
            elif v:
                _check_plain(v, (at, k), depth + 1, later)
        elif t is list:
            # A list of scalars other than floats (its items at depth + 2) has nothing to check or note.
            if v and not (depth < MAX_DEPTH - 1 and _PLAIN_SCALARS.issuperset(map(type, v))):
                _check_plain(v, (at, k), depth + 1, later)
        else:
            raise WireError("field", f"{_where((at, k))}: unsupported msgpack value {t.__name__}")


def _array_spec(obj: dict[str, Any]) -> tuple[list[int], np.dtype[Any], bytes] | None:
    """``(shape, dtype, data)`` of an array map that is exactly as encode writes one and whose data
    fit its shape; None for anything else, which :func:`_array_from_wire` then examines."""
    if tuple(obj) != ND_KEYS:
        return None
    nd, data, dtype_str, shape = obj.values()  # in the order of ND_KEYS
    if type(nd) is not int or nd != 1 or type(data) is not bytes or type(dtype_str) is not str:
        return None
    dtype = DTYPES.get(dtype_str)
    if dtype is None or type(shape) is not list or len(shape) > MAX_NDIM:
        return None
    size = dtype.itemsize
    for d in shape:
        if type(d) is not int or not 0 <= d <= INT64_MAX:
            return None
        size *= d
    if len(data) != size or (dtype is _B1 and data.translate(None, b"\x00\x01")):
        return None
    return shape, dtype, data


def _array_from_spec(shape: list[int], dtype: np.dtype[Any], data: bytes) -> np.ndarray | None:
    """The read-only array of an :func:`_array_spec`, or None if numpy refuses the shape or the data
    hold NaN or Inf (:func:`_array_from_wire` then says which)."""
    try:
        array = np.ndarray(shape, dtype, data)  # a view of the bytes, so read-only
    except (ValueError, TypeError):
        return None
    if dtype is _F8 and not _finite_f8(data):
        return None
    return array


def _array_from_wire(obj: dict[str, Any], at: _Location) -> np.ndarray:
    if tuple(obj) != ND_KEYS or type(obj[ND_KEY]) is not int or obj[ND_KEY] != 1:
        raise WireError(
            "shape", f"{_where(at)}: array map must have exactly the keys {ND_KEYS} and __nd__ 1"
        )
    dtype_str, shape, data = obj["dtype"], obj["shape"], obj["data"]
    dtype = DTYPES.get(dtype_str) if type(dtype_str) is str else None
    if dtype is None:
        raise WireError(
            "shape", f"{_where(at)}: dtype {dtype_str!r} not allowed, expected one of {sorted(DTYPES)}"
        )
    if type(shape) is not list or len(shape) > MAX_NDIM:
        raise WireError("shape", f"{_where(at)}: shape must be a list of at most {MAX_NDIM} ints >= 0")
    size = 1
    for d in shape:
        if type(d) is not int or not 0 <= d <= INT64_MAX:
            raise WireError("shape", f"{_where(at)}: shape must be a list of at most {MAX_NDIM} ints >= 0")
        size *= d
    if type(data) is not bytes:
        raise WireError("shape", f"{_where(at)}: data must be bytes")
    need = size * dtype.itemsize
    if len(data) != need:
        raise WireError(
            "shape", f"{_where(at)}: shape {tuple(shape)} of {dtype_str} needs {need} bytes, got {len(data)}"
        )
    if dtype is _B1 and data.translate(None, b"\x00\x01"):
        raise WireError("shape", f"{_where(at)}: bool array bytes must be 0 or 1")
    try:
        array = np.ndarray(shape, dtype, data)  # a view of the bytes, so read-only
    except (ValueError, TypeError) as exc:  # e.g. dimensions too large for numpy even with a zero among them
        raise WireError("shape", f"{_where(at)}: shape {tuple(shape)}: {exc}") from exc
    if dtype is _F8 and not _finite_f8(data):
        raise WireError("nonfinite", f"{_where(at)}: array has NaN or Inf")
    return array


def _lookup_key(keys: Mapping[str, bytes] | Callable[[str], bytes | None], source: str) -> bytes:
    key = keys.get(source) if type(keys) is dict or isinstance(keys, Mapping) else keys(source)
    if key is None:
        raise WireError("unknown_source", f"no key for source {source!r}")
    return _check_key(key, f"key for {source!r}")


_HEADER_KEY_SET = frozenset(HEADER_KEYS)
_unpackb = msgpack.unpackb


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
    if type(payload) is not bytes:
        if not isinstance(payload, (bytes, bytearray, memoryview)):
            raise WireError("malformed", f"payload must be bytes, got {type(payload).__name__}")
        payload = bytes(payload)
    if len(payload) > max_size:
        raise WireError("oversize", f"{len(payload)} bytes > max_size {max_size}")
    try:
        obj = _unpackb(payload, raw=False, use_list=True, strict_map_key=True)
    except Exception as exc:  # msgpack documents that unpackb may raise more than UnpackException
        raise WireError("malformed", f"not msgpack: {type(exc).__name__}: {exc}") from exc
    if type(obj) is not dict:
        raise WireError("malformed", f"message must be a msgpack map, got {type(obj).__name__}")

    # Keys in canonical order imply the two checks of the key set below, which matter only otherwise.
    keys_in_order = tuple(obj) == HEADER_KEYS
    # Version first: a later version may have a different header.
    if not keys_in_order and "v" not in obj:
        raise WireError("field", "missing header field 'v'")
    if type(obj["v"]) is not int or obj["v"] != VERSION:
        raise WireError("version", f"unsupported version {obj['v']!r:.40}, this is version {VERSION}")
    if not keys_in_order and obj.keys() != _HEADER_KEY_SET:
        missing = sorted(set(HEADER_KEYS) - set(obj))
        extra = sorted(map(repr, set(obj) - set(HEADER_KEYS)))
        raise WireError("field", f"header fields missing {missing}, unexpected {extra}")
    msg_type, source, body, tag = obj["t"], obj["src"], obj["b"], obj["tag"]
    if type(msg_type) is not str:
        raise WireError("field", "type 't' must be a str")
    if type(source) is not str or not 0 < len(source) <= MAX_SOURCE_LEN:
        raise WireError("field", f"source 'src' must be a str of 1..{MAX_SOURCE_LEN} characters")
    seq, step, epoch = obj["seq"], obj["k"], obj["e"]
    if not (
        type(seq) is int
        and type(step) is int
        and type(epoch) is int
        and 0 <= seq <= INT64_MAX
        and 0 <= step <= INT64_MAX
        and 0 <= epoch <= INT64_MAX
    ):  # one is wrong: find the first, in this order
        seq = _check_header_int("seq", seq)
        step = _check_header_int("k", step)
        epoch = _check_header_int("e", epoch)
    if type(body) is not dict:
        raise WireError("field", "body 'b' must be a map")
    if type(tag) is not bytes:
        raise WireError("field", "tag must be bytes")
    if msg_type not in MESSAGE_TYPES:
        raise WireError("type", f"unknown message type {msg_type!r}")
    if expect_type is not None and msg_type != expect_type:
        raise WireError("type", f"expected type {expect_type!r}, got {msg_type!r}")
    key = _lookup_key(keys, source)

    # Canonical form: only one spelling of each message is valid, so byte-identity means identity.
    if not keys_in_order:
        raise WireError("malformed", "header keys not in canonical order")
    root, later = _plain_body(body)
    if _pack(obj) != payload:
        raise WireError("malformed", "not in canonical msgpack form")

    if len(tag) != TAG_SIZE:
        raise WireError("tag", f"tag must be {TAG_SIZE} bytes, got {len(tag)}")
    # The payload is canonical, so the bytes the tag covers are in it: the 7-entry map is the payload
    # with the map header one entry shorter and without the tag entry (see encode).
    if not hmac.compare_digest(_tag(key, _MAP7 + payload[1:-_TAG_SUFFIX]), tag):
        raise WireError("tag", f"bad tag for source {source!r}")

    return _trusted_envelope(msg_type, source, seq, step, epoch, _finish_body(root, later, shapes))


def _plain_body(body: dict[str, Any]) -> tuple[list[Any], list[_Deferred]]:
    """The checks of a parsed body that need no key (value types, canonical key order), depth first;
    returns the body in a one-element list and what :func:`_finish_body` has to convert."""
    # The body is held in a one-element list so that a body that is itself an array map can be
    # replaced by its array like any other deferred value.
    root = [body]
    later: list[_Deferred] = []
    if ND_KEY in body:
        later.append((root, 0, None, None))
        _check_plain(body, None, 0, None)
    else:
        _check_plain(body, None, 0, later)
    return root, later


def _finish_body(root: list[Any], later: list[_Deferred], shapes: Mapping[str, tuple[int, ...]] | None) -> Any:
    """Arrays and non-finite floats of an authenticated body (in place, depth first), then ``shapes``."""
    # The body conversion, in place (the parsed containers are ours). A valid array map becomes its
    # array directly; anything else, or an array numpy refuses or holding NaN/Inf, goes through
    # _array_from_wire, which finds the error.
    for container, k, at, spec in later:
        value = container[k]
        if type(value) is float:
            raise WireError("nonfinite", f"{_where(at)}: float {value}")
        array = None if spec is None else _array_from_spec(*spec)
        container[k] = _array_from_wire(value, at) if array is None else array
    decoded = root[0]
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
    if type(decoded) is not dict:  # the body was an array map
        raise WireError("field", f"body must be a mapping, got {type(decoded).__name__}")
    return decoded


# --------------------------------------------------------------------------- replay and counters


@dataclass
class _SourceState:
    highest: int | None = None
    # The last DUPLICATE_WINDOW accepted digests, oldest first, and the same digests as a set for an
    # O(1) membership test. Digests are only added when not already present, so they are distinct.
    recent: deque[bytes] = field(default_factory=lambda: deque(maxlen=DUPLICATE_WINDOW))
    recent_set: set[bytes] = field(default_factory=set)

    def remember(self, digest: bytes) -> None:
        if len(self.recent) == DUPLICATE_WINDOW:
            self.recent_set.discard(self.recent[0])  # the deque drops it on the append
        self.recent.append(digest)
        self.recent_set.add(digest)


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
            state = self._seq.get(env.source)
            if state is None:  # not setdefault: that would build a state (deque and set) every time
                state = self._seq[env.source] = _SourceState()
            if digest in state.recent_set:
                raise WireError("duplicate", f"copy of accepted seq from {env.source!r}")
            if state.highest is not None and env.seq <= state.highest:
                raise WireError("replay", f"seq {env.seq} from {env.source!r} not above {state.highest}")
            state.highest = env.seq
            state.remember(digest)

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
            state = self._epoch.get(source)
            if state is None:
                state = self._epoch[source] = _SourceState()
            if digest is not None and digest in state.recent_set:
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
                state.remember(digest)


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
