"""Values and invariants of mtd/defender.py and its precision guard (mtd/resilient.py) checked against
independent references (brute force by definition, closed forms, a hand-written pipeline): the checks
the mutation run over them found missing (docs/mutation.md). Small models, a few steps each: every
test here runs well under a second."""

from __future__ import annotations

import numpy as np
import pytest

from mtd.control import lqr_gains
from mtd.defender import Defender, DefenderConfig
from mtd.exclusion import ExclusionConfig
from mtd.detect import CentralDetector, SensorDetectors
from mtd.filters import CentralKF, CrossCovarianceLedger, ReducedFilter, reduce_all
from mtd.fusion import Quarantine, fuse_gls, gls_gain
from mtd.plant import Plant
from mtd.resilient import (UNIT_ROUNDOFF, Z_ROUNDING, PrecisionGate, ResilientConfig, enclosing_ball,
                           lasso_decoder, median_decoder, precision_margin, precision_margins, robust_alarms,
                           safe_input)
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


def _run_inputs(model, steps, seed, *, bias_sensor=1, bias=(6, 9), lose=0.15, skip=0.1, readings_at=None,
                ramp=0.0):
    """Per step: mode, prev, the local filters' messages (some lost, some skipped updates), readings
    (NaN where the message was lost), the update mask. An on-off bias on one sensor (quarantined, then
    readmitted by the policy). Feedback is not applied to the plant: the inputs u are given per step.
    ``ramp``: the bias grows by this much per step instead of being 40. ``readings_at``: {k: {sensor: value}} readings carried instead of the ones the filters used (to make
    the precision guard trip on one sensor)."""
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
            y[bias_sensor] += 40.0 if not ramp else ramp * (k - bias[0] + 1)
        updated = rng.random(model.m) > skip
        est = {}
        for s, f in enumerate(filters):
            if updated[s]:
                e = f.step(float(y[s]), mode, prev, u_prev)
                est[s] = (e.zeta, e.z)
            else:
                est[s] = (f.skip(mode, prev, u_prev), 0.0)
        readings = y.copy()
        for s, value in (readings_at or {}).get(k, {}).items():   # a reading field unlike the filter's
            readings[s] = value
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
    gate = PrecisionGate((model.m,), cfg.window, cfg.window)
    sd = np.sqrt(np.diag(model.R))
    x_last = None
    was_lost = False
    rows = []
    for k, mode, prev, u_prev, est, readings, updated in inputs:
        received = np.array([s in est for s in range(model.m)])
        z = np.array([est[s][1] if s in est else 0.0 for s in range(model.m)])
        pred = None
        if x_last is not None:
            a = prev if prev is not None else mode
            pred = model.A[a] @ x_last + (model.B[a] @ u_prev if u_prev is not None else 0.0)
        # precision margins of the sensors not quarantined before this step, by hand (0 for the others)
        x_ref = model.x0 if pred is None else pred
        margins = np.array([0.0 if quar.quarantined[s] else
                            UNIT_ROUNDOFF * (abs(np.nan_to_num(readings[s])) + np.abs(model.C[mode][s]) @ np.abs(x_ref))
                            / sd[s] for s in range(model.m)])
        lost = cfg.precision_tol is not None and margins.max() > cfg.precision_tol
        notices = []
        if lost != was_lost:
            notices.append(("precision_lost" if lost else "precision_ok", margins.max(), np.nanmax(np.abs(readings))))
            was_lost = lost
        alarms, stats, thr = det.update(z, received)
        obeyed, _blind = gate.obey(k, lost, margins, alarms, stats, thr)
        events = quar.update(k, obeyed, stats, thr, received)
        used = tuple(int(s) for s in range(model.m) if received[s] and not quar.quarantined[s])
        P = ledger.step(mode, prev, updated)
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
                         events=[(e.sensor, e.action, e.reason) for e in events], margin=margins.max(), lost=lost,
                         notices=notices, dropped=int((alarms & ~obeyed).sum())))
        x_last = x
    return rows


def _check_equal(res, want, k, tol):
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
    assert res.precision_margin == pytest.approx(want["margin"], rel=1e-12, abs=1e-300), k
    assert res.precision_lost == want["lost"], k
    assert [n.kind for n in res.notices] == [n[0] for n in want["notices"]], k
    for n, (_, margin, biggest) in zip(res.notices, want["notices"], strict=True):
        assert n.step == k and n.detail["tolerance"] == tol
        assert n.detail["margin"] == pytest.approx(margin, rel=1e-12)
        assert n.detail["max_abs_reading"] == biggest
    if want["u"] is None:
        assert res.u is None
    else:
        np.testing.assert_allclose(res.u, want["u"], rtol=1e-9, atol=1e-9)


