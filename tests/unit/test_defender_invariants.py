"""Values and invariants of mtd/defender.py and its precision guard (mtd/resilient.py) checked against
independent references (brute force by definition, closed forms, a hand-written pipeline): the checks
the mutation run over them found missing (docs/mutation.md). Small models, a few steps each: every
test here runs well under a second."""

from __future__ import annotations

import numpy as np
import pytest

from mtd.control import lqr_gains
from mtd.defender import Defender, DefenderConfig
from mtd.detect import CentralDetector, SensorDetectors
from mtd.filters import CentralKF, CrossCovarianceLedger, ReducedFilter, reduce_all
from mtd.fusion import Quarantine, fuse_gls
from mtd.plant import Plant
from mtd.resilient import UNIT_ROUNDOFF, Z_ROUNDING, PrecisionGate, precision_margin, precision_margins, robust_alarms
from mtd.schedule import Schedule


# --- the precision guard: PrecisionGate against its definition ---------------------------------------

def _gate_brute_force(ks, losts, margins, alarms, stats, thr, horizon, window):
    """Obeyed alarms and blind flags step by step from the definition, by looking back over the whole
    history: blind at k when some step j <= k lost precision and k - (the last such j) < horizon; a
    sensor's margin is its largest over the current run of blind steps; while blind an alarm is obeyed
    only if sqrt(g) - sqrt(window) Z_ROUNDING margin > sqrt(gamma)."""
    out = []
    lost_steps: list[int] = []
    blind_hist: list[bool] = []
    for i, k in enumerate(ks):
        if losts[i]:
            lost_steps.append(k)
        blind = bool(lost_steps) and k - lost_steps[-1] < horizon
        blind_hist.append(blind)
        if not blind:
            out.append((alarms[i].copy(), False))
            continue
        start = i
        while start > 0 and blind_hist[start - 1]:
            start -= 1
        margin = np.max(np.stack(margins[start:i + 1]), axis=0)
        robust = np.sqrt(stats[i]) - np.sqrt(window) * Z_ROUNDING * margin > np.sqrt(thr[i])
        out.append((alarms[i] & robust, True))
    return out


@pytest.mark.parametrize("seed", range(4))
def test_precision_gate_equals_its_definition_on_random_histories(seed):
    """Random lost flags (runs of lost and clean steps), margins spanning the robust boundary, random
    alarms: the gate's obeyed alarms and blind flag equal the look-back definition at every step."""
    rng = np.random.default_rng(seed)
    m, horizon, window, steps = 4, 3 + seed % 3, 2 + seed % 2, 60
    ks = list(range(steps))
    losts = list(rng.random(steps) < 0.12)
    stats = [rng.uniform(0, 400, m) for _ in ks]
    thr = [np.full(m, 25.0) for _ in ks]
    # err = sqrt(window) 1e4 margin against sqrt(g) - 5 in [-5, 15]: margins up to 1e-3 cross it
    margins = [rng.uniform(0, 1e-3, m) * (rng.random(m) < 0.7) for _ in ks]
    alarms = [rng.random(m) < 0.6 for _ in ks]
    gate = PrecisionGate((m,), horizon, window)
    want = _gate_brute_force(ks, losts, margins, alarms, stats, thr, horizon, window)
    n_blind = n_dropped = 0
    for i, k in enumerate(ks):
        obeyed, blind = gate.obey(k, losts[i], margins[i], alarms[i], stats[i], thr[i])
        assert bool(blind) == want[i][1], k
        assert obeyed.tolist() == want[i][0].tolist(), k
        n_blind += want[i][1]
        n_dropped += int((alarms[i] & ~want[i][0]).sum())
    # the histories exercise both branches: blind steps with dropped alarms, and clean steps
    assert 0 < n_blind < steps and n_dropped > 0


