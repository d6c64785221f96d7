"""Kalman filters: centralized time-varying, per-sensor reduced order, and the cross-covariance ledger.

Pure functions (``kf_predict``, ``kf_update``) carry the formulas; the classes are thin state holders
around them, so the in-process simulation and the services run the same arithmetic.

Conventions: the mode of step k applies to C_k and to A_k in x_{k+1} = A_k x_k + B_k u_k + w_k. A
filter's ``step(y_k, mode_k, prev_mode, u_prev)`` first predicts from k-1 with (A_{k-1}, B_{k-1},
u_{k-1}) and then updates with y_k and C_k; at k = 0 it starts from the prior (x0, P0).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import scipy.linalg as sla

from .linalg import cho, cho_solve, solve_lower
from .memo import active, array_key
from .model import Model
from .observability import SensorSubspace, subspaces


def kf_predict(x: np.ndarray, P: np.ndarray, A: np.ndarray, Q: np.ndarray,
               Bu: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Time update. x^- = A x + B u ; P^- = A P A^T + Q."""
    return predict_mean(x, A, Bu), predict_cov(P, A, Q)


def predict_mean(x: np.ndarray, A: np.ndarray, Bu: np.ndarray | None = None) -> np.ndarray:
    """Mean half of the time update: x^- = A x + B u (``Bu`` precomputed, or None without input)."""
    result: np.ndarray = A @ x if Bu is None else A @ x + Bu
    return result


