"""Windowed chi-square detectors ("Robust Estimation and Identification", eq. chi).

Per sensor s: g_{k,s} = sum_{j=k-T*+1}^{k} z_{j,s}^2  >  gamma = chi2.isf(alpha, T*)   => alarm.
Centralized: the same over the whitened innovation vectors of the optimal Kalman filter,
g_k = sum over the window of ||z_j||^2 against chi2.isf(alpha, total degrees of freedom in the window).

Users give thresholds as false-alarm probabilities alpha; ``describe()`` prints the resulting quantile
and what the statistic is (a sum of *squared* normalized residues), so the gate's meaning is explicit.
Until a window is full, the statistic covers the steps seen so far and the threshold uses that many
degrees of freedom, so alpha holds at every step.
"""

from __future__ import annotations

from collections import deque
from functools import lru_cache
from typing import Any

import numpy as np
from scipy.special import gammainccinv, gammaincinv


# The chi-square quantiles through the regularized incomplete gamma function, as scipy.stats.chi2 computes
# them (equal to it, tested): importing scipy.stats takes about 1 s, a service starts in half that.
def chi2_isf(alpha: float, dof: float) -> float:
    """x with P(chi2_dof > x) = alpha: x = 2 Q^-1(dof / 2, alpha) (Q the upper regularized gamma)."""
    return float(2.0 * gammainccinv(0.5 * dof, alpha))


def chi2_ppf(p: float, dof: float) -> float:
    """x with P(chi2_dof <= x) = p: x = 2 P^-1(dof / 2, p) (P the lower regularized gamma)."""
    return float(2.0 * gammaincinv(0.5 * dof, p))


@lru_cache(maxsize=4096)
def chi2_threshold(alpha: float, dof: int) -> float:
    """gamma = chi2.isf(alpha, dof): P(chi2_dof > gamma) = alpha."""
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"alpha must be a probability in (0, 1), found {alpha}")
    if dof < 1:
        raise ValueError(f"dof must be >= 1, found {dof}")
    return chi2_isf(alpha, dof)


class SensorDetectors:
    """One windowed chi-square detector per sensor, vectorized over the m sensors."""

    def __init__(self, m: int, window: int = 5, alpha: float = 6.9e-8):
        if window < 1:
            raise ValueError(f"window must be >= 1, found {window}")
        self.m, self.window, self.alpha = m, window, alpha
        self._sq = np.zeros((window, m))
        self._count = np.zeros(m, dtype=int)
        self._pos = np.zeros(m, dtype=int)
        self.gamma = chi2_threshold(alpha, window)
        self._gammas = np.array([chi2_threshold(alpha, d) for d in range(1, window + 1)])
        self._all = np.ones(m, dtype=bool)
        self._cols = np.arange(m)
        # every window full (the usual step after the first ``window``): the thresholds are constant
        self._full = False
        self._gamma_full = np.full(m, self._gammas[-1])
        self._gamma_full.flags.writeable = False

    def update(self, z: np.ndarray, valid: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Add one step of normalized residues. Returns (alarms, statistics, thresholds), each (m,).

        Sensors with ``valid`` False (no message this step) keep their window unchanged.
        """
        valid = self._all if valid is None else np.asarray(valid, dtype=bool)
        # (np.count_nonzero: a fraction of ndarray.all()'s cost on a few sensors; this runs every step)
        if np.count_nonzero(valid) == valid.size:
            # every sensor reported (the usual step): the same updates without selecting columns
            self._sq[self._pos, self._cols] = np.asarray(z, dtype=float) ** 2
            self._pos += 1
            self._pos %= self.window
            np.minimum(self._count + 1, self.window, out=self._count)
        else:
            z = np.where(valid, np.asarray(z, dtype=float), 0.0)
            cols = np.flatnonzero(valid)
            self._sq[self._pos[cols], cols] = z[cols] ** 2
            self._pos[cols] = (self._pos[cols] + 1) % self.window
            self._count[cols] = np.minimum(self._count[cols] + 1, self.window)
        stats = self._sq.sum(axis=0)
        if not self._full:
            self._full = bool((self._count == self.window).all())
        if self._full:
            thresholds = self._gamma_full
        elif self._count.all():
            thresholds = self._gammas[self._count - 1]
        else:
            thresholds = np.where(self._count > 0, self._gammas[np.maximum(self._count, 1) - 1], np.inf)
        return (stats > thresholds) & valid, stats, thresholds

    def clear(self, s: int) -> None:
        """Sensor s's window starts empty again (its filter restarted: older residues are another filter's)."""
        self._sq[:, s] = 0.0
        self._count[s] = 0
        self._pos[s] = 0
        self._full = False

    def describe(self) -> str:
        return (f"per-sensor chi-square: statistic = sum of squared normalized residues z^2 over the last "
                f"{self.window} steps; alpha = {self.alpha:.3g} -> gamma = chi2.isf(alpha, {self.window}) "
                f"= {self.gamma:.4g}")

    def state(self) -> dict[str, Any]:
        return {"sq": self._sq.copy(), "count": self._count.copy(), "pos": self._pos.copy()}

    def restore(self, state: dict[str, Any]) -> None:
        self._sq = np.array(state["sq"], dtype=float).reshape(self.window, self.m)
        self._count = np.array(state["count"], dtype=int)
        self._pos = np.array(state["pos"], dtype=int)
        self._full = False


class CentralDetector:
    """Windowed chi-square on the centralized filter's whitened innovations (dimension may vary)."""

    def __init__(self, window: int = 3, alpha: float = 4.2e-4):
        if window < 1:
            raise ValueError(f"window must be >= 1, found {window}")
        self.window, self.alpha = window, alpha
        self._hist: deque[tuple[float, int]] = deque(maxlen=window)

    def update(self, z: np.ndarray) -> tuple[bool, float, float]:
        z = np.asarray(z, dtype=float)
        self._hist.append((float(z @ z), int(z.size)))
        dof = sum(d for _, d in self._hist)
        stat = sum(s for s, _ in self._hist)
        if dof == 0:
            return False, 0.0, np.inf
        gamma = chi2_threshold(self.alpha, dof)
        return stat > gamma, stat, gamma

    def state(self) -> dict[str, Any]:
        return {"hist": [list(h) for h in self._hist]}

    def restore(self, state: dict[str, Any]) -> None:
        self._hist = deque(((float(a), int(b)) for a, b in state["hist"]), maxlen=self.window)

    def describe(self, m: int) -> str:
        return (f"centralized chi-square: statistic = sum of ||z||^2 (whitened innovations) over the last "
                f"{self.window} steps; alpha = {self.alpha:.3g} -> gamma = chi2.isf(alpha, {self.window}*m_used)"
                f" = {chi2_threshold(self.alpha, self.window * m):.4g} with all {m} sensors")
