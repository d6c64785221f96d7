"""Benchmark of the cross-covariance ledger: the block-structured step against the dense reference.

Printed, not asserted (these machines are noisy): for the paper model with m = 10, 20, 40, 100
sensors (n = 15; sensors in groups of five, sum(r_s) = 36 per group), the time per ledger step of

* ``CrossCovarianceLedger`` as shipped (it picks its dense or its block form by size), and each of its
  two forms forced (to show the crossover behind ``CrossCovarianceLedger.DENSE_MAX``), and
* a frozen copy of the original dense recursion (``DenseLedger`` in ``tests/unit/test_ledger_fast.py``,
  the reference the tests compare with; O(S^3) per step),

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
from tests.unit.test_ledger_fast import DenseLedger  # the frozen reference the tests check against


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
