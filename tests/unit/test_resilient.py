"""Resilient estimate, safe control, precision guard and the sequential (GLR) test (issue 10)."""

import dataclasses
from itertools import combinations

import numpy as np
import pytest
from scipy.optimize import minimize
from scipy.stats import chi2

from mtd.defender import Defender, DefenderConfig
from mtd.exclusion import CovarianceShare, ExclusionBank, ExclusionConfig
from mtd.filters import ReducedFilter, reduce_all
from mtd.plant import Plant
from mtd.resilient import (UNIT_ROUNDOFF, ResilientConfig, enclosing_ball, lasso_decoder, precision_margin,
                           robust_alarms, safe_input, weighted_median)
from mtd.schedule import Schedule
from mtd.sim import AttackSpec, Simulation, simulate


def _modes(model, steps, seed):
    return Schedule(bytes([seed + 1]) * 16, model.n_modes, model.epoch_length, model.n).modes(steps)


def _brute_ball_2d(P):
    """Smallest enclosing circle by enumeration of circles through 2 or 3 points."""
    best = np.inf
    cands = []
    for i, j in combinations(range(len(P)), 2):
        cands.append(((P[i] + P[j]) / 2, np.linalg.norm(P[i] - P[j]) / 2))
    for i, j, k in combinations(range(len(P)), 3):
        a, b, c = P[i], P[j], P[k]
        M = 2 * np.array([b - a, c - a])
        if abs(np.linalg.det(M)) < 1e-12:
            continue
        o = np.linalg.solve(M, np.array([b @ b - a @ a, c @ c - a @ a]))
        cands.append((o, np.linalg.norm(a - o)))
    for o, r in cands:
        if np.all(np.linalg.norm(P - o, axis=1) <= r + 1e-9):
            best = min(best, r)
    return best


@pytest.mark.parametrize("seed", range(8))
def test_enclosing_ball_against_brute_force(seed):
    """The Badoiu-Clarkson centre is within (1 + 1/sqrt(T)) of the exact smallest circle, and the
    returned radius is the exact max distance from the returned centre."""
    P = np.random.default_rng(seed).standard_normal((7, 2)) * [3.0, 1.0]
    c, r = enclosing_ball(P, 400)
    r_star = _brute_ball_2d(P)
    assert r == pytest.approx(np.linalg.norm(P - c, axis=1).max())
    assert r_star - 1e-9 <= r <= (1 + 1 / np.sqrt(400)) * r_star


@pytest.mark.parametrize("seed", range(6))
def test_weighted_median_minimizes_weighted_l1(seed):
    """The weighted median attains min sum w |x - v| (the minimum is at a data point)."""
    rng = np.random.default_rng(seed)
    v, w = rng.standard_normal(7), rng.uniform(0.1, 2, 7)
    cost = lambda x: float(np.sum(w * np.abs(x - v)))
    assert cost(weighted_median(v, w)) == pytest.approx(min(cost(x) for x in v))


