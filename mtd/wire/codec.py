"""The canonical msgpack encoding of an envelope, its tag, and :func:`decode`, the only door in."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any, cast

import msgpack
import numpy as np

from .envelope import (DTYPES, HEADER_KEYS, INT64_MAX, INT64_MIN, MAX_DEPTH, MAX_NDIM, MAX_SOURCE_LEN, MESSAGE_TYPES,
                       ND_KEY, ND_KEYS, TAG_SIZE, UINT64_MAX, VERSION, Envelope, WireError, _check_header_int,
                       _check_utf8, trusted_envelope)
from . import tags as _tags
from .tags import MacKey, as_mac_key

__all__ = ["encode", "decode", "tagged", "pack", "to_wire", "plain_body", "finish_body"]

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




_Packer = msgpack.Packer
_isfinite = math.isfinite


def pack(obj: Any) -> bytes:
    """Msgpack with the options the canonical encoding uses (maps keep the order they are given)."""
    # A Packer per call, not a shared one: a Packer has a buffer and is not thread-safe, and building
    # one is cheaper than msgpack.packb's keyword handling.
    result: bytes = _Packer(use_bin_type=True).pack(obj)
    return result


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


def to_wire(obj: Any, at: _Location, depth: int) -> Any:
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
        result: bool = INT64_MIN <= value <= UINT64_MAX
        return result
    return t is bool


def _list_to_wire(obj: list[Any] | tuple[Any, ...], at: _Location, depth: int) -> list[Any]:
    if depth >= MAX_DEPTH:  # the items are too deep: let _to_wire say so
        return [to_wire(x, (at, i), depth + 1) for i, x in enumerate(obj)]
    return [x if _is_plain_leaf(x, type(x)) else to_wire(x, (at, i), depth + 1) for i, x in enumerate(obj)]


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
        return {key: to_wire(obj[key], (at, key), depth + 1) for key in sorted(obj)}
    out = {}
    for key in sorted(obj):
        value = obj[key]
        out[key] = value if _is_plain_leaf(value, type(value)) else to_wire(value, (at, key), depth + 1)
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


def encode(env: Envelope, key: bytes | MacKey) -> bytes:
    """Encode and tag a message.

    Parameters
    ----------
    env : Envelope
        The message; ``env.version`` must be :data:`VERSION` and ``env.type`` in :data:`MESSAGE_TYPES`.
    key : bytes or MacKey
        The sender's MAC key (at least 16 bytes; :func:`mtd.keys.mac_key` gives 32); a
        :class:`mtd.wire.tags.MacKey` saves the key schedule per message.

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
    as_mac_key(key)
    if env.version != VERSION:
        raise WireError("version", f"can only encode version {VERSION}, got {env.version}")
    if env.type not in MESSAGE_TYPES:
        raise WireError("type", f"unknown message type {env.type!r}")
    return tagged(env, to_wire(env.body, None, 0), key)


def tagged(env: Envelope, wire_body: Any, key: bytes | MacKey) -> bytes:
    """The tagged message of ``env``'s header with a body already in wire form (canonical)."""
    untagged = pack(_header(env, wire_body))
    return b"".join((_MAP8, untagged[1:], _TAG_ENTRY, _tags.tag(key, untagged)))

# --------------------------------------------------------------------------- decoding

# What msgpack gives for a scalar that encode writes (bool, not int, for true and false).
_PLAIN_SCALARS = frozenset({type(None), bool, int, str, bytes})

# A deferred body value: its container, its key there, its location, and for a valid array map its
# _array_spec (else None). The walk before the tag check notes, in depth-first order, every array map
# and every non-finite float outside array maps; after the tag check they are handled in that order,
# which is the order in which a depth-first conversion of the whole body would meet them, so the
# first error is the same.
_Deferred = tuple[Any, "str | int", _Location, Any]


def _canonical_items(obj: dict[Any, Any], at: _Location) -> Any:
    """The items of a parsed map whose keys are all str and in sorted order."""
    keys = list(obj)
    try:
        "".join(keys)  # raises TypeError unless every key is a str (msgpack keys are str or bytes)
    except TypeError:
        raise WireError("field", f"{_where(at)}: map keys must be str") from None
    if keys != sorted(keys):
        raise WireError("malformed", f"{_where(at)}: map keys not in canonical (sorted) order")
    return obj.items()


