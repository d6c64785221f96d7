"""FilterPy as the yardstick: the project's filters against the Kalman filter users know, in one run.

On the paper model (``paper_model(0)``: n = 15, m = 10, seven modes) and the same 600 readings (one
run of :func:`mtd.sim.simulate` with the stabilizing feedback, so the numbers stay of the size of the
noise; every filter is given the same inputs u), best of 5 (passes interleaved: each pass times every variant once), BLAS pinned to one thread,
one process:

* FilterPy ``KalmanFilter``: ``predict(u, B, F)`` + ``update(z, R, H)`` per step (its update is the
  Joseph form, as the project's), with the mode's F = A(j_{k-1}) and H = C(j_k);
* ``CentralKF.step`` (the centralized baseline), and the frozen copy of it before it was made faster
  (:class:`ReferenceCentralKF`), to show what changed;
* the defender's critical path at m = 10: ``Defender.step`` with its data-independent part prepared
  by ``Defender.prepare`` after the previous step, as the fusion service runs it (the local
  estimates computed beforehand);
* a whole in-process step (plant, 10 reduced filters, defender: ``simulate`` / steps), for scale.

It also prints how far the estimates and covariances of CentralKF are from FilterPy's on the same
readings (tests/unit/test_filterpy_yardstick.py holds them to 1e-9). Targets (issue 11): CentralKF no
slower than FilterPy; the critical path at most 3 x FilterPy's step. Printed, never asserted.

Run: ``python -m bench.filterpy [--steps 600] [--repeats 5] [--json FILE]``.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import time
from pathlib import Path

import numpy as np
import scipy.linalg as sla

from mtd.defender import Defender, DefenderConfig
from mtd.filters import CentralKF, ReducedFilter, _gain_and_factor, joseph, predict_cov, predict_mean, reduce_all
from mtd.model import Model, paper_model
from mtd.schedule import Schedule
from mtd.sim import simulate


class ReferenceCentralKF:
    """Frozen copy of ``CentralKF.step`` as it was before it was made faster (for the benchmark and
    the test that the new one computes the same numbers)."""

    def __init__(self, model: Model):
        self.model = model
        self.x: np.ndarray | None = None
        self.P: np.ndarray | None = None

    def step(self, y, mode, prev_mode=None, u_prev=None, used=None):
        m = self.model
        prev = prev_mode if prev_mode is not None else mode
        P_pred = m.P0.copy() if self.x is None else predict_cov(self.P, m.A[prev], m.Q)
        idx = np.arange(m.m) if used is None else np.asarray(used, dtype=int)
        C = m.C[mode][idx]
        R = m.R[np.ix_(idx, idx)]
        K, _, L = _gain_and_factor(P_pred, C, R)
        P = joseph(P_pred, K, C, R)
        if self.x is None:
            x_pred = m.x0.copy()
        else:
            Bu = None if (u_prev is None or m.B is None) else m.B[prev] @ u_prev
            x_pred = predict_mean(self.x, m.A[prev], Bu)
        r = np.asarray(y)[idx] - C @ x_pred
        self.x = x_pred + K @ r
        self.P = P
        z = sla.solve_triangular(L, r, lower=True, check_finite=False)
        return self.x, self.P, z


def readings(model: Model, steps: int, seed: int = 0):
    """Modes, readings and inputs of one closed-loop run (the inputs every filter is given)."""
    modes = Schedule(b"bench-filterpy-0123", model.n_modes, model.epoch_length, model.n).modes(steps)
    rec = simulate(model, modes, seed=seed)
    return modes, rec.y, rec.u


def filterpy_run(model: Model, modes, ys, us, filterpy_kf=None):
    """FilterPy's KalmanFilter over the readings; returns (x, P) per step."""
    if filterpy_kf is None:
        from filterpy.kalman import KalmanFilter as filterpy_kf
    n, m = model.n, model.m
    kf = filterpy_kf(dim_x=n, dim_z=m, dim_u=model.p)
    kf.x = model.x0.reshape(n, 1).copy()
    kf.P = model.P0.copy()
    kf.Q = model.Q.copy()
    kf.R = model.R.copy()
    xs, Ps = np.empty((len(modes), n)), np.empty((len(modes), n, n))
    for k in range(len(modes)):
        if k:
            prev = modes[k - 1]
            kf.predict(u=us[k - 1].reshape(-1, 1), B=model.B[prev], F=model.A[prev])
        kf.update(ys[k].reshape(m, 1), H=model.C[modes[k]])
        xs[k], Ps[k] = kf.x[:, 0], kf.P
    return xs, Ps


