"""The in-process experiments, the lockstep path against the reference path, in one run.

``mtd experiment paper`` and ``identify`` run the scenarios of each Monte Carlo run in lockstep
(:mod:`mtd.sim_batch`); ``--reference`` runs every scenario on its own through :func:`mtd.sim.simulate`,
as before. This benchmark runs both paths on the same runs in one process (same workers, alternating
so that load changes hit both alike), prints wall times, their ratio, the largest difference between
the two summaries (relative, every number) and, for identify, the time inside the exclusion bank.

Run: ``python -m bench.experiments [--paper-runs 20] [--identify-runs 6] [--workers 2]``.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import time

import numpy as np

from mtd.experiment import PaperSettings, run_paper
from mtd.experiment_identify import IdentifySettings, run_identify
from mtd.model import paper_model


def largest_difference(a, b, skip=("elapsed_s", "time", "cost")) -> float:
    """max over every number of |a - b| / max(1, |a|) (inf where the structure or a flag differs)."""
    if isinstance(a, dict):
        if a.keys() != b.keys():
            return np.inf
        return max((largest_difference(a[k], b[k], skip) for k in a if k not in skip), default=0.0)
    if isinstance(a, (list, tuple)):
        if len(a) != len(b):
            return np.inf
        return max((largest_difference(u, v, skip) for u, v in zip(a, b, strict=True)), default=0.0)
    if isinstance(a, np.ndarray):
        return float(np.max(np.abs(a - b) / np.maximum(1.0, np.abs(a)), initial=0.0))
    if isinstance(a, float) and isinstance(b, float):
        return 0.0 if a == b else abs(a - b) / max(1.0, abs(a))
    return 0.0 if a == b else np.inf


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--paper-runs", type=int, default=20, help="runs of the paper experiment (default 20)")
    p.add_argument("--identify-runs", type=int, default=6, help="runs of the identify experiment (default 6)")
    p.add_argument("--workers", type=int, default=2)
    args = p.parse_args(argv)
    model = paper_model(0)
    print(f"paper model seed 0; {args.workers} workers; BLAS threads {os.environ.get('OPENBLAS_NUM_THREADS')}")
    print(f"{'experiment':28s} {'reference s':>12s} {'lockstep s':>11s} {'ratio':>6s} {'max rel diff':>13s}")
    st = PaperSettings(runs=args.paper_runs, workers=args.workers)
    t = {}
    out = {}
    for ref in (True, False, True, False):          # alternating; the second of each kept
        t0 = time.perf_counter()
        out[ref] = run_paper(model, st, reference=ref)[0]
        t[ref] = time.perf_counter() - t0
    d = largest_difference(out[True], out[False])
    print(f"{f'paper, {st.runs} runs x 3 scenarios':28s} {t[True]:12.1f} {t[False]:11.1f} {t[True] / t[False]:6.2f} "
          f"{d:13.1e}")
    si = IdentifySettings(runs=args.identify_runs, workers=args.workers)
    for ref in (True, False):
        t0 = time.perf_counter()
        out[ref] = run_identify(model, si, reference=ref)
        t[ref] = time.perf_counter() - t0
    d = largest_difference(out[True], out[False])
    print(f"{f'identify, {si.runs} runs x 6 scenarios':28s} {t[True]:12.1f} {t[False]:11.1f} "
          f"{t[True] / t[False]:6.2f} {d:13.1e}")
    for ref in (True, False):
        tm = out[ref]["time"]
        share = tm["exclusion_s"] / (tm["simulation_s"] + tm["exclusion_s"])
        print(f"  identify {'reference' if ref else 'lockstep '}: simulation {tm['simulation_s']:.1f}s, exclusion bank "
              f"{tm['exclusion_s']:.1f}s ({100 * share:.0f}% of the two; summed over workers)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
