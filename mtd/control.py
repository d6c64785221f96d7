"""Stabilizing per-mode state feedback u_k = -L(mode_k) x_hat_k on the fused estimate.

The paper's modes are open-loop unstable and its experiment sets u = 0; a long run of the literal plant
(a service running for minutes) needs feedback, or the state grows like 1.1^k. L(j) is the
discrete-time LQR gain of (A(j), B(j)) with state and input weights I: it makes every mode stable on
its own, and with epochs of N = 2n steps the switched closed loop stays bounded in practice. The
estimation errors do not depend on u at all (u is known to every filter), so feedback changes the
plant's state, never the estimators' accuracy or the detectors' statistics.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg as sla

from .memo import active
from .model import Model


def lqr_gains(model: Model, state_weight: float = 1.0, input_weight: float = 1.0) -> np.ndarray:
    """L(j) for every mode, shape (l, p, n): P = DARE(A, B, qI, rI), L = (B^T P B + rI)^-1 B^T P A.
    Inside a :class:`mtd.memo.Memo` block, once per model and weights (read-only)."""
    memo = active()
    if memo is not None:
        return memo.get(("lqr", model, state_weight, input_weight),
                        lambda: _lqr_gains(model, state_weight, input_weight))
    return _lqr_gains(model, state_weight, input_weight)


def _lqr_gains(model: Model, state_weight: float, input_weight: float) -> np.ndarray:
    if model.B is None:
        raise ValueError("the model has no input matrix B: feedback needs one")
    gains = []
    for j in range(model.n_modes):
        A, B = model.A[j], model.B[j]
        Qc = state_weight * np.eye(model.n)
        Rc = input_weight * np.eye(B.shape[1])
        P = sla.solve_discrete_are(A, B, Qc, Rc)
        gains.append(np.linalg.solve(B.T @ P @ B + Rc, B.T @ P @ A))
    return np.array(gains)
