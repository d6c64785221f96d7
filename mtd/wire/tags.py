"""Message tags: HMAC-SHA-256 (RFC 2104) under a stream's MAC key.

A :class:`MacKey` holds the standard library's HMAC object keyed once (the padded-key states of RFC 2104
depend on the key only) and copies it per message, so a holder of a key pays the key schedule once and
nothing is cached at module level: a key lives exactly as long as whoever holds it. Plain ``bytes``
keys are accepted everywhere a key is and cost one keyed HMAC per message.
"""

from __future__ import annotations

import hashlib
import hmac

__all__ = ["TAG_SIZE", "MacKey", "as_mac_key", "tag", "verify"]

TAG_SIZE = 32
MIN_KEY_SIZE = 16


class MacKey:
    """A MAC key prepared once: ``tag(data)`` is HMAC-SHA-256(key, data). ``repr`` shows no key."""

    __slots__ = ("_proto",)

    def __init__(self, key: bytes) -> None:
        if not isinstance(key, bytes) or len(key) < MIN_KEY_SIZE:
            raise TypeError(f"a MAC key must be bytes of at least {MIN_KEY_SIZE} bytes")
        self._proto = hmac.new(key, digestmod=hashlib.sha256)

    def tag(self, data: bytes) -> bytes:
        h = self._proto.copy()
        h.update(data)
        return h.digest()

    def __repr__(self) -> str:
        return "MacKey(...)"


def as_mac_key(key: bytes | MacKey, name: str = "key") -> bytes | MacKey:
    """``key`` checked: a :class:`MacKey`, or bytes of at least 16 bytes (else ``TypeError`` naming it)."""
    if type(key) is MacKey:
        return key
    if not isinstance(key, bytes) or len(key) < MIN_KEY_SIZE:
        raise TypeError(f"{name} must be bytes of at least {MIN_KEY_SIZE} bytes or a MacKey")
    return key


def tag(key: bytes | MacKey, data: bytes) -> bytes:
    """HMAC-SHA-256 of ``data`` under ``key``."""
    if isinstance(key, MacKey):
        return key.tag(data)
    return hmac.digest(key, data, "sha256")


def verify(key: bytes | MacKey, data: bytes, expected: bytes) -> bool:
    """Whether ``expected`` is the tag of ``data`` (constant-time comparison)."""
    return hmac.compare_digest(tag(key, data), expected)
