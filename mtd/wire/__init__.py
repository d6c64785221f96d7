"""Messages on the wire: msgpack envelopes, HMAC tags, replay windows (sealing: :mod:`mtd.seal`).

Modules: :mod:`.envelope` (header constants, :class:`WireError`, :class:`Envelope`), :mod:`.tags` (HMAC
keys), :mod:`.codec` (canonical encoding, :func:`encode`, :func:`decode`), :mod:`.replay`
(:class:`ReplayGuard`, :class:`RejectCounter`). Everything public is re-exported here.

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
computes the tag over a slice of the payload once it is known canonical; a :class:`MacKey` keys the
standard library's HMAC once and copies it per message (its holder keeps it; nothing is cached here); the walks over a body dispatch on exact types and spell out an error's path only when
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

from .codec import decode, encode
from .envelope import (DTYPES, DUPLICATE_WINDOW, HEADER_KEYS, INT64_MAX, INT64_MIN, MAX_DEPTH, MAX_NDIM,
                       MAX_SOURCE_LEN, MESSAGE_TYPES, ND_KEY, REASONS, TAG_SIZE, UINT64_MAX, VERSION, Envelope,
                       WireError)
from .replay import RejectCounter, ReplayGuard
from .tags import MacKey

__all__ = [
    "VERSION",
    "MESSAGE_TYPES",
    "REASONS",
    "TAG_SIZE",
    "DTYPES",
    "HEADER_KEYS",
    "ND_KEY",
    "DUPLICATE_WINDOW",
    "INT64_MIN",
    "INT64_MAX",
    "UINT64_MAX",
    "MAX_DEPTH",
    "MAX_NDIM",
    "MAX_SOURCE_LEN",
    "WireError",
    "Envelope",
    "MacKey",
    "encode",
    "decode",
    "ReplayGuard",
    "RejectCounter",
]
