"""Kalman filters: centralized time-varying, per-sensor reduced order, and the cross-covariance ledger.

Pure functions (``kf_predict``, ``kf_update``) carry the formulas; the classes are thin state holders
around them, so the in-process simulation and the services run the same arithmetic.

Conventions: the mode of step k applies to C_k and to A_k in x_{k+1} = A_k x_k + B_k u_k + w_k. A
filter's ``step(y_k, mode_k, prev_mode, u_prev)`` first predicts from k-1 with (A_{k-1}, B_{k-1},
u_{k-1}) and then updates with y_k and C_k; at k = 0 it starts from the prior (x0, P0).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla

from .model import Model
from .observability import SensorSubspace, subspaces


def kf_predict(x: np.ndarray, P: np.ndarray, A: np.ndarray, Q: np.ndarray,
               Bu: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Time update. x^- = A x + B u ; P^- = A P A^T + Q."""
    x_pred = A @ x if Bu is None else A @ x + Bu
    P_pred = A @ P @ A.T + Q
    return x_pred, 0.5 * (P_pred + P_pred.T)


def kf_gain(P_pred: np.ndarray, C: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """K = P^- C^T S^-1 with S = C P^- C^T + R. Returns (K, S)."""
    S = C @ P_pred @ C.T + R
    S = 0.5 * (S + S.T)
    K = sla.solve(S, C @ P_pred, assume_a="pos").T
    return K, S


def joseph(P_pred: np.ndarray, K: np.ndarray, C: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Joseph form P = (I - K C) P^- (I - K C)^T + K R K^T (symmetric and PSD under rounding)."""
    IKC = np.eye(P_pred.shape[0]) - K @ C
    P = IKC @ P_pred @ IKC.T + K @ R @ K.T
    return 0.5 * (P + P.T)


def kf_update(x_pred: np.ndarray, P_pred: np.ndarray, y: np.ndarray, C: np.ndarray, R: np.ndarray):
    """Measurement update with whitened innovation.

    Returns ``(x, P, K, z, S)`` where ``z = L^-1 (y - C x^-)`` with ``S = L L^T`` (Cholesky), so
    ``z^T z = r^T S^-1 r`` is chi-square with dim(y) degrees of freedom under H0.
    """
    K, S = kf_gain(P_pred, C, R)
    r = y - C @ x_pred
    # x = x^- + K (y - C x^-)
    x = x_pred + K @ r
    P = joseph(P_pred, K, C, R)
    L = np.linalg.cholesky(S)
    z = sla.solve_triangular(L, r, lower=True)
    return x, P, K, z, S


# --- centralized filter --------------------------------------------------------------------------

@dataclass(frozen=True)
class CentralEstimate:
    x: np.ndarray          # posterior estimate x_hat_k
    P: np.ndarray          # posterior covariance
    z: np.ndarray          # whitened innovation over the used sensors
    used: np.ndarray       # indices of the sensors used


class CentralKF:
    """Optimal time-varying Kalman filter on all non-quarantined sensors (the centralized baseline)."""

    def __init__(self, model: Model):
        self.model = model
        self.x: np.ndarray | None = None
        self.P: np.ndarray | None = None

    def state(self) -> dict:
        return {"x": None if self.x is None else self.x.copy(), "P": None if self.P is None else self.P.copy()}

    def restore(self, state: dict) -> None:
        self.x = None if state["x"] is None else np.array(state["x"], dtype=float)
        self.P = None if state["P"] is None else np.array(state["P"], dtype=float)

    def predict(self, prev_mode: int, u_prev: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        m = self.model
        if self.x is None:
            return m.x0.copy(), m.P0.copy()
        Bu = None if (u_prev is None or m.B is None) else m.B[prev_mode] @ u_prev
        return kf_predict(self.x, self.P, m.A[prev_mode], m.Q, Bu)

    def step(self, y: np.ndarray, mode: int, prev_mode: int | None = None,
             u_prev: np.ndarray | None = None, used: np.ndarray | None = None) -> CentralEstimate:
        """Predict from k-1 and update with the readings of the ``used`` sensors (default: all)."""
        m = self.model
        x_pred, P_pred = self.predict(prev_mode if prev_mode is not None else mode, u_prev)
        idx = np.arange(m.m) if used is None else np.asarray(used, dtype=int)
        if idx.size == 0:
            self.x, self.P = x_pred, P_pred
            return CentralEstimate(x_pred, P_pred, np.zeros(0), idx)
        C = m.C[mode][idx]
        R = m.R[np.ix_(idx, idx)]
        self.x, self.P, _, z, _ = kf_update(x_pred, P_pred, np.asarray(y)[idx], C, R)
        return CentralEstimate(self.x, self.P, z, idx)


# --- reduced-order local filters ("Robust Estimation and Identification") ------------------------

@dataclass(frozen=True, eq=False)
class ReducedModel:
    """The model seen by sensor s in its reduced coordinates zeta = T_o^T x.

    A_{k,s} = T_o^T A_k T_o, C_{k,s} = C_k^s T_o, Q_s = T_o^T Q T_o, B_{k,s} = T_o^T B_k.
    Exact because the unobservable subspace is A-invariant and T_o is orthonormal to it.
    """

    sensor: int
    T_o: np.ndarray            # (n, r)
    A: np.ndarray              # (l, r, r)
    c: np.ndarray              # (l, r)
    Q: np.ndarray              # (r, r)
    R: float
    B: np.ndarray | None       # (l, r, p)
    zeta0: np.ndarray          # (r,)
    P0: np.ndarray             # (r, r)

    @property
    def dim(self) -> int:
        return int(self.T_o.shape[1])


def reduce_model(model: Model, sensor: int, sub: SensorSubspace) -> ReducedModel:
    T = sub.T_o
    A = np.einsum("ni,lnm,mj->lij", T, model.A, T)
    c = model.C[:, sensor, :] @ T
    B = None if model.B is None else np.einsum("ni,lnp->lip", T, model.B)
    return ReducedModel(sensor=sensor, T_o=T, A=A, c=c, Q=T.T @ model.Q @ T, R=float(model.R[sensor, sensor]),
                        B=B, zeta0=T.T @ model.x0, P0=T.T @ model.P0 @ T)


def reduce_all(model: Model, subs: list[SensorSubspace] | None = None) -> list[ReducedModel]:
    subs = subs if subs is not None else subspaces(model.A, model.C)
    return [reduce_model(model, s, sub) for s, sub in enumerate(subs)]


@dataclass(frozen=True)
class LocalEstimate:
    """What a sensor publishes for step k: zeta_hat_{k,s}, its gain K_{k,s}, normalized residue z."""

    sensor: int
    zeta: np.ndarray
    gain: np.ndarray
    z: float
    y: float


class ReducedFilter:
    """Kalman filter of one sensor on its reduced state, fed only its own scalar measurement."""

    def __init__(self, rm: ReducedModel):
        self.rm = rm
        self.zeta: np.ndarray | None = None
        self.P: np.ndarray | None = None

    def predict(self, prev_mode: int, u_prev: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        rm = self.rm
        if self.zeta is None:
            return rm.zeta0.copy(), rm.P0.copy()
        Bu = None if (u_prev is None or rm.B is None) else rm.B[prev_mode] @ u_prev
        # zeta^-_{k+1,s} = A_{k,s} zeta_{k,s} + B_{k,s} u_k ; P^{s,s}_{k+1|k} = A P A^T + Q_{s,s}
        return kf_predict(self.zeta, self.P, rm.A[prev_mode], rm.Q, Bu)

    def step(self, y: float, mode: int, prev_mode: int | None = None,
             u_prev: np.ndarray | None = None) -> LocalEstimate:
        rm = self.rm
        zeta_pred, P_pred = self.predict(prev_mode if prev_mode is not None else mode, u_prev)
        c = rm.c[mode]
        # Scalar measurement: S = c P^- c^T + R_ss, K = P^- c^T / S, z = S^{-1/2} (y - c zeta^-)
        Pc = P_pred @ c
        S = float(c @ Pc) + rm.R
        K = Pc / S
        r = float(y) - float(c @ zeta_pred)
        zeta = zeta_pred + K * r
        IKC = np.eye(rm.dim) - np.outer(K, c)
        P = IKC @ P_pred @ IKC.T + rm.R * np.outer(K, K)
        self.zeta, self.P = zeta, 0.5 * (P + P.T)
        return LocalEstimate(rm.sensor, zeta, K, r / np.sqrt(S), float(y))

    def skip(self, mode: int, prev_mode: int | None = None, u_prev: np.ndarray | None = None) -> np.ndarray:
        """Step k without a reading (it never arrived): predict only, K_{k,s} = 0. Returns zeta^-_k.

        The ledger must then be told that this sensor did not update at k (``updated`` mask).
        """
        self.zeta, self.P = self.predict(prev_mode if prev_mode is not None else mode, u_prev)
        return self.zeta

    def state(self) -> dict:
        """Checkpoint of the filter (posterior of the last step), for a restart that resumes."""
        return {"zeta": None if self.zeta is None else self.zeta.copy(),
                "P": None if self.P is None else self.P.copy()}

    def restore(self, state: dict) -> None:
        self.zeta = None if state["zeta"] is None else np.array(state["zeta"], dtype=float)
        self.P = None if state["P"] is None else np.array(state["P"], dtype=float)


class CrossCovarianceLedger:
    """Joint covariance of all local filters' errors, stacked: one Joseph recursion on sum(r_s).

    P^{s1,s2}_{k+1|k} = A_{k,s1} P^{s1,s2}_k A_{k,s2}^T + Q_{s1,s2}
    P^{s1,s2}_k = (I - K_{s1} C_{s1}) P^{s1,s2}_{k|k-1} (I - K_{s2} C_{s2})^T + K_{s1} R_{s1 s2} K_{s2}^T
    with Q_{s1,s2} = T_{s1}^T Q T_{s2}. The gains are recomputed here from the diagonal blocks, so the
    ledger depends only on modes and on which sensors updated, never on data. A sensor that did not
    update at a step (its reading never reached it) has K = 0 there.
    """

    def __init__(self, model: Model, reduced: list[ReducedModel]):
        self.model = model
        self.reduced = reduced
        self.dims = np.array([rm.dim for rm in reduced])
        self.offsets = np.concatenate([[0], np.cumsum(self.dims)])
        self.slices = [slice(int(self.offsets[i]), int(self.offsets[i + 1])) for i in range(len(reduced))]
        self.T = np.hstack([rm.T_o for rm in reduced])                 # (n, sum r)
        self.Qbar = self.T.T @ model.Q @ self.T
        self.Abar = np.zeros((model.n_modes, self.T.shape[1], self.T.shape[1]))
        self.Cbar = np.zeros((model.n_modes, len(reduced), self.T.shape[1]))
        for s, rm in enumerate(reduced):
            self.Abar[:, self.slices[s], self.slices[s]] = rm.A
            self.Cbar[:, s, self.slices[s]] = rm.c
        self.P: np.ndarray | None = None
        self.gains: np.ndarray | None = None                           # (sum r,) stacked K_{k,s}

    @property
    def size(self) -> int:
        return int(self.T.shape[1])

    def prior(self) -> np.ndarray:
        return self.T.T @ self.model.P0 @ self.T

    def step(self, mode: int, prev_mode: int | None = None, updated: np.ndarray | None = None) -> np.ndarray:
        """Advance to the posterior of step k. Returns the stacked posterior covariance."""
        if self.P is None:
            P_pred = self.prior()
        else:
            A = self.Abar[prev_mode if prev_mode is not None else mode]
            P_pred = A @ self.P @ A.T + self.Qbar
        m = len(self.reduced)
        upd = np.ones(m, dtype=bool) if updated is None else np.asarray(updated, dtype=bool)
        C = self.Cbar[mode]
        Kbar = np.zeros((self.size, m))
        for s in range(m):
            if upd[s]:
                sl = self.slices[s]
                c = C[s, sl]
                Pss = P_pred[sl, sl]
                # K_{k,s} = P^{s,s}_{k|k-1} C_{k,s}^T (C_{k,s} P^{s,s}_{k|k-1} C_{k,s}^T + R_ss)^-1
                Kbar[sl, s] = Pss @ c / (c @ Pss @ c + self.model.R[s, s])
        self.P = joseph(P_pred, Kbar, C, self.model.R)
        self.gains = Kbar.sum(axis=1)
        return self.P

    def state(self) -> dict:
        return {"P": None if self.P is None else self.P.copy()}

    def restore(self, state: dict) -> None:
        self.P = None if state["P"] is None else np.array(state["P"], dtype=float)
        self.gains = None

    def block(self, s1: int, s2: int) -> np.ndarray:
        assert self.P is not None
        return self.P[self.slices[s1], self.slices[s2]]