CONFIGS = [
    DefenderConfig(window=3, alpha=1e-4, central_window=2, central_alpha=1e-2, strikes=2, readmit_after=3,
                   feedback=True),
    DefenderConfig(window=1, alpha=1e-3, central_window=4, central_alpha=1e-3, eps_rel=1e-6),
]


#: the reading of sensor 2 (whose own filter saw an ordinary one) at 1e13 on two steps: precision lost
#: there and for a window after, sensor 2's moderate alarms meanwhile not obeyed
PRECISION_TRIP = {12: {2: 1e13}, 13: {2: -1e13}}


@pytest.mark.parametrize("cfg, readings_at", [(CONFIGS[0], None), (CONFIGS[1], None), (CONFIGS[0], PRECISION_TRIP)],
                         ids=["strikes-readmit-feedback", "window1", "precision-trip"])
def test_step_equals_the_pipeline_built_from_its_parts(small_model, cfg, readings_at):
    """Over 40 steps with lost messages, skipped updates, known inputs and an on-off bias (quarantined
    after ``strikes`` alarms, readmitted by the policy), every field of every step equals the hand-built
    pipeline: fused and centralized estimates and covariances, statistics, thresholds, alarms, the
    central detector, the fused and quarantined sets, the events and the feedback input. The
    defaults are not used, so a setting that does not reach its part changes the numbers."""
    inputs = (_run_inputs(small_model, 40, 3) if readings_at is None else
              _run_inputs(small_model, 40, 3, bias_sensor=2, bias=(12, 16), readings_at=readings_at))
    want = _reference(small_model, cfg, inputs)
    d = Defender(small_model, cfg)
    results = [d.step(*row) for row in inputs]
    for k, (res, w) in enumerate(zip(results, want, strict=True)):
        _check_equal(res, w, k, cfg.precision_tol)
        assert res.k == k and res.x_resilient is res.x_fused or np.array_equal(res.x_resilient, res.x_fused)
        assert (res.resilient, res.resilient_source, res.safe) == (False, "fusion", None)
        assert np.isnan(res.z[[s not in inputs[k][4] for s in range(small_model.m)]]).all()
    # the scenario exercises what it claims
    kinds = {e[1] for w in want for e in w["events"]}
    assert kinds == {"quarantine", "readmit"} or cfg.readmit_after is None
    assert any(w["degraded"] for w in want) and any(not w["degraded"] for w in want)
    assert any(len(w["used"]) < small_model.m for w in want) and want[30]["used"] == ()
    if readings_at is not None:
        assert [n[0] for w in want for n in w["notices"]] == ["precision_lost", "precision_ok"]
        assert sum(w["dropped"] for w in want) > 0


# --- configuration and construction -------------------------------------------------------------

@pytest.mark.parametrize("kwargs, match", [
    (dict(alpha=0.0), "alpha must be a false-alarm probability"),
    (dict(alpha=1.0), "alpha must be a false-alarm probability"),
    (dict(central_alpha=0.0), "central_alpha must be a false-alarm probability"),
    (dict(central_alpha=1.0), "central_alpha must be a false-alarm probability"),
    (dict(window=0), "detector windows must be >= 1"),
    (dict(central_window=0), "detector windows must be >= 1"),
    (dict(precision_tol=0.0), "precision_tol must be in"),
    (dict(precision_tol=1.0), "precision_tol must be in"),
])
def test_config_refuses_each_bad_setting(kwargs, match):
    with pytest.raises(ValueError, match=match):
        DefenderConfig(**kwargs)


def test_config_accepts_the_edges_inside_its_ranges():
    """The open intervals' insides right next to the ends, windows of 1, no precision check."""
    DefenderConfig(alpha=1e-300, central_alpha=1 - 1e-12, window=1, central_window=1, precision_tol=None)
    DefenderConfig(precision_tol=1e-300)
    DefenderConfig(precision_tol=1 - 1e-12)


