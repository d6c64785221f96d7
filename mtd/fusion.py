"""Minimum-variance unbiased (MVUB) fusion of the local estimates, and quarantine bookkeeping.

"Robust Estimation and Identification": each sensor s provides zeta_hat_s = T_s^T x - e_s with
cov(e) = P (the cross-covariance ledger). Two equivalent estimators:

* the paper's form: y_hat = W bold_x + eta, bold_x = [zeta^uo_1; ...; zeta^uo_m; x],
  x_hat = last n entries of (W^T Q^-1 W)^-1 W^T Q^-1 y_hat with Q_ij = T_i^o P^{ij} T_j^oT + d_ij eps I;
* generalized least squares on the reduced estimates (what production code uses: smaller and better
  conditioned): x_hat = (T P~^-1 T^T)^-1 T P~^-1 zeta_hat with T = [T_1^o ... T_m^o], P~ = P + eps I.

Projecting the nuisance zeta^uo_i out of the paper's form leaves exactly the GLS form; a test checks
the two agree on random models.

When the fused sensors do not observe the whole state (T_active has rank < n), the estimate is
*degraded*: it is computed on the observed subspace only, the lost subspace is reported, and along it
the caller supplies a prediction (fusion never returns a number along a direction no sensor sees as
if it were measured).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.linalg as sla

from .linalg import cho, cho_solve
from .memo import active, array_key

#: Default eps of P~ = P + eps I, relative to the mean diagonal of the fused block of P.
EPS_REL = 1e-9


@dataclass(eq=False, slots=True)   # built every step: not frozen (3 us to build frozen, 0.7 us so); read-only
class FusedEstimate:
    x: np.ndarray                  # (n,) fused estimate (observed subspace; prediction along lost)
    P: np.ndarray                  # (n, n) covariance (J^-1 on the observed subspace)
    used: tuple[int, ...]          # sensors fused
    degraded: bool                 # True when the used sensors do not observe the whole state
    lost: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))  # (n, d) basis of lost subspace


def _eps(P: np.ndarray, eps: float | None, eps_rel: float = EPS_REL) -> float:
    if eps is not None:
        return eps
    return eps_rel * max(float(np.mean(np.diag(P))), 1e-300)


@dataclass(frozen=True, eq=False)
class GlsGain:
    """The data-independent part of GLS fusion for one sensor set: x_hat = G zeta_hat + H x_pred.

    G, H and P depend only on the ledger covariance and on which sensors are fused, never on the
    estimates, so the fusion service computes them for the next step before its data arrive
    (:meth:`mtd.defender.Defender.prepare`); :meth:`apply` is then one matrix-vector product.
    """

    G: np.ndarray                  # (n, sum r_s) gain on the stacked reduced estimates
    H: np.ndarray | None           # (n, n) projection onto the lost subspace (None: nothing lost)
    P: np.ndarray                  # (n, n) fused covariance (NaN when nothing is fused)
    used: tuple[int, ...]
    degraded: bool
    lost: np.ndarray

    def apply(self, zetas: list[np.ndarray], prediction: np.ndarray | None = None) -> FusedEstimate:
        """The fused estimate of ``zetas`` (in the order of ``used``) and, along the lost subspace,
        ``prediction`` (default 0)."""
        if not self.G.shape[1]:  # nothing fused: the prediction itself (H is the identity)
            x = np.zeros(self.P.shape[0]) if prediction is None else prediction.copy()
        else:
            x = self.G @ np.concatenate(zetas)
            if self.H is not None and prediction is not None:
                x = x + self.H @ prediction
        return FusedEstimate(x, self.P, self.used, self.degraded, self.lost)


def gls_gain(T_blocks: list[np.ndarray], P: np.ndarray, *, n: int | None = None, eps: float | None = None,
             eps_rel: float = EPS_REL, used: tuple[int, ...] = (), lost: np.ndarray | None = None,
             rank_rtol: float = 1e-9, stacked: np.ndarray | None = None) -> GlsGain:
    """GLS fusion weights of the given sensors (see :func:`fuse_gls` for the parameters).

    ``n`` (state dimension) is needed only when ``T_blocks`` is empty; ``stacked`` is
    ``np.hstack(T_blocks)`` if the caller keeps it (fused sets change rarely). Inside a
    :class:`mtd.memo.Memo` block the gain is looked up by the bytes of ``T_blocks``, ``P`` and
    ``lost`` and the other arguments (the same numbers, shared and read-only).
    """
    if not T_blocks:
        if n is None:
            raise ValueError("gls_gain: n is required when no sensor is fused")
        return GlsGain(np.zeros((n, 0)), np.eye(n), np.full((n, n), np.nan), used, True, np.eye(n))
    memo = active()
    if memo is None:
        return _gls_gain(T_blocks, P, eps, eps_rel, used, lost, rank_rtol, stacked)
    key = ("gls", tuple(array_key(np.asarray(t)) for t in T_blocks), array_key(np.asarray(P)), eps, eps_rel,
           tuple(used), array_key(None if lost is None else np.asarray(lost)), rank_rtol)
    # (lost copied: the shared result holds it read-only, the caller's array stays as it was)
    return memo.get(key, lambda: _gls_gain(T_blocks, P, eps, eps_rel, used, None if lost is None else np.array(lost),
                                           rank_rtol, stacked))


def _gls_gain(T_blocks: list[np.ndarray], P: np.ndarray, eps: float | None, eps_rel: float, used: tuple[int, ...],
              lost: np.ndarray | None, rank_rtol: float, stacked: np.ndarray | None) -> GlsGain:
    n = T_blocks[0].shape[0]
    T = np.hstack(T_blocks) if stacked is None else stacked
    # P~ = P + eps I (added to the diagonal only: the same numbers as adding eps * I)
    Pt = np.array(P, dtype=float)
    Pt.flat[::Pt.shape[0] + 1] += _eps(P, eps, eps_rel)
    c = cho(Pt)
    # J = T P~^-1 T^T ; x_hat = J^-1 T P~^-1 zeta_hat = G zeta_hat ; cov = J^-1
    Pinv_Tt = cho_solve(c, T.T)
    J = T @ Pinv_Tt
    Lost = lost_subspace(T_blocks, n, rank_rtol) if lost is None else lost
    if Lost.shape[1] == 0:
        J = 0.5 * (J + J.T)
        cJ = cho(J)
        G = cho_solve(cJ, Pinv_Tt.T)
        Pf = cho_solve(cJ, np.eye(n))
        return GlsGain(G, None, 0.5 * (Pf + Pf.T), used, False, np.zeros((n, 0)))
    # Degraded: solve on the observed subspace V only; x_hat = V Jv^-1 V^T T P~^-1 zeta_hat + Lost Lost^T x_pred
    V = sla.null_space(Lost.T)
    rank = V.shape[1]
    Jv = V.T @ J @ V
    Jv = 0.5 * (Jv + Jv.T)
    cJ = cho(Jv)
    G = V @ cho_solve(cJ, V.T @ Pinv_Tt.T)
    Pf = V @ cho_solve(cJ, np.eye(rank)) @ V.T
    return GlsGain(G, Lost @ Lost.T, 0.5 * (Pf + Pf.T), used, True, Lost)


def fuse_gls(T_blocks: list[np.ndarray], zetas: list[np.ndarray], P: np.ndarray, *,
             eps: float | None = None, eps_rel: float = EPS_REL, prediction: np.ndarray | None = None,
             used: tuple[int, ...] = (), lost: np.ndarray | None = None,
             rank_rtol: float = 1e-9) -> FusedEstimate:
    """GLS fusion of the given sensors' reduced estimates: ``gls_gain(...).apply(zetas, prediction)``.

    Parameters
    ----------
    T_blocks : list of (n, r_s) arrays
        Orthonormal T_s^o of the fused sensors, in the order of ``zetas`` and of P's blocks.
    zetas : list of (r_s,) arrays
    P : (sum r_s, sum r_s) array
        Their joint error covariance (the ledger restricted to these sensors).
    eps : float, optional
        The paper's eps; default ``eps_rel`` times the mean diagonal of P.
    lost : (n, d) array, optional
        Precomputed basis of the unobserved subspace of these sensors (see :func:`lost_subspace`).
    prediction : (n,) array, optional
        Used along the lost subspace when the sensors do not observe the state (default 0).
    """
    n = T_blocks[0].shape[0] if T_blocks else (0 if prediction is None else prediction.shape[0])
    gain = gls_gain(T_blocks, P, n=n, eps=eps, eps_rel=eps_rel, used=used, lost=lost, rank_rtol=rank_rtol)
    return gain.apply(zetas, prediction)


def fuse_paper(T_o: list[np.ndarray], T_uo: list[np.ndarray], zetas: list[np.ndarray], P: np.ndarray,
               slices: list[slice], *, eps: float) -> tuple[np.ndarray, np.ndarray]:
    """The paper's MVUB formula, literally (for tests; O((m n)^3)).

    x_hat = last n entries of (W^T Q^-1 W)^-1 W^T Q^-1 y_hat, cov = last block of (W^T Q^-1 W)^-1,
    y_hat_i = T_i^o zeta_hat_i, Q_ij = T_i^o P^{ij} T_j^oT + delta_ij eps I.
    """
    m = len(T_o)
    n = T_o[0].shape[0]
    uo_dims = [t.shape[1] for t in T_uo]
    W = np.zeros((m * n, sum(uo_dims) + n))
    col = 0
    for i in range(m):
        W[i * n:(i + 1) * n, col:col + uo_dims[i]] = -T_uo[i]
        W[i * n:(i + 1) * n, -n:] = np.eye(n)
        col += uo_dims[i]
    Qs = np.zeros((m * n, m * n))
    for i in range(m):
        for j in range(m):
            Qs[i * n:(i + 1) * n, j * n:(j + 1) * n] = T_o[i] @ P[slices[i], slices[j]] @ T_o[j].T
    Qs += eps * np.eye(m * n)
    yhat = np.concatenate([T_o[i] @ zetas[i] for i in range(m)])
    QinvW = np.linalg.solve(Qs, W)
    M = W.T @ QinvW
    cov = np.linalg.inv(M)
    xb = cov @ (QinvW.T @ yhat)
    return xb[-n:], cov[-n:, -n:]


def lost_subspace(T_blocks: list[np.ndarray], n: int, rank_rtol: float = 1e-9) -> np.ndarray:
    """Orthonormal basis of the state directions that none of the given sensors observes."""
    if not T_blocks:
        return np.eye(n)
    U, s, _ = np.linalg.svd(np.hstack(T_blocks), full_matrices=True)
    rank = int(np.sum(s > rank_rtol * max(s[0], 1.0)))
    return U[:, rank:]


@dataclass
class QuarantineEvent:
    step: int
    sensor: int
    action: str            # "quarantine" or "readmit"
    reason: str            # "chi2", "exclusion", "operator", "policy"
    statistic: float
    threshold: float
    evidence: dict[str, Any] | None = None   # e.g. accepted and rejected explanations for "exclusion"


class Quarantine:
    """Which sensors are left out of fusion and of the centralized baseline.

    A sensor is quarantined after ``strikes`` alarms in a row of its per-sensor detector (default 1:
    at the paper's alpha = 6.9e-8 one alarm is already conclusive). Readmission is an explicit operator
    action (``readmit``); an automatic policy with hysteresis is off unless ``readmit_after`` is set
    (an on-off attacker exploits easy readmission): a quarantined sensor is readmitted after
    ``readmit_after`` consecutive steps without alarm.
    """

    def __init__(self, m: int, *, strikes: int = 1, readmit_after: int | None = None):
        if strikes < 1:
            raise ValueError("strikes must be >= 1")
        if readmit_after is not None and readmit_after < 1:
            raise ValueError("readmit_after must be >= 1 or None")
        self.m = m
        self.strikes = strikes
        self.readmit_after = readmit_after
        self.quarantined = np.zeros(m, dtype=bool)
        self._run = np.zeros(m, dtype=int)
        self._clean = np.zeros(m, dtype=int)

    @property
    def active(self) -> np.ndarray:
        return np.flatnonzero(~self.quarantined)

    def update(self, step: int, alarms: np.ndarray, stats: np.ndarray, thresholds: np.ndarray,
               valid: np.ndarray | None = None) -> list[QuarantineEvent]:
        events: list[QuarantineEvent] = []
        # (np.count_nonzero: a fraction of ndarray.all()/any()'s cost on a few sensors, every step)
        everyone = valid is None or np.count_nonzero(valid) == valid.size
        alarmed = np.count_nonzero(alarms) > 0
        if everyone and not alarmed:
            # the usual step: everyone reported and nothing alarmed. The counts below without their
            # selections, and no new quarantine (every run of alarms is 0 now).
            self._run.fill(0)
            self._clean += 1
        elif everyone:      # every sensor reported: the same counts, fewer calls
            hit = alarms
            self._run = np.where(hit, self._run + 1, 0)
            self._clean = np.where(hit, 0, self._clean + 1)
        else:
            assert valid is not None  # everyone otherwise
            hit = alarms & valid
            self._run = np.where(hit, self._run + 1, np.where(valid, 0, self._run))
            self._clean = np.where(hit, 0, np.where(valid, self._clean + 1, self._clean))
        newly: list[int] = []
        if not everyone or alarmed:
            newly = np.flatnonzero((self._run >= self.strikes) & ~self.quarantined).tolist()
        for i in newly:
            self.quarantined[i] = True
            events.append(QuarantineEvent(step, i, "quarantine", "chi2", float(stats[i]), float(thresholds[i])))
        if self.readmit_after is not None:
            for s in np.flatnonzero(self.quarantined & (self._clean >= self.readmit_after)):
                self.quarantined[s] = False
                self._run[s] = 0
                events.append(QuarantineEvent(step, int(s), "readmit", "policy", float(stats[s]),
                                              float(thresholds[s])))
        return events

    def state(self) -> dict[str, Any]:
        return {"quarantined": self.quarantined.copy(), "run": self._run.copy(), "clean": self._clean.copy()}

    def restore(self, state: dict[str, Any]) -> None:
        self.quarantined = np.array(state["quarantined"], dtype=bool)
        self._run = np.array(state["run"], dtype=int)
        self._clean = np.array(state["clean"], dtype=int)

    def quarantine(self, step: int, sensor: int, reason: str, statistic: float = np.nan,
                   threshold: float = np.nan, evidence: dict[str, Any] | None = None) -> list[QuarantineEvent]:
        if self.quarantined[sensor]:
            return []
        self.quarantined[sensor] = True
        return [QuarantineEvent(step, sensor, "quarantine", reason, statistic, threshold, evidence)]

    def readmit(self, step: int, sensor: int) -> list[QuarantineEvent]:
        """Operator readmission (authenticated by the caller)."""
        if not self.quarantined[sensor]:
            return []
        self.quarantined[sensor] = False
        self._run[sensor] = 0
        self._clean[sensor] = 0
        return [QuarantineEvent(step, sensor, "readmit", "operator", np.nan, np.nan)]
