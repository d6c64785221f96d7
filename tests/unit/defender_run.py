"""What tests of the defender's paths share: one step of the sensors' local filters with lost
readings and lost messages, and the numbers of a step's result to compare."""

from __future__ import annotations

import numpy as np


def step_fields(res):
    """The numbers of a StepResult that two paths must give alike."""
    return (res.x_fused, res.P_fused, res.x_kf, res.P_kf, res.stats, res.thresholds, res.alarms,
            np.array([res.central_stat, res.central_threshold]), res.u if res.u is not None else np.zeros(0))


def local_estimates(filters, y, mode, prev, u, rng):
    """Every local filter's step k, with about 5 % of the sensors skipping their update (a lost
    reading: predict only) and about 5 % of the messages lost on the way. Returns (updated, estimates
    as the defender takes them). Draws from ``rng`` in that order."""
    m = len(filters)
    updated = rng.random(m) > 0.05
    est = {}
    for s, f in enumerate(filters):
        if updated[s]:
            e = f.step(y[s], mode, prev, u)
            est[s] = (e.zeta, e.z)
        else:
            est[s] = (f.skip(mode, prev, u), 0.0)
    for s in np.flatnonzero(rng.random(m) < 0.05):
        est.pop(int(s), None)
    return updated, est