def test_construction_wires_each_setting_to_its_part(small_model):
    """The detectors, the quarantine, the precision gate and the noise scale take the configured
    values; feedback gains only with feedback; the resilient estimate only with exclusion."""
    cfg = DefenderConfig(window=4, strikes=3, readmit_after=7, feedback=True)
    d = Defender(small_model, cfg)
    assert (d.quarantine.strikes, d.quarantine.readmit_after) == (3, 7)
    np.testing.assert_array_equal(d.L, lqr_gains(small_model))
    np.testing.assert_allclose(d._noise_sd, np.sqrt(np.diag(small_model.R)), rtol=1e-15)
    assert (d._gate.horizon, d._gate.window) == (4, 4) and d._taint_horizon == 4
    assert d.resilient_config is None and d.exclusion is None and d._cand_index == {}
    assert d._res_alive.shape == (0,)
    assert Defender(small_model, DefenderConfig()).L is None
    # with exclusion: the longest memory of any deciding test is the taint horizon
    for windows, glr, want in [((2, 3), 5, small_model.epoch_length), ((2, 20), 5, 20), ((2,), 30, 30)]:
        ex = ExclusionConfig(q=1, windows=windows, glr_window=glr)
        d = Defender(small_model, DefenderConfig(window=3, exclusion=ex))
        assert d._taint_horizon == max(3, want) and d._gate.horizon == d._taint_horizon and d._gate.window == 3
        assert d.resilient_config is DefenderConfig().resilient or d.resilient_config == ResilientConfig()
        assert d._cand_index == {c: i for i, c in enumerate(d.exclusion.candidates)}
        assert d._res_alive.shape == (d.exclusion.n_candidates,) and not d._res_alive.any()


# --- checkpoint, restore, rejoin -------------------------------------------------------------------

def _fields(res):
    return [res.x_fused, res.P_fused, res.x_kf, res.P_kf, res.stats, res.thresholds, res.alarms,
            np.array([res.central_stat, res.central_threshold, res.central_alarm]),
            np.zeros(0) if res.u is None else res.u, np.array(res.used), np.array(res.quarantined)]


def test_restore_of_a_checkpoint_continues_bit_for_bit(small_model):
    """A defender restored from another's checkpoint (taken mid-run, with a sensor quarantined and
    feedback on) gives the same results at every later step as the one that went on."""
    cfg = DefenderConfig(window=3, alpha=1e-4, central_window=2, central_alpha=1e-2, strikes=2, readmit_after=3,
                         feedback=True)
    inputs = _run_inputs(small_model, 30, 5, bias=(3, 12))
    a = Defender(small_model, cfg)
    for row in inputs[:8]:
        a.step(*row)
    assert a.quarantine.quarantined.any()
    state = a.checkpoint()
    assert state["last"]["k"] == 7 and "x_resilient" in state["last"]
    b = Defender(small_model, cfg)
    b.restore(state)
    assert b.last.k == 7 and np.array_equal(b.last.x_fused, a.last.x_fused)
    assert b.last.x_fused is not a.last.x_fused
    for row in inputs[8:]:
        ra, rb = a.step(*row), b.step(*row)
        for fa, fb in zip(_fields(ra), _fields(rb), strict=True):
            assert np.array_equal(fa, fb, equal_nan=True), row[0]
        assert [(e.sensor, e.action) for e in ra.events] == [(e.sensor, e.action) for e in rb.events]
        assert rb.notices == [] and ra.notices == []


def test_a_restored_prediction_uses_the_published_estimate(small_model):
    """The checkpoint keeps the last published (resilient) estimate beside the fused one; a restored
    defender predicts its published estimate from it, its fused one from x_fused."""
    cfg = DefenderConfig(exclusion=ExclusionConfig(q=1))
    inputs = _run_inputs(small_model, 6, 2, bias=(0, 0), lose=0.0, skip=0.0)
    a = Defender(small_model, cfg)
    for row in inputs[:3]:
        a.step(*row)
    state = a.checkpoint()
    assert np.array_equal(state["last"]["x_resilient"], a.last.x_resilient)
    state["last"]["x_resilient"] = state["last"]["x_resilient"] + 1.0   # a different published estimate
    b = Defender(small_model, cfg)
    b.restore(state)
    np.testing.assert_array_equal(b.last.x_resilient, a.last.x_resilient + 1.0)
    np.testing.assert_array_equal(b.last.x_fused, a.last.x_fused)
    assert b.last.k == 2 and np.isnan(b.last.P_fused).all() and b.last.P_fused.shape == (small_model.n,) * 2
    # the candidate filters restart from the last fused estimate with 100 P0 and hold off two epochs
    bank = b.exclusion
    assert bank.holdoff == 2 * small_model.epoch_length and bank.x is None and bank.P is None
    np.testing.assert_allclose(bank.x0, bank._Pi @ a.last.x_fused, rtol=1e-12)
    np.testing.assert_allclose(bank.P0, bank._Pi @ (100.0 * small_model.P0) @ bank._Pi, rtol=1e-12)
    del state["last"]["x_resilient"]
    c = Defender(small_model, cfg)
    c.restore(state)
    assert c.last.x_resilient is None