def test_robust_alarms_on_the_boundary_and_with_negative_statistics():
    """Strictly above: sqrt(g) - sqrt(T) Z margin equal to sqrt(gamma) is no robust alarm; a negative
    statistic (rounding of an empty window) counts as 0, never as NaN."""
    # sqrt(g) = 7, sqrt(T) Z margin = 2 * 1e4 * 1e-4 = 2, sqrt(gamma) = 5: 7 - 2 = 5, not above
    assert robust_alarms(np.array([49.0]), np.array([25.0]), 4, np.array([1e-4])).tolist() == [False]
    assert robust_alarms(np.array([49.0]), np.array([24.99]), 4, np.array([1e-4])).tolist() == [True]
    # window enters as sqrt(window): with T = 9 the same margin costs 3, with T = 1 only 1
    assert robust_alarms(np.array([49.0]), np.array([16.5]), 9, np.array([1e-4])).tolist() == [False]
    assert robust_alarms(np.array([49.0]), np.array([35.0]), 1, np.array([1e-4])).tolist() == [True]
    assert robust_alarms(np.array([-1.0]), np.array([0.0]), 4, np.array([0.0])).tolist() == [False]
    out = robust_alarms(np.array([-1.0, 4.0]), np.array([-1.0, 1.0]), 4, np.array([0.0, 0.0]))
    assert out.dtype == bool


def test_precision_margins_closed_form_per_sensor():
    """u (|y_s| + sum_j |C_sj| |x_j|) / sigma_s by hand, with NaN readings and estimates read as 0."""
    y = np.array([3.0, -2.0, np.nan])
    C = np.array([[1.0, -2.0], [0.5, 0.0], [-1.0, 1.0]])
    x = np.array([-4.0, np.nan])
    sd = np.array([2.0, 0.5, 1.0])
    want = UNIT_ROUNDOFF * np.array([(3 + 4) / 2.0, (2 + 2) / 0.5, (0 + 4) / 1.0])
    np.testing.assert_allclose(precision_margins(y, C, x, sd), want, rtol=1e-15)
    assert precision_margin(y, C, x, sd) == pytest.approx(want.max(), rel=1e-15)
    assert UNIT_ROUNDOFF == 2.0 ** -53


def test_precision_gate_on_a_batch_keeps_scenarios_apart():
    """Shape (S, m): one scenario losing precision makes only that scenario blind; the others obey
    every alarm and keep a zero margin."""
    gate = PrecisionGate((3, 2), horizon=2, window=4)
    alarms = np.ones((3, 2), dtype=bool)
    stats = np.full((3, 2), 49.0)
    thr = np.full((3, 2), 25.0)
    margins = np.array([[0.0, 0.0], [1e-4, 2e-4], [0.0, 0.0]])   # err 2 and 4 against 7 - 5 = 2
    obeyed, blind = gate.obey(0, np.array([False, True, False]), margins, alarms, stats, thr)
    assert blind.tolist() == [False, True, False]
    assert obeyed.tolist() == [[True, True], [False, False], [True, True]]
    np.testing.assert_array_equal(gate.margin, [[0, 0], [1e-4, 2e-4], [0, 0]])
    # one step later (horizon 2) still blind with the margin kept; two later not blind, margin reset
    obeyed, blind = gate.obey(1, np.zeros(3, bool), np.zeros((3, 2)), alarms, stats, thr)
    assert blind.tolist() == [False, True, False] and not obeyed[1].any()
    obeyed, blind = gate.obey(2, np.zeros(3, bool), np.zeros((3, 2)), alarms, stats, thr)
    assert not blind.any() and obeyed.all() and not gate.margin.any()
    assert gate.ever.tolist() == [False, True, False] and gate.lost_at.tolist() == [-1, 0, -1]


# --- Defender.step against the pipeline written out by hand ------------------------------------------

def _modes(model, steps, seed):
    return Schedule(bytes([seed + 1]) * 16, model.n_modes, model.epoch_length, model.n).modes(steps)


