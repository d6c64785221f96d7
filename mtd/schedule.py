"""The secret mode schedule (the moving target).

The mode is constant over an epoch of N steps (design recommendation 2: N >= 2n) and the mode of epoch
e is a deterministic function of a secret and e, drawn from a CSPRNG (HMAC-SHA-256 keyed by the
secret, as the paper's remark on "a cryptographically secure pseudo random number generator where the
random seed is known both by the defender and the plant"). Default: IID uniform over the l modes.
Alternative: an aperiodic irreducible Markov chain (recommendation 3 still holds when every transition
probability is below 1). Being a function of (secret, e), a standby scheduler with the same secret
computes identical commands.
"""

from __future__ import annotations

import hashlib
import hmac
from dataclasses import dataclass, field

import numpy as np


class ScheduleError(ValueError):
    """Bad schedule parameters (epoch too short, transition matrix not stochastic, ...)."""


def _u64(secret: bytes, label: bytes, epoch: int, counter: int) -> int:
    msg = label + epoch.to_bytes(8, "big", signed=False) + counter.to_bytes(4, "big")
    return int.from_bytes(hmac.new(secret, msg, hashlib.sha256).digest()[:8], "big")


def uniform_index(secret: bytes, epoch: int, n: int, label: bytes = b"mtd/mode/iid") -> int:
    """Unbiased integer in [0, n) from the CSPRNG (rejection sampling on 64-bit draws)."""
    limit = (1 << 64) - ((1 << 64) % n)
    counter = 0
    while True:
        u = _u64(secret, label, epoch, counter)
        if u < limit:
            return u % n
        counter += 1


def uniform_float(secret: bytes, epoch: int, label: bytes) -> float:
    """U[0, 1) with 53 random bits."""
    return (_u64(secret, label, epoch, 0) >> 11) / float(1 << 53)


@dataclass(frozen=True)
class Schedule:
    """Mode of every epoch and step, from a secret.

    Parameters
    ----------
    secret : bytes
        At least 16 bytes; shared by plant, scheduler and defender, never by the attacker.
    n_modes : int
    epoch_length : int
        N; must be >= 2 * state_dim unless ``allow_short_epochs``.
    state_dim : int, optional
        n, to enforce recommendation 2.
    transition : (l, l) array_like, optional
        Markov chain transition matrix (rows sum to 1); None for IID uniform.
    """

    secret: bytes
    n_modes: int
    epoch_length: int
    state_dim: int | None = None
    transition: np.ndarray | None = None
    allow_short_epochs: bool = False
    _cache: dict[int, int] = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not isinstance(self.secret, (bytes, bytearray)) or len(self.secret) < 16:
            raise ScheduleError("secret must be at least 16 bytes")
        if self.n_modes < 1:
            raise ScheduleError("n_modes must be >= 1")
        if self.epoch_length < 1:
            raise ScheduleError("epoch_length must be >= 1")
        if self.state_dim is not None and self.epoch_length < 2 * self.state_dim and not self.allow_short_epochs:
            raise ScheduleError(f"epoch_length N = {self.epoch_length} < 2n = {2 * self.state_dim} breaks design "
                                "recommendation 2; pass allow_short_epochs=True to override explicitly")
        if self.transition is not None:
            P = np.array(self.transition, dtype=float)
            if P.shape != (self.n_modes, self.n_modes) or np.any(P < 0) or not np.allclose(P.sum(axis=1), 1.0):
                raise ScheduleError(f"transition must be a ({self.n_modes}, {self.n_modes}) row-stochastic matrix")
            P.setflags(write=False)
            object.__setattr__(self, "transition", P)

    @property
    def kind(self) -> str:
        return "iid" if self.transition is None else "markov"

    def epoch_of(self, step: int) -> int:
        return step // self.epoch_length

    def epoch_start(self, epoch: int) -> int:
        return epoch * self.epoch_length

    def mode_of_epoch(self, epoch: int) -> int:
        if epoch < 0:
            raise ScheduleError(f"epoch must be >= 0, found {epoch}")
        if self.transition is None:
            return uniform_index(self.secret, epoch, self.n_modes)
        return self._markov(epoch)

    def _markov(self, epoch: int) -> int:
        cache = self._cache
        # Walk the chain from the closest cached epoch; epoch 0 is uniform.
        start = max((e for e in cache if e <= epoch), default=None)
        if start is None:
            cache[0] = uniform_index(self.secret, 0, self.n_modes, b"mtd/mode/markov0")
            start = 0
        mode = cache[start]
        assert self.transition is not None  # _markov is reached only with a transition matrix
        cum = np.cumsum(self.transition, axis=1)
        for e in range(start + 1, epoch + 1):
            u = uniform_float(self.secret, e, b"mtd/mode/markov")
            mode = min(int(np.searchsorted(cum[mode], u, side="right")), self.n_modes - 1)
            if e % 64 == 0:
                cache[e] = mode
        cache[epoch] = mode
        return mode

    def mode_at(self, step: int) -> int:
        return self.mode_of_epoch(self.epoch_of(step))

    def modes(self, steps: int, start: int = 0) -> np.ndarray:
        """Mode index of each step in [start, start + steps)."""
        out = np.empty(steps, dtype=int)
        for i in range(steps):
            out[i] = self.mode_at(start + i)
        return out

    def no_fixed_guess_has_positive_probability(self) -> tuple[bool, str]:
        """Design recommendation 3 for this schedule, with its evidence."""
        if self.n_modes < 2:
            return False, "only one mode: the attacker's guess is always right"
        if self.transition is None:
            return True, f"IID uniform over {self.n_modes} modes: any fixed guess is right w.p. 1/{self.n_modes} per epoch"
        pmax = float(np.max(self.transition))
        if pmax < 1.0:
            return True, f"Markov chain with largest transition probability {pmax:.3g} < 1"
        return False, "a transition has probability 1: some guess sequences are right with positive probability"