def central_run(model: Model, modes, ys, us, cls=CentralKF):
    kf = cls(model)
    xs, Ps = np.empty((len(modes), model.n)), np.empty((len(modes), model.n, model.n))
    for k in range(len(modes)):
        kf.step(ys[k], modes[k], modes[k - 1] if k else None, us[k - 1] if k else None)
        xs[k], Ps[k] = kf.x, kf.P
    return xs, Ps


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=600, help="steps per timed pass (default 600)")
    p.add_argument("--repeats", type=int, default=5, help="timed passes, best kept (default 5)")
    p.add_argument("--json", help="also write the figures to this JSON file")
    args = p.parse_args(argv)
    from filterpy.kalman import KalmanFilter
    import filterpy

    model = paper_model(0)
    T, R = args.steps, args.repeats
    modes, ys, us = readings(model, T)
    reduced = reduce_all(model)

    def f_filterpy():
        kf = KalmanFilter(dim_x=model.n, dim_z=model.m, dim_u=model.p)
        kf.x, kf.P, kf.Q, kf.R = model.x0.reshape(-1, 1).copy(), model.P0.copy(), model.Q.copy(), model.R.copy()
        A, B, C = model.A, model.B, model.C
        zs, ucols = ys.reshape(T, model.m, 1), us.reshape(T, -1, 1)
        for k in range(T):
            if k:
                kf.predict(u=ucols[k - 1], B=B[modes[k - 1]], F=A[modes[k - 1]])
            kf.update(zs[k], H=C[modes[k]])

    def f_central(cls=CentralKF):
        kf = cls(model)
        kf.step(ys[0], modes[0], None, None)
        for k in range(1, T):
            kf.step(ys[k], modes[k], modes[k - 1], us[k - 1])

    # Local estimates beforehand: the critical path is the fusion side's step only.
    filters = [ReducedFilter(rm) for rm in reduced]
    ests = []
    for k in range(T):
        prev = modes[k - 1] if k else None
        u = us[k - 1] if k else None
        ests.append({s: (e.zeta, e.z) for s, f in enumerate(filters) for e in [f.step(ys[k][s], modes[k], prev, u)]})
    def f_critical():
        d = Defender(model, DefenderConfig(), reduced)
        t_step = 0.0
        for k in range(T):
            t0 = time.perf_counter()
            d.step(k, modes[k], modes[k - 1] if k else None, us[k - 1] if k else None, ests[k], ys[k])
            t_step += time.perf_counter() - t0
            if k + 1 < T:
                d.prepare(int(modes[k + 1]), int(modes[k]))
        return t_step

    # Interleaved: each pass times every variant once, so load changes hit them alike; best pass kept.
    fns = {"filterpy": f_filterpy, "central": f_central, "reference": lambda: f_central(ReferenceCentralKF),
           "critical": f_critical, "simulate": lambda: simulate(model, modes, seed=0, reduced=reduced)}
    best = dict.fromkeys(fns, np.inf)
    for rep in range(R):
        for name, fn in fns.items():
            if name == "simulate" and rep >= max(1, R // 2):
                continue
            t0 = time.perf_counter()
            inner = fn()
            best[name] = min(best[name], inner if name == "critical" else time.perf_counter() - t0)
    t_fp, t_kf, t_ref, t_crit, t_sim = (best[k] / T for k in ("filterpy", "central", "reference", "critical",
                                                               "simulate"))

    xf, Pf = filterpy_run(model, modes, ys, us, KalmanFilter)
    xc, Pc = central_run(model, modes, ys, us)
    dx = float(np.max(np.abs(xf - xc)) / max(1.0, np.max(np.abs(xf))))
    dP = float(np.max(np.abs(Pf - Pc)) / np.max(np.abs(Pf)))

    rows = [("FilterPy KalmanFilter predict + update (Joseph)", t_fp),
            ("CentralKF.step (centralized baseline)", t_kf),
            ("CentralKF.step before this change (frozen copy)", t_ref),
            ("defender critical path, m = 10 (Defender.step, prepared)", t_crit),
            ("whole in-process step (plant, 10 filters, defender)", t_sim)]
    print(f"paper model n = {model.n}, m = {model.m}; {T} steps, best of {R}; BLAS threads "
          f"{os.environ.get('OPENBLAS_NUM_THREADS')}; filterpy {filterpy.__version__}, numpy {np.__version__}")
    print(f"{'':58s} {'us/step':>9s} {'x FilterPy':>11s}")
    for name, t in rows:
        print(f"{name:58s} {t * 1e6:9.1f} {t / t_fp:11.2f}")
    goal1, goal2 = t_kf <= t_fp, t_crit <= 3 * t_fp
    print(f"target CentralKF <= FilterPy: {'met' if goal1 else 'not met'} ({t_kf / t_fp:.2f} x); "
          f"critical path <= 3 x FilterPy: {'met' if goal2 else 'not met'} ({t_crit / t_fp:.2f} x)")
    print(f"CentralKF vs FilterPy on the same readings: max |dx| / max |x| = {dx:.2e}, "
          f"max |dP| / max |P| = {dP:.2e}")
    if args.json:
        out = {"steps": T, "repeats": R, "us_per_step": {name: t * 1e6 for name, t in rows},
               "ratio_central_over_filterpy": t_kf / t_fp, "ratio_critical_over_filterpy": t_crit / t_fp,
               "targets_met": {"central_no_slower": goal1, "critical_within_3x": goal2},
               "agreement": {"x_rel": dx, "P_rel": dP}}
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