#: messages lost on purpose: sensor 2 (the only one that sees the whole state) with 0, then all three
FORCED_LOSSES = {20: {0, 2}, 21: {2}, 30: {0, 1, 2}, 31: {0, 1, 2}}


def _run_inputs(model, steps, seed, *, bias_sensor=1, bias=(6, 9), lose=0.15, skip=0.1):
    """Per step: mode, prev, the local filters' messages (some lost, some skipped updates), readings
    (NaN where the message was lost), the update mask. An on-off bias on one sensor (quarantined, then
    readmitted by the policy). Feedback is not applied to the plant: the inputs u are given per step."""
    rng = np.random.default_rng(seed)
    modes = _modes(model, steps, seed)
    plant = Plant(model, np.random.default_rng(seed + 100))
    filters = [ReducedFilter(rm) for rm in reduce_all(model)]
    us = [rng.standard_normal(model.p) * 0.3 for _ in range(steps)]
    out = []
    for k in range(steps):
        mode, prev = int(modes[k]), int(modes[k - 1]) if k else None
        u_prev = us[k - 1] if k else None
        y = plant.read(mode)
        if bias[0] <= k < bias[1]:
            y[bias_sensor] += 40.0
        updated = rng.random(model.m) > skip
        est = {}
        for s, f in enumerate(filters):
            if updated[s]:
                e = f.step(float(y[s]), mode, prev, u_prev)
                est[s] = (e.zeta, e.z)
            else:
                est[s] = (f.skip(mode, prev, u_prev), 0.0)
        readings = y.copy()
        lost = set(np.flatnonzero(rng.random(model.m) < lose).tolist()) | FORCED_LOSSES.get(k, set())
        for s in lost:
            est.pop(int(s))
            readings[s] = np.nan
        out.append((k, mode, prev, u_prev, est, readings, updated))
        plant.advance(mode, us[k])
    return out


def _reference(model, cfg, inputs):
    """The step of mtd/defender.py's docstring from the parts: detectors -> quarantine -> ledger ->
    GLS fusion of the active sensors that delivered (prediction A x + B u along what they miss) ->
    centralized KF on the same sensors -> its detector -> u = -L x."""
    reduced = reduce_all(model)
    det = SensorDetectors(model.m, cfg.window, cfg.alpha)
    quar = Quarantine(model.m, strikes=cfg.strikes, readmit_after=cfg.readmit_after)
    ledger = CrossCovarianceLedger(model, reduced)
    kf = CentralKF(model)
    cdet = CentralDetector(cfg.central_window, cfg.central_alpha)
    L = lqr_gains(model) if cfg.feedback else None
    x_last = None
    rows = []
    for k, mode, prev, u_prev, est, readings, updated in inputs:
        received = np.array([s in est for s in range(model.m)])
        z = np.array([est[s][1] if s in est else 0.0 for s in range(model.m)])
        alarms, stats, thr = det.update(z, received)
        events = quar.update(k, alarms, stats, thr, received)
        used = tuple(int(s) for s in range(model.m) if received[s] and not quar.quarantined[s])
        P = ledger.step(mode, prev, updated)
        pred = None
        if x_last is not None:
            a = prev if prev is not None else mode
            pred = model.A[a] @ x_last + (model.B[a] @ u_prev if u_prev is not None else 0.0)
        if used:
            idx = np.concatenate([np.arange(ledger.slices[s].start, ledger.slices[s].stop) for s in used])
            fused = fuse_gls([reduced[s].T_o for s in used], [est[s][0] for s in used], P[np.ix_(idx, idx)],
                             eps_rel=cfg.eps_rel, prediction=pred)
            x, Pf, degraded = fused.x, fused.P, fused.degraded
        else:
            x = np.zeros(model.n) if pred is None else pred
            Pf, degraded = np.full((model.n, model.n), np.nan), True
        c = kf.step(np.nan_to_num(readings), mode, prev, u_prev, used=np.array(used, dtype=int))
        c_alarm, c_stat, c_thr = cdet.update(c.z)
        u = None if L is None else -L[mode] @ x
        rows.append(dict(x=x, P=Pf, degraded=degraded, x_kf=c.x, P_kf=c.P, stats=stats, thr=thr, alarms=alarms,
                         c=(bool(c_alarm), c_stat, c_thr), used=used, u=u,
                         quarantined=tuple(int(s) for s in np.flatnonzero(quar.quarantined)),
                         events=[(e.sensor, e.action, e.reason) for e in events]))
        x_last = x
    return rows


