"""Benchmark of the cross-covariance ledger: the block-structured step against the dense reference.

Printed, not asserted (these machines are noisy): for the paper model with m = 10, 20, 40, 100
sensors (n = 15; sensors in groups of five, sum(r_s) = 36 per group), the time per ledger step of

* ``CrossCovarianceLedger`` as shipped (it picks its dense or its block form by size), and each of its
  two forms forced (to show the crossover behind ``CrossCovarianceLedger.DENSE_MAX``), and
* a frozen copy of the original dense recursion (:class:`DenseLedger` below, O(S^3) per step),

all measured in the same run, with their ratio and the largest difference of the posteriors relative
to the reference's largest entry. Modes follow the schedule; about 10% of the sensors miss each step
(random ``updated`` masks), as in a lossy deployment.

BLAS is pinned to one thread: this module sets OMP_NUM_THREADS, OPENBLAS_NUM_THREADS and
MKL_NUM_THREADS to 1 before numpy is imported (several processes share two cores; many small matrices).
Run: ``python -m bench.ledger [--steps N] [--sensors 10 20 40 100]``.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse
import time

import numpy as np

from mtd.filters import CrossCovarianceLedger, reduce_all
from mtd.model import paper_model
from mtd.schedule import Schedule


def _joseph(P_pred, K, C, R):
    IKC = np.eye(P_pred.shape[0]) - K @ C
    P = IKC @ P_pred @ IKC.T + K @ R @ K.T
    return 0.5 * (P + P.T)


class DenseLedger:
    """Frozen copy of the original dense ledger step (the reference; do not optimize)."""

    def __init__(self, model, reduced):
        self.model = model
        self.reduced = reduced
        dims = np.array([rm.dim for rm in reduced])
        offsets = np.concatenate([[0], np.cumsum(dims)])
        self.slices = [slice(int(offsets[i]), int(offsets[i + 1])) for i in range(len(reduced))]
        self.T = np.hstack([rm.T_o for rm in reduced])
        self.Qbar = self.T.T @ model.Q @ self.T
        S = self.T.shape[1]
        self.Abar = np.zeros((model.n_modes, S, S))
        self.Cbar = np.zeros((model.n_modes, len(reduced), S))
        for s, rm in enumerate(reduced):
            self.Abar[:, self.slices[s], self.slices[s]] = rm.A
            self.Cbar[:, s, self.slices[s]] = rm.c
        self.P = None
        self.gains = None

    def step(self, mode, prev_mode=None, updated=None):
        if self.P is None:
            P_pred = self.T.T @ self.model.P0 @ self.T
        else:
            A = self.Abar[prev_mode if prev_mode is not None else mode]
            P_pred = A @ self.P @ A.T + self.Qbar
        m = len(self.reduced)
        upd = np.ones(m, dtype=bool) if updated is None else np.asarray(updated, dtype=bool)
        C = self.Cbar[mode]
        Kbar = np.zeros((self.T.shape[1], m))
        for s in range(m):
            if upd[s]:
                sl = self.slices[s]
                c = C[s, sl]
                Pss = P_pred[sl, sl]
                Kbar[sl, s] = Pss @ c / (c @ Pss @ c + self.model.R[s, s])
        self.P = _joseph(P_pred, Kbar, C, self.model.R)
        self.gains = Kbar.sum(axis=1)
        return self.P


def _ms_per_step(ledger, modes, masks, steps: int, repeats: int = 3) -> float:
    """Best of ``repeats`` of the mean time of steps 1..steps-1 (step 0, from the prior, is untimed)."""
    best = np.inf
    for _ in range(repeats):
        ledger.P = None
        ledger.step(int(modes[0]), None, masks[0])
        t0 = time.perf_counter()
        for k in range(1, steps):
            ledger.step(int(modes[k]), int(modes[k - 1]), masks[k])
        best = min(best, (time.perf_counter() - t0) / (steps - 1))
    return best * 1e3


def bench_size(m: int, steps: int) -> dict:
    model = paper_model(0, sensor_groups=m // 5)
    reduced = reduce_all(model)
    modes = Schedule(b"bench-secret-0123", model.n_modes, model.epoch_length, model.n).modes(steps)
    masks = np.random.default_rng(0).random((steps, model.m)) >= 0.1
    shipped = CrossCovarianceLedger(model, reduced)
    dense = CrossCovarianceLedger(model, reduced)
    dense.DENSE_MAX = np.inf
    blocks = CrossCovarianceLedger(model, reduced)
    blocks.DENSE_MAX = -1
    ref = DenseLedger(model, reduced)
    err = 0.0
    for k in range(steps):
        prev = int(modes[k - 1]) if k else None
        P_ref = ref.step(int(modes[k]), prev, masks[k])
        P = shipped.step(int(modes[k]), prev, masks[k])
        err = max(err, float(np.abs(P - P_ref).max() / np.abs(P_ref).max()))
    ref_steps = max(4, min(steps, int(steps * 0.2))) if shipped.size > 400 else steps
    return {"m": m, "S": shipped.size, "form": "dense" if shipped.size <= shipped.DENSE_MAX else "blocks",
            "new": _ms_per_step(shipped, modes, masks, steps),
            "dense": _ms_per_step(dense, modes, masks, ref_steps),
            "blocks": _ms_per_step(blocks, modes, masks, steps),
            "ref": _ms_per_step(ref, modes, masks, ref_steps), "err": err}


def main(args=None) -> int:
    if args is None or not hasattr(args, "steps"):
        p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
        p.add_argument("--steps", type=int, default=100)
        p.add_argument("--sensors", type=int, nargs="+", default=[10, 20, 40, 100])
        args = p.parse_args()
    print("ledger step, ms (best of 3), BLAS pinned to 1 thread; n = 15, sensors in groups of 5, "
          f"~10% missing per step; DENSE_MAX = {CrossCovarianceLedger.DENSE_MAX}")
    print(f"{'m':>4} {'S':>5} {'form':>6} {'new':>9} {'reference':>10} {'ref/new':>8} "
          f"{'dense form':>11} {'block form':>11} {'max rel diff':>13}")
    for m in args.sensors:
        r = bench_size(m, args.steps)
        print(f"{r['m']:>4} {r['S']:>5} {r['form']:>6} {r['new']:>9.3f} {r['ref']:>10.3f} "
              f"{r['ref'] / r['new']:>8.1f} {r['dense']:>11.3f} {r['blocks']:>11.3f} {r['err']:>13.1e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
