"""An opt-in memo of pure computations that many simulated runs repeat (the deterministic simulator).

Many runs of one model on one mode schedule compute the same covariance recursions: the
deterministic simulator's seeds all start from the prior on the same schedule, and inside one seed
the checker's reference repeats fusion's ledger and gains and the sensors' Kalman gains. Those
numbers depend only on the model, the modes, the update mask or fused set and the covariance they
start from, never on data, so they are equal until a seed's faults change a mask. And one sealed
message is opened by every receiver of its stream (the plant's input by both sensor hosts and
fusion), then again by the checker, each time with the same key bytes.

Inside ``with Memo():`` these pure functions look their result up by everything it depends on and
compute it only on a miss: :meth:`CrossCovarianceLedger.step <mtd.filters.CrossCovarianceLedger.step>`,
:func:`mtd.filters.central_gain`, :func:`mtd.filters.local_gain`, :func:`mtd.fusion.gls_gain`,
:func:`mtd.control.lqr_gains`, :func:`mtd.seal.open_sealed` and
:func:`mtd.wire.estimates.parse_estimates` (by the body object, which its entry holds). Keys hold

- model constants (the :class:`mtd.model.Model` and :class:`mtd.filters.ReducedModel` objects) by
  identity: they are frozen, and a key holds them, so an id is never reused while its entry lives;
- modes, update masks, sensor sets and scalars by value;
- covariances and other arrays by value: shape, dtype and bytes (a restored checkpoint's copy hits
  as well; equal bytes in, equal bytes out);
- for a message: its bytes and the bytes of every key the receiver holds for the stream, with the
  expected type, shapes and size limit. A forged copy is other bytes, and a receiver without the
  key has other key bytes: both miss, and are verified (and refused) as ever. A refusal raises and
  is not stored.

So a hit returns exactly what the computation would return, bit for bit. Results are shared between
callers, so their arrays are made read-only (code that wrote into a shared covariance would raise
instead of changing another run's numbers); an opened message's body is shared as it is (its arrays
are read-only already, and no receiver writes into a body). Least recently used entries are dropped
past ``max_entries``.

Outside a ``with`` block (the default, and what the services run) every function computes as
before; the only cost is one context-variable lookup per call. The services would gain nothing from
it: one fusion process never sees the same covariance twice, nor opens one message twice.
"""

from __future__ import annotations

from collections.abc import Callable, Hashable
from contextvars import ContextVar, Token
from typing import Any, Self, TypeVar

import numpy as np

__all__ = ["Memo", "active", "array_key"]

T = TypeVar("T")

_ACTIVE: ContextVar[Memo | None] = ContextVar("mtd_memo", default=None)
_MISSING: Any = object()


def active() -> Memo | None:
    """The memo of the innermost enclosing ``with Memo()`` block, or None (compute everything)."""
    return _ACTIVE.get()


def array_key(a: np.ndarray | None) -> Hashable:
    """An array as a dictionary key, by value: ``(shape, dtype, bytes)`` (None stays None)."""
    if a is None:
        return None
    return a.shape, a.dtype.str, a.tobytes()


def _freeze(value: Any) -> None:
    """Make every array reachable through tuples and dataclass fields of ``value`` read-only."""
    if isinstance(value, np.ndarray):
        value.flags.writeable = False
    elif isinstance(value, tuple):
        for v in value:
            _freeze(v)
    else:
        names = getattr(type(value), "__dataclass_fields__", None)     # a dataclass instance's fields
        for name in names or ():
            _freeze(getattr(value, name, None))


class Memo:
    """Least-recently-used memo of pure computations, keyed by everything they depend on.

    Parameters
    ----------
    max_entries : int
        Entries kept (each holds its key's covariance or message bytes and the result: a few kB for
        the simulator's 4-state model).

    Use as a context manager (``with memo:``); the block may be entered again later, with the
    entries kept. ``hits`` and ``misses`` count lookups.
    """

    def __init__(self, max_entries: int = 4096) -> None:
        if max_entries < 1:
            raise ValueError(f"max_entries must be >= 1, got {max_entries}")
        self.max_entries = max_entries
        self._entries: dict[Hashable, Any] = {}
        self._tokens: list[Token[Memo | None]] = []
        self.hits = 0
        self.misses = 0

    def __len__(self) -> int:
        return len(self._entries)

    def __enter__(self) -> Self:
        self._tokens.append(_ACTIVE.set(self))
        return self

    def __exit__(self, *exc: object) -> None:
        _ACTIVE.reset(self._tokens.pop())

    def get(self, key: Hashable, compute: Callable[[], T], *, freeze: bool = True) -> T:
        """The value stored under ``key``, else ``compute()`` (with ``freeze``, its arrays made
        read-only), stored.

        ``compute`` must be a pure function of what ``key`` names; an exception it raises is passed
        on and nothing is stored."""
        entries = self._entries
        value: T = entries.pop(key, _MISSING)
        if value is not _MISSING:
            self.hits += 1
            entries[key] = value          # now the most recently used
            return value
        self.misses += 1
        value = compute()
        if freeze:
            _freeze(value)
        entries[key] = value
        if len(entries) > self.max_entries:
            del entries[next(iter(entries))]
        return value