def predict_cov(P: np.ndarray, A: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """Covariance half of the time update: P^- = A P A^T + Q, symmetrized."""
    P_pred = A @ P @ A.T + Q
    result: np.ndarray = 0.5 * (P_pred + P_pred.T)
    return result


def kf_gain(P_pred: np.ndarray, C: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """K = P^- C^T S^-1 with S = C P^- C^T + R. Returns (K, S)."""
    K, S, _ = _gain_and_factor(P_pred, C, R)
    return K, S


def _gain_and_factor(P_pred: np.ndarray, C: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(K, S, lower Cholesky factor of S): the factor also whitens the innovation."""
    S = C @ P_pred @ C.T + R
    S = 0.5 * (S + S.T)
    c = cho(S)
    # K = P^- C^T S^-1, i.e. K^T = S^-1 C P^- (P^- and S symmetric)
    K = cho_solve(c, C @ P_pred).T
    return K, S, c


def joseph(P_pred: np.ndarray, K: np.ndarray, C: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Joseph form P = (I - K C) P^- (I - K C)^T + K R K^T (symmetric and PSD under rounding)."""
    IKC = np.eye(P_pred.shape[0]) - K @ C
    P = IKC @ P_pred @ IKC.T + K @ R @ K.T
    result: np.ndarray = 0.5 * (P + P.T)
    return result


def kf_update(x_pred: np.ndarray, P_pred: np.ndarray, y: np.ndarray, C: np.ndarray,
              R: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Measurement update with whitened innovation.

    Returns ``(x, P, K, z, S)`` where ``z = L^-1 (y - C x^-)`` with ``S = L L^T`` (Cholesky), so
    ``z^T z = r^T S^-1 r`` is chi-square with dim(y) degrees of freedom under H0.
    """
    K, S, L = _gain_and_factor(P_pred, C, R)
    r = y - C @ x_pred
    # x = x^- + K (y - C x^-)
    x = x_pred + K @ r
    P = joseph(P_pred, K, C, R)
    z = sla.solve_triangular(L, r, lower=True, check_finite=False)
    return x, P, K, z, S


# --- centralized filter --------------------------------------------------------------------------

@dataclass(eq=False, slots=True)   # built every step: not frozen (3 us to build frozen, 0.7 us so); read-only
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
        self._eye = np.eye(model.n)

    def state(self) -> dict[str, Any]:
        return {"x": None if self.x is None else self.x.copy(), "P": None if self.P is None else self.P.copy()}

    def restore(self, state: dict[str, Any]) -> None:
        self.x = None if state["x"] is None else np.array(state["x"], dtype=float)
        self.P = None if state["P"] is None else np.array(state["P"], dtype=float)

    def gain(self, mode: int, prev_mode: int | None = None, used: np.ndarray | None = None) -> CentralGain:
        """The data-independent part of the next step (covariances, gain, whitening) for ``used``.

        Depends only on the current covariance, the modes and the sensor set, so it can be computed
        before the readings arrive; :meth:`apply` then does the rest. ``step`` is ``apply(gain(...))``.
        """
        return central_gain(self.model, self.P, mode, prev_mode, used, self._eye)

    def apply(self, gain: CentralGain, y: np.ndarray, u_prev: np.ndarray | None = None) -> CentralEstimate:
        """Finish the step that ``gain`` was computed for, with the readings ``y`` (all m of them)."""
        m = self.model
        if self.P is None:
            x_pred = m.x0.copy()
        else:
            # x^- = A x + B u
            x_pred = m.A[gain.prev_mode] @ self.x
            if u_prev is not None and m.B is not None:
                x_pred = x_pred + m.B[gain.prev_mode] @ u_prev
        if gain.idx.size == 0:
            self.x, self.P = x_pred, gain.P
            return CentralEstimate(x_pred, gain.P, np.zeros(0), gain.idx)
        y = np.asarray(y, dtype=float)
        r = (y if gain.full else y[gain.idx]) - gain.C @ x_pred
        # x = x^- + K (y - C x^-) ; z = L^-1 r with S = L L^T
        self.x = x_pred + gain.K @ r
        self.P = gain.P
        assert gain.L is not None  # a gain with sensors has its factor
        return CentralEstimate(self.x, self.P, solve_lower(gain.L, r), gain.idx)

    def step(self, y: np.ndarray, mode: int, prev_mode: int | None = None,
             u_prev: np.ndarray | None = None, used: np.ndarray | None = None) -> CentralEstimate:
        """Predict from k-1 and update with the readings of the ``used`` sensors (default: all)."""
        return self.apply(self.gain(mode, prev_mode, used), y, u_prev)


@dataclass(eq=False, slots=True)   # built every step: not frozen (3 us to build frozen, 0.7 us so); read-only
class CentralGain:
    """What :meth:`CentralKF.gain` computes ahead of the data for one step and one sensor set."""

    mode: int
    prev_mode: int                 # mode whose A propagated k-1 -> k (= mode at k = 0)
    idx: np.ndarray                # sensors used
    C: np.ndarray | None           # C_k restricted to them
    K: np.ndarray | None           # Kalman gain
    P_pred: np.ndarray             # P_{k|k-1}
    P: np.ndarray                  # P_{k|k} (Joseph form)
    L: np.ndarray | None           # lower Cholesky factor of S (strict upper triangle: not zeroed, unused)
    base: np.ndarray | None        # the filter's covariance it was computed from (identity, to check)
    full: bool = False             # idx is every sensor in order (readings used as they are)


def central_gain(model: Model, P: np.ndarray | None, mode: int, prev_mode: int | None = None,
                 used: np.ndarray | None = None, eye: np.ndarray | None = None) -> CentralGain:
    """:meth:`CentralKF.gain` as a function of the filter's covariance ``P`` (None: before the first
    step, the prior P0 is P_{0|-1}), so runs that share a covariance share the gain. ``eye``: the
    n x n identity (saves building it every step).

    The formulas of :func:`kf_gain` and :func:`joseph`, with fewer numpy calls (at n = 15 a call costs
    more than its arithmetic): C P^- is formed once for S and K, all sensors need no fancy indexing,
    and S is factored as computed (Cholesky reads its lower triangle; no symmetrization).
    Inside a :class:`mtd.memo.Memo` block it is looked up by (model, modes, ``used``, P's bytes).
    """
    prev = prev_mode if prev_mode is not None else mode
    memo = active()
    if memo is None:
        return _central_gain(model, P, mode, prev, used, eye)
    idx_key = None if used is None else array_key(np.asarray(used, dtype=int))
    g = memo.get(("central", model, mode, prev, idx_key, array_key(P)),
                 lambda: _without_base(_central_gain(model, P, mode, prev,
                                                     None if used is None else np.array(used, dtype=int), eye)))
    return CentralGain(g.mode, g.prev_mode, g.idx, g.C, g.K, g.P_pred, g.P, g.L, P, g.full)


def _without_base(g: CentralGain) -> CentralGain:
    """The gain to share: ``base`` (the caller's covariance, an identity) is set per caller."""
    return CentralGain(g.mode, g.prev_mode, g.idx, g.C, g.K, g.P_pred, g.P, g.L, None, g.full)


def _central_gain(model: Model, P: np.ndarray | None, mode: int, prev: int, used: np.ndarray | None,
                  eye: np.ndarray | None) -> CentralGain:
    # P_{k|k-1} = A P A^T + Q (P0 before the first step; not symmetrized: S is factored from its lower
    # triangle and the Joseph update below is)
    if P is None:
        P_pred = model.P0.copy()
    else:
        A = model.A[prev]
        P_pred = A @ P @ A.T + model.Q
    m = model.C.shape[1]
    if used is None:
        idx = _every_sensor(m)
    else:
        idx = np.asarray(used, dtype=int)
    if idx.size == 0:
        return CentralGain(mode, prev, idx, None, None, P_pred, P_pred, None, P)
    full = used is None or (idx.size == m and np.array_equal(idx, np.arange(m)))
    if full:
        C, R = model.C[mode], model.R
    else:
        C, R = model.C[mode][idx], model.R[np.ix_(idx, idx)]
    # S = C P^- C^T + R = L L^T ; K = P^- C^T S^-1, i.e. K^T = S^-1 (C P^-)
    CP = C @ P_pred
    L = cho(CP @ C.T + R)
    K = cho_solve(L, CP).T
    # Joseph form P = (I - K C) P^- (I - K C)^T + K R K^T, symmetrized
    IKC = (np.eye(model.n) if eye is None else eye) - K @ C
    P_post = IKC @ P_pred @ IKC.T + K @ R @ K.T
    P_post += P_post.T          # in place: numpy buffers the overlapping operand (the same numbers)
    P_post *= 0.5
    return CentralGain(mode, prev, idx, C, K, P_pred, P_post, L, P, full)


@functools.cache
def _every_sensor(m: int) -> np.ndarray:
    """``np.arange(m)``, read-only and built once (a gain with every sensor holds it)."""
    idx = np.arange(m)
    idx.flags.writeable = False
    return idx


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


def with_input(reduced: list[ReducedModel], model: Model) -> list[ReducedModel]:
    """The reduced models with ``model``'s input matrix (B_{k,s} = T_o^T B_k), e.g. reduced models of
    a model without B used on its error form (:func:`mtd.sim.error_form`)."""
    if model.B is None:
        return reduced
    return [rm if rm.B is not None else replace(rm, B=np.einsum("ni,lnp->lip", rm.T_o, model.B))
            for rm in reduced]


@dataclass(eq=False, slots=True)   # built every step: not frozen (3 us to build frozen, 0.7 us so); read-only
class LocalEstimate:
    """What a sensor publishes for step k: zeta_hat_{k,s}, its gain K_{k,s}, normalized residue z."""

    sensor: int
    zeta: np.ndarray
    gain: np.ndarray
    z: float
    y: float


@dataclass(eq=False, slots=True)   # built every step: not frozen (3 us to build frozen, 0.7 us so); read-only
class LocalGain:
    """What :meth:`ReducedFilter.gain` computes ahead of the reading for one step."""

    mode: int
    prev_mode: int                 # mode whose A propagated k-1 -> k (= mode at k = 0)
    c: np.ndarray                  # C_{k,s} in the reduced coordinates
    K: np.ndarray                  # gain K_{k,s}
    S: float                       # innovation variance
    P: np.ndarray                  # P^{s,s}_{k|k}
    P_pred: np.ndarray             # P^{s,s}_{k|k-1}
    base: np.ndarray | None        # the covariance it was computed from (identity, to check)


def local_gain(rm: ReducedModel, P: np.ndarray | None, mode: int, prev_mode: int | None = None,
               eye: np.ndarray | None = None) -> LocalGain:
    """:meth:`ReducedFilter.gain` as a function of the filter's covariance ``P`` (None: before the
    first step), so runs on the same modes share it. ``eye``: the r x r identity (saves building it).
    Inside a :class:`mtd.memo.Memo` block it is looked up by (reduced model, modes, P's bytes)."""
    prev = prev_mode if prev_mode is not None else mode
    memo = active()
    if memo is None:
        return _local_gain(rm, P, mode, prev, eye)
    g = memo.get(("local", rm, mode, prev, array_key(P)), lambda: _local_gain(rm, P, mode, prev, eye, shared=True))
    return LocalGain(g.mode, g.prev_mode, g.c, g.K, g.S, g.P, g.P_pred, P)


def _local_gain(rm: ReducedModel, P: np.ndarray | None, mode: int, prev: int, eye: np.ndarray | None,
                shared: bool = False) -> LocalGain:
    """:func:`local_gain` computed; ``shared``: without ``base`` (set per caller)."""
    # P^{s,s}_{k|k-1} = A P A^T + Q_{s,s} (P0 before the first step)
    P_pred = rm.P0.copy() if P is None else predict_cov(P, rm.A[prev], rm.Q)
    c = rm.c[mode]
    # Scalar measurement: S = c P^- c^T + R_ss, K = P^- c^T / S
    Pc = P_pred @ c
    S = float(c @ Pc) + rm.R
    K = Pc / S
    # Joseph form P = (I - K c) P^- (I - K c)^T + R_ss K K^T (K[:, None] * c is np.outer(K, c))
    IKC = (np.eye(rm.dim) if eye is None else eye) - K[:, None] * c
    P_post = IKC @ P_pred @ IKC.T + rm.R * (K[:, None] * K)
    return LocalGain(mode, prev, c, K, S, 0.5 * (P_post + P_post.T), P_pred, None if shared else P)


class ReducedFilter:
    """Kalman filter of one sensor on its reduced state, fed only its own scalar measurement."""

    def __init__(self, rm: ReducedModel):
        self.rm = rm
        self.zeta: np.ndarray | None = None
        self.P: np.ndarray | None = None
        self._next: LocalGain | None = None
        self._eye = np.eye(rm.dim)

    def _mean_pred(self, prev_mode: int, u_prev: np.ndarray | None) -> np.ndarray:
        """zeta^-_{k+1,s} = A_{k,s} zeta_{k,s} + B_{k,s} u_k (zeta0 before the first step)."""
        rm = self.rm
        if self.P is None:
            return rm.zeta0.copy()
        Bu = None if (u_prev is None or rm.B is None) else rm.B[prev_mode] @ u_prev
        assert self.zeta is not None  # set with P
        return predict_mean(self.zeta, rm.A[prev_mode], Bu)

    def _cov_pred(self, prev_mode: int) -> np.ndarray:
        """P^{s,s}_{k+1|k} = A P A^T + Q_{s,s} (P0 before the first step)."""
        rm = self.rm
        return rm.P0.copy() if self.P is None else predict_cov(self.P, rm.A[prev_mode], rm.Q)

    def predict(self, prev_mode: int, u_prev: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        return self._mean_pred(prev_mode, u_prev), self._cov_pred(prev_mode)

    def gain(self, mode: int, prev_mode: int | None = None) -> LocalGain:
        """The data-independent part of a step (covariances and gain); :meth:`step` uses it.

        :meth:`prepare` computes it for the next step ahead of the reading, off the critical path.
        """
        return local_gain(self.rm, self.P, mode, prev_mode, self._eye)

    def prepare(self, next_mode: int, mode: int) -> None:
        """Compute the next step's gain now (call after step k with the modes of k+1 and k); the next
        :meth:`step` uses it if the modes match and the filter was not restored in between."""
        self._next = self.gain(next_mode, mode)

    def step(self, y: float, mode: int, prev_mode: int | None = None,
             u_prev: np.ndarray | None = None) -> LocalEstimate:
        rm = self.rm
        g, self._next = self._next, None
        prev = prev_mode if prev_mode is not None else mode
        if g is None or g.mode != mode or g.prev_mode != prev or g.base is not self.P:
            g = self.gain(mode, prev_mode)
        zeta_pred = self._mean_pred(prev, u_prev)
        # z = S^{-1/2} (y - c zeta^-) ; zeta = zeta^- + K (y - c zeta^-)
        r = float(y) - float(g.c @ zeta_pred)
        zeta = zeta_pred + g.K * r
        self.zeta, self.P = zeta, g.P
        return LocalEstimate(rm.sensor, zeta, g.K, r / np.sqrt(g.S), float(y))

    def skip(self, mode: int, prev_mode: int | None = None, u_prev: np.ndarray | None = None) -> np.ndarray:
        """Step k without a reading (it never arrived): predict only, K_{k,s} = 0. Returns zeta^-_k.

        The ledger must then be told that this sensor did not update at k (``updated`` mask).
        """
        self._next = None
        self.zeta, self.P = self.predict(prev_mode if prev_mode is not None else mode, u_prev)
        return self.zeta

    def state(self) -> dict[str, Any]:
        """Checkpoint of the filter (posterior of the last step), for a restart that resumes."""
        return {"zeta": None if self.zeta is None else self.zeta.copy(),
                "P": None if self.P is None else self.P.copy()}

    def restore(self, state: dict[str, Any]) -> None:
        self.zeta = None if state["zeta"] is None else np.array(state["zeta"], dtype=float)
        self.P = None if state["P"] is None else np.array(state["P"], dtype=float)


def warmup_spread(model: Model, reduced: list[ReducedModel], steps: list[tuple[int, int | None]],
                  P: np.ndarray) -> float:
    """How far a ledger warmed up over ``steps`` (mode, prev_mode; every sensor updated) from the prior
    can still be from the exact one: the recursion run again from the prior over the second half of
    the steps only, max |P_half - P| / max |P|. The recursion forgets its start geometrically (the
    filters' error dynamics are stable), so when the shorter run agrees with ``P`` the longer one
    agrees with a run from step 0 at least as well."""
    half = steps[len(steps) // 2:]
    if not half:
        return float("inf")
    led = CrossCovarianceLedger(model, reduced)
    for mode, prev in half:
        led.step(mode, prev)
    assert led.P is not None
    return float(np.abs(led.P - P).max() / max(np.abs(P).max(), np.finfo(float).tiny))


#: a ledger block this many times its prior is reset (CrossCovarianceLedger.unbounded): far above any
#: covariance a filter that updates reaches, and hundreds of steps of growth below float64's overflow
UNBOUNDED = 1e100


class CrossCovarianceLedger:
    """Joint covariance of all local filters' errors, stacked: one Joseph recursion on sum(r_s).

    P^{s1,s2}_{k+1|k} = A_{k,s1} P^{s1,s2}_k A_{k,s2}^T + Q_{s1,s2}
    P^{s1,s2}_k = (I - K_{s1} C_{s1}) P^{s1,s2}_{k|k-1} (I - K_{s2} C_{s2})^T + K_{s1} R_{s1 s2} K_{s2}^T
    with Q_{s1,s2} = T_{s1}^T Q T_{s2}. The gains are recomputed here from the diagonal blocks, so the
    ledger depends only on modes and on which sensors updated, never on data. A sensor that did not
    update at a step (its reading never reached it) has K = 0 there.

    Two forms of the same recursion, chosen by the stacked size S = sum(r_s): up to ``DENSE_MAX`` the
    dense stacked matrices (a few S x S products: numpy's per-call overhead dominates there); above it
    the block structure: Abar and I - Kbar Cbar are block diagonal and Kbar R Kbar^T = (g g^T) o
    R[sigma, sigma] (g the stacked gains, sigma(a) the sensor owning row a), so a step costs
    O(S^2 max r_s) instead of O(S^3). ``bench/ledger.py`` measures both.
    """

    DENSE_MAX = 96         # largest S run in the dense form (crossover measured with bench/ledger.py)
    _SLAB = 96             # block form: about this many columns per slab (whole groups)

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
        self._sigma = np.repeat(np.arange(len(reduced)), self.dims)    # sensor owning each stacked row
        self._cflat = self.Cbar.sum(axis=1)                            # (l, sum r): C_{k,s} on block s
        self._blocks: dict[str, Any] | None = None                               # constants of the block form
        self._recent: tuple[Any, ...] = ()                                       # last 2 (exactly symmetric) P_k out
        self._memo_key = ("ledger", model, *reduced)                             # constants, by identity
        self._prior_scale: np.ndarray | None = None                              # see unbounded

    @property
    def size(self) -> int:
        return int(self.T.shape[1])

    def prior(self) -> np.ndarray:
        result: np.ndarray = self.T.T @ self.model.P0 @ self.T
        return result

    def step(self, mode: int, prev_mode: int | None = None, updated: np.ndarray | None = None) -> np.ndarray:
        """Advance to the posterior of step k. Returns the stacked posterior covariance.

        Inside a :class:`mtd.memo.Memo` block the step is looked up by (model, reduced models,
        form, modes, mask, P's bytes): the same numbers, shared and read-only."""
        m = len(self.reduced)
        upd = np.ones(m, dtype=bool) if updated is None else np.asarray(updated, dtype=bool)
        a = prev_mode if prev_mode is not None else mode
        blocks = self.size > self.DENSE_MAX
        step = self._step_blocks if blocks else self._step_dense
        memo = active()
        if memo is None:
            self.P, self.gains = step(mode, a, upd)
            return self.P
        key = (self._memo_key, blocks, mode, a, upd.tobytes(), array_key(self.P))
        self.P, self.gains = memo.get(key, lambda: step(mode, a, upd))
        if blocks:
            self._recent = (self.P, *self._recent[:1])   # exactly symmetric, as if computed here
        return self.P

    def _step_dense(self, mode: int, a: int, upd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One step on the dense stacked matrices. Returns (P_k, stacked gains)."""
        if self.P is None:
            P_pred = self.prior()
        else:
            A = self.Abar[a]
            # P^{s1,s2}_{k|k-1} = A_{k-1,s1} P^{s1,s2}_{k-1} A_{k-1,s2}^T + Q_{s1,s2}, all blocks at once
            P_pred = A @ self.P @ A.T + self.Qbar
        C, R, sig = self.Cbar[mode], self.model.R, self._sigma
        rows = np.arange(self.size)
        # K_{k,s} = P^{s,s}_{k|k-1} C_{k,s}^T (C_{k,s} P^{s,s}_{k|k-1} C_{k,s}^T + R_ss)^-1 for all s:
        # column s of P_{k|k-1} Cbar^T reads only block s's columns, so at block s's rows it is P^{s,s} C_s^T
        PC = P_pred @ C.T
        pc = PC[rows, sig]
        S = np.bincount(sig, weights=self._cflat[mode] * pc, minlength=len(self.reduced)) + np.diag(R)
        g = np.where(upd[sig], pc / S[sig], 0.0)
        Kbar = np.zeros((self.size, len(self.reduced)))
        Kbar[rows, sig] = g
        # Joseph form P_k = (I - Kbar C) P^- (I - Kbar C)^T + Kbar R Kbar^T without forming I - Kbar C:
        # D P^- = P^- - Kbar (C P^-) and (D P^-) D^T = D P^- - ((D P^-) C^T) Kbar^T are products with the
        # m columns of Kbar, not with a dense S x S matrix. (C P^- is computed, not taken as (P^- C^T)^T:
        # a covariance restored from a checkpoint may be slightly asymmetric.)
        DP = P_pred - Kbar @ (C @ P_pred)
        P = DP - (DP @ C.T) @ Kbar.T + Kbar @ R @ Kbar.T
        return 0.5 * (P + P.T), g

    def _structure(self) -> dict[str, Any]:
        """Constants of the block form, built once.

        The sensors are taken in classes j = 0..p-1, p the period of the sequence of block sizes (the
        paper's groups: r = 12, 9, 6, 6, 3 repeated, p = 5), class j holding sensors j, j + p, ...: their
        G = m / p blocks have one size and are evenly spaced, c = (rows of one period) apart, so one
        batched matmul on a strided view applies them all. Without a period p = m, G = 1: one class per
        sensor and a single slab (correct, but slower than with groups).
        """
        if self._blocks is None:
            d = [int(r) for r in self.dims]
            m = len(d)
            p = next(p for p in range(1, m + 1) if m % p == 0 and d == d[:p] * (m // p))
            G, c = m // p, sum(d[:p])
            offsets = np.concatenate([[0], np.cumsum(d[:p])]).astype(int)
            R = self.model.R
            classes = []
            for j in range(p):
                o, r = int(offsets[j]), d[j]
                if r == 0:
                    continue
                sens = np.arange(j, m, p)
                A = np.stack([self.reduced[s].A for s in sens], axis=1)                  # (l, G, r, r)
                classes.append(dict(
                    o=o, r=r, sens=sens, A=A, At=np.ascontiguousarray(A.swapaxes(-1, -2)),
                    c=np.stack([self.reduced[s].c for s in sens], axis=1),              # (l, G, r)
                    Q=np.stack([self.Qbar[self.slices[s], self.slices[s]] for s in sens]),
                    R=R[sens, sens], I=np.eye(r)))
            self._blocks = dict(G=G, c=c, ar=np.arange(G), classes=classes, Tt=np.ascontiguousarray(self.T.T),
                                q=max(1, min(G, round(self._SLAB / max(c, 1)))))
        return self._blocks

    def _rowop(self, mats: list[np.ndarray], X: np.ndarray, out: np.ndarray) -> np.ndarray:
        """out = M X for the block-diagonal M whose blocks of class j are mats[j] (G, r, r)."""
        b = self._blocks
        assert b is not None  # _structure() ran first
        X3, O3 = X.reshape(b["G"], b["c"], -1), out.reshape(b["G"], b["c"], -1)
        for cl, M in zip(b["classes"], mats, strict=True):
            rows = slice(cl["o"], cl["o"] + cl["r"])
            np.matmul(M, X3[:, rows], out=O3[:, rows])
        return out

    def _step_blocks(self, mode: int, a: int, upd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One step on the block structure. Returns (P_k, stacked gains)."""
        b = self._structure()
        first = self.P is None
        X = self.prior() if first else np.ascontiguousarray(self.P, dtype=float)
        S, G, c = self.size, b["G"], b["c"]
        X4 = X.reshape(G, c, G, c)
        g = np.zeros(S)
        g3 = g.reshape(G, c)
        Ls, Gs = [], []
        for cl in b["classes"]:
            rows = slice(cl["o"], cl["o"] + cl["r"])
            Pss = X4[b["ar"], rows, b["ar"], rows]                       # (G, r, r) diagonal blocks
            if not first:
                A = cl["A"][a]
                # P^{s,s}_{k|k-1} = A_{k-1,s} P^{s,s}_{k-1} A_{k-1,s}^T + Q_{s,s}
                Pss = A @ Pss @ cl["At"][a] + cl["Q"]
            cs = cl["c"][mode]
            # K_{k,s} = P^{s,s}_{k|k-1} C_{k,s}^T (C_{k,s} P^{s,s}_{k|k-1} C_{k,s}^T + R_ss)^-1
            pc = (Pss @ cs[:, :, None])[:, :, 0]
            K = pc / (np.einsum("gi,gi->g", cs, pc) + cl["R"])[:, None]
            K[~upd[cl["sens"]]] = 0.0
            g3[:, rows] = K
            L = cl["I"] - K[:, :, None] * cs[:, None, :]                 # I - K_{k,s} C_{k,s}
            Ls.append(L)
            Gs.append(L if first else L @ A)
        if not any(X is Y for Y in self._recent):
            X = 0.5 * (X + X.T)       # not one of our (exactly symmetric) posteriors: the prior, a restore
        # Prediction folded into the Joseph update ("Robust Estimation and Identification"), F = I - Kbar C:
        # P_k = (F Abar) P_{k-1} (F Abar)^T + F Qbar F^T + Kbar R Kbar^T, with F Abar and F block diagonal,
        # so block (s1, s2) of the first term reads only block (s1, s2) of P_{k-1}. Built by column slabs
        # of whole groups: the upper triangle is computed, the lower one mirrored (P_k exactly symmetric).
        if not first:
            M = self._rowop(Ls, b["Tt"], np.empty(b["Tt"].shape))        # F T^T, so F Qbar F^T = M Q M^T
            N = M @ self.model.Q
        X3 = X.reshape(G, c, S)
        R, sig, q = self.model.R, self._sigma, b["q"]
        P = np.empty((S, S))
        for g0 in range(0, G, q):
            g1 = min(G, g0 + q)
            r0, r1 = g0 * c, g1 * c
            # W = (F Abar)_sl P_{k-1}[sl, :r1], so P_{k-1}[:r1, sl] (F Abar)_sl^T = W^T (P_{k-1} symmetric)
            W = np.empty((g1 - g0, c, r1))
            for cl, Gm in zip(b["classes"], Gs, strict=True):
                rows = slice(cl["o"], cl["o"] + cl["r"])
                np.matmul(Gm[g0:g1], X3[g0:g1, rows, :r1], out=W[:, rows])
            Wt = W.reshape(r1 - r0, r1).T.reshape(g1, c, r1 - r0)
            Z = np.empty((g1, c, r1 - r0))
            for cl, Gm in zip(b["classes"], Gs, strict=True):
                rows = slice(cl["o"], cl["o"] + cl["r"])
                np.matmul(Gm[:g1], Wt[:, rows], out=Z[:, rows])
            Z = Z.reshape(r1, r1 - r0)                                   # (F Abar P (F Abar)^T)[:r1, sl]
            if not first:                                                # Z += (M Q M^T)[:r1, sl] = N M_sl^T
                Z = sla.blas.dgemm(1.0, M[r0:r1].T, N[:r1].T, beta=1.0, c=Z.T, trans_a=1, overwrite_c=1).T
            # (Kbar R Kbar^T)[a, b] = g_a R[sigma(a), sigma(b)] g_b
            KRK = np.take(R[:, sig[r0:r1]] * g[r0:r1], sig[:r1], axis=0)
            KRK *= g[:r1, None]
            np.add(Z, KRK, out=P[:r1, r0:r1])
            D = P[r0:r1, r0:r1]                                          # diagonal tile: symmetrize
            D += D.T.copy()
            D *= 0.5
            P[r0:r1, :r0] = P[:r0, r0:r1].T                              # lower triangle: mirror
        self._recent = (P, *self._recent[:1])
        return P, g

    def unbounded(self, bound: float = UNBOUNDED) -> list[int]:
        """Sensors whose own block is not finite or has grown past ``bound`` times its prior (a sensor
        that has not updated for thousands of steps on unstable modes: its block grows like rho(A)^2k).

        Such a block must be reset before it overflows: at infinity, the dense step's products of the
        zero blocks of F with it (0 * inf) turn every block of the ledger into NaN, the fused sensors'
        ones included, and fusion would fuse nothing again (found by the 30-minute soak)."""
        if self.P is None or not self.size:
            return []
        if self._prior_scale is None:       # the largest prior variance of each sensor's block (constant)
            self._prior_scale = np.maximum(np.maximum.reduceat(np.abs(np.diag(self.prior())), self.offsets[:-1]),
                                           1e-300)
        big = np.maximum.reduceat(np.abs(np.diag(self.P)), self.offsets[:-1])
        with np.errstate(invalid="ignore"):
            bad = ~(big <= bound * self._prior_scale)          # NaN and inf included
        return np.flatnonzero(bad).tolist() if np.count_nonzero(bad) else []

    def reset_blocks(self, sensors: tuple[int, ...] | list[int]) -> None:
        """These sensors' filters restarted from the prior: their own blocks start again at the prior's,
        their cross blocks at 0 (a new array, so plans prepared for the old one do not fit). The true
        cross-covariances of a restarted filter with the others are unknown; the recursion forgets
        whatever it starts from (geometrically, as the filters' error dynamics are stable), so after a
        hold-out the blocks are right again (mtd.nodes.fusion: the sensor is not fused meanwhile)."""
        if self.P is None or not len(sensors):
            return
        P, prior = self.P.copy(), self.prior()
        for s in sensors:
            sl = self.slices[s]
            P[sl, :] = 0.0
            P[:, sl] = 0.0
            P[sl, sl] = prior[sl, sl]
        self.P = P

    def state(self) -> dict[str, Any]:
        return {"P": None if self.P is None else self.P.copy()}

    def restore(self, state: dict[str, Any]) -> None:
        self.P = None if state["P"] is None else np.array(state["P"], dtype=float)
        self.gains = None

    def block(self, s1: int, s2: int) -> np.ndarray:
        assert self.P is not None
        return self.P[self.slices[s1], self.slices[s2]]
