"""The body of a sensor host's estimates message: one fixed-size body per host and step.

A sensor process is the trust unit (DESIGN section 4, amended): host ``h`` publishes, for step k,
one message on ``sensor/<h>/estimates`` that carries an entry for each of the sensors it owns, in the
order of its key grant (:attr:`mtd.keys.Grant.sensors`). With ``n`` the host's sensor count and
``r`` the largest reduced dimension among them, every field is an array of a shape fixed by the host
(``n``, ``r``), so the body's size never moves with the data, the mode or which sensors skipped:

============  ==========  =========================================================================
field         shape       what entry j says about sensor ``ids[j]`` at step k
============  ==========  =========================================================================
``ids``       (n,) i8     the sensor of the entry
``present``   (n,) bool   the entry carries sensor ``ids[j]``'s step k (False: not in this message,
                          e.g. its filter restarted, or it finished k after this message went out)
``updated``   (n,) bool   the filter took the reading (False: the reading was lost, predict only)
``zeta``      (n, r) f8   zeta_hat_{k,s}, its first ``dim_s`` entries; the rest are zero
``z``         (n,) f8     normalized residue (0 when not updated)
``y``         (n,) f8     the reading the filter took (0 when not updated)
``since``     (n,) i8     the step from which the filter has run from the prior (0 normally)
``skipped``   (n, B) u1   bit i (little-endian bit order) set: step ``k - H + i`` was skipped,
                          i = 0..H (``H`` = :data:`SKIP_HORIZON`, ``B = ceil((H + 1) / 8)``)
``skip_from`` (n,) i8     first step of the earliest skip range reported (-1: none); below
                          ``k - H`` when that range reaches back beyond the bitmap
============  ==========  =========================================================================

The skip report says what the per-sensor ``skipped`` list of ranges said before (the ranges that end
at ``k - H`` or later, the first one's start unclipped), in a fixed size.

:func:`estimates_body` builds the body (the sensor host), :func:`parse_estimates` checks it and
returns its entries (fusion, after the envelope is authenticated and opened). An entry that names a
sensor the host does not own, or names one twice, is returned as refused, not as an entry; any
other defect refuses the whole message (:class:`mtd.wire.WireError`, reasons ``field``/``shape``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..memo import active
from .envelope import WireError

__all__ = ["SKIP_HORIZON", "SKIP_BITS", "SKIP_BYTES", "HostLayout", "Entry", "estimates_body", "parse_estimates"]

#: Steps back (before the message's step) that each entry's skip report covers. Fusion keeps at least
#: this much ledger history (mtd/journal.py) to replay from.
SKIP_HORIZON = 512
SKIP_BITS = SKIP_HORIZON + 1
SKIP_BYTES = (SKIP_BITS + 7) // 8

_FIELDS = {"ids": "<i8", "present": "|b1", "updated": "|b1", "zeta": "<f8", "z": "<f8", "y": "<f8",
           "since": "<i8", "skipped": "|u1", "skip_from": "<i8"}


@dataclass(frozen=True)
class HostLayout:
    """What fixes the body of one host: the sensors it owns (entry order) and their reduced dimensions.

    Parameters
    ----------
    ids : tuple of int
        The sensors the host owns, in entry order (its key grant's ``sensors``).
    dims : tuple of int
        ``dims[j]``: the reduced dimension of sensor ``ids[j]`` (>= 1).
    """

    ids: tuple[int, ...]
    dims: tuple[int, ...]

    def __post_init__(self) -> None:
        if not self.ids or len(self.ids) != len(self.dims) or len(set(self.ids)) != len(self.ids):
            raise ValueError(f"a host layout needs distinct sensors and one dimension each, got {self.ids}, {self.dims}")
        if min(self.dims) < 1:
            raise ValueError(f"reduced dimensions must be >= 1, got {self.dims}")

    @property
    def width(self) -> int:
        """``r``: the width of ``zeta`` (the largest dimension among the host's sensors)."""
        return max(self.dims)

    def shapes(self) -> dict[str, tuple[int, ...]]:
        """The shape of every field, for :func:`mtd.wire.decode`'s ``shapes``."""
        n = len(self.ids)
        return {"ids": (n,), "present": (n,), "updated": (n,), "zeta": (n, self.width), "z": (n,), "y": (n,),
                "since": (n,), "skipped": (n, SKIP_BYTES), "skip_from": (n,)}


@dataclass(frozen=True)
class Entry:
    """One sensor's estimate of step k, as fusion uses it."""

    sensor: int
    zeta: np.ndarray
    z: float
    y: float
    updated: bool
    since: int
    skipped: list[tuple[int, int]]


def _bits(k: int, ranges: Sequence[Sequence[int]]) -> tuple[np.ndarray, int]:
    """The packed bitmap of steps ``k - H .. k`` covered by ``ranges``, and the first range's start."""
    bits = np.zeros(SKIP_BITS, dtype=bool)
    base = k - SKIP_HORIZON
    for a, b in ranges:
        lo, hi = max(int(a), base), min(int(b), k)
        if lo <= hi:
            bits[lo - base:hi - base + 1] = True
    first = min((int(a) for a, b in ranges if int(b) >= base), default=-1)
    return np.packbits(bits, bitorder="little"), first


def estimates_body(layout: HostLayout, k: int, entries: Mapping[int, Mapping[str, Any]]) -> dict[str, Any]:
    """The body of host ``layout``'s message for step ``k``.

    Parameters
    ----------
    layout : HostLayout
        The sending host.
    k : int
        The step (the envelope's).
    entries : Mapping[int, Mapping]
        Sensor -> its estimate of step k: ``zeta`` (dim,), ``z``, ``y``, ``updated``, ``since`` and
        ``skipped`` (sorted ``[first, last]`` ranges, as :meth:`mtd.nodes.protocol.SkipRanges.report`
        gives them). Sensors of the host that are not in ``entries`` are sent as not present.

    Raises
    ------
    ValueError
        If an entry is for a sensor the host does not own or its ``zeta`` has the wrong length.
    """
    n, r = len(layout.ids), layout.width
    body = {"ids": np.asarray(layout.ids, dtype=np.int64), "present": np.zeros(n, dtype=bool),
            "updated": np.zeros(n, dtype=bool), "zeta": np.zeros((n, r)), "z": np.zeros(n), "y": np.zeros(n),
            "since": np.zeros(n, dtype=np.int64), "skipped": np.zeros((n, SKIP_BYTES), dtype=np.uint8),
            "skip_from": np.full(n, -1, dtype=np.int64)}
    row = {s: j for j, s in enumerate(layout.ids)}
    for s, e in entries.items():
        j = row.get(s)
        if j is None:
            raise ValueError(f"sensor {s} is not one of the host's {layout.ids}")
        zeta = np.asarray(e["zeta"], dtype=float)
        if zeta.shape != (layout.dims[j],):
            raise ValueError(f"sensor {s}: zeta has shape {zeta.shape}, expected ({layout.dims[j]},)")
        body["present"][j] = True
        body["updated"][j] = bool(e["updated"])
        body["zeta"][j, :layout.dims[j]] = zeta
        body["z"][j], body["y"][j], body["since"][j] = float(e["z"]), float(e["y"]), int(e["since"])
        ranges = e.get("skipped") or ()
        if ranges:
            body["skipped"][j], body["skip_from"][j] = _bits(k, ranges)
    return body


def _ranges(k: int, packed: np.ndarray, first: int, s: int) -> list[tuple[int, int]]:
    """The skip ranges of one entry from its bitmap and ``skip_from`` (checked)."""
    bits = np.unpackbits(packed, bitorder="little")
    if bits[SKIP_BITS:].any():
        raise WireError("field", f"sensor {s}: skipped bitmap has bits past step k")
    base = k - SKIP_HORIZON
    steps = np.flatnonzero(bits[:SKIP_BITS]) + base
    if steps.size == 0:
        if first != -1:
            raise WireError("field", f"sensor {s}: skip_from {first} without skipped steps")
        return []
    if steps[0] < 0:
        raise WireError("field", f"sensor {s}: skipped bitmap has steps before 0")
    # Runs of consecutive steps: a new run starts where the gap to the previous step is > 1.
    starts = np.flatnonzero(np.diff(steps) > 1) + 1
    edges = zip(np.r_[0, starts], np.r_[starts - 1, steps.size - 1], strict=True)
    out = [(int(steps[a]), int(steps[b])) for a, b in edges]
    # The earliest range's start: the bitmap's unless the range reaches back beyond it.
    if first < 0 or first > out[0][0] or (first < out[0][0] and out[0][0] != base):
        raise WireError("field", f"sensor {s}: skip_from {first} does not start the first range {out[0]}")
    out[0] = (first, out[0][1])
    return out


def parse_estimates(body: Mapping[str, Any], k: int, layout: HostLayout) -> tuple[list[Entry], list[tuple[int, str]]]:
    """The entries of host ``layout``'s opened body for step ``k``, and the refused ones.

    Returns
    -------
    entries : list of Entry
        The present entries for sensors the host owns, each once.
    refused : list of (int, str)
        ``(sensor, why)`` of entries that name a sensor the host does not own (``"not_owned"``) or one
        already named in this message (``"repeated"``); the caller audits them.

    Raises
    ------
    WireError
        ``field`` or ``shape`` for a missing, extra, mistyped or misshapen field, a non-zero pad of
        ``zeta``, a negative ``since``, or an inconsistent skip report.

    Inside a :class:`mtd.memo.Memo` block (the deterministic simulator, where one opened message is
    one object for fusion and the checker) a body parsed before for the same step and layout is not
    parsed again: the entry holds the body, so the body's id cannot name another object meanwhile.
    """
    memo = active()
    if memo is None:
        return _parse_estimates(body, k, layout)
    held, (entries, refused) = memo.get(("estimates", id(body), k, layout),
                                        lambda: (body, _parse_estimates(body, k, layout)), freeze=False)
    if held is not body:       # cannot happen while the entry holds it; computed, to be certain
        return _parse_estimates(body, k, layout)
    return list(entries), list(refused)


def _parse_estimates(body: Mapping[str, Any], k: int,
                     layout: HostLayout) -> tuple[list[Entry], list[tuple[int, str]]]:
    shapes = layout.shapes()
    if set(body) != set(shapes):
        raise WireError("field", f"estimates body fields {sorted(body)}, expected {sorted(shapes)}")
    for name, dtype in _FIELDS.items():
        a = body[name]
        if not isinstance(a, np.ndarray) or a.dtype.str != dtype:
            raise WireError("field", f"estimates body field {name!r} must be an array of {dtype}")
        if a.shape != shapes[name]:
            raise WireError("shape", f"estimates body field {name!r}: expected shape {shapes[name]} but found {a.shape}")
    owned = {s: j for j, s in enumerate(layout.ids)}
    ids, present, updated = body["ids"].tolist(), body["present"].tolist(), body["updated"].tolist()
    zeta, z, y, since = body["zeta"], body["z"].tolist(), body["y"].tolist(), body["since"].tolist()
    skipped, skip_from = body["skipped"], body["skip_from"].tolist()
    skip_any = skipped.any(axis=1).tolist()
    entries: list[Entry] = []
    refused: list[tuple[int, str]] = []
    seen: set[int] = set()
    for j, s in enumerate(ids):
        if s not in owned:
            refused.append((s, "not_owned"))
            continue
        if s in seen:
            refused.append((s, "repeated"))
            continue
        seen.add(s)
        if not present[j]:
            continue
        dim = layout.dims[owned[s]]
        if zeta[j, dim:].any():
            raise WireError("field", f"sensor {s}: zeta is padded with non-zeros beyond its {dim} entries")
        if since[j] < 0:
            raise WireError("field", f"sensor {s}: since must be >= 0")
        if skip_any[j] or skip_from[j] != -1:
            ranges = _ranges(k, skipped[j], skip_from[j], s)
        else:
            ranges = []
        entries.append(Entry(s, zeta[j, :dim], z[j], y[j], updated[j], since[j], ranges))
    return entries, refused
