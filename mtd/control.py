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


def input_plan(model: Model, gains: np.ndarray, x_hat: np.ndarray, u: np.ndarray,
               modes: list[int]) -> np.ndarray:
    """The inputs of the next steps, planned now, for a plant that does not hear from fusion in time.

    (Beyond the paper: packetized predictive control, Quevedo and Nesic 2011, on the per-mode
    feedback above.) At step k, with the published estimate x_hat_k, the input u_k sent for k and the
    modes ``modes`` = [j_k, j_{k+1}, ..., j_{k+H}] of the schedule (H + 1 of them), the plan is
    the nominal closed loop run on the prediction:

        x_{k+i|k} = A(j_{k+i-1}) x_{k+i-1|k} + B(j_{k+i-1}) u_{k+i-1|k},   x_{k|k} = x_hat_k, u_{k|k} = u_k
        u_{k+i|k} = -L(j_{k+i}) x_{k+i|k},                                   i = 1..H

    Returns the (H, p) array [u_{k+1|k}, ..., u_{k+H|k}]. A plant that applies u_{k+d|k} while no
    input newer than k has arrived runs open loop only on what x_hat_k did not know (the noise of the
    d steps since, and x_hat_k's error): the planned inputs follow the state the loop would have
    reached without them. Holding u_k instead feeds an input computed for x_k back into x_{k+d},
    a delay that an unstable mode does not survive (docs/bench.md "Soak").
    """
    if model.B is None:
        raise ValueError("the model has no input matrix B: an input plan needs one")
    if len(modes) < 1:
        raise ValueError("modes must hold at least the current step's mode")
    H = len(modes) - 1
    plan = np.empty((H, model.B.shape[2]))
    x = np.asarray(x_hat, dtype=float)
    u_i = np.asarray(u, dtype=float)
    for i in range(1, H + 1):
        a = modes[i - 1]
        x = model.A[a] @ x + model.B[a] @ u_i
        u_i = -gains[modes[i]] @ x
        plan[i - 1] = u_i
    return plan
