"""The simulated physical plant: applies the mode and the input, draws the noise, produces readings.

x_0 ~ N(x0, P0);  y_k = C_k x_k + v_k, v ~ N(0, R);  x_{k+1} = A_k x_k + B_k u_k + w_k, w ~ N(0, Q).
The random draws happen in a fixed order (x_0 at construction; v_k in ``read``; w_k in ``advance``),
so the in-process simulation and the plant service produce identical numbers from the same seed.
"""

from __future__ import annotations

import numpy as np

from .model import Model


def _sqrt_psd(M: np.ndarray) -> np.ndarray:
    w, V = np.linalg.eigh(M)
    result: np.ndarray = V * np.sqrt(np.clip(w, 0.0, None))
    return result


class Plant:
    def __init__(self, model: Model, rng: np.random.Generator):
        self.model = model
        self.rng = rng
        self._sq_Q = _sqrt_psd(model.Q)
        self._sq_R = _sqrt_psd(model.R)
        self.x = model.x0 + _sqrt_psd(model.P0) @ rng.standard_normal(model.n)

    def read(self, mode: int) -> np.ndarray:
        """Transducer readings of all sensors at this step (before any attack)."""
        v = self._sq_R @ self.rng.standard_normal(self.model.m)
        result: np.ndarray = self.model.C[mode] @ self.x + v
        return result

    def advance(self, mode: int, u: np.ndarray | None) -> None:
        m = self.model
        w = self._sq_Q @ self.rng.standard_normal(m.n)
        x = m.A[mode] @ self.x + w
        if u is not None and m.B is not None:
            x = x + m.B[mode] @ u
        self.x = x