def test_lasso_decoder_is_the_huber_minimizer_and_bounds_one_outlier():
    """IRLS reaches the minimum of the Huber form (checked by a generic optimizer), equals weighted
    least squares when nothing is an outlier, and one sensor's arbitrary offset moves it boundedly."""
    rng = np.random.default_rng(0)
    n = 3
    T = [np.eye(n)[:, [0, 1]], np.eye(n)[:, [1, 2]], np.eye(n), np.eye(n)[:, [0, 2]]]
    covs = [np.diag(rng.uniform(0.5, 1.5, t.shape[1])) for t in T]
    x = rng.standard_normal(n)
    z = [t.T @ x + rng.multivariate_normal(np.zeros(t.shape[1]), P) * 0.1 for t, P in zip(T, covs, strict=True)]
    lam = [np.sqrt(chi2.ppf(0.99, t.shape[1])) for t in T]

    def huber(xx, zs):
        tot = 0.0
        for t, zz, P, lm in zip(T, zs, covs, lam, strict=True):
            e = zz - t.T @ xx
            tt = np.sqrt(e @ np.linalg.solve(P, e))
            tot += 0.5 * tt ** 2 if tt <= lm else lm * tt - 0.5 * lm ** 2
        return tot

    J = sum(t @ np.linalg.inv(P) @ t.T for t, P in zip(T, covs, strict=True))
    wls = np.linalg.solve(J, sum(t @ np.linalg.inv(P) @ zz for t, P, zz in zip(T, covs, z, strict=True)))
    np.testing.assert_allclose(lasso_decoder(T, z, covs, np.zeros(n)), wls, atol=1e-9)
    bad = [zz.copy() for zz in z]
    bad[2] = bad[2] + 1e6                                        # one sensor pushed arbitrarily far
    xl = lasso_decoder(T, bad, covs, np.zeros(n), iterations=200)
    ref = minimize(lambda xx: huber(xx, bad), wls, method="Nelder-Mead",
                   options={"xatol": 1e-10, "fatol": 1e-12, "maxiter": 20000}).x
    assert huber(xl, bad) <= huber(ref, bad) + 1e-7
    assert np.linalg.norm(xl - x) < 10.0                         # bounded, unlike least squares (~1e6)


def test_safe_policies():
    """limit scales the input to radius/rho, zero is zero, agreed ignores x_r along disagreement."""
    rng = np.random.default_rng(1)
    L = rng.standard_normal((3, 3))
    x_r = rng.standard_normal(3)
    spread = np.array([[10.0, 0.0, 0.0], [-10.0, 0.0, 0.0], [0.0, 0.1, -0.1]])   # disagree along e_0 only
    u = -L @ x_r
    np.testing.assert_allclose(safe_input("limit", u, L, x_r, spread, 10.0, 2.0), u * 0.2)
    assert not safe_input("zero", u, L, x_r, spread, 10.0, 2.0).any()
    ua = safe_input("agreed", u, L, x_r, spread, 10.0, 2.0)
    x2 = x_r + np.array([5.0, 0, 0])
    np.testing.assert_allclose(safe_input("agreed", -L @ x2, L, x2, spread, 10.0, 2.0), ua, atol=1e-9)
    np.testing.assert_allclose(safe_input("agreed", u, L, x_r, spread, 1.0, 2.0), u)   # rho <= radius


def test_precision_margin_closed_form():
    """u (|y| + |C| |x|) / sigma, maximized over sensors."""
    C = np.array([[1.0, -2.0], [0.0, 3.0]])
    m = precision_margin(np.array([1e6, -4.0]), C, np.array([1.0, 1e3]), np.array([2.0, 1.0]))
    assert m == pytest.approx(UNIT_ROUNDOFF * max((1e6 + 1 + 2e3) / 2, 4 + 3e3))


def test_config_validation():
    with pytest.raises(ValueError, match="method"):
        ResilientConfig(method="mean")
    with pytest.raises(ValueError, match="safe_policy"):
        ResilientConfig(safe_policy="hold")
    with pytest.raises(ValueError, match="glr_window"):
        ExclusionConfig(glr_window=-1)
    with pytest.raises(ValueError, match="precision_tol"):
        DefenderConfig(precision_tol=2.0)


# --- the sequential test ---------------------------------------------------------------------------

def test_glr_statistic_against_direct_computation(small_model):
    """The bank's GLR statistic is max_j ||sum_{i>=j} eps_i||^2 / (k - j + 1) over the window, with
    eps the whitened innovations, recomputed here from the stored innovations by brute force."""
    model = small_model
    bank = ExclusionBank(model, ExclusionConfig(q=1, glr_window=4), batch=1)
    modes = _modes(model, 12, 0)
    plant = Plant(model, np.random.default_rng(0))
    hist = []
    for k in range(12):
        y = plant.read(int(modes[k]))
        y[1] += 3.0 * (k >= 5)
        bank.advance_covariance(int(modes[k]), int(modes[k - 1]) if k else None)
        x_pred = bank.x0[:, :, None] if bank.x is None else bank.A[bank._prev] @ bank.x
        r = (y[None, :, None] - bank._Cm @ x_pred) * bank._retained[:, :, None]
        hist.append((bank._Wh @ r)[:, :, 0])
        bank.update_means(y[None])
        plant.advance(int(modes[k]), None)
        E = np.array(hist[-4:])[::-1]
        # element-wise max over start times, per candidate
        ref = np.max([(np.sum(E[:j + 1], axis=0) ** 2).sum(axis=1) / (j + 1) for j in range(len(E))], axis=0)
        np.testing.assert_allclose(bank.last_glr[0], ref, rtol=1e-9)


