"""Attack policies ("Attacker Information"): each a function of the attacker's information only.

I^a_k = {Gamma, D d^a_{0:k-1}, f({(A_k, C_k)})}: the attacker knows the modes, the noise statistics,
the mode distribution, the switching instants and its own past injections; never the true outputs,
the inputs or the schedule. This is made structural: an additive policy is built from a
:class:`PublicKnowledge` (no secret, no readings) and exposes only ``injection(k)``; the
:class:`Attacker` wrapper adds it to the reading without ever handing the reading to the policy.
The oracle receives the true mode sequence explicitly (the leaked-secret case), and replay is the
one policy that records its own compromised sensors' readings (it replaces rather than adds).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Protocol

import numpy as np

from .model import Model


@dataclass(frozen=True, eq=False)
class PublicKnowledge:
    """What any attacker knows: Gamma, noise statistics, prior, epoch length, mode distribution."""

    A: np.ndarray
    C: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    P0: np.ndarray
    epoch_length: int
    mode_probabilities: np.ndarray

    @classmethod
    def of(cls, model: Model, mode_probabilities: np.ndarray | None = None) -> PublicKnowledge:
        p = np.full(model.n_modes, 1.0 / model.n_modes) if mode_probabilities is None else mode_probabilities
        return cls(model.A, model.C, model.Q, model.R, model.P0, model.epoch_length, np.asarray(p))


class AdditivePolicy(Protocol):
    sensors: tuple[int, ...]

    def injection(self, k: int) -> np.ndarray:
        """D d^a_k restricted to ``sensors``, shape (len(sensors),)."""
        ...


def attack_scale(pub: PublicKnowledge, sensors: tuple[int, ...], mode: int, direction: np.ndarray,
                 kappa: float) -> np.ndarray:
    """x0* = alpha * direction with RMS_s (d_0^s / sigma_s) = kappa, sigma_s^2 = C^s P0 C^sT + R_ss.

    Computed with the attacker's own mode at the attack's start.
    """
    C = pub.C[mode][list(sensors)]
    sigma = np.sqrt(np.einsum("si,ij,sj->s", C, pub.P0, C) + np.diag(pub.R)[list(sensors)])
    ratio = (C @ direction) / sigma
    rms = float(np.sqrt(np.mean(ratio ** 2)))
    if rms == 0.0:
        raise ValueError("attack direction is invisible to the attacked sensors")
    return direction * (kappa / rms)


class ModeSequenceAttack:
    """Theorem "MTImage" attack: D^s d_k = C^s(l_k) prod_{j<k} A(l_j) x0* along a mode sequence l_k.

    The sequence comes from ``mode_source(epoch)``: a guess (new uniform guess each epoch, from the
    attacker's own RNG) or, for the oracle, the true schedule handed over explicitly.
    """

    def __init__(self, pub: PublicKnowledge, sensors: tuple[int, ...], mode_source: Callable[[int], int], *,
                 kappa: float = 2.0, start: int = 0, rng: np.random.Generator):
        self.pub, self.sensors, self.start = pub, tuple(sensors), start
        self._mode_source = mode_source
        n = pub.A.shape[1]
        u = rng.standard_normal(n)
        u /= np.linalg.norm(u)
        self._mode = mode_source(start // pub.epoch_length)
        self._epoch = start // pub.epoch_length
        self.x_star = attack_scale(pub, self.sensors, self._mode, u, kappa)
        self.x0_star = self.x_star.copy()
        self._k = start
        self.guesses: dict[int, int] = {self._epoch: self._mode}

    def injection(self, k: int) -> np.ndarray:
        """d_k for step k >= the last step asked. A later step (an attacker that was down and missed
        readings) advances the sequence through the steps in between, as if each had been asked, so
        the attack after a gap is the one the policy would have run without it."""
        if k < self.start:
            return np.zeros(len(self.sensors))
        if k < self._k:
            raise ValueError(f"injection cannot go back in time (asked for {k} after {self._k})")
        while self._k < k:
            # x*_{j+1} = A(l_j) x*_j
            self.x_star = self.pub.A[self._mode] @ self.x_star
            self._k += 1
            epoch = self._k // self.pub.epoch_length
            if epoch != self._epoch:
                self._epoch = epoch
                self._mode = self._mode_source(epoch)
                self.guesses[epoch] = self._mode
        # d_k = C^K(l_k) x*_k
        return self.pub.C[self._mode][list(self.sensors)] @ self.x_star


def guess_attack(pub: PublicKnowledge, sensors, *, kappa: float = 2.0, start: int = 0,
                 rng: np.random.Generator) -> ModeSequenceAttack:
    """The guessing attacker: each epoch's mode drawn from the public mode distribution."""
    guess_rng = np.random.default_rng(rng.integers(2 ** 63))
    p = pub.mode_probabilities
    return ModeSequenceAttack(pub, sensors, lambda e: int(guess_rng.choice(len(p), p=p)),
                              kappa=kappa, start=start, rng=rng)


def oracle_attack(pub: PublicKnowledge, sensors, leaked_schedule: Callable[[int], int], *,
                  kappa: float = 2.0, start: int = 0, rng: np.random.Generator) -> ModeSequenceAttack:
    """The leaked-secret attacker: the true mode of each epoch, handed over explicitly."""
    return ModeSequenceAttack(pub, sensors, leaked_schedule, kappa=kappa, start=start, rng=rng)


def _sigma0(pub: PublicKnowledge, sensors: tuple[int, ...], mode: int = 0) -> np.ndarray:
    C = pub.C[mode][list(sensors)]
    return np.sqrt(np.einsum("si,ij,sj->s", C, pub.P0, C) + np.diag(pub.R)[list(sensors)])


class BiasAttack:
    """Constant bias of ``kappa`` initial innovation standard deviations on each attacked sensor."""

    def __init__(self, pub: PublicKnowledge, sensors, *, kappa: float = 2.0, start: int = 0):
        self.sensors, self.start = tuple(sensors), start
        self.d = kappa * _sigma0(pub, self.sensors)

    def injection(self, k: int) -> np.ndarray:
        return self.d.copy() if k >= self.start else np.zeros(len(self.sensors))


class RampAttack:
    """Bias growing by ``kappa`` initial innovation standard deviations per ``period`` steps."""

    def __init__(self, pub: PublicKnowledge, sensors, *, kappa: float = 2.0, start: int = 0, period: int = 10):
        self.sensors, self.start = tuple(sensors), start
        self.slope = kappa * _sigma0(pub, self.sensors) / period

    def injection(self, k: int) -> np.ndarray:
        return self.slope * max(0, k - self.start)


class ReplayAttack:
    """Records its own compromised sensors' readings for ``record`` steps before ``start``, then
    replays them in a loop instead of the live readings (a replacement, not an additive attack)."""

    def __init__(self, sensors, *, start: int, record: int = 30):
        if record < 1 or start < record:
            raise ValueError("replay needs 1 <= record <= start")
        self.sensors, self.start, self.record = tuple(sensors), start, record
        self._tape: list[np.ndarray] = []

    def replace(self, k: int, readings: np.ndarray) -> np.ndarray:
        if k < self.start:
            if k >= self.start - self.record:
                self._tape.append(np.array(readings, dtype=float))
            return readings
        return self._tape[(k - self.start) % len(self._tape)]


class Attacker:
    """Sits on the compromised sensors' transducer streams and applies one policy.

    For an additive policy the reading never reaches the policy: y~ = y + policy.injection(k).
    """

    def __init__(self, policy):
        self.policy = policy
        self.sensors = tuple(policy.sensors)

    def tamper(self, k: int, readings: np.ndarray) -> np.ndarray:
        """Tampered readings of the compromised sensors (shape (len(sensors),))."""
        if isinstance(self.policy, ReplayAttack):
            return self.policy.replace(k, readings)
        return np.asarray(readings, dtype=float) + self.policy.injection(k)


POLICIES = ("guess", "oracle", "bias", "ramp", "replay", "fdi")


def make_policy(name: str, model: Model, sensors, *, kappa: float = 2.0, start: int = 0,
                rng: np.random.Generator, leaked_schedule: Callable[[int], int] | None = None,
                record: int = 30, belief=None):
    pub = PublicKnowledge.of(model)
    if name == "fdi":   # stealthy a = H(j') c for a believed mode j' (mtd/fdi.py)
        from .fdi import FdiAttack
        return FdiAttack(pub, sensors, belief=belief, kappa=kappa, start=start, rng=rng)
    if name == "guess":
        return guess_attack(pub, sensors, kappa=kappa, start=start, rng=rng)
    if name == "oracle":
        if leaked_schedule is None:
            raise ValueError("the oracle policy needs the leaked schedule")
        return oracle_attack(pub, sensors, leaked_schedule, kappa=kappa, start=start, rng=rng)
    if name == "bias":
        return BiasAttack(pub, sensors, kappa=kappa, start=start)
    if name == "ramp":
        return RampAttack(pub, sensors, kappa=kappa, start=start)
    if name == "replay":
        return ReplayAttack(sensors, start=start, record=record)
    raise ValueError(f"unknown attack policy {name!r}; choose from {POLICIES}")
