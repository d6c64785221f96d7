"""Data-independent covariance analysis: what a design gives before it is deployed.

Both covariances depend only on the mode sequence (never on data): the centralized filter's
posterior P_k and the fused estimator's (T P~^-1 T^T)^-1 from the cross-covariance ledger.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from .filters import CentralKF, CrossCovarianceLedger, reduce_all
from .fusion import fuse_gls, lost_subspace
from .model import Model, ModelError


def covariance_traces(model: Model, modes: np.ndarray) -> dict[str, Any]:
    modes = np.asarray(modes)
    if modes.ndim != 1 or modes.size == 0:
        raise ModelError("the mode sequence must be a non-empty list of mode indices")
    if modes.min() < 0 or modes.max() >= model.n_modes:
        bad = int(np.flatnonzero((modes < 0) | (modes >= model.n_modes))[0])
        raise ModelError(f"mode index {int(modes[bad])} at step {bad} is outside 0..{model.n_modes - 1}")
    reduced = reduce_all(model)
    ledger = CrossCovarianceLedger(model, reduced)
    kf = CentralKF(model)
    T_blocks = [rm.T_o for rm in reduced]
    lost = lost_subspace(T_blocks, model.n)
    zeros = [np.zeros(rm.dim) for rm in reduced]
    kf_tr, fu_tr = [], []
    for k, mode in enumerate(modes):
        prev = int(modes[k - 1]) if k else None
        P = ledger.step(int(mode), prev)
        est = kf.step(np.zeros(model.m), int(mode), prev)
        fused = fuse_gls(T_blocks, zeros, P, lost=lost)
        kf_tr.append(float(np.trace(est.P)))
        fu_tr.append(float(np.trace(fused.P)))
    return {"steps": int(modes.size), "kf_trace": kf_tr, "fusion_trace": fu_tr,
            "reduced_dims": [rm.dim for rm in reduced],
            "mean_kf_trace": float(np.mean(kf_tr)), "mean_fusion_trace": float(np.mean(fu_tr)),
            "degraded": bool(lost.shape[1] > 0)}


def read_modes(path: str | Path) -> np.ndarray:
    """A mode file: one 0-based mode index per line (blank lines and # comments ignored)."""
    out = []
    with open(path) as fh:
        for lineno, line in enumerate(fh, 1):
            text = line.split("#", 1)[0].strip()
            if not text:
                continue
            try:
                out.append(int(text))
            except ValueError:
                raise ModelError(f"{path}:{lineno}: not a mode index: {text!r}") from None
    return np.array(out, dtype=int)
