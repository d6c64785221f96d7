"""Resilient estimate and safe control between the first alarm and identification (issue 10).

Beyond the paper. The exclusion bank (:mod:`mtd.exclusion`) keeps, for every candidate attacked set
K', the estimate x_hat_{K'} of a Kalman filter on the retained sensors S \\ K'. From the step at which
the current explanation (the quarantined set) is rejected until it is accepted again, the defender
publishes, instead of the MVUB fusion of all active sensors, an estimate built from the *accepted*
explanations only.

**The centre.** x_r = centre of the smallest ball enclosing {x_hat_c : c in A}, A the accepted
candidates that contain the quarantined set and observe the whole state; rho = max_{c in A}
||x_r - x_hat_c|| is published with it. If the true attacked set K is in A (it is, with probability
>= 1 - alpha per step, whatever the attack, when |K| <= q and its retained sensors observe the whole
state), the triangle inequality gives

    ||x_r - x|| <= ||x_hat_K - x|| + rho,

and x_hat_K is computed from honest readings (and the known input) only: the attacked set cannot drive
it. What the attacker can move is rho, and only through explanations the tests still accept; rho is
published, and the safe policy acts when it exceeds a configured radius.

**Comparisons from the secure state estimation literature** (same trigger, same runs):

* ``median``: the l1 decoder over local estimates, per state coordinate the weighted median of the
  local estimates of the sensors that observe it (weights 1 / standard deviation); it needs fewer
  than half the sensors observing a coordinate to be attacked (on the paper model block 1 is observed
  by two sensors, one of them attacked);
* ``lasso``: after Liu, Mo and Garone, "Local decomposition of Kalman filters and its application for
  secure state estimation" (IEEE TAC 2021): min over x, mu of sum_s 1/2 ||W_s^-1/2 (zeta_s - T_s^T x
  - mu_s)||^2 + lambda ||W_s^-1/2 mu_s||_2 with W_s each local filter's covariance (group l1 per
  sensor, not their full-covariance l1). Eliminating mu gives a Huber M-estimate in the whitened
  residual norm, solved here by iteratively reweighted least squares.
* ``likely`` (the default, measured best): the accepted explanation whose tests are farthest from
  their thresholds (smallest max statistic / threshold). The bound above holds for it too, with rho
  computed around it (any x_r: ||x_r - x_hat_K|| <= rho when K is accepted); the centre minimizes the
  worst case, the most likely explanation measured far smaller errors, because the explanations far
  from the truth are the ones the tests barely accept.

**Safe control** (when rho > radius): ``none`` (feedback on x_r), ``limit`` (the input scaled by
radius / rho), ``zero`` (u = 0) or ``agreed`` (feedback only along the directions in which every
accepted explanation lies within the radius of x_r).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .detect import chi2_ppf

METHODS = ("centre", "likely", "lasso", "median")
SAFE_POLICIES = ("none", "limit", "zero", "agreed")


@dataclass(frozen=True)
class ResilientConfig:
    """Resilient estimate and safe control (used when identification by exclusion is on)."""

    #: "likely" measured best (docs/identification.md); "centre" is the minimax choice for the bound
    method: str = "likely"
    #: steps the current explanation must stay accepted before the resilient estimate is switched off
    release: int = 5
    #: safe control policy when the accepted explanations disagree by more than the radius
    safe_policy: str = "none"
    #: radius (state units); None: 3 sqrt(tr P) of the MVUB fusion at that step
    safe_radius: float | None = None
    #: Huber / group-lasso level of the ``lasso`` comparison, as a chi-square quantile per sensor
    lasso_level: float = 0.99
    #: iterations of the minimum enclosing ball (Badoiu-Clarkson: radius within 1 + 1/sqrt(iters))
    ball_iterations: int = 200

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, found {self.method!r}")
        if self.safe_policy not in SAFE_POLICIES:
            raise ValueError(f"safe_policy must be one of {SAFE_POLICIES}, found {self.safe_policy!r}")
        if self.release < 1:
            raise ValueError(f"release must be >= 1, found {self.release}")
        if self.safe_radius is not None and not self.safe_radius > 0:
            raise ValueError(f"safe_radius must be > 0 or None, found {self.safe_radius}")
        if not 0.0 < self.lasso_level < 1.0:
            raise ValueError(f"lasso_level must be in (0, 1), found {self.lasso_level}")


@dataclass
class DefenderEvent:
    """An audited change of the defender's mode (not a quarantine).

    kind: ``resilient_on`` / ``resilient_off`` (with the accepted explanations), ``safe_on`` /
    ``safe_off`` (the safe control policy engages / releases, with rho and the radius),
    ``precision_lost`` / ``precision_ok`` (float64 no longer resolves the noise at these magnitudes:
    no decision is taken on the statistics while lost).
    """

    step: int
    kind: str
    detail: dict[str, Any] = field(default_factory=dict)


def enclosing_ball(points: np.ndarray, iterations: int = 200) -> tuple[np.ndarray, float]:
    """Approximate centre and radius of the smallest ball enclosing ``points`` (N, n).

    Badoiu-Clarkson: c_{i+1} = c_i + (p_far - c_i) / (i + 1), p_far the point farthest from c_i; after
    T iterations max ||c - p|| <= (1 + 1/sqrt(T)) R*. The returned radius is computed exactly for the
    returned centre, so bounds that use it do not depend on the approximation.
    """
    P = np.asarray(points, float)
    if P.ndim != 2 or P.shape[0] == 0:
        raise ValueError(f"points must be a non-empty (N, n) array, found shape {P.shape}")
    c = P.mean(axis=0)
    best_c, best_r = c, float(np.sqrt(((P - c) ** 2).sum(axis=1).max()))
    for i in range(1, iterations + 1):
        d = ((P - c) ** 2).sum(axis=1)
        far = int(d.argmax())
        r = float(np.sqrt(d[far]))
        if r < best_r:
            best_c, best_r = c.copy(), r
        c = c + (P[far] - c) / (i + 1)
    r = float(np.sqrt(((P - c) ** 2).sum(axis=1).max()))
    if r < best_r:
        best_c, best_r = c, r
    return best_c, best_r


def weighted_median(values: np.ndarray, weights: np.ndarray) -> float:
    """argmin_x sum_i w_i |x - v_i| (the lower weighted median)."""
    order = np.argsort(values)
    v, w = np.asarray(values, float)[order], np.asarray(weights, float)[order]
    cw = np.cumsum(w)
    return float(v[np.searchsorted(cw, 0.5 * cw[-1])])


def median_decoder(T_blocks: list[np.ndarray], zetas: list[np.ndarray], covs: list[np.ndarray],
                   fallback: np.ndarray) -> np.ndarray:
    """l1 decoder over local estimates: per coordinate i, the weighted median of e_i^T T_s zeta_s over
    the sensors whose observed subspace contains e_i (weights 1 / sd); ``fallback`` elsewhere."""
    n = fallback.shape[0]
    x = np.array(fallback, float)
    local = [T @ z for T, z in zip(T_blocks, zetas, strict=True)]                        # T_s zeta_s in R^n
    sd = [np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", T, P, T), 1e-300)) for T, P in zip(T_blocks, covs, strict=True)]
    seen = [np.einsum("ij,ij->i", T, T) > 1 - 1e-9 for T in T_blocks]      # e_i in span(T_s)
    for i in range(n):
        who = [s for s in range(len(T_blocks)) if seen[s][i]]
        if who:
            x[i] = weighted_median(np.array([local[s][i] for s in who]), np.array([1.0 / sd[s][i] for s in who]))
    return x


def lasso_decoder(T_blocks: list[np.ndarray], zetas: list[np.ndarray], covs: list[np.ndarray],
                  x_start: np.ndarray, level: float = 0.99, iterations: int = 30) -> np.ndarray:
    """Group-lasso over local estimates (after Liu, Mo, Garone 2021), by IRLS on its Huber form.

    min_{x, mu} sum_s 1/2 ||W_s^-1/2 (zeta_s - T_s^T x - mu_s)||^2 + lambda_s ||W_s^-1/2 mu_s||
    = min_x sum_s rho_s(t_s), t_s = ||W_s^-1/2 (zeta_s - T_s^T x)||, rho = Huber(lambda_s):
    weights w_s = min(1, lambda_s / t_s), x = (sum w_s T_s W_s^-1 T_s^T)^-1 sum w_s T_s W_s^-1 zeta_s.
    lambda_s^2 = chi2.ppf(level, r_s): an honest sensor is in the quadratic part with that probability.
    """
    Winv = [np.linalg.inv(P) for P in covs]
    lam = np.array([np.sqrt(chi2_ppf(level, T.shape[1])) for T in T_blocks])
    x = np.array(x_start, float)
    n = x.shape[0]
    for _ in range(iterations):
        J = 1e-12 * np.eye(n)
        h = np.zeros(n)
        for s, (T, z, Wi) in enumerate(zip(T_blocks, zetas, Winv, strict=True)):
            e = z - T.T @ x
            t = float(np.sqrt(max(e @ Wi @ e, 0.0)))
            w = 1.0 if t <= lam[s] else lam[s] / t
            J += w * T @ Wi @ T.T
            h += w * T @ Wi @ z
        x_new = np.linalg.solve(J, h)
        if np.linalg.norm(x_new - x) <= 1e-10 * (1.0 + np.linalg.norm(x)):
            return x_new
        x = x_new
    return x


def safe_input(policy: str, u: np.ndarray, L: np.ndarray, x_r: np.ndarray, spread: np.ndarray,
               rho: float, radius: float) -> np.ndarray:
    """The input under ``policy`` when the accepted explanations disagree (rho > radius).

    ``spread`` (N_A, n): the accepted explanations' estimates minus x_r; ``u = -L x_r`` the nominal input.
    """
    if policy == "none" or rho <= radius:
        return u
    if policy == "limit":
        # ||u|| scaled by radius / rho: the input shrinks as the explanations part
        return u * (radius / rho)
    if policy == "zero":
        return np.zeros_like(u)
    if policy == "agreed":
        # Directions of the explanations' scatter (right singular vectors); drop those along which some
        # explanation lies farther than the radius from x_r: u = -L (I - V_d V_d^T) x_r
        _, _, Vt = np.linalg.svd(spread, full_matrices=False)
        extent = np.abs(spread @ Vt.T).max(axis=0)
        Vd = Vt[extent > radius].T
        result: np.ndarray = -L @ (x_r - Vd @ (Vd.T @ x_r))
        return result
    raise ValueError(f"unknown safe policy {policy!r}")


#: float64 unit roundoff
UNIT_ROUNDOFF = float(np.finfo(np.float64).eps) / 2


def finite_or_zero(a: np.ndarray) -> np.ndarray:
    """``np.nan_to_num(a)`` (NaN to 0, +-inf to the largest finite float), without its cost (about
    40 us on ten numbers) when every number is finite already, the usual case on the critical path."""
    a = np.asarray(a, dtype=float)
    # a NaN or an infinity makes the sum non-finite; so may an overflow of finite numbers, which then
    # only takes the slower path (nan_to_num leaves finite numbers as they are)
    return a if math.isfinite(np.add.reduce(a, axis=None)) else np.nan_to_num(a)


def precision_margins(y: np.ndarray, C: np.ndarray, x_hat: np.ndarray, noise_sd: np.ndarray, *,
                      abs_C: np.ndarray | None = None) -> np.ndarray:
    """u (|y_s| + |C^s| |x_hat|) / sigma_s for each sensor s: the rounding of its reading's innovation,
    in noise standard deviations (u = 2^-53). Every statistic the detectors use subtracts numbers of
    this size. ``abs_C``: ``np.abs(C)`` if the caller keeps it."""
    abs_C = np.abs(C) if abs_C is None else abs_C
    scale = np.abs(finite_or_zero(y)) + abs_C @ np.abs(finite_or_zero(x_hat))
    return np.asarray(UNIT_ROUNDOFF * scale / noise_sd, dtype=float)


def precision_margin(y: np.ndarray, C: np.ndarray, x_hat: np.ndarray, noise_sd: np.ndarray) -> float:
    """max_s of :func:`precision_margins`.

    The defender's default tolerance 1e-7 leaves a factor 1e4 (``Z_ROUNDING``) for the filters'
    accumulated rounding (their error dynamics are stable) and keeps the rounding of z below 1e-3: a
    chi-square statistic near its threshold then moves by less than 0.1. It is reached at readings of
    about 1e9 noise standard deviations; the leaked-secret demo flagged an honest sensor at about 1e16."""
    return float(np.max(precision_margins(y, C, x_hat, noise_sd)))


#: The rounding of a normalized residue z, in noise standard deviations, is at most this many times
#: its reading's :func:`precision_margins` (the filters' accumulated rounding; see precision_margin).
Z_ROUNDING = 1e4


def robust_alarms(stats: np.ndarray, thresholds: np.ndarray, window: int, margins: np.ndarray) -> np.ndarray:
    """Alarms that rounding cannot have made, per sensor ("Robust Estimation and Identification", eq. chi).

    g = ||z||^2 over a window of ``window`` residues, each rounded by at most e = Z_ROUNDING * margin
    (``margins``: the largest margin of the sensor's readings that the window may hold). By the
    triangle inequality the exact residues have ||z_exact|| >= sqrt(g) - sqrt(window) e, so an alarm
    with sqrt(g) - sqrt(window) e > sqrt(gamma) holds for the exact numbers too. This is what keeps a
    sensor whose own reading is enormous (an attacker's bias of 1e10 sigma, which takes float64's
    resolution of the noise away) quarantinable, while an honest sensor's window of rounding noise
    (the plant's state at 1e16 sigma) is not."""
    err = np.sqrt(float(window)) * Z_ROUNDING * np.asarray(margins, dtype=float)
    with np.errstate(invalid="ignore"):
        return np.asarray(np.sqrt(np.maximum(stats, 0.0)) - err > np.sqrt(thresholds))


class PrecisionGate:
    """Which per-sensor alarms a decision may obey, given the precision guard's history.

    Not blind (no step within ``horizon`` lost precision): all of them. Blind: only those that
    :func:`robust_alarms` keeps, with each sensor's largest margin since blind began. ``shape``: (m,)
    for one defender, (S, m) for a batch of scenarios (``lost`` then (S,))."""

    def __init__(self, shape: tuple[int, ...], horizon: int, window: int) -> None:
        self.horizon, self.window = horizon, window
        self.lost_at: np.ndarray = np.full(shape[:-1], -1, dtype=np.int64)
        self.ever = np.zeros(shape[:-1], dtype=bool)
        self.margin = np.zeros(shape)
        self._never = np.zeros(shape[:-1], dtype=bool)

    def obey(self, k: int, lost: np.ndarray | bool, margins: np.ndarray, alarms: np.ndarray,
             stats: np.ndarray, thresholds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(alarms to obey, blind) after step ``k``'s guard said ``lost`` with these ``margins``."""
        lost = np.asarray(lost, dtype=bool)
        # (np.count_nonzero: a fraction of ndarray.any()'s cost on a few numbers; this runs every step)
        if not np.count_nonzero(lost) and not np.count_nonzero(self.ever):
            return alarms, self._never.copy()      # precision never lost: every alarm (the usual step)
        self.lost_at = np.where(lost, k, self.lost_at)
        self.ever |= lost
        blind = self.ever & (k - self.lost_at < self.horizon)
        self.margin = np.where(blind[..., None], np.maximum(self.margin, margins), 0.0)
        if not blind.any():
            return alarms, blind
        shape = self.margin.shape
        robust = robust_alarms(np.reshape(stats, shape), np.reshape(thresholds, shape), self.window, self.margin)
        keep = robust | ~blind[..., None]
        return alarms & keep.reshape(np.shape(alarms)), blind