def test_glr_false_rejection_rate_at_most_alpha(small_model):
    """Under H0 (no attack) the empty explanation is rejected by the GLR at most alpha per step
    (Monte Carlo with a large alpha, 16 streams x 150 steps)."""
    model = small_model
    alpha = 0.05
    cfg = ExclusionConfig(q=0, windows=(), alpha=alpha, glr_window=10)
    B, T = 16, 150
    bank = ExclusionBank(model, cfg, batch=B)
    plants = [Plant(model, np.random.default_rng(s)) for s in range(B)]
    modes = _modes(model, T, 1)
    rejected = 0
    for k in range(T):
        y = np.stack([p.read(int(modes[k])) for p in plants])
        bank.advance_covariance(int(modes[k]), int(modes[k - 1]) if k else None)
        rejected += int((~bank.update_means(y)).sum())
        for p in plants:
            p.advance(int(modes[k]), None)
    rate = rejected / (B * T)
    assert rate <= alpha + 3 * np.sqrt(alpha / (B * T))


def test_shared_covariances_change_nothing(small_model):
    """Two banks sharing their covariances give the same decisions and estimates as unshared ones."""
    model = small_model
    cfg = ExclusionConfig(q=1, glr_window=5)
    share = CovarianceShare()
    a, b, c = (ExclusionBank(model, cfg, share=share), ExclusionBank(model, cfg, share=share),
               ExclusionBank(model, cfg))
    plant = Plant(model, np.random.default_rng(3))
    modes = _modes(model, 20, 2)
    for k in range(20):
        y = plant.read(int(modes[k]))[None]
        out = [bk.step(int(modes[k]), int(modes[k - 1]) if k else None, y) for bk in (a, b, c)]
        plant.advance(int(modes[k]), None)
        assert a.P is b.P
        for o in out[1:]:
            np.testing.assert_array_equal(o[0], out[0][0])
        np.testing.assert_allclose(a.x, c.x, rtol=1e-12, atol=1e-12)


# --- the defender -------------------------------------------------------------------------------

def test_true_explanation_cannot_be_driven_and_bounds_the_published_error(paper):
    """With feedback off the plant is the same whatever the attack: the true explanation's estimate
    x_K is identical under kappa 2 and kappa 5, and at every resilient step where K is accepted the
    published estimate satisfies ||x_pub - x|| <= ||x_K - x|| + rho."""
    modes = _modes(paper, 24, 3)
    K = (5, 6, 7, 8, 9)
    cfg = DefenderConfig(exclusion=ExclusionConfig(glr_window=30))
    share = CovarianceShare()
    sims = [Simulation(paper, modes, seed=5, attack=AttackSpec("guess", K, kappa, 0), config=cfg, feedback=False,
                       share=share) for kappa in (2.0, 5.0)]
    bank = sims[0].defender.exclusion
    cK = bank.candidates.index(K)
    checked = 0
    for k in range(24):
        for sim in sims:
            sim.step(k)
        xs = [sim.defender.exclusion.x[cK, :, 0] for sim in sims]
        np.testing.assert_allclose(xs[0], xs[1], rtol=1e-9, atol=1e-9)
        rec, d = sims[0].rec, sims[0].defender
        if rec.resilient[k] and d._accepted[cK] and d._res_alive[cK]:
            err = np.linalg.norm(rec.x_resilient[k] - rec.x[k])
            assert err <= np.linalg.norm(xs[0] - rec.x[k]) + rec.resilient_radius[k] + 1e-9
            checked += 1
    assert checked >= 5
    on = [e for e in sims[0].rec.notices if e.kind == "resilient_on"]
    assert on and on[0].detail["accepted"] and on[0].detail["method"] == "likely"


