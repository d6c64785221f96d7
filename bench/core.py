"""Benchmark of the core: per-step cost of the centralized filter and of the defender pipeline.

Printed, not asserted (these machines are noisy): for the paper model and for m = 10, 20, 40, 80
sensors, the per-step time of

* the centralized time-varying Kalman filter alone (the baseline), and
* the whole defender pipeline: m reduced filters, the cross-covariance ledger, MVUB fusion, detectors
  and the centralized filter (what one fusion step plus all sensors cost in one process),
* the fusion side alone, and split as the fusion service runs it: ``Defender.step`` with the
  data-independent part already computed by ``Defender.prepare`` (the critical path) and the
  ``prepare`` itself (after publishing),

with their ratio measured in the same run. Scaling rule: the state stays n = 15 (five 3x3 blocks of
the paper's A(j)); sensors come in groups of five, each group reading blocks 1..5 with its own
U[0,1] rows, so m = 5 * groups and sum(r_s) = 36 * groups.

BLAS is pinned to one thread (several processes share two cores; many small matrices).
Run: ``python -m bench.core`` or ``mtd bench``.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import time

import numpy as np

from mtd.defender import Defender, DefenderConfig
from mtd.filters import CentralKF, ReducedFilter, reduce_all
from mtd.model import paper_model
from mtd.plant import Plant
from mtd.schedule import Schedule


def _time_per_step(fn, steps: int, repeats: int = 3) -> float:
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn(steps)
        best = min(best, (time.perf_counter() - t0) / steps)
    return best


def bench_model(m: int, steps: int) -> dict:
    model = paper_model(0, sensor_groups=m // 5)
    modes = Schedule(b"bench-secret-0123", model.n_modes, model.epoch_length, model.n).modes(steps)
    plant = Plant(model, np.random.default_rng(0))
    ys = []
    for k in range(steps):
        ys.append(plant.read(modes[k]))
        plant.advance(modes[k], None)
    reduced = reduce_all(model)

    def central(T):
        kf = CentralKF(model)
        for k in range(T):
            kf.step(ys[k], modes[k], modes[k - 1] if k else None)

    def pipeline(T):
        filters = [ReducedFilter(rm) for rm in reduced]
        d = Defender(model, DefenderConfig(), reduced)
        for k in range(T):
            prev = modes[k - 1] if k else None
            est = {s: (e.zeta, e.z) for s, f in enumerate(filters)
                   for e in [f.step(ys[k][s], modes[k], prev, None)]}
            d.step(k, modes[k], prev, None, est, ys[k])

    def fusion_only(T):
        filters = [ReducedFilter(rm) for rm in reduced]
        ests = []
        for k in range(T):
            prev = modes[k - 1] if k else None
            ests.append({s: (e.zeta, e.z) for s, f in enumerate(filters)
                         for e in [f.step(ys[k][s], modes[k], prev, None)]})
        d = Defender(model, DefenderConfig(), reduced)
        t0 = time.perf_counter()
        for k in range(T):
            d.step(k, modes[k], modes[k - 1] if k else None, None, ests[k], ys[k])
        return time.perf_counter() - t0, ests

    def fusion_prepared(T, ests):
        # As the fusion service runs it: Defender.prepare for k+1 right after step k (off the critical path).
        d = Defender(model, DefenderConfig(), reduced)
        t_step = t_prep = 0.0
        for k in range(T):
            t0 = time.perf_counter()
            d.step(k, modes[k], modes[k - 1] if k else None, None, ests[k], ys[k])
            t1 = time.perf_counter()
            if k + 1 < T:
                d.prepare(int(modes[k + 1]), int(modes[k]))
            t_step += t1 - t0
            t_prep += time.perf_counter() - t1
        return t_step / T, t_prep / max(T - 1, 1)

    t_c = _time_per_step(central, steps)
    t_p = _time_per_step(pipeline, steps)
    runs = [fusion_only(steps) for _ in range(3)]
    t_f = min(r[0] for r in runs) / steps
    prepared = min((fusion_prepared(steps, runs[0][1]) for _ in range(3)), key=lambda r: r[0])
    return {"m": m, "sum_r": int(sum(rm.dim for rm in reduced)), "central_us": t_c * 1e6,
            "pipeline_us": t_p * 1e6, "fusion_side_us": t_f * 1e6, "ratio": t_p / t_c,
            "critical_us": prepared[0] * 1e6, "prepare_us": prepared[1] * 1e6}


def bench_exclusion(m: int, q: int, steps: int = 60) -> dict:
    """Per-step cost of identification by exclusion: candidate covariances and per-stream means."""
    from mtd.exclusion import ExclusionBank, ExclusionConfig

    model = paper_model(0, sensor_groups=m // 5)
    modes = Schedule(b"bench-secret-0123", model.n_modes, model.epoch_length, model.n).modes(steps)
    bank = ExclusionBank(model, ExclusionConfig(q=q), batch=1)
    y = np.zeros((1, m))
    t_cov = t_mean = 0.0
    for k in range(steps):
        t0 = time.perf_counter()
        bank.advance_covariance(int(modes[k]), int(modes[k - 1]) if k else None)
        t1 = time.perf_counter()
        bank.identify(bank.update_means(y, None))
        t_cov += t1 - t0
        t_mean += time.perf_counter() - t1
    return {"m": m, "q": q, "candidates": bank.n_candidates, "cov_ms": 1e3 * t_cov / steps,
            "mean_ms": 1e3 * t_mean / steps}


def main(args=None) -> int:
    if args is None or not hasattr(args, "steps"):
        p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
        p.add_argument("--steps", type=int, default=300)
        p.add_argument("--sensors", type=int, nargs="+", default=[10, 20, 40, 80])
        args = p.parse_args()
    print("per-step cost (best of 3), BLAS pinned to 1 thread; n = 15, sensors in groups of 5")
    print("  fusion side = Defender.step alone; prepared = the same steps with Defender.prepare(k+1) after")
    print("  each step, as the fusion service runs: step (the critical path) + prepare (after publishing)")
    print(f"{'m':>4} {'sum r_s':>8} {'central KF':>12} {'pipeline':>12} {'fusion side':>12} {'pipeline/KF':>12}"
          f" {'prepared: step':>15} {'+ prepare':>11}")
    for m in args.sensors:
        r = bench_model(m, args.steps)
        print(f"{r['m']:>4} {r['sum_r']:>8} {r['central_us']:>10.1f}us {r['pipeline_us']:>10.1f}us "
              f"{r['fusion_side_us']:>10.1f}us {r['ratio']:>12.1f} {r['critical_us']:>13.1f}us "
              f"{r['prepare_us']:>9.1f}us")
    print("identification by exclusion (candidate sets |K'| <= q), per step; covariances are data independent")
    print(f"{'m':>4} {'q':>3} {'candidates':>11} {'covariances':>12} {'means+rule':>11} {'KF (same run)':>14}")
    for m, q in getattr(args, "exclusion", None) or [(10, 5), (10, 3), (20, 2), (20, 3), (40, 2)]:
        kf_us = bench_model(m, 60)["central_us"]
        r = bench_exclusion(m, q)
        print(f"{m:>4} {q:>3} {r['candidates']:>11} {r['cov_ms']:>10.2f}ms {r['mean_ms']:>9.3f}ms "
              f"{kf_us / 1e3:>12.3f}ms")
    from mtd.experiment import PaperSettings, run_paper

    model = paper_model(0)
    runs = 10
    t0 = time.perf_counter()
    run_paper(model, PaperSettings(runs=runs, workers=2))
    el = time.perf_counter() - t0
    print(f"paper experiment: {runs} runs x 3 scenarios in {el:.1f}s on 2 workers -> "
          f"~{el / runs * 200:.0f}s extrapolated for the default 200 runs")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