def _check_equal(res, want, k):
    np.testing.assert_allclose(res.x_fused, want["x"], rtol=1e-9, atol=1e-9, err_msg=f"x k={k}")
    np.testing.assert_allclose(res.P_fused, want["P"], rtol=1e-9, atol=1e-12, err_msg=f"P k={k}")
    np.testing.assert_allclose(res.x_kf, want["x_kf"], rtol=1e-9, atol=1e-9, err_msg=f"x_kf k={k}")
    np.testing.assert_allclose(res.P_kf, want["P_kf"], rtol=1e-9, atol=1e-12, err_msg=f"P_kf k={k}")
    np.testing.assert_allclose(res.stats, want["stats"], rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(res.thresholds, want["thr"])
    assert res.alarms.tolist() == want["alarms"].tolist(), k
    assert (res.central_alarm, res.central_stat, res.central_threshold) == pytest.approx(want["c"], rel=1e-9)
    assert res.used == want["used"] and res.quarantined == want["quarantined"], k
    assert res.degraded == want["degraded"], k
    assert [(e.sensor, e.action, e.reason) for e in res.events] == want["events"], k
    if want["u"] is None:
        assert res.u is None
    else:
        np.testing.assert_allclose(res.u, want["u"], rtol=1e-9, atol=1e-9)


CONFIGS = [
    DefenderConfig(window=3, alpha=1e-4, central_window=2, central_alpha=1e-2, strikes=2, readmit_after=3,
                   feedback=True),
    DefenderConfig(window=1, alpha=1e-3, central_window=4, central_alpha=1e-3, eps_rel=1e-6),
]


@pytest.mark.parametrize("cfg", CONFIGS, ids=["strikes-readmit-feedback", "window1"])
def test_step_equals_the_pipeline_built_from_its_parts(small_model, cfg):
    """Over 40 steps with lost messages, skipped updates, known inputs and an on-off bias (quarantined
    after ``strikes`` alarms, readmitted by the policy), every field of every step equals the hand-built
    pipeline: fused and centralized estimates and covariances, statistics, thresholds, alarms, the
    central detector, the fused and quarantined sets, the events and the feedback input. The
    defaults are not used, so a setting that does not reach its part changes the numbers."""
    inputs = _run_inputs(small_model, 40, 3)
    want = _reference(small_model, cfg, inputs)
    d = Defender(small_model, cfg)
    results = [d.step(*row) for row in inputs]
    for k, (res, w) in enumerate(zip(results, want, strict=True)):
        _check_equal(res, w, k)
        assert res.k == k and res.x_resilient is res.x_fused or np.array_equal(res.x_resilient, res.x_fused)
        assert (res.resilient, res.resilient_source, res.safe) == (False, "fusion", None)
        assert np.isnan(res.z[[s not in inputs[k][4] for s in range(small_model.m)]]).all()
    # the scenario exercises what it claims
    kinds = {e[1] for w in want for e in w["events"]}
    assert kinds == {"quarantine", "readmit"} or cfg.readmit_after is None
    assert any(w["degraded"] for w in want) and any(not w["degraded"] for w in want)
    assert any(len(w["used"]) < small_model.m for w in want) and want[30]["used"] == ()
