"""Attack policies ("Attacker Information"): each a function of the attacker's information only.

I^a_k = {Gamma, D d^a_{0:k-1}, f({(A_k, C_k)})}: the attacker knows the modes, the noise statistics,
the mode distribution, the switching instants and its own past injections; never the true outputs,
the inputs or the schedule. This is made structural: an additive policy is built from a
:class:`PublicKnowledge` (no secret, no readings) and exposes only ``injection(k)``; the
:class:`Attacker` wrapper adds it to the reading without ever handing the reading to the policy.
The oracle receives the true mode sequence explicitly (the leaked-secret case), and replay is the
one policy that records its own compromised sensors' readings (it replaces rather than adds).

The adaptive attacker (the paper's "future work", outside its assumption; docs/adaptive.md) relaxes
"Attacker Information" item 1 for its own sensors only: I^a_k = I^a_k(paper) + {y^K_{0:k}}, the true
readings of the compromised sensors K, nothing else (no input, no other sensor, no schedule). It is a
:class:`ReadingPolicy` (``inject(k, own_readings)``) and the :class:`Attacker` wrapper hands it exactly
the compromised sensors' true readings of step k.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import scipy.linalg as sla

from .linalg import cho, cho_solve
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
    #: prior mean of x_0, input matrices (l, n, p) and the public feedback design u = -L(j) x_hat
    #: ((l, p, n), None without feedback): the model and the control design, not the inputs themselves
    x0: np.ndarray | None = None
    B: np.ndarray | None = None
    feedback_gains: np.ndarray | None = None

    @classmethod
    def of(cls, model: Model, mode_probabilities: np.ndarray | None = None,
           feedback_gains: np.ndarray | None = None) -> PublicKnowledge:
        p = np.full(model.n_modes, 1.0 / model.n_modes) if mode_probabilities is None else mode_probabilities
        return cls(model.A, model.C, model.Q, model.R, model.P0, model.epoch_length, np.asarray(p),
                   model.x0, model.B, feedback_gains)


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

    def __init__(self, pub: PublicKnowledge, sensors: Sequence[int], mode_source: Callable[[int], int], *,
                 kappa: float = 2.0, start: int = 0, rng: np.random.Generator):
        self.pub, self.sensors, self.start = pub, tuple(sensors), start
        self._mode_source = mode_source
        n = int(pub.A.shape[1])
        u = rng.standard_normal(n)
        u = u / np.linalg.norm(u)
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
        result: np.ndarray = self.pub.C[self._mode][list(self.sensors)] @ self.x_star
        return result


def guess_attack(pub: PublicKnowledge, sensors: Sequence[int], *, kappa: float = 2.0, start: int = 0,
                 rng: np.random.Generator) -> ModeSequenceAttack:
    """The guessing attacker: each epoch's mode drawn from the public mode distribution."""
    guess_rng = np.random.default_rng(rng.integers(2 ** 63))
    p = pub.mode_probabilities
    return ModeSequenceAttack(pub, sensors, lambda e: int(guess_rng.choice(len(p), p=p)),
                              kappa=kappa, start=start, rng=rng)


def oracle_attack(pub: PublicKnowledge, sensors: Sequence[int], leaked_schedule: Callable[[int], int], *,
                  kappa: float = 2.0, start: int = 0, rng: np.random.Generator) -> ModeSequenceAttack:
    """The leaked-secret attacker: the true mode of each epoch, handed over explicitly."""
    return ModeSequenceAttack(pub, sensors, leaked_schedule, kappa=kappa, start=start, rng=rng)


def _sigma0(pub: PublicKnowledge, sensors: tuple[int, ...], mode: int = 0) -> np.ndarray:
    C = pub.C[mode][list(sensors)]
    result: np.ndarray = np.sqrt(np.einsum("si,ij,sj->s", C, pub.P0, C) + np.diag(pub.R)[list(sensors)])
    return result


class BiasAttack:
    """Constant bias of ``kappa`` initial innovation standard deviations on each attacked sensor."""

    def __init__(self, pub: PublicKnowledge, sensors: Sequence[int], *, kappa: float = 2.0, start: int = 0):
        self.sensors, self.start = tuple(sensors), start
        self.d = kappa * _sigma0(pub, self.sensors)

    def injection(self, k: int) -> np.ndarray:
        return self.d.copy() if k >= self.start else np.zeros(len(self.sensors))


class RampAttack:
    """Bias growing by ``kappa`` initial innovation standard deviations per ``period`` steps."""

    def __init__(self, pub: PublicKnowledge, sensors: Sequence[int], *, kappa: float = 2.0, start: int = 0,
                 period: int = 10):
        self.sensors, self.start = tuple(sensors), start
        self.slope = kappa * _sigma0(pub, self.sensors) / period

    def injection(self, k: int) -> np.ndarray:
        return self.slope * max(0, k - self.start)