def test_clean_run_publishes_the_fusion_and_never_switches(paper):
    """Without attack the resilient estimate stays off: the published estimate is the MVUB fusion
    bit for bit, and there are no notices and no quarantines."""
    modes = _modes(paper, 40, 4)
    rec = simulate(paper, modes, seed=8, config=DefenderConfig(exclusion=ExclusionConfig(glr_window=30)))
    assert not rec.resilient.any() and rec.notices == [] and not rec.quarantined.any()
    np.testing.assert_array_equal(rec.x_resilient, rec.x_fused)


def test_switches_off_after_identification(paper):
    """Once every attacked sensor is quarantined the current explanation is accepted again and the
    resilient estimate goes off within ``release`` steps, with an audited notice."""
    modes = _modes(paper, 90, 2)
    rec = simulate(paper, modes, seed=1, attack=AttackSpec("guess", kappa=5.0),
                   config=DefenderConfig(exclusion=ExclusionConfig(glr_window=30),
                                         resilient=ResilientConfig(release=3)))
    t = rec.identify_step()
    assert t is not None and rec.honest_quarantined() == []
    off = [e for e in rec.notices if e.kind == "resilient_off"]
    assert off and t < off[0].step <= t + 3 + 2
    assert not rec.resilient[off[0].step:].any()


def _far_state_steps(model, tol, *, scale=1e17, bias=None, steps=12):
    """The plant's state and every filter's prior at ``scale`` times x0 (so the exact innovations are
    of the size of the noise, and float64 rounds them by about 1e-16 scale): the defender's results.
    ``bias``: (sensor, value) added to that sensor's reading from step 0 (an attack)."""
    far = dataclasses.replace(model, x0=scale * np.ones(model.n), P0=np.eye(model.n))
    reduced = reduce_all(far)
    d = Defender(far, DefenderConfig(precision_tol=tol), reduced)
    filters = [ReducedFilter(rm) for rm in reduced]
    plant = Plant(far, np.random.default_rng(0))
    modes = _modes(far, steps, 0)
    out = []
    for k in range(steps):
        mode, prev = int(modes[k]), int(modes[k - 1]) if k else None
        y = plant.read(mode)
        if bias is not None:
            y[bias[0]] += bias[1]
        est = {s: (e.zeta, e.z) for s, f in enumerate(filters) for e in [f.step(y[s], mode, prev)]}
        out.append(d.step(k, mode, prev, None, est, y))
        plant.advance(mode, None)
    return out


def test_no_decision_past_float64_precision(small_model):
    """The state at 1e17 noise deviations: residues are rounding, not data. Precision is flagged with
    a notice and nobody is quarantined; without the guard the same rounding quarantines sensors (so the
    guard is what prevents it)."""
    guarded = _far_state_steps(small_model, 1e-7)
    assert all(r.precision_lost for r in guarded)
    assert [n.kind for r in guarded for n in r.notices] == ["precision_lost"]
    assert all(not r.events for r in guarded) and guarded[-1].quarantined == ()
    unguarded = _far_state_steps(small_model, None)
    assert unguarded[-1].quarantined != ()


@pytest.mark.parametrize("bias", [1e10, 1e14, 1e30])
def test_an_enormous_bias_is_still_quarantined(small_model, bias):
    """An attacker that adds a bias beyond float64's resolution of the noise (the precision guard's
    tolerance is reached at about 1e9 sigma) once took every decision away, itself included: it was
    never quarantined and drove the plant (found after a fusion restart, docs/identification.md). Its
    alarm is far beyond what rounding can make, so it stands; the honest sensors, whose readings
    float64 still resolves, are not flagged."""
    res = _far_state_steps(small_model, 1e-7, scale=1.0, bias=(2, bias), steps=6)
    assert res[0].precision_lost
    assert res[0].quarantined == (2,)
    assert all(r.quarantined == (2,) for r in res)
    # once it is out, the others' readings are resolved again: precision is back
    assert not res[-1].precision_lost


