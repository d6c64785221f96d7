"""The envelope of every message: header constants, :class:`WireError` and :class:`Envelope`."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .tags import TAG_SIZE

__all__ = ["VERSION", "MESSAGE_TYPES", "REASONS", "TAG_SIZE", "WireError", "Envelope", "trusted_envelope"]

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


def trusted_envelope(msg_type: str, source: str, seq: int, step: int, epoch: int, body: Any) -> Envelope:
    """An :class:`Envelope` from fields that :func:`decode` has already checked, skipping
    ``__post_init__`` (the dataclass is frozen, so the fields go straight into the instance dict)."""
    env = object.__new__(Envelope)
    env.__dict__.update(
        type=msg_type, source=source, seq=seq, step=step, epoch=epoch, body=body, version=VERSION
    )
    return env