def _check_plain(obj: Any, at: _Location, depth: int, later: list[_Deferred] | None) -> None:
    """Check that the parsed map or list ``obj`` holds only what :func:`encode` writes, with map keys
    in canonical order, depth first; note in ``later`` what the body conversion has to handle.

    ``obj`` is at ``depth <= MAX_DEPTH``. ``later`` is None inside an array map, whose contents
    :func:`_array_from_wire` checks itself (and the conversion does not look into). Values that cannot
    fail a check (scalars, valid array maps, lists of non-float scalars) are passed over without a call.
    """
    items: Any = _canonical_items(obj, at) if type(obj) is dict else enumerate(obj)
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


def _lookup_key(keys: Mapping[str, bytes | MacKey] | Callable[[str], bytes | MacKey | None],
                source: str) -> bytes | MacKey:
    key = keys.get(source) if type(keys) is dict or isinstance(keys, Mapping) else keys(source)
    if key is None:
        raise WireError("unknown_source", f"no key for source {source!r}")
    return as_mac_key(key, f"key for {source!r}")


_HEADER_KEY_SET = frozenset(HEADER_KEYS)
_unpackb = msgpack.unpackb


def _as_bytes(payload: Any, max_size: int) -> bytes:
    if type(payload) is not bytes:
        if not isinstance(payload, (bytes, bytearray, memoryview)):
            raise WireError("malformed", f"payload must be bytes, got {type(payload).__name__}")
        payload = bytes(payload)
    if len(payload) > max_size:
        raise WireError("oversize", f"{len(payload)} bytes > max_size {max_size}")
    return cast("bytes", payload)


def _parse_map(payload: bytes) -> dict[str, Any]:
    try:
        obj = _unpackb(payload, raw=False, use_list=True, strict_map_key=True)
    except Exception as exc:  # msgpack documents that unpackb may raise more than UnpackException
        raise WireError("malformed", f"not msgpack: {type(exc).__name__}: {exc}") from exc
    if type(obj) is not dict:
        raise WireError("malformed", f"message must be a msgpack map, got {type(obj).__name__}")
    return obj


def _check_header(obj: dict[str, Any], keys_in_order: bool) -> tuple[str, str, int, int, int, dict[str, Any], bytes]:
    """The header's fields checked in the documented order: (t, src, seq, k, e, b, tag)."""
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
    return msg_type, source, seq, step, epoch, body, tag


def decode(
    payload: bytes,
    keys: Mapping[str, bytes | MacKey] | Callable[[str], bytes | MacKey | None],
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
    keys : Mapping[str, bytes or MacKey] or Callable[[str], bytes or MacKey or None]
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
        If the keyring gives a key that is neither a MacKey nor bytes of at least 16 bytes (a caller's bug).
    """
    payload = _as_bytes(payload, max_size)
    obj = _parse_map(payload)
    # Keys in canonical order imply the two checks of the key set, which matter only otherwise.
    keys_in_order = tuple(obj) == HEADER_KEYS
    msg_type, source, seq, step, epoch, body, tag = _check_header(obj, keys_in_order)
    if msg_type not in MESSAGE_TYPES:
        raise WireError("type", f"unknown message type {msg_type!r}")
    if expect_type is not None and msg_type != expect_type:
        raise WireError("type", f"expected type {expect_type!r}, got {msg_type!r}")
    key = _lookup_key(keys, source)

    # Canonical form: only one spelling of each message is valid, so byte-identity means identity.
    if not keys_in_order:
        raise WireError("malformed", "header keys not in canonical order")
    root, later = plain_body(body)
    if pack(obj) != payload:
        raise WireError("malformed", "not in canonical msgpack form")

    if len(tag) != TAG_SIZE:
        raise WireError("tag", f"tag must be {TAG_SIZE} bytes, got {len(tag)}")
    # The payload is canonical, so the bytes the tag covers are in it: the 7-entry map is the payload
    # with the map header one entry shorter and without the tag entry (see encode).
    if not _tags.verify(key, _MAP7 + payload[1:-_TAG_SUFFIX], tag):
        raise WireError("tag", f"bad tag for source {source!r}")

    return trusted_envelope(msg_type, source, seq, step, epoch, finish_body(root, later, shapes))


def plain_body(body: dict[str, Any]) -> tuple[list[Any], list[_Deferred]]:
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


def finish_body(root: list[Any], later: list[_Deferred], shapes: Mapping[str, tuple[int, ...]] | None) -> Any:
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
