"""Replay windows and rejection counters of a receiver (call them only with what decode accepted)."""

from __future__ import annotations

import hashlib
import threading
from collections import Counter, deque
from dataclasses import dataclass, field

from .envelope import DUPLICATE_WINDOW, Envelope, WireError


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