def test_robust_alarms_closed_form():
    """sqrt(g) - sqrt(T) Z_ROUNDING margin > sqrt(gamma), elementwise, against hand-computed cases."""
    stats = np.array([100.0, 100.0, 100.0, 1e30, 1e30, 4.0])
    thr = np.full(6, 25.0)
    margins = np.array([0.0, 2e-4, 3e-4, 1e5, 1e11, 0.0])   # err = sqrt(4) 1e4 margin: 0, 4, 6, 2e9, 2e15
    # sqrt(100) = 10, sqrt(25) = 5: robust while sqrt(4) * 1e4 * margin < 5
    got = robust_alarms(stats, thr, 4, margins)
    assert got.tolist() == [True, True, False, True, False, False]
    assert not robust_alarms(np.array([1e3]), np.array([1.0]), 5, np.array([np.inf]))[0]


def test_quarantined_readings_do_not_stop_decisions(small_model):
    """A quarantined sensor's reading at 1e14 (an attacker growing without bound) does not flag the
    precision: only readings that still enter a decision count."""
    reduced = reduce_all(small_model)
    d = Defender(small_model, DefenderConfig(), reduced)
    d.quarantine.quarantine(0, 2, "operator")
    filters = [ReducedFilter(rm) for rm in reduced]
    plant = Plant(small_model, np.random.default_rng(0))
    modes = _modes(small_model, 4, 0)
    for k in range(4):
        mode, prev = int(modes[k]), int(modes[k - 1]) if k else None
        y = plant.read(mode)
        y[2] = 1e14
        est = {s: (e.zeta, e.z) for s, f in enumerate(filters) for e in [f.step(y[s], mode, prev)]}
        assert not d.step(k, mode, prev, None, est, y).precision_lost
        plant.advance(mode, None)


def test_no_decision_on_a_window_that_holds_a_lost_precision_step(small_model):
    """When precision comes back, the detectors' windows still hold residues of the lost steps (an
    honest sensor's, huge only because float64 lost the noise): nothing is decided until every window
    has moved past them. Seen in a soak: honest sensors 0 and 1 were quarantined on the step the guard
    said precision_ok, on windows filled while it was lost."""
    reduced = reduce_all(small_model)
    modes = _modes(small_model, 30, 0)
    lost_steps = range(8, 11)

    def run(guard_windows: bool):
        d = Defender(small_model, DefenderConfig(), reduced)
        # on a lost step every reading is rounded by far more than the residue of 1e8 below
        d._precision = lambda k, *a: (0.0, k in lost_steps, np.full(small_model.m, 1e5 if k in lost_steps else 0.0))
        if not guard_windows:
            d._gate.horizon = 1           # only the lost steps themselves are blind
        fs = [ReducedFilter(rm) for rm in reduced]
        p = Plant(small_model, np.random.default_rng(0))
        out = []
        for k in range(30):
            mode, prev = int(modes[k]), int(modes[k - 1]) if k else None
            y = p.read(mode)
            est = {s: (e.zeta, e.z) for s, f in enumerate(fs) for e in [f.step(y[s], mode, prev)]}
            if k in lost_steps:
                est[0] = (est[0][0], 1e8)  # what a residue looks like when rounding swamps the noise
            out.append(d.step(k, mode, prev, None, est, y))
            p.advance(mode, None)
        return out

    guarded = run(True)
    assert all(not r.events for r in guarded) and guarded[-1].quarantined == ()
    assert guarded[11].alarms[0]            # the window still holds the lost residues: an alarm, not obeyed
    unguarded = run(False)
    assert 0 in unguarded[-1].quarantined   # what the horizon prevents