def test_restore_of_the_precision_state(small_model):
    """The gate's history comes back as it was checkpointed; a checkpoint without per-sensor margins
    (older) makes every sensor as blind as the worst (inf) when precision had been lost, else 0."""
    d = Defender(small_model, DefenderConfig())
    d._res_active, d._res_clean, d._safe_active, d._precision_lost = True, 3, True, True
    d._gate.ever, d._gate.lost_at = np.asarray(True), np.asarray(5, dtype=np.int64)
    d._gate.margin = np.array([1e-3, 0.0, 2e-3])
    state = d.checkpoint()
    assert state["resilient"] == {**state["resilient"], "active": True, "clean": 3, "safe": True,
                                  "precision_lost": True, "lost_at": 5}
    e = Defender(small_model, DefenderConfig())
    e.restore(state)
    assert (e._res_active, e._res_clean, e._safe_active, e._precision_lost) == (True, 3, True, True)
    assert bool(e._gate.ever) and int(e._gate.lost_at) == 5
    np.testing.assert_array_equal(e._gate.margin, [1e-3, 0.0, 2e-3])
    old = {**state, "resilient": {k: v for k, v in state["resilient"].items() if k != "blind_margin"}}
    e.restore(old)
    assert np.isinf(e._gate.margin).all() and e._gate.margin.shape == (small_model.m,)
    never = Defender(small_model, DefenderConfig()).checkpoint()
    assert never["resilient"]["lost_at"] is None and never["last"] is None
    del never["resilient"]["blind_margin"]
    e.restore(never)
    assert not bool(e._gate.ever) and int(e._gate.lost_at) == -1 and not e._gate.margin.any()
    assert e._gate.margin.shape == (small_model.m,) and e.last is None
    assert (e._res_active, e._res_clean, e._safe_active, e._precision_lost) == (False, 0, False, False)
    e.restore({k: v for k, v in never.items() if k != "resilient"})
    assert (e._res_active, e._res_clean) == (False, 0)