class ReplayAttack:
    """Records its own compromised sensors' readings for ``record`` steps before ``start``, then
    replays them in a loop instead of the live readings (a replacement, not an additive attack)."""

    def __init__(self, sensors: Sequence[int], *, start: int, record: int = 30):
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


INPUT_MODELS = ("closed_loop", "noise")


def _steady_state_posterior_cov(A: np.ndarray, C: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Steady-state a-posteriori covariance of the Kalman filter on (A, C, Q, R) (public data only).

    P^- = DARE(A^T, C^T, Q, R);  P = P^- - P^- C^T (C P^- C^T + R)^-1 C P^-.
    """
    Pm = sla.solve_discrete_are(A.T, C.T, Q, R)
    S = C @ Pm @ C.T + R
    P = Pm - Pm @ C.T @ np.linalg.solve(S, C @ Pm)
    result: np.ndarray = 0.5 * (P + P.T)
    return result


class ModeBank:
    """Multiple-model test over the attacker's own sensors: one Kalman filter per mode.

    Parameters
    ----------
    pub : PublicKnowledge
        The public model. Only ``A, C, Q, R, x0, P0, epoch_length, mode_probabilities`` and, for
        ``input_model="closed_loop"``, ``B`` and ``feedback_gains`` are used.
    sensors : tuple of int
        The compromised sensors K; the bank sees y^K_k only.
    input_model : {"closed_loop", "noise"}
        How the bank treats the secret input u (without feedback u = 0 and both are the same):

        * ``"closed_loop"``: the attacker knows the public feedback design u = -L(j) x_hat but not
          x_hat. With x_hat = x - e, x_{k+1} = (A(j) - B(j) L(j)) x_k + w_k + B(j) L(j) e_k, and e is
          taken as white noise with the steady-state covariance P_e(j) of the centralized Kalman
          filter on all sensors (a lower bound on fusion's error; the attack's own bias on x_hat and
          so on u is not modelled).
        * ``"noise"``: the attacker does not use the control law: x_{k+1} = A(j) x_k + w_k + B(j) u_k
          with u_k white of covariance Sigma_u(j) = L P_x L^T, P_x the stationary closed-loop state
          covariance (it knows how large u is, not its value).

    Notes
    -----
    Epochs (the switching instants k = e N are public): at each epoch start the posterior is reset to
    the public mode distribution (IID modes) and every filter restarts from one common prior, the
    moment-matched mixture of the previous epoch's filters after their own time update (the state is
    continuous across a switch, the mode is not). Within an epoch (section "Attacker Information",
    relaxed; a multiple-model hypothesis test):

        r_j = y^K - C^K(j) x_j^-,  S_j = C^K(j) P_j^- C^K(j)^T + R_KK,
        log p(j | y^K_{eN:k}) = log p_j + sum_t [-1/2 (r_j^T S_j^-1 r_j + log det S_j)] + const.
    """

    def __init__(self, pub: PublicKnowledge, sensors: tuple[int, ...], *, input_model: str = "closed_loop"):
        if input_model not in INPUT_MODELS:
            raise ValueError(f"unknown input model {input_model!r}; choose from {INPUT_MODELS}")
        self.sensors = tuple(int(s) for s in sensors)
        K = list(self.sensors)
        l, n = pub.A.shape[0], pub.A.shape[1]
        self.N = int(pub.epoch_length)
        self.log_prior = np.log(np.asarray(pub.mode_probabilities, dtype=float))
        self.H = pub.C[:, K, :]                       # (l, |K|, n)
        self.R = pub.R[np.ix_(K, K)]
        self.F = np.array(pub.A, dtype=float)
        self.W = np.broadcast_to(pub.Q, (l, n, n)).copy()
        L = pub.feedback_gains
        if L is not None and pub.B is not None:
            for j in range(l):
                BL = pub.B[j] @ L[j]
                Acl = pub.A[j] - BL
                Pe = _steady_state_posterior_cov(pub.A[j], pub.C[j], pub.Q, pub.R)
                # closed loop: x+ = (A - B L) x + w + B L e,  e ~ N(0, P_e)
                W_cl = pub.Q + BL @ Pe @ BL.T
                if input_model == "closed_loop":
                    self.F[j], self.W[j] = Acl, W_cl
                else:
                    # P_x = (A - BL) P_x (A - BL)^T + W_cl;  Sigma_u = L P_x L^T;  W = Q + B Sigma_u B^T
                    Px = sla.solve_discrete_lyapunov(Acl, W_cl)
                    Bu = pub.B[j] @ L[j] @ Px @ L[j].T @ pub.B[j].T
                    self.W[j] = pub.Q + 0.5 * (Bu + Bu.T)
        self.input_model = input_model
        x0 = np.zeros(n) if pub.x0 is None else np.asarray(pub.x0, dtype=float)
        self.x = np.broadcast_to(x0, (l, n)).copy()          # a-posteriori means, one per mode
        self.P = np.broadcast_to(pub.P0, (l, n, n)).copy()
        self.log_post = self.log_prior.copy()
        self._next = 0                                       # next step the bank expects
        self._fresh = True                                   # x, P are the prior of step _next

    @property
    def posterior(self) -> np.ndarray:
        """p(j | own readings of the current epoch), shape (l,)."""
        w = np.exp(self.log_post - self.log_post.max())
        result: np.ndarray = w / w.sum()
        return result

    def _time_update(self) -> None:
        """Predict every filter from step _next - 1 to _next; mix and reset at an epoch start."""
        for j in range(self.F.shape[0]):
            # x_j^- = F_j x_j ;  P_j^- = F_j P_j F_j^T + W_j
            self.x[j] = self.F[j] @ self.x[j]
            P = self.F[j] @ self.P[j] @ self.F[j].T + self.W[j]
            self.P[j] = 0.5 * (P + P.T)
        if self._next % self.N == 0:
            # moment-matched mixture: x = sum p_j x_j ; P = sum p_j (P_j + (x_j - x)(x_j - x)^T)
            p = self.posterior
            xm = p @ self.x
            dx = self.x - xm
            Pm = np.einsum("j,jab->ab", p, self.P) + np.einsum("j,ja,jb->ab", p, dx, dx)
            self.x[:] = xm
            self.P[:] = 0.5 * (Pm + Pm.T)
            self.log_post = self.log_prior.copy()

    def observe(self, k: int, y: np.ndarray) -> np.ndarray:
        """Feed the own sensors' true readings of step k (k >= every step fed before); return the
        posterior over modes. Steps missed in between are predicted through without an update."""
        y = np.asarray(y, dtype=float)
        if y.shape != (len(self.sensors),):
            raise ValueError(f"own readings must have shape ({len(self.sensors)},), found {y.shape}")
        if k < self._next:
            raise ValueError(f"the bank cannot go back in time (asked for {k}, expects {self._next})")
        while self._next < k or not self._fresh:
            if self._fresh:              # a missed step: its prior becomes its posterior
                self._fresh = False
                self._next += 1
            self._time_update()
            self._fresh = True
        for j in range(self.F.shape[0]):
            H = self.H[j]
            S = H @ self.P[j] @ H.T + self.R
            c = cho(0.5 * (S + S.T))
            r = y - H @ self.x[j]
            # K = P^- H^T S^-1 ; x = x^- + K r ; Joseph form for P
            G = cho_solve(c, H @ self.P[j]).T
            self.x[j] = self.x[j] + G @ r
            IKH = np.eye(self.x.shape[1]) - G @ H
            P = IKH @ self.P[j] @ IKH.T + G @ self.R @ G.T
            self.P[j] = 0.5 * (P + P.T)
            # log N(r; 0, S) up to a constant common to all modes
            white = sla.solve_triangular(c, r, lower=True, check_finite=False)
            self.log_post[j] += -0.5 * float(white @ white) - float(np.sum(np.log(np.diag(c))))
        self._fresh = False
        self._next = k + 1
        return self.posterior


class AdaptiveAttack:
    """Learns the mode from its own sensors' true readings, attacks along its most probable mode.

    Theorem "MTImage" attack along the learned sequence: ĵ_k = argmax_j p(j | y^K of this epoch up to
    k), D^K d_k = C^K(ĵ_k) x*_k with x*_{k+1} = A(ĵ_{k+1}) x*_k inside an epoch (the mode learned at
    k+1 is the attacker's best belief of A_k as well, the mode being constant in the epoch) and
    x*_{k+1} = A(ĵ_k) x*_k across a switch. With the true mode at every step this is exactly the
    oracle's injection (same direction draw from ``rng``, same scale).

    Parameters
    ----------
    pub : PublicKnowledge
    sensors : tuple of int
        The compromised sensors K.
    kappa : float
        Scale of x0* (as :func:`attack_scale`, computed with the attacker's mode at the first injection).
    start : int
        First step with an injection (the bank listens from the first reading it is given).
    threshold : float
        The attacker injects in an epoch only from the first step at which max_j p(j) >= threshold
        (and then to the epoch's end); 0 injects always. x*_k keeps evolving while silent.
    input_model : str
        See :class:`ModeBank`.
    rng : numpy.random.Generator
        The attacker's own randomness (the direction of x0*).
    bank : object with ``observe(k, y) -> posterior``, optional
        A different mode learner (tests use a stub that returns the true mode).
    """

    def __init__(self, pub: PublicKnowledge, sensors: Sequence[int], *, kappa: float = 2.0, start: int = 0,
                 threshold: float = 0.0, input_model: str = "closed_loop", rng: np.random.Generator,
                 bank: Any = None):
        if not 0.0 <= threshold <= 1.0:
            raise ValueError(f"threshold must be a probability in [0, 1], found {threshold}")
        self.pub, self.sensors, self.start = pub, tuple(int(s) for s in sensors), start
        self.kappa, self.threshold = kappa, threshold
        n = int(pub.A.shape[1])
        u = rng.standard_normal(n)                   # the same draw as ModeSequenceAttack's
        self._direction: np.ndarray = u / np.linalg.norm(u)
        self.bank = bank if bank is not None else ModeBank(pub, self.sensors, input_model=input_model)
        self.x_star: np.ndarray | None = None
        self._k = -1                                 # step of x_star
        self._mode = -1                              # mode used at step _k
        self._armed_epoch = -1
        #: for evaluation only: per step asked, the mode believed and its posterior probability
        self.believed: dict[int, tuple[int, float]] = {}

    def inject(self, k: int, own_readings: np.ndarray) -> np.ndarray:
        """D^K d_k from the own sensors' true readings of step k, shape (len(sensors),)."""
        post = np.asarray(self.bank.observe(k, own_readings), dtype=float)
        mode = int(np.argmax(post))
        conf = float(post[mode])
        self.believed[k] = (mode, conf)
        if k < self.start:
            return np.zeros(len(self.sensors))
        A, N = self.pub.A, self.pub.epoch_length
        if self.x_star is None:
            self.x_star = attack_scale(self.pub, self.sensors, mode, self._direction, self.kappa)
            self.x0_star = self.x_star.copy()
        else:
            while self._k < k:
                # x*_{t+1} = A(mode believed for step t) x*_t: inside the epoch of k, the current belief
                self.x_star = A[mode if self._k // N == k // N else self._mode] @ self.x_star
                self._k += 1
        self._k, self._mode = k, mode
        epoch = k // N
        if conf >= self.threshold:
            self._armed_epoch = max(self._armed_epoch, epoch)
        if self._armed_epoch != epoch:
            return np.zeros(len(self.sensors))
        # d_k = C^K(ĵ_k) x*_k
        result: np.ndarray = self.pub.C[mode][list(self.sensors)] @ self.x_star
        return result


class Attacker:
    """Sits on the compromised sensors' transducer streams and applies one policy.

    For an additive policy the reading never reaches the policy: y~ = y + policy.injection(k). The
    adaptive policy receives a copy of the compromised sensors' true readings of step k (the only
    readings this wrapper ever holds) and returns its injection: y~ = y + policy.inject(k, y).
    """

    def __init__(self, policy: Any) -> None:  # any of the policies above (they share no base class)
        self.policy = policy
        self.sensors = tuple(policy.sensors)

    def tamper(self, k: int, readings: np.ndarray) -> np.ndarray:
        """Tampered readings of the compromised sensors (shape (len(sensors),))."""
        readings = np.asarray(readings, dtype=float)
        if readings.shape != (len(self.sensors),):
            raise ValueError(f"readings of the compromised sensors must have shape ({len(self.sensors)},), "
                             f"found {readings.shape}")
        if isinstance(self.policy, ReplayAttack):
            return self.policy.replace(k, readings)
        if isinstance(self.policy, AdaptiveAttack):
            adapted: np.ndarray = readings + self.policy.inject(k, readings.copy())
            return adapted
        tampered: np.ndarray = readings + self.policy.injection(k)
        return tampered


POLICIES = ("guess", "oracle", "bias", "ramp", "replay", "adaptive", "fdi")


def make_policy(name: str, model: Model, sensors: Sequence[int], *, kappa: float = 2.0, start: int = 0,
                rng: np.random.Generator, leaked_schedule: Callable[[int], int] | None = None,
                record: int = 30, feedback_gains: np.ndarray | None = None, threshold: float = 0.0,
                input_model: str = "closed_loop", belief: Any = None) -> Any:
    """Build a policy by name. ``feedback_gains`` (the public feedback design, None without feedback),
    ``threshold`` and ``input_model`` are used by ``adaptive`` only, ``belief`` by ``fdi`` only."""
    pub = PublicKnowledge.of(model, feedback_gains=feedback_gains)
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
    if name == "adaptive":
        return AdaptiveAttack(pub, sensors, kappa=kappa, start=start, threshold=threshold,
                              input_model=input_model, rng=rng)
    raise ValueError(f"unknown attack policy {name!r}; choose from {POLICIES}")
