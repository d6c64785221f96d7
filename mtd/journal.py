"""Fusion's rolling ledger journal: which sensors updated at each recent step, and replay on correction.

The cross-covariance ledger (``mtd.filters.CrossCovarianceLedger``) depends only on the modes and on
which sensors updated their filter at each step (the ``updated`` mask), never on data. When fusion
processes step k without sensor s's estimate it must still guess whether s updated (default: yes, the
message was lost or late); the sensor later tells the truth, in the ``updated`` flag of a late estimate
or in the ``skipped`` ranges every estimate carries. If the guess was wrong, the journal restores the
ledger from the nearest snapshot at or before the first wrong step and replays the recorded steps with
the corrected masks (a few hundred microseconds per step). A correction for a step older than the
journal's horizon cannot be replayed: the sensor is then reported as unsynced and must not be fused.

The blocks of the ledger between two sensors depend only on those two sensors' masks (A and K C are
block diagonal), so a wrong guess about an absent sensor never changes the covariance used to fuse the
others; only its own rows must be right again before it is fused, which is what the replay ensures.
"""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np

from mtd.filters import CrossCovarianceLedger

__all__ = ["LedgerJournal"]


class LedgerJournal:
    """Recent (step, mode, prev_mode, updated mask) of the ledger with periodic snapshots.

    Call ``record(k, mode, prev, mask)`` just before the ledger steps to k (the snapshot taken then is
    the state *before* step k), ``correct(j, s, updated)`` when a sensor reports what it did at j, and
    ``replay()`` before the next step; ``replay`` returns the number of steps replayed.
    """

    def __init__(self, ledger: CrossCovarianceLedger, m: int, *, horizon: int = 1024, snapshot_every: int = 32):
        if horizon < snapshot_every or snapshot_every < 1:
            raise ValueError(f"need horizon >= snapshot_every >= 1, got {horizon}, {snapshot_every}")
        self.ledger = ledger
        self.m = m
        self.horizon = horizon
        self.snapshot_every = snapshot_every
        self.entries: deque[tuple[int, int, int | None, np.ndarray]] = deque()
        #: step -> sensors whose ledger blocks were reset just before that step (replayed with it)
        self.resets: dict[int, tuple[int, ...]] = {}
        self.snapshots: dict[int, dict[str, Any]] = {}
        self.dirty_from: int | None = None
        self.replays = 0

    @property
    def oldest(self) -> int | None:
        """Oldest step whose mask can still be corrected."""
        return self.entries[0][0] if self.entries else None

    def record(self, k: int, mode: int, prev_mode: int | None, mask: np.ndarray,
               resets: tuple[int, ...] = ()) -> None:
        """``resets``: sensors whose blocks the caller resets after this call, before the ledger steps
        (the snapshot is the state before them; a replay resets them again at k)."""
        if self.entries and k != self.entries[-1][0] + 1:
            raise ValueError(f"journal steps must be consecutive: {self.entries[-1][0]} then {k}")
        if not self.snapshots or k % self.snapshot_every == 0:
            self.snapshots[k] = self.ledger.state()
        self.entries.append((k, mode, prev_mode, np.array(mask, dtype=bool)))
        if resets:
            self.resets[k] = tuple(int(s) for s in resets)
        # Keep at least `horizon` steps, starting at a snapshot (a replay starts from one).
        base = max((s for s in self.snapshots if s <= k - self.horizon + 1), default=None)
        if base is not None:
            for s in [s for s in self.snapshots if s < base]:
                del self.snapshots[s]
            while self.entries[0][0] < base:
                self.entries.popleft()
            for j in [j for j in self.resets if j < base]:
                del self.resets[j]

    def mask(self, j: int) -> np.ndarray | None:
        oldest = self.oldest
        if oldest is None or not oldest <= j <= self.entries[-1][0]:
            return None
        return self.entries[j - oldest][3]

    def correct(self, j: int, s: int, updated: bool) -> str:
        """Set sensor s's mask at step j: ``"same"``, ``"changed"``, ``"future"`` or ``"too_old"``."""
        if not self.entries or j > self.entries[-1][0]:
            return "future"
        mask = self.mask(j)
        if mask is None:
            return "too_old"
        if bool(mask[s]) == bool(updated):
            return "same"
        mask[s] = bool(updated)
        self.dirty_from = j if self.dirty_from is None else min(self.dirty_from, j)
        return "changed"

    def replay(self) -> int:
        """Rebuild the ledger's posterior of the last recorded step with the corrected masks."""
        if self.dirty_from is None or not self.entries:
            self.dirty_from = None
            return 0
        start = max(s for s in self.snapshots if s <= self.dirty_from)
        self.ledger.restore(self.snapshots[start])
        count = 0
        for k, mode, prev, mask in self.entries:
            if k < start:
                continue
            if k > start and k % self.snapshot_every == 0:
                self.snapshots[k] = self.ledger.state()
            if k in self.resets:
                self.ledger.reset_blocks(self.resets[k])
            self.ledger.step(mode, prev, mask)
            count += 1
        self.dirty_from = None
        self.replays += 1
        return count

    # ---- checkpoint --------------------------------------------------------------------------------

    def state(self) -> dict[str, Any]:
        """Plain data for a checkpoint: the entries and only the oldest snapshot (the others are rebuilt)."""
        if not self.entries:
            return {"entries": [], "base": None, "base_k": None}
        base_k = min(self.snapshots)
        ks = np.array([e[0] for e in self.entries], dtype=np.int64)
        modes = np.array([e[1] for e in self.entries], dtype=np.int64)
        prevs = np.array([-1 if e[2] is None else e[2] for e in self.entries], dtype=np.int64)
        masks = np.array([e[3] for e in self.entries], dtype=bool).reshape(len(self.entries), self.m)
        return {"k": ks, "mode": modes, "prev": prevs, "mask": masks, "base": self.snapshots[base_k],
                "base_k": base_k, "dirty_from": self.dirty_from,
                "resets": [[int(j), *map(int, ss)] for j, ss in sorted(self.resets.items())]}

    def restore(self, state: dict[str, Any], ledger_now: dict[str, Any]) -> None:
        """Restore from ``state()``; ``ledger_now`` is the ledger state of the same checkpoint. The
        in-between snapshots are rebuilt by replaying on the journal's ledger, which ends in
        ``ledger_now`` again."""
        self.entries.clear()
        self.snapshots.clear()
        self.resets = {int(r[0]): tuple(int(x) for x in r[1:]) for r in state.get("resets", [])}
        self.dirty_from = None
        if state.get("base_k") is None:
            self.ledger.restore(ledger_now)
            return
        for k, mode, prev, mask in zip(state["k"], state["mode"], state["prev"], state["mask"], strict=True):
            self.entries.append((int(k), int(mode), None if int(prev) < 0 else int(prev), np.array(mask, bool)))
        base_k = int(state["base_k"])
        self.snapshots[base_k] = state["base"]
        self.dirty_from = base_k
        self.replay()   # with the masks as corrected so far: ends in the checkpoint's ledger or a fixed one
        self.replays -= 1