def test_rejoin_starts_what_depends_on_data_afresh(small_model):
    """After rejoin: no previous estimate (the next is fused from the local estimates alone, as at
    step 0), the centralized filter from x0 with 100 P0, the candidate filters restarted and held off
    for two epochs; the ledger is kept (data independent)."""
    cfg = DefenderConfig(exclusion=ExclusionConfig(q=1))
    inputs = _run_inputs(small_model, 12, 4, bias=(0, 0), lose=0.0, skip=0.0)
    d = Defender(small_model, cfg)
    for row in inputs[:6]:
        d.step(*row)
    d.prepare(inputs[6][1], inputs[5][1])
    ledger_P = d.ledger.P
    d.rejoin()
    assert d.last is None and d._prepared is None and d._next is None and d.ledger.P is ledger_P
    np.testing.assert_array_equal(d.central.x, small_model.x0)
    assert d.central.x is not small_model.x0
    np.testing.assert_array_equal(d.central.P, 100.0 * small_model.P0)
    assert d.exclusion.holdoff == 2 * small_model.epoch_length and d.exclusion.x is None
    np.testing.assert_allclose(d.exclusion.x0, d.exclusion._Pi @ small_model.x0, rtol=1e-12)
    np.testing.assert_allclose(d.exclusion.P0, d.exclusion._Pi @ (100 * small_model.P0) @ d.exclusion._Pi)
    # the next step: the centralized filter predicts from x0 / 100 P0; fusion has no prediction
    k, mode, prev, u_prev, est, readings, updated = inputs[6]
    kf = CentralKF(small_model)
    kf.x, kf.P = small_model.x0.copy(), 100.0 * small_model.P0
    want = kf.step(readings, mode, prev, u_prev)
    res = d.step(k, mode, prev, u_prev, est, readings, updated)
    np.testing.assert_allclose(res.x_kf, want.x, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(res.P_kf, want.P, rtol=1e-9, atol=1e-12)
    ref = Defender(small_model, cfg)
    ref.ledger.P = ledger_P
    np.testing.assert_allclose(res.x_fused, ref.step(k, mode, prev, u_prev, est, readings, updated).x_fused,
                               rtol=1e-12, atol=1e-12)


# --- prepare, and the exclusion bank's steps inside the defender -------------------------------------

def _same_resilient(ra, rb):
    assert np.array_equal(ra.x_resilient, rb.x_resilient)
    assert (ra.resilient, ra.resilient_source, ra.safe, ra.n_accepted, ra.accepted) == (
        rb.resilient, rb.resilient_source, rb.safe, rb.n_accepted, rb.accepted)
    assert np.array_equal(ra.resilient_radius, rb.resilient_radius, equal_nan=True)


@pytest.mark.parametrize("seed", [0, 1])
def test_prepared_steps_with_exclusion_equal_unprepared_steps(small_model, seed):
    """With identification by exclusion, a ramp attack (resilient estimate on, then identified), lost
    messages (the bank skips those steps) and wrong guesses of the next mode, a defender that prepares
    every step gives the same estimates, decisions and resilient estimate as one that never does; and
    a prepared covariance step that fits is not computed again."""
    rng = np.random.default_rng(seed)
    inputs = _run_inputs(small_model, 36, 3, bias=(4, 36), ramp=0.5, lose=0.08, skip=0.0)
    cfg = DefenderConfig(exclusion=ExclusionConfig(q=1, glr_window=10), resilient=ResilientConfig(release=2))
    prepared, plain = Defender(small_model, cfg), Defender(small_model, cfg)
    calls = {"n": 0}
    real = prepared.exclusion.advance_covariance

    def counting(*a, **kw):
        calls["n"] += 1
        return real(*a, **kw)

    prepared.exclusion.advance_covariance = counting
    expected_calls, wrong, on = 0, False, 0
    for i, row in enumerate(inputs):
        complete = all(s in row[4] for s in range(small_model.m))
        # the step advances the covariances itself only when nothing fitting was prepared
        expected_calls += complete and (i == 0 or wrong)
        ra, rb = prepared.step(*row), plain.step(*row)
        for fa, fb in zip(_fields(ra), _fields(rb), strict=True):
            assert np.array_equal(fa, fb, equal_nan=True), i
        _same_resilient(ra, rb)
        on += ra.resilient
        assert [(e.sensor, e.reason) for e in ra.events] == [(e.sensor, e.reason) for e in rb.events]
        assert [n.kind for n in ra.notices] == [n.kind for n in rb.notices]
        if i + 1 < len(inputs):
            nxt = inputs[i + 1][1]
            wrong = bool(rng.random() < 0.2)
            prepared.prepare((nxt + 1) % small_model.n_modes if wrong else nxt, row[1])
            expected_calls += 1
            assert prepared._prepared_k == i + 1 and prepared._prepared is not None
    assert calls["n"] == expected_calls
    assert plain.quarantine.quarantined[1] and on > 0
    assert sum(all(s in row[4] for s in range(small_model.m)) for row in inputs) < len(inputs)


def test_readmit_returns_the_sensor_to_fusion(small_model):
    d = Defender(small_model, DefenderConfig())
    assert d.readmit(0, 1) == []
    d.quarantine.quarantine(0, 1, "operator")
    ev = d.readmit(3, 1)
    assert [(e.step, e.sensor, e.action, e.reason) for e in ev] == [(3, 1, "readmit", "operator")]
    assert not d.quarantine.quarantined.any()


# --- what the defender does when its numbers fail -----------------------------------------------

def _indefinite(P, negative):
    """P with its smallest eigenvalue replaced by ``negative`` times its largest."""
    w, V = np.linalg.eigh(P)
    return V @ np.diag(np.r_[negative * w.max(), w[1:]]) @ V.T


def test_fusion_gain_widens_eps_step_by_step_then_predicts(small_model):
    """A positive definite block: the plain GLS gain (eps_rel of the config), nothing said. Indefinite
    by 1e-8 of its scale: eps x 1e3 is the first that works; by 1e-5: eps x 1e6; by 1: no eps tried
    works and the gain is the prediction's (nothing fused)."""
    cfg = DefenderConfig(eps_rel=1e-10)
    d = Defender(small_model, cfg)
    used = (0, 1, 2)
    idx, T_blocks, _lost = d._layout(used)
    rng = np.random.default_rng(1)
    F = rng.standard_normal((len(idx), len(idx)))
    P = F @ F.T + np.eye(len(idx))
    g = d._fusion_gain(P, used)
    want = gls_gain(T_blocks, P, eps_rel=1e-10, used=used)
    np.testing.assert_allclose(g.G, want.G, rtol=1e-12, atol=1e-14)
    assert d._gain_trouble is None and g.used == used
    for negative, said in [(-1e-8 * 1.0, "eps scaled by 1000"), (-1e-5, "eps scaled by 1e+06")]:
        g = d._fusion_gain(_indefinite(P, negative), used)
        assert d._gain_trouble == f"the ledger's block is not positive definite: {said}"
        assert g.used == used and g.G.shape == (small_model.n, len(idx))
        d._gain_trouble = None
    g = d._fusion_gain(_indefinite(P, -1.0), used)
    assert d._gain_trouble == "the ledger's block is not positive definite at any eps tried: prediction only"
    assert g.used == () and g.G.shape == (small_model.n, 0) and g.degraded
    # no sensor: the prediction's gain, nothing said
    d._gain_trouble = None
    g = d._fusion_gain(P, ())
    assert g.G.shape == (small_model.n, 0) and d._gain_trouble is None


def test_a_regularised_gain_is_said_once_in_the_steps_notices(small_model):
    """The step whose ledger block needed a larger eps carries one gain_regularised notice with the
    reason; the next step none."""
    inputs = _run_inputs(small_model, 4, 1, bias=(0, 0), lose=0.0, skip=0.0)
    d = Defender(small_model, DefenderConfig())
    d.step(*inputs[0])
    real = d._ledger_next

    def indefinite_once(mode, prev, updated):
        P, gains = real(mode, prev, updated)
        return _indefinite(P, -1e-5), gains

    d._ledger_next = indefinite_once
    res = d.step(*inputs[1])
    assert [(n.step, n.kind, n.detail) for n in res.notices] == [
        (1, "gain_regularised", {"why": "the ledger's block is not positive definite: eps scaled by 1e+06"})]
    d._ledger_next = real
    assert d.step(*inputs[2]).notices == [] and d._gain_trouble is None


def test_a_failing_central_gain_restarts_the_baseline_from_the_prior(small_model):
    """A LinAlgError in the centralized filter's gain: that step's baseline is a fresh filter's first
    step (x0, P0), the notice central_restart comes with it, once."""
    inputs = _run_inputs(small_model, 6, 2, bias=(0, 0), lose=0.0, skip=0.0)
    d = Defender(small_model, DefenderConfig())
    for row in inputs[:3]:
        d.step(*row)
    old = d.central

    def failing(*a, **kw):
        raise np.linalg.LinAlgError("not positive definite")

    old.gain = failing
    k, mode, prev, u_prev, est, readings, updated = inputs[3]
    res = d.step(k, mode, prev, u_prev, est, readings, updated)
    assert d.central is not old
    fresh = CentralKF(small_model).step(readings, mode, prev, u_prev, used=np.arange(small_model.m))
    np.testing.assert_allclose(res.x_kf, fresh.x, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(res.P_kf, fresh.P, rtol=1e-12, atol=1e-12)
    assert [(n.kind, n.detail) for n in res.notices] == [
        ("central_restart", {"why": "the centralized baseline's covariance stopped being positive definite"})]
    assert d.step(*inputs[4]).notices == [] and not d._central_restarted


@pytest.mark.parametrize("where", ["prepare", "step"])
def test_a_failing_candidate_covariance_restarts_the_bank_from_the_last_fused_estimate(small_model, where):
    """advance_covariance raising (in prepare or in the step): the bank restarts from the last fused
    estimate with 100 P0, holds off two epochs, nothing is prepared; the step says why, once."""
    inputs = _run_inputs(small_model, 8, 2, bias=(0, 0), lose=0.0, skip=0.0)
    d = Defender(small_model, DefenderConfig(exclusion=ExclusionConfig(q=1)))
    for row in inputs[:3]:
        d.step(*row)
    bank = d.exclusion

    def failing(*a, **kw):
        raise np.linalg.LinAlgError("not positive definite")

    real = bank.advance_covariance
    bank.advance_covariance = failing
    x_last = d.last.x_fused.copy()
    if where == "prepare":
        d.prepare(inputs[3][1], inputs[2][1])
        assert d._prepared is None and d._next is not None
        bank.advance_covariance = real
    res = d.step(*inputs[3])
    if where == "step":
        bank.advance_covariance = real
    assert bank.holdoff in (2 * small_model.epoch_length, 2 * small_model.epoch_length - 1)
    np.testing.assert_allclose(bank.x0, bank._Pi @ x_last, rtol=1e-12)
    np.testing.assert_allclose(bank.P0, bank._Pi @ (100.0 * small_model.P0) @ bank._Pi, rtol=1e-12)
    notices = res.notices
    why = {"why": "a candidate covariance stopped being positive definite"}
    assert [(n.kind, n.detail) for n in notices] == [("exclusion_restart", why)]
    assert d._bank_restarted is None
    assert all(n.kind != "exclusion_restart" for row in inputs[5:] for n in d.step(*row).notices)


# --- the resilient estimate and safe control, step by step against their definition -------------------

def _resilient_reference(d, res, alive, was_on, fresh, est, prediction_pub):
    """The published estimate of mtd/resilient.py's docstring from the bank's state after the step:
    A = accepted explanations that contain the quarantined set; of them those accepted at every step
    since the estimate went on and observing the whole state (else those of A observing it); the
    estimate by the configured method; rho the largest distance to their estimates."""
    cfg, bank = d.resilient_config, d.exclusion
    acc = d._accepted
    q = np.zeros(bank.member.shape[1], bool)
    q[list(res.quarantined)] = True
    contains = np.array([q[~bank.member[c]].sum() == 0 for c in range(bank.n_candidates)])
    A = np.flatnonzero(acc & contains)
    if not was_on:
        alive = acc.copy()
    elif fresh:
        alive = alive & acc
    pick = np.flatnonzero(alive & acc & contains & bank.full)
    if not pick.size:
        pick = np.array([c for c in A if bank.full[c]], dtype=int)
    X = bank.x[pick, :, 0]
    source = cfg.method
    if cfg.method in ("likely", "centre") and not len(pick) or cfg.method in ("median", "lasso") and not [
            s for s in res.used if s in est]:
        x, source = prediction_pub, "prediction"
    elif cfg.method == "likely":
        x = X[int(np.argmin(bank.last_ratio[0, pick]))]
    elif cfg.method == "centre":
        x = enclosing_ball(X, cfg.ball_iterations)[0]
    else:
        active = [s for s in res.used if s in est]
        args = ([d.reduced[s].T_o for s in active], [est[s][0] for s in active],
                [d.ledger.block(s, s) for s in active])
        x = median_decoder(*args, prediction_pub)
        if cfg.method == "lasso":
            x = lasso_decoder(*args, x, cfg.lasso_level)
    rho = float(np.max(np.linalg.norm(X - x, axis=1))) if len(pick) else np.nan
    return x, rho, A, alive, source, X


def _pub_prediction(model, last, prev, u_prev):
    if last is None:
        return model.x0
    x = model.A[prev] @ (last.x_resilient if last.x_resilient is not None else last.x_fused)
    return x + model.B[prev] @ u_prev if u_prev is not None else x


@pytest.mark.parametrize("method, sensor, release", [("likely", 1, 2), ("likely", 0, 3), ("centre", 0, 3),
                                                     ("median", 1, 2), ("lasso", 2, 4)])
def test_resilient_estimate_equals_its_definition_at_every_step(small_model, method, sensor, release):
    """A ramp attack on one sensor: the estimate goes on when the quarantined set's explanation is
    rejected (resilient_on, with the accepted explanations), is the configured method's estimate over
    the accepted explanations with rho their largest distance to it, and goes off after ``release``
    steps in a row with the explanation accepted (resilient_off). Off, the fusion is published."""
    cfg = DefenderConfig(exclusion=ExclusionConfig(q=1, glr_window=10),
                         resilient=ResilientConfig(method=method, release=release))
    inputs = _run_inputs(small_model, 34, 3, bias_sensor=sensor, bias=(4, 34), ramp=0.5, lose=0.0, skip=0.0)
    d = Defender(small_model, cfg)
    on, clean, alive, steps_on, kinds = False, 0, None, 0, []
    for k, mode, prev, u_prev, est, readings, updated in inputs:
        pub = _pub_prediction(small_model, d.last, prev, u_prev)
        res = d.step(k, mode, prev, u_prev, est, readings, updated)
        bank = d.exclusion
        idx = bank.candidates.index(res.quarantined) if res.quarantined in bank.candidates else None
        current_ok = idx is not None and bool(d._accepted[idx])
        was_on = on
        # decisions only on a complete step (the bank's accepted set is this step's)
        fresh = len(est) == small_model.m
        if fresh and not on and not current_ok:
            on, clean = True, 0
        elif fresh and on:
            clean = clean + 1 if current_ok else 0
            on = clean < release
        x, rho, A, alive_next, source, _ = _resilient_reference(d, res, alive, was_on, fresh, est, pub)
        alive = alive_next if (on or was_on) else None
        assert res.n_accepted == len(A) and res.accepted == tuple(bank.candidates[c] for c in A), k
        assert res.resilient == on, k
        expect = [n for n in (["resilient_on"] if on and not was_on else ["resilient_off"] if was_on and not on
                              else [])]
        assert [n.kind for n in res.notices] == expect, k
        for n in res.notices:
            assert n.detail["accepted"] == [list(c) for c in res.accepted]
            assert n.detail["n_accepted"] == res.n_accepted and n.detail["quarantined"] == list(res.quarantined)
            assert n.kind == "resilient_off" or n.detail["method"] == method
        kinds += [n.kind for n in res.notices]
        if on:
            steps_on += 1
            np.testing.assert_allclose(res.x_resilient, x, rtol=1e-10, atol=1e-10, err_msg=f"k={k}")
            assert res.resilient_source == source, k
            assert res.resilient_radius == pytest.approx(rho, rel=1e-9, abs=1e-12), k
        else:
            assert res.resilient_source == "fusion" and np.isnan(res.resilient_radius)
            np.testing.assert_array_equal(res.x_resilient, res.x_fused)
    assert steps_on >= 2 and kinds[:1] == ["resilient_on"], kinds
    assert ("resilient_off" in kinds) == (sensor != 2)      # the ramp on sensor 2 is not explained away


@pytest.mark.parametrize("policy, radius", [("zero", 1e-3), ("limit", None), ("agreed", 0.5), ("none", 1e-3)])
def test_safe_control_equals_its_definition_at_every_step(small_model, policy, radius):
    """With feedback: u = -L(mode) x_pub; while resilient and rho above the radius (configured, or
    3 sqrt(tr P_fused)), the policy's input (safe_input) and safe = policy; safe_on / safe_off each
    time that changes, with the policy and rho."""
    cfg = DefenderConfig(feedback=True, exclusion=ExclusionConfig(q=1, glr_window=10),
                         resilient=ResilientConfig(method="likely", release=3, safe_policy=policy, safe_radius=radius))
    inputs = _run_inputs(small_model, 34, 3, bias_sensor=0, bias=(4, 34), ramp=0.5, lose=0.0, skip=0.0)
    d = Defender(small_model, cfg)
    L = lqr_gains(small_model)
    alive, on, engaged_steps, was_safe, kinds = None, False, 0, False, []
    for k, mode, prev, u_prev, est, readings, updated in inputs:
        pub = _pub_prediction(small_model, d.last, prev, u_prev)
        was_on = on
        res = d.step(k, mode, prev, u_prev, est, readings, updated)
        on = res.resilient
        fresh = len(est) == small_model.m
        _, _, _, alive_next, _, X = _resilient_reference(d, res, alive, was_on, fresh, est, pub)
        alive = alive_next if (on or was_on) else None
        u = -L[mode] @ res.x_resilient
        r = radius
        if r is None:
            tr = np.trace(res.P_fused)
            r = 3 * np.sqrt(tr) if np.isfinite(tr) else np.inf
        engaged = on and policy != "none" and len(X) > 0 and res.resilient_radius > r
        if engaged:
            u = safe_input(policy, u, L[mode], res.x_resilient, X - res.x_resilient, res.resilient_radius, r)
            engaged_steps += 1
        np.testing.assert_allclose(res.u, u, rtol=1e-9, atol=1e-12, err_msg=f"k={k}")
        assert res.safe == (policy if engaged else None), k
        safe_notices = [n for n in res.notices if n.kind.startswith("safe")]
        if engaged != was_safe:
            assert [(n.kind, n.detail["policy"]) for n in safe_notices] == [("safe_on" if engaged else "safe_off", policy)]
            assert safe_notices[0].detail["rho"] == res.resilient_radius or np.isnan(res.resilient_radius)
        else:
            assert safe_notices == [], k
        was_safe = engaged
        kinds += [n.kind for n in safe_notices]
    if policy == "none":
        assert engaged_steps == 0
    else:
        assert engaged_steps > 0 and kinds[0] == "safe_on"


def test_rejoin_forgets_quarantine_windows_and_precision(small_model):
    """What a fusion learnt before it joined (fused steps with no data, or anything else) does not
    survive rejoin: quarantine, detector and centralized windows, precision history, resilient/safe."""
    d = Defender(small_model, DefenderConfig())
    for row in _run_inputs(small_model, 10, 4, bias=(0, 0), lose=0.0, skip=0.0):
        d.step(*row)
    d.quarantine.quarantine(9, 1, "operator")
    d._gate.obey(9, True, np.ones(small_model.m), np.ones(small_model.m, bool), np.ones(small_model.m),
                 np.ones(small_model.m))
    d._precision_lost = d._res_active = True
    assert d.detectors.state()["count"].any() and d._gate.ever.any()
    d.rejoin()
    assert not d.quarantine.quarantined.any() and not d.detectors.state()["count"].any()
    assert d.central_detector.state()["hist"] == [] and not d._gate.ever.any()
    assert not (d._precision_lost or d._res_active or d._safe_active)
