"""Values and invariants of the core checked against independent references (brute force, scipy,
closed forms): the checks a mutation run of mtd/ found missing (docs/mutation.md)."""

from __future__ import annotations

import itertools
import hashlib
import hmac
from itertools import combinations

import numpy as np
import pytest
from scipy.stats import chi2

from mtd.exclusion import ExclusionBank, ExclusionConfig, candidate_sets, count_candidates
from mtd.fusion import EPS_REL, fuse_gls, gls_gain
from mtd.model import Model, ModelError
from mtd.schedule import Schedule, ScheduleError, uniform_float, uniform_index


# --- exclusion: the identification rule ------------------------------------------------------------

def _rule_brute_force(candidates, accepted, identified):
    """The rule of mtd/exclusion.py's docstring by sets: s is identified when every accepted K' that
    contains the already identified sensors also contains s; nothing when no such K' is accepted."""
    explanations = [set(K) for K, ok in zip(candidates, accepted, strict=True) if ok and identified <= set(K)]
    if not explanations:
        return set()
    return set.intersection(*explanations) - identified


def test_identify_equals_the_rule_by_sets_on_random_acceptances(small_model):
    """identify() returns exactly the sensors the set-by-set rule gives, stream by stream, over random
    accepted masks (including none accepted, which identifies nothing) and growing identified sets."""
    rng = np.random.default_rng(7)
    bank = ExclusionBank(small_model, ExclusionConfig(q=2), batch=4)
    cands = bank.candidates
    known = [set() for _ in range(4)]
    for trial in range(60):
        accepted = rng.random((4, len(cands))) < rng.choice([0.0, 0.1, 0.4, 0.9])
        if trial % 7 == 0:
            accepted[:] = False
        new = bank.identify(accepted)
        for b in range(4):
            expected = _rule_brute_force(cands, accepted[b], known[b])
            assert set(np.flatnonzero(new[b])) == expected
            known[b] |= expected
            assert set(np.flatnonzero(bank.identified[b])) == known[b]


def test_nothing_accepted_identifies_nothing(small_model):
    """With no explanation accepted the intersection is empty by definition, not every sensor."""
    bank = ExclusionBank(small_model, ExclusionConfig(q=1), batch=2)
    new = bank.identify(np.zeros((2, bank.n_candidates), dtype=bool))
    assert not new.any() and not bank.identified.any()


def test_only_one_explanation_accepted_identifies_exactly_its_sensors(small_model):
    """One accepted K' = {0, 2}: its members are identified, no other sensor."""
    bank = ExclusionBank(small_model, ExclusionConfig(q=2), batch=1)
    accepted = np.array([[K == (0, 2) for K in bank.candidates]])
    new = bank.identify(accepted)
    assert list(np.flatnonzero(new[0])) == [0, 2]


def test_holdoff_counts_down_one_step_per_identify(small_model):
    """A restart's holdoff of h steps returns nothing for exactly h calls, then the rule applies."""
    bank = ExclusionBank(small_model, ExclusionConfig(q=1), batch=1)
    bank.restart(np.zeros(small_model.n), np.eye(small_model.n), holdoff=3)
    accepted = np.array([[K == (1,) for K in bank.candidates]])
    for _ in range(3):
        held = bank.identify(accepted)
        assert held.shape == (1, small_model.m) and held.dtype == bool and not held.any()
    assert list(np.flatnonzero(bank.identify(accepted)[0])) == [1]


def test_candidate_sets_are_every_subset_up_to_q_smallest_first():
    """candidate_sets(m, q) is all subsets of size <= q (itertools by brute force), by size."""
    for m, q in [(1, 0), (3, 1), (4, 2), (5, 5), (4, 7)]:
        c = candidate_sets(m, q)
        expected = [K for k in range(min(q, m) + 1) for K in combinations(range(m), k)]
        assert c == expected and count_candidates(m, q) == len(expected)
        assert [len(K) for K in c] == sorted(len(K) for K in c)


# --- exclusion: the windowed chi-square and the GLR against brute force -----------------------------

def _run_bank(model, config, steps, seed, scale=1.0):
    """A bank on the model's own simulated readings (with a bias on sensor 0 when scale > 1), and the
    per-step (last_sq, accepted, last_ratio) it reports."""
    from mtd.sim import simulate
    modes = Schedule(bytes([seed + 1]) * 16, model.n_modes, model.epoch_length).modes(steps)
    rec = simulate(model, modes, seed=seed, feedback=False)
    bank = ExclusionBank(model, config, batch=1)
    out = []
    for k in range(steps):
        y = rec.y[k].copy()
        y[0] += (scale - 1.0) * (k % 5)
        accepted, _ = bank.step(int(modes[k]), int(modes[k - 1]) if k else None, y[None],
                                rec.u[k - 1][None] if k else None)
        out.append((bank.last_sq.copy(), accepted.copy(), bank.last_ratio.copy(),
                    {w: s.copy() for w, s in bank.last_stats.items()} if config.windows else {},
                    None if bank.last_glr is None else bank.last_glr.copy()))
    return bank, out


@pytest.mark.parametrize("windows,glr,q", [((1, 3, 7), 0, 1), ((2, 5), 4, 1), ((4,), 0, 3)])
def test_window_sums_thresholds_and_alpha_split_equal_brute_force(small_model, windows, glr, q):
    """Each window's statistic is the sum of the candidate's last min(w, k) values of r^T S^-1 r; it is
    compared with chi2.isf(alpha_chi2 / len(windows), dof * j) (scipy), alpha_chi2 being alpha less
    the GLR's share; accepted is every test passing, and last_ratio the largest statistic/threshold."""
    cfg = ExclusionConfig(q=q, windows=windows, alpha=1e-2, glr_window=glr)
    bank, out = _run_bank(small_model, cfg, 25, seed=1, scale=3.0)
    dof = np.array([small_model.m - len(K) for K in bank.candidates])
    a_chi2 = cfg.alpha * (1 - cfg.glr_share) if glr else cfg.alpha
    history = np.array([sq[0] for sq, *_ in out])               # (steps, N)
    for k, (_sq, accepted, ratio, stats, _) in enumerate(out):
        ok = np.ones(len(dof), dtype=bool)
        worst = np.zeros(len(dof))
        for w in windows:
            j = min(w, k + 1)
            expected = history[k + 1 - j:k + 1].sum(axis=0)
            np.testing.assert_allclose(stats[w][0], expected, rtol=1e-12, atol=0)
            # a candidate that retains no sensor has no statistic: threshold infinite
            gamma = np.where(dof > 0, chi2.isf(a_chi2 / len(windows), np.maximum(dof, 1) * j), np.inf)
            ok &= expected <= gamma
            worst = np.maximum(worst, np.where(dof > 0, expected / gamma, 0.0))
        if not glr:
            assert np.array_equal(accepted[0], ok)
            np.testing.assert_allclose(ratio[0], worst, rtol=1e-12)
        else:
            assert not (accepted[0] & ~ok).any()     # the GLR can only reject more
            assert np.all(ratio[0] >= worst * (1 - 1e-12))
    assert not out[-1][1][0].all()                   # the bias is large enough to reject somewhere


def test_glr_statistic_and_threshold_equal_brute_force(small_model):
    """The window-limited GLR is max over the last W start times j of ||sum_{i>=j} z_i||^2 / (k-j+1),
    with z the whitened innovations, against chi2.isf(alpha_glr / W, dof) (scipy)."""
    W = 4
    cfg = ExclusionConfig(q=1, windows=(), alpha=1e-2, glr_window=W)
    from mtd.sim import simulate
    steps = 20
    modes = Schedule(b"\x03" * 16, small_model.n_modes, small_model.epoch_length).modes(steps)
    rec = simulate(small_model, modes, seed=5, feedback=False)
    bank = ExclusionBank(small_model, cfg, batch=1)
    dof = np.array([small_model.m - len(K) for K in bank.candidates])
    gamma = chi2.isf(cfg.alpha / W, dof)
    zs = []
    for k in range(steps):
        y = rec.y[k] + np.array([0.4 * k, 0.0, 0.0])
        bank.advance_covariance(int(modes[k]), int(modes[k - 1]) if k else None)
        x_prev = None if bank.x is None else bank.x.copy()
        prev = bank._prev if k else None
        accepted = bank.update_means(y[None], rec.u[k - 1][None] if k else None)
        # the innovation, recomputed from the filter's own prediction and whitened by its factor
        if x_prev is None:
            x_pred = bank.x0[:, :, None]
        else:
            x_pred = bank.A[prev] @ x_prev + bank.B[prev] @ rec.u[k - 1][None].T[None]
        r = (y[None, :, None] - bank._Cm @ x_pred) * bank._retained[:, :, None]
        zs.append((bank._Wh @ r)[:, :, 0])                       # (N, m)
        Z = np.array(zs)
        g = np.array([(Z[j:].sum(axis=0) ** 2).sum(axis=1) / (k + 1 - j)
                      for j in range(max(0, k + 1 - W), k + 1)])    # (J, N)
        np.testing.assert_allclose(bank.last_glr[0], g.max(axis=0), rtol=1e-9)
        start = k - (max(0, k + 1 - W) + g.argmax(axis=0))
        assert np.array_equal(bank.last_glr_start[0], start)
        assert np.array_equal(accepted[0], g.max(axis=0) <= gamma)
        np.testing.assert_allclose(bank.last_ratio[0], g.max(axis=0) / gamma, rtol=1e-9)   # GLR alone
    assert not accepted[0].all()


def test_alpha_split_between_tests_is_exact():
    """The budgets of the windowed chi-square, the GLR and the matched test add up to alpha, in the
    proportions the config names (closed form)."""
    a = 1e-3
    for windows, glr, matched in [((1, 3), 30, False), ((1,), 0, False), ((), 5, False), ((1, 3), 30, True),
                                  ((), 0, True), ((2,), 0, True), ((), 4, True)]:
        cfg = ExclusionConfig(windows=windows, glr_window=glr, matched=matched, alpha=a,
                              glr_share=0.3, matched_share=0.2)
        rest = a * (1 - 0.2) if matched and (windows or glr) else (0.0 if matched else a)
        exp_chi2 = (rest * 0.7 if glr else rest) if windows else 0.0
        exp_glr = (rest * 0.3 if windows else rest) if glr else 0.0
        exp_matched = (a - rest) if matched else 0.0
        assert cfg.alpha_chi2 == pytest.approx(exp_chi2, rel=1e-15, abs=0)
        assert cfg.alpha_glr == pytest.approx(exp_glr, rel=1e-15, abs=0)
        assert cfg.alpha_matched == pytest.approx(exp_matched, rel=1e-15, abs=0)
        assert cfg.alpha_chi2 + cfg.alpha_glr + cfg.alpha_matched == pytest.approx(a, rel=1e-12)


@pytest.mark.parametrize("kwargs,match", [
    (dict(q=-1), "q must be >= 0"),
    (dict(windows=(), glr_window=0), "windows must be positive integers"),
    (dict(windows=(0, 3)), "windows must be positive integers"),
    (dict(alpha=0.0), "alpha must be a probability"),
    (dict(alpha=1.0), "alpha must be a probability"),
    (dict(glr_window=-1), "glr_window must be >= 0"),
    (dict(glr_share=1.0), "glr_share must be in"),
    (dict(glr_share=0.0), "glr_share must be in"),
    (dict(matched=True, matched_share=1.0), "matched_share must be in"),
    (dict(matched=True, matched_share=0.0), "matched_share must be in"),
    (dict(matched=True, windows=(), glr_window=5, matched_share=1.0), "matched_share must be in"),
    (dict(matched=True, windows=(2,), glr_window=0, matched_share=1.0), "matched_share must be in"),
])
def test_exclusion_config_refuses_each_bad_value(kwargs, match):
    """Each bad parameter is refused with a message naming it."""
    with pytest.raises(ValueError, match=match):
        ExclusionConfig(**kwargs)


@pytest.mark.parametrize("kwargs", [dict(q=0), dict(windows=(1,)), dict(windows=(), glr_window=1),
                                    dict(windows=(), glr_window=0, matched=True),
                                    dict(glr_window=0, glr_share=1.0), dict(matched=True, windows=(), glr_window=0,
                                                                            matched_share=1.0)])
def test_exclusion_config_accepts_the_edge_values(kwargs):
    """Boundary values that are valid (q = 0, one window, a share unused by the tests that run) pass."""
    ExclusionConfig(**kwargs)


# --- schedule ----------------------------------------------------------------------------------------

def test_step_to_epoch_mapping_is_floor_division():
    """mode_at(k) is the mode of epoch floor(k / N); epoch e starts at e N; modes() covers [start,
    start + steps) (brute force over steps around every epoch boundary)."""
    s = Schedule(b"s" * 16, 5, 7)
    by_epoch = [s.mode_of_epoch(e) for e in range(12)]
    for k in range(80):
        assert s.epoch_of(k) == k // 7
        assert s.mode_at(k) == by_epoch[k // 7]
    for e in range(12):
        assert s.epoch_start(e) == 7 * e and s.epoch_of(s.epoch_start(e)) == e
        assert s.epoch_of(s.epoch_start(e) - 1) == e - 1
    assert list(s.modes(30, start=11)) == [by_epoch[k // 7] for k in range(11, 41)]
    assert len(set(by_epoch)) > 1                 # the check above can tell epochs apart


def test_iid_mode_is_the_hmac_draw_with_rejection():
    """The IID mode of epoch e is HMAC-SHA-256(secret, label || e || counter), first 8 bytes, taken
    mod l at the first counter below the largest multiple of l (recomputed here with hmac)."""
    secret = bytes(range(16))

    def draw(e, n, label=b"mtd/mode/iid"):
        for counter in range(100):
            msg = label + e.to_bytes(8, "big") + counter.to_bytes(4, "big")
            u = int.from_bytes(hmac.new(secret, msg, hashlib.sha256).digest()[:8], "big")
            if u < (1 << 64) - ((1 << 64) % n):
                return u % n
        raise AssertionError("no draw")

    s = Schedule(secret, 7, 30)
    for e in range(40):
        assert s.mode_of_epoch(e) == draw(e, 7) == uniform_index(secret, e, 7)
    assert uniform_index(secret, 3, 1) == 0
    u = uniform_float(secret, 9, b"lbl")
    msg = b"lbl" + (9).to_bytes(8, "big") + (0).to_bytes(4, "big")
    ref = (int.from_bytes(hmac.new(secret, msg, hashlib.sha256).digest()[:8], "big") >> 11) / 2 ** 53
    assert u == ref and 0.0 <= u < 1.0


def test_rejection_sampling_skips_draws_above_the_limit(monkeypatch):
    """A 64-bit draw at or above the largest multiple of n is rejected and the next counter used."""
    import mtd.schedule as sch
    n = 3
    limit = (1 << 64) - ((1 << 64) % n)
    draws = {0: limit, 1: limit + 1, 2: 7}
    monkeypatch.setattr(sch, "_u64", lambda secret, label, epoch, counter: draws[counter])
    assert sch.uniform_index(b"x" * 16, 0, n) == 7 % n
    draws = {0: limit, 1: 4, 2: 8}                 # the counter goes up by one
    assert sch.uniform_index(b"x" * 16, 0, n) == 4 % n
    draws = {0: limit - 1}
    assert sch.uniform_index(b"x" * 16, 0, n) == (limit - 1) % n


def test_markov_walk_equals_a_direct_walk_and_random_access():
    """The Markov schedule is epoch 0 uniform (its own label), then each epoch's mode the first j with
    u < cumsum(P[mode])[j] (u from uniform_float); random access past cached epochs gives the same."""
    secret = b"w" * 16
    P = np.array([[0.2, 0.5, 0.3], [0.6, 0.1, 0.3], [0.0, 0.5, 0.5]])
    s = Schedule(secret, 3, 10, transition=P)
    mode = uniform_index(secret, 0, 3, b"mtd/mode/markov0")
    walk = [mode]
    for e in range(1, 200):
        u = uniform_float(secret, e, b"mtd/mode/markov")
        mode = int(np.flatnonzero(u < np.cumsum(P[mode]))[0])
        walk.append(mode)
    fresh = Schedule(secret, 3, 10, transition=P)
    assert fresh.mode_of_epoch(150) == walk[150]          # straight to 150 (caches 64, 128)
    assert fresh.mode_of_epoch(70) == walk[70]            # back: from the cached epoch 64
    assert [s.mode_of_epoch(e) for e in range(200)] == walk
    assert s.kind == "markov" and Schedule(secret, 3, 10).kind == "iid"


@pytest.mark.parametrize("kwargs,match", [
    (dict(secret=b"k" * 15), "at least 16 bytes"),
    (dict(secret="k" * 16), "at least 16 bytes"),
    (dict(n_modes=0), "n_modes must be >= 1"),
    (dict(epoch_length=0), "epoch_length must be >= 1"),
    (dict(state_dim=4, epoch_length=7), "N = 7 < 2n = 8 breaks design recommendation 2"),
    (dict(transition=np.full((2, 2), 0.5)), "row-stochastic"),
    (dict(transition=np.array([[1.5, -0.5], [0.5, 0.5], [0.5, 0.5]])), "row-stochastic"),
    (dict(transition=np.array([[1.5, -0.5, 0.0], [0.5, 0.5, 0.0], [0.0, 0.0, 1.0]])), "row-stochastic"),
    (dict(transition=np.array([[0.5, 0.4, 0.0], [0.5, 0.5, 0.0], [0.0, 0.0, 1.0]])), "row-stochastic"),
])
def test_schedule_refuses_each_bad_parameter(kwargs, match):
    """Each bad schedule parameter is refused, naming what is wrong."""
    base = dict(secret=b"k" * 16, n_modes=3, epoch_length=8)
    base.update(kwargs)
    with pytest.raises(ScheduleError, match=match):
        Schedule(**base)


def test_schedule_accepts_the_edge_values():
    """A 16-byte secret, one mode, N = 2n exactly, and a valid chain are accepted; the chain is stored
    read-only."""
    Schedule(b"k" * 16, 1, 1)
    Schedule(bytearray(b"k" * 16), 2, 8, state_dim=4)
    s = Schedule(b"k" * 16, 2, 8, transition=[[0.0, 1.0], [1.0, 0.0]])
    assert not s.transition.flags.writeable
    with pytest.raises(ScheduleError, match="epoch must be >= 0"):
        s.mode_of_epoch(-1)


# --- fusion: eps relative to the fused block's scale ------------------------------------------------

def _gls_reference(T_blocks, zetas, P, eps):
    """GLS with explicit inverses: x = (T P~^-1 T^T)^-1 T P~^-1 zeta, cov = (T P~^-1 T^T)^-1."""
    T = np.hstack(T_blocks)
    Pi = np.linalg.inv(P + eps * np.eye(P.shape[0]))
    J = T @ Pi @ T.T
    return np.linalg.solve(J, T @ Pi @ np.concatenate(zetas)), np.linalg.inv(J)


@pytest.mark.parametrize("scale", [1e-6, 1.0, 1e6])
def test_default_eps_is_relative_to_the_mean_diagonal(scale):
    """With the default eps, fusion equals the explicit-inverse GLS with eps = EPS_REL * mean(diag P),
    so scaling P by c scales the fused covariance by c and leaves the estimate unchanged."""
    rng = np.random.default_rng(11)
    n = 3
    T_blocks = [np.linalg.qr(rng.standard_normal((n, r)))[0] for r in (2, 2, 1)]
    M = rng.standard_normal((5, 5))
    P = scale * (M @ M.T + 0.5 * np.eye(5))
    zetas = [rng.standard_normal(2), rng.standard_normal(2), rng.standard_normal(1)]
    ref_x, ref_P = _gls_reference(T_blocks, zetas, P, EPS_REL * np.mean(np.diag(P)))
    est = fuse_gls(T_blocks, zetas, P)
    np.testing.assert_allclose(est.x, ref_x, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(est.P, ref_P, rtol=1e-9, atol=1e-12 * scale)
    unit = fuse_gls(T_blocks, zetas, P / scale)
    np.testing.assert_allclose(est.P, scale * unit.P, rtol=1e-9)
    np.testing.assert_allclose(est.x, unit.x, rtol=1e-9, atol=1e-12)
    # a large explicit eps regularises by that amount exactly
    big = fuse_gls(T_blocks, zetas, P, eps=0.3 * scale)
    ref_x, ref_P = _gls_reference(T_blocks, zetas, P, 0.3 * scale)
    np.testing.assert_allclose(big.x, ref_x, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(big.P, ref_P, rtol=1e-9)
    rel = fuse_gls(T_blocks, zetas, P, eps_rel=0.3)
    ref_x, _ = _gls_reference(T_blocks, zetas, P, 0.3 * np.mean(np.diag(P)))
    np.testing.assert_allclose(rel.x, ref_x, rtol=1e-9, atol=1e-12)


def test_gain_without_sensors_returns_the_prediction_and_needs_n():
    """Nothing fused: the estimate is the prediction (or 0), everything is lost, covariance NaN."""
    g = gls_gain([], np.zeros((0, 0)), n=3, used=())
    assert g.degraded and g.G.shape == (3, 0) and np.isnan(g.P).all()
    np.testing.assert_array_equal(g.lost, np.eye(3))
    x = np.array([1.0, -2.0, 3.0])
    out = g.apply([], x)
    np.testing.assert_array_equal(out.x, x)
    assert out.x is not x
    np.testing.assert_array_equal(g.apply([]).x, np.zeros(3))
    with pytest.raises(ValueError, match="n is required"):
        gls_gain([], np.zeros((0, 0)))


# --- model validation ---------------------------------------------------------------------------------

def _model_kwargs(l=2, n=3, m=2):
    return dict(A=np.stack([np.eye(n) * 0.5] * l), C=np.ones((l, m, n)), Q=np.eye(n), R=np.eye(m),
                x0=np.zeros(n), P0=np.eye(n), epoch_length=6)


@pytest.mark.parametrize("field,value,match", [
    ("A", np.zeros((2, 3, 4)), r"A must have shape \(l, n, n\)"),
    ("A", np.zeros((2, 4, 3)), r"A must have shape \(l, n, n\)"),
    ("A", np.zeros((0, 3, 3)), r"A must have shape \(l, n, n\)"),
    ("A", np.zeros((2, 0, 0)), r"A must have shape \(l, n, n\)"),
    ("A", np.eye(3), "A must have 3 dimensions"),
    ("A", [["a"]], "A is not a numeric array"),
    ("C", np.ones((3, 2, 3)), r"incompatible dimensions of C; expected \(2, m, 3\)"),
    ("C", np.ones((1, 2, 3)), r"incompatible dimensions of C; expected \(2, m, 3\)"),
    ("C", np.ones((2, 2, 2)), r"incompatible dimensions of C"),
    ("Q", np.eye(3) - 2 * np.diag([0, 0, 1.0]), "Q must be positive semidefinite"),
    ("R", np.diag([1.0, 0.0]), "R must be positive definite"),
    ("R", np.eye(3), r"incompatible dimensions of R; expected \(2, 2\)"),
    ("x0", np.zeros(4), r"incompatible dimensions of x0; expected \(3,\)"),
    ("P0", np.eye(4), r"incompatible dimensions of P0"),
    ("P0", np.array([[1.0, 0.5, 0], [0.4, 1, 0], [0, 0, 1]]), "P0 is not symmetric"),
    ("B", np.zeros((2, 4, 1)), "incompatible dimensions of B"),
    ("B", np.zeros((3, 3, 1)), "incompatible dimensions of B"),
    ("B", np.zeros((4, 1)), "incompatible dimensions of B"),
    ("epoch_length", 0, "epoch_length must be a positive integer"),
    ("epoch_length", 2.0, "epoch_length must be a positive integer"),
    ("epoch_length", True, "epoch_length must be a positive integer"),
    ("sensor_names", ("a",), "sensor_names must have 2 entries"),
    ("sensor_names", ("a", "a"), "sensor_names must be unique"),
])
def test_model_refuses_each_bad_array(field, value, match):
    """A non-square A, a C with the wrong number of modes or states, and each other bad field is
    refused with a message naming it."""
    kwargs = _model_kwargs()
    kwargs[field] = value
    with pytest.raises(ModelError, match=match):
        Model(**kwargs)


def test_model_accepts_the_edge_values_and_stores_read_only_arrays():
    """PSD Q with a zero eigenvalue, an (n, p) B broadcast per mode, an array epoch length, one mode
    and one state are valid; stored arrays are read-only and the sizes are read from them."""
    kw = _model_kwargs()
    kw.update(Q=np.diag([1.0, 1.0, 0.0]), B=np.ones((3, 2)), epoch_length=np.array(4),
              sensor_names=("left", "right"))
    mdl = Model(**kw)
    assert (mdl.n_modes, mdl.n, mdl.m, mdl.p, mdl.epoch_length) == (2, 3, 2, 2, 4)
    assert mdl.B.shape == (2, 3, 2) and np.array_equal(mdl.B[1], np.ones((3, 2)))
    assert mdl.sensor_names == ("left", "right")
    for name in ("A", "C", "Q", "R", "x0", "P0", "B"):
        assert not getattr(mdl, name).flags.writeable
    one = Model(A=[[[0.9]]], C=[[[1.0]]], Q=[[0.0]], R=[[1.0]], x0=[0.0], P0=[[1.0]], epoch_length=1)
    assert (one.n_modes, one.n, one.m, one.p, one.sensor_names) == (1, 1, 1, 0, ("s0",))
    short = mdl.with_epoch_length(9)
    assert short.epoch_length == 9 and short.sensor_names == mdl.sensor_names and short.B is not None
    np.testing.assert_array_equal(short.B, mdl.B)


# --- detectors: warm-up, eviction and checkpoints -----------------------------------------------------

def test_central_detector_equals_brute_force_window_with_varying_dimensions():
    """The centralized statistic is the sum of ||z||^2 over the last `window` steps and the threshold
    chi2.isf(alpha, sum of their dimensions) (scipy), also while the window fills and when a step has
    no innovation at all (no sensor used)."""
    from mtd.detect import CentralDetector
    rng = np.random.default_rng(4)
    w, alpha = 3, 1e-2
    det = CentralDetector(w, alpha)
    assert det.update(np.zeros(0)) == (False, 0.0, np.inf)
    hist = [np.zeros(0)]
    for k in range(40):
        z = rng.standard_normal(int(rng.integers(0, 4))) * (1 + 3 * (k % 9 == 0))
        hist.append(z)
        alarm, stat, gamma = det.update(z)
        last = hist[-w:]
        dof = sum(v.size for v in last)
        assert stat == pytest.approx(sum(float(v @ v) for v in last), rel=1e-12, abs=0)
        if dof == 0:
            assert (alarm, gamma) == (False, np.inf)
        else:
            assert gamma == pytest.approx(chi2.isf(alpha, dof), rel=1e-12)
            assert alarm == (stat > gamma)
    back = CentralDetector(w, alpha)
    back.restore(det.state())
    z = rng.standard_normal(2)
    assert back.update(z) == det.update(z)
    assert f"{chi2.isf(alpha, w * 4):.4g}" in det.describe(4)


def test_sensor_detector_checkpoint_resumes_identically():
    """state() then restore() into a fresh detector gives the same alarms, statistics and thresholds
    afterwards, with and without missing messages; window 1 is valid and 0 is refused."""
    from mtd.detect import SensorDetectors
    rng = np.random.default_rng(8)
    a, b = SensorDetectors(4, 3, 1e-2), SensorDetectors(4, 3, 1e-2)
    for _ in range(5):
        a.update(rng.standard_normal(4) * 2, rng.random(4) < 0.7)
    b.restore(a.state())
    for k in range(10):
        z, valid = rng.standard_normal(4) * 2, (None if k % 2 else rng.random(4) < 0.7)
        for x, y in zip(a.update(z, valid), b.update(z, valid), strict=True):
            np.testing.assert_array_equal(x, y)
    one = SensorDetectors(2, 1, 1e-2)
    alarms, stats, thr = one.update(np.array([0.5, 4.0]))
    np.testing.assert_allclose(stats, [0.25, 16.0])
    assert thr[0] == pytest.approx(chi2.isf(1e-2, 1)) and list(alarms) == [False, True]
    from mtd.detect import CentralDetector
    for cls, args in ((SensorDetectors, (2, 0)), (CentralDetector, (0,))):
        with pytest.raises(ValueError, match="window must be >= 1"):
            cls(*args)
    with pytest.raises(ValueError, match="dof must be >= 1"):
        from mtd.detect import chi2_threshold
        chi2_threshold(0.1, 0)


# --- fusion: quarantine bookkeeping against a reference, lost subspace ----------------------------------

def _quarantine_reference(m, strikes, readmit_after, steps):
    """Per-sensor counters by plain loops: a run of alarms quarantines after `strikes` in a row
    (a step without a message neither extends nor breaks the run); `readmit_after` clean reported
    steps readmit."""
    q, run, clean, out = [False] * m, [0] * m, [0] * m, []
    for step, (alarms, valid) in enumerate(steps):
        ev = []
        for s in range(m):
            if valid[s] and alarms[s]:
                run[s], clean[s] = run[s] + 1, 0
            elif valid[s]:
                run[s], clean[s] = 0, clean[s] + 1
        for s in range(m):
            if run[s] >= strikes and not q[s]:
                q[s] = True
                ev.append((step, s, "quarantine"))
        if readmit_after is not None:
            for s in range(m):
                if q[s] and clean[s] >= readmit_after:
                    q[s], run[s] = False, 0
                    ev.append((step, s, "readmit"))
        out.append((ev, list(q)))
    return out


@pytest.mark.parametrize("strikes,readmit_after", [(1, None), (2, 3), (3, 1)])
def test_quarantine_equals_a_loop_reference(strikes, readmit_after):
    """Quarantine.update's events and quarantined set equal a loop-by-loop reference over random
    alarms and missing messages; its checkpoint resumes identically."""
    from mtd.fusion import Quarantine
    rng = np.random.default_rng(strikes * 10 + (readmit_after or 0))
    m = 5
    steps = []
    for k in range(80):
        valid = np.ones(m, bool) if k % 3 else rng.random(m) < 0.6
        # every fourth step nobody alarms (the usual step, which update takes a shorter way)
        steps.append((rng.random(m) < (0.35 if k % 4 else 0.0), valid))
    ref = _quarantine_reference(m, strikes, readmit_after, steps)
    qa = Quarantine(m, strikes=strikes, readmit_after=readmit_after)
    qb = Quarantine(m, strikes=strikes, readmit_after=readmit_after)
    stats = np.arange(m, dtype=float)
    thr = np.full(m, 2.5)
    for step, ((alarms, valid), (ev_ref, q_ref)) in enumerate(zip(steps, ref, strict=True)):
        if step == 40:
            qb.restore(qa.state())
        ev = qa.update(step, alarms, stats, thr, None if valid.all() and step % 2 else valid)
        assert [(e.step, e.sensor, e.action) for e in ev] == ev_ref
        assert all(e.statistic == stats[e.sensor] and e.threshold == 2.5 for e in ev)
        assert all(e.reason == ("chi2" if e.action == "quarantine" else "policy") for e in ev)
        assert list(qa.quarantined) == q_ref
        np.testing.assert_array_equal(qa.active, np.flatnonzero(~np.array(q_ref)))
        if step >= 40:
            evb = qb.update(step, alarms, stats, thr, valid)
            assert [(e.step, e.sensor, e.action) for e in evb] == ev_ref


def test_operator_quarantine_and_readmission_reset_the_counters():
    """An operator quarantine of an active sensor is one event (a second is none); readmission clears
    the run, so the sensor needs `strikes` new alarms to be quarantined again."""
    from mtd.fusion import Quarantine
    q = Quarantine(3, strikes=2)
    ev = q.quarantine(4, 1, "exclusion", 3.0, 2.0, {"n_accepted": 1})
    assert [(e.step, e.sensor, e.action, e.reason, e.statistic, e.threshold, e.evidence) for e in ev] == \
        [(4, 1, "quarantine", "exclusion", 3.0, 2.0, {"n_accepted": 1})]
    assert q.quarantine(5, 1, "exclusion") == [] and list(q.active) == [0, 2]
    alarm = np.array([False, True, False])
    q.update(6, alarm, np.zeros(3), np.ones(3))
    ev = q.readmit(7, 1)
    assert [(e.sensor, e.action, e.reason) for e in ev] == [(1, "readmit", "operator")] and q.readmit(8, 1) == []
    assert q.update(9, alarm, np.zeros(3), np.ones(3)) == []          # one alarm: run 1 < 2
    assert [e.sensor for e in q.update(10, alarm, np.zeros(3), np.ones(3))] == [1]
    for kwargs, match in ((dict(strikes=0), "strikes must be >= 1"), (dict(readmit_after=0), "readmit_after")):
        with pytest.raises(ValueError, match=match):
            Quarantine(3, **kwargs)
    Quarantine(3, strikes=1, readmit_after=1)


def test_lost_subspace_is_the_orthogonal_complement_of_the_observed_columns():
    """lost_subspace is an orthonormal basis of the null space of T^T (scipy.linalg.null_space), of
    dimension n - rank, for full, partial and no observation, and with tiny but nonzero columns."""
    import scipy.linalg as sla
    from mtd.fusion import lost_subspace
    rng = np.random.default_rng(2)
    n = 5
    for blocks in ([rng.standard_normal((n, 2)), rng.standard_normal((n, 3))],
                   [rng.standard_normal((n, 2))], [np.eye(n)[:, :1], np.eye(n)[:, 1:2] * 1e-3], []):
        L = lost_subspace(blocks, n)
        T = np.hstack(blocks) if blocks else np.zeros((n, 0))
        ref = sla.null_space(T.T) if blocks else np.eye(n)
        assert L.shape == ref.shape
        np.testing.assert_allclose(L.T @ L, np.eye(L.shape[1]), atol=1e-12)
        np.testing.assert_allclose(L @ L.T, ref @ ref.T, atol=1e-10)


def test_degraded_fusion_takes_the_prediction_exactly_along_the_lost_subspace():
    """With sensors that miss a direction, the fused estimate's component along the lost subspace is
    the prediction's, and the rest equals GLS on the observed subspace (explicit inverses)."""
    rng = np.random.default_rng(9)
    n = 3
    T_blocks = [np.eye(n)[:, :1], np.eye(n)[:, 1:2]]                     # x_3 unobserved
    P = np.array([[1.0, 0.3], [0.3, 2.0]])
    zetas = [np.array([0.7]), np.array([-1.2])]
    pred = rng.standard_normal(n)
    est = fuse_gls(T_blocks, zetas, P, prediction=pred)
    assert est.degraded and est.lost.shape == (n, 1)
    assert est.x[2] == pytest.approx(pred[2], abs=1e-12)
    Pt = P + EPS_REL * np.mean(np.diag(P)) * np.eye(2)
    Pi = np.linalg.inv(Pt)
    ref = np.linalg.solve(Pi, Pi @ np.array([0.7, -1.2]))               # T = I on the observed plane
    np.testing.assert_allclose(est.x[:2], ref, rtol=1e-9)
    np.testing.assert_allclose(est.P[:2, :2], Pt, rtol=1e-9)
    assert np.all(est.P[2] == 0) and np.all(est.P[:, 2] == 0)
    no_pred = fuse_gls(T_blocks, zetas, P)
    assert no_pred.x[2] == 0.0


# --- model files ---------------------------------------------------------------------------------------

def test_model_file_errors_name_the_problem(tmp_path):
    """A missing file, a file that is not an .npz, one without an array and bad metadata are refused
    with messages that say which; metadata round-trips and an atomic save leaves no temporary file."""
    from mtd.model import load_metadata, load_model, save_model, save_model_atomic
    mdl = Model(**_model_kwargs())
    with pytest.raises(ModelError, match="model file not found"):
        load_model(tmp_path / "none.npz")
    with pytest.raises(ModelError, match="model file not found"):
        load_metadata(tmp_path / "none.npz")
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip")
    with pytest.raises(ModelError, match="not a readable .npz model file"):
        load_model(junk)
    with pytest.raises(ModelError, match="not a readable .npz model file"):
        load_metadata(junk)
    part = tmp_path / "part.npz"
    np.savez(part, format=np.array("mtd-model/1"), A=mdl.A, C=mdl.C)
    with pytest.raises(ModelError, match=r"missing arrays \['Q', 'R', 'x0', 'P0', 'epoch_length'\]"):
        load_model(part)
    with pytest.raises(ModelError, match="metadata 'bad key'"):
        save_model(mdl, tmp_path / "m.npz", {"bad key": [1]})
    with pytest.raises(ModelError, match="metadata 'obj'"):
        save_model(mdl, tmp_path / "m.npz", {"obj": np.array([{}], dtype=object)})
    noformat = tmp_path / "noformat.npz"
    np.savez(noformat, A=mdl.A)
    with pytest.raises(ModelError, match="format must be 'mtd-model/1', found ''$"):
        load_model(noformat)
    named = Model(**{**_model_kwargs(), "sensor_names": ("left", "right")})
    out = tmp_path / "a" / "b" / "m.npz"
    save_model_atomic(named, out, {"seed": 3, "kind": "paper"})
    save_model_atomic(named, out.with_name("again.npz"))          # the folder exists now
    assert sorted(p.name for p in out.parent.iterdir()) == ["again.npz", "m.npz"]
    meta = load_metadata(out)
    assert sorted(meta) == ["kind", "seed"] and int(meta["seed"]) == 3 and str(meta["kind"]) == "paper"
    back = load_model(out)
    assert back.B is None and back.sensor_names == ("left", "right") and back.epoch_length == 6
    np.testing.assert_array_equal(back.C, named.C)
    assert load_metadata(tmp_path / "part.npz") == {}
    bare = tmp_path / "bare.npz"                                   # a file without sensor names
    np.savez(bare, format=np.array("mtd-model/1"), A=mdl.A, C=mdl.C, Q=mdl.Q, R=mdl.R, x0=mdl.x0, P0=mdl.P0,
             epoch_length=np.array(6))
    assert load_model(bare).sensor_names == ("s0", "s1")


# --- linalg ----------------------------------------------------------------------------------------------

def test_cholesky_helpers_equal_numpy_and_refuse_bad_input():
    """cho, cho_solve and solve_lower equal numpy's Cholesky, solve and a triangular solve; a matrix
    that is not positive definite and a singular triangle raise LinAlgError."""
    from mtd.linalg import cho, cho_solve, solve_lower
    rng = np.random.default_rng(1)
    M = rng.standard_normal((4, 4))
    A = M @ M.T + 0.1 * np.eye(4)
    B = rng.standard_normal((4, 3))
    L = np.tril(cho(A))
    np.testing.assert_allclose(L, np.linalg.cholesky(A), rtol=1e-12)
    np.testing.assert_allclose(cho_solve(cho(A), B), np.linalg.solve(A, B), rtol=1e-10)
    np.testing.assert_allclose(solve_lower(cho(A), B), np.linalg.solve(L, B), rtol=1e-10)
    with pytest.raises(np.linalg.LinAlgError, match="not positive definite"):
        cho(np.diag([1.0, -1.0]))
    for diag, info in (([1.0, 0.0], 2), ([0.0, 1.0], 1)):
        with pytest.raises(np.linalg.LinAlgError, match=f"singular triangular factor .LAPACK trtrs info {info}"):
            solve_lower(np.diag(diag), np.ones((2, 1)))
    for diag, info in (([1.0, -1.0], 2), ([-1.0, 1.0], 1)):
        with pytest.raises(np.linalg.LinAlgError, match=f"not positive definite .LAPACK potrf info {info}"):
            cho(np.diag(diag))


def test_detector_defaults_are_the_papers_numerical_example():
    """Defaults follow "Numerical Example": per-sensor window 5 at alpha 6.9e-8, centralized window 3
    at alpha 4.2e-4; a window of 1 is valid for both."""
    from mtd.detect import CentralDetector, SensorDetectors
    d, c = SensorDetectors(10), CentralDetector()
    assert (d.window, d.alpha, c.window, c.alpha) == (5, 6.9e-8, 3, 4.2e-4)
    assert d.gamma == pytest.approx(chi2.isf(6.9e-8, 5), rel=1e-12)
    one = CentralDetector(1, 1e-2)
    one.update(np.array([9.0]))
    assert one.update(np.array([0.5]))[1] == 0.25          # the window holds one step


def _square_root_hitting(gamma):
    """A float z with z * z == gamma exactly, or None (searched among the neighbours of sqrt)."""
    z = float(np.sqrt(gamma))
    for _ in range(8):
        if z * z == gamma:
            return z
        z = float(np.nextafter(z, np.inf if z * z < gamma else -np.inf))
    return None


def test_an_alarm_needs_the_statistic_above_the_threshold_not_equal():
    """eq. chi alarms when g > gamma: a statistic exactly at the threshold raises none, one ulp above
    does, for the per-sensor and the centralized detector."""
    from mtd.detect import CentralDetector, SensorDetectors
    for alpha in (1e-2, 3e-2, 5e-2, 7e-2, 0.11, 0.13, 0.17, 0.19):
        gamma = float(chi2.isf(alpha, 1))
        z = _square_root_hitting(gamma)
        if z is not None:
            break
    assert z is not None
    up = float(np.nextafter(z, np.inf))
    det = SensorDetectors(2, 1, alpha)
    alarms, stats, thr = det.update(np.array([z, up]))
    assert stats[0] == thr[0] and list(alarms) == [False, True]
    cen = CentralDetector(1, alpha)
    assert not cen.update(np.array([z]))[0]
    assert bool(cen.update(np.array([up]))[0])


def test_integer_inputs_and_plain_list_checkpoints_are_numbers():
    """Integer residues give the float statistic (2^32 squared does not wrap), a 0/1 validity mask is
    a mask, and a checkpoint given as plain lists (integer zeros, float counters, as a JSON or msgpack
    round trip may give) restores a working detector."""
    from mtd.detect import CentralDetector, SensorDetectors
    big = 2 ** 32
    det = SensorDetectors(2, 2, 1e-2)
    _, stats, _ = det.update(np.array([big, 1]))
    assert stats[0] == float(big) ** 2
    _, stats, _ = det.update(np.array([big, 3]), valid=np.array([1, 0]))
    assert stats[0] == 2 * float(big) ** 2 and stats[1] == 1.0
    alarms, _, _ = det.update(np.array([0.1, 50.0]), valid=[1, 0])
    assert alarms.dtype == bool and list(alarms) == [True, False]
    assert CentralDetector(2, 1e-2).update(np.array([big]))[1] == float(big) ** 2
    fresh = SensorDetectors(2, 3, 1e-2)
    fresh.restore({"sq": [[0, 0], [0, 0], [0, 0]], "count": [0.0, 0.0], "pos": [0.0, 0.0]})
    ref = SensorDetectors(2, 3, 1e-2)
    for z in ([0.5, 1.5], [2.5, 0.25], [1.0, 7.0], [0.75, 0.5]):
        for a, b in zip(fresh.update(np.array(z)), ref.update(np.array(z)), strict=True):
            np.testing.assert_array_equal(a, b)


def test_markov_draw_at_the_edges_of_the_cumulative_rows(monkeypatch):
    """The next mode is the first j with u < cumsum(P[mode])[j]: u = 0 never picks a mode of
    probability 0, and u above a row's rounded total (0.1 ten times sums below 1) picks the last
    mode, not one past it. Epoch 0 uses its own label, not the IID one."""
    import mtd.schedule as sch
    P = np.array([[0.0, 0.5, 0.5], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])
    monkeypatch.setattr(sch, "uniform_float", lambda secret, epoch, label: 0.0)
    s = Schedule(b"e" * 16, 3, 4, transition=P)
    walk = [s.mode_of_epoch(e) for e in range(6)]
    assert all(P[a, b] > 0 for a, b in itertools.pairwise(walk)), walk
    P10 = np.full((10, 10), 0.1)
    assert np.cumsum(P10[0])[-1] < 1.0
    monkeypatch.setattr(sch, "uniform_float", lambda secret, epoch, label: 1.0 - 2.0 ** -53)
    assert Schedule(b"e" * 16, 10, 4, transition=P10).mode_of_epoch(3) == 9
    monkeypatch.undo()
    differs = 0
    for i in range(24):
        secret = bytes([i]) * 16
        first = Schedule(secret, 3, 4, transition=P).mode_of_epoch(0)
        assert first == uniform_index(secret, 0, 3, b"mtd/mode/markov0")
        differs += first != uniform_index(secret, 0, 3)
    assert differs > 0


def test_modes_are_integer_indices_and_recommendation_3_verdicts():
    """modes() gives integers (they index A and C); one mode breaks recommendation 3, IID over l >= 2
    modes keeps it, as does a chain whose largest transition is below 1."""
    s = Schedule(b"k" * 16, 3, 4)
    assert s.modes(9, start=2).dtype.kind == "i"
    assert Schedule(b"k" * 16, 1, 4).no_fixed_guess_has_positive_probability()[0] is False
    ok, why = s.no_fixed_guess_has_positive_probability()
    assert ok is True and "1/3" in why
    ok, why = Schedule(b"k" * 16, 2, 4, transition=[[0.3, 0.7], [0.5, 0.5]]).no_fixed_guess_has_positive_probability()
    assert ok is True and "0.7" in why


@pytest.mark.parametrize("scale", [1.0, 1e6])
def test_covariance_checks_sit_at_their_stated_tolerances(scale):
    """Symmetry is checked to 1e-10 * max(1, max |entry|), positive definiteness as the smallest
    eigenvalue above 1e-12 * that scale and semidefiniteness down to -1e-10 * it: values either side
    of each bound are accepted and refused (R definite, Q semidefinite, P0 definite)."""
    base = _model_kwargs()
    tol = 1e-10 * scale

    def build(**over):
        kw = dict(base)
        kw.update(over)
        return Model(**kw)

    def sym(off):
        M = np.eye(3) * scale
        M[0, 1] += off
        return M

    build(P0=sym(0.5 * tol))
    with pytest.raises(ModelError, match="P0 is not symmetric"):
        build(P0=sym(1.5 * tol))
    build(R=np.diag([scale, 10 * 1e-12 * scale]))
    with pytest.raises(ModelError, match="R must be positive definite"):
        build(R=np.diag([scale, 0.5 * 1e-12 * scale]))
    build(Q=np.diag([scale, scale, -0.5 * tol]))
    with pytest.raises(ModelError, match="Q must be positive semidefinite"):
        build(Q=np.diag([scale, scale, -1.5 * tol]))
    with pytest.raises(ModelError, match="P0 must be positive definite"):
        build(P0=np.diag([scale, scale, 0.0]))


def test_gls_gain_with_precomputed_stack_and_lost_basis_equals_the_plain_call():
    """Passing the stacked T (``stacked``) or the lost basis (``lost``) gives the same gain as
    computing them; fuse_gls with no sensor returns the prediction; the used sensors are reported."""
    rng = np.random.default_rng(12)
    n = 4
    T_blocks = [np.linalg.qr(rng.standard_normal((n, 2)))[0], np.linalg.qr(rng.standard_normal((n, 1)))[0]]
    M = rng.standard_normal((3, 3))
    P = M @ M.T + 0.2 * np.eye(3)
    from mtd.fusion import lost_subspace
    plain = gls_gain(T_blocks, P, used=(0, 2))
    fast = gls_gain(T_blocks, P, used=(0, 2), stacked=np.hstack(T_blocks), lost=lost_subspace(T_blocks, n))
    for a, b in ((plain.G, fast.G), (plain.H, fast.H), (plain.P, fast.P), (plain.lost, fast.lost)):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-14)
    assert plain.used == (0, 2) and plain.degraded and plain.lost.shape == (n, 1)
    zetas = [rng.standard_normal(2), rng.standard_normal(1)]
    pred = rng.standard_normal(n)
    est = plain.apply(zetas, pred)
    np.testing.assert_allclose(est.x, plain.G @ np.concatenate(zetas) + plain.lost @ plain.lost.T @ pred,
                               rtol=1e-12)
    assert est.used == (0, 2) and est.degraded
    x = fuse_gls([], [], np.zeros((0, 0)), prediction=pred)
    np.testing.assert_array_equal(x.x, pred)
    assert x.degraded and np.isnan(x.P).all()


# --- filters: checkpoints before the first step, plain-list restores, inputs ----------------------------

def test_filter_checkpoints_of_fresh_filters_and_plain_list_restores(small_model):
    """A filter checkpointed before its first step restores to a fresh one (state None), and one
    restored from plain lists of integers (as a JSON round trip of round numbers gives) runs like one
    restored from its own arrays: local filter, ledger and centralized filter."""
    from mtd.filters import CentralKF, CrossCovarianceLedger, ReducedFilter, reduce_all
    from mtd.sim import simulate
    red = reduce_all(small_model)
    modes = Schedule(b"\x07" * 16, small_model.n_modes, small_model.epoch_length).modes(6)
    rec = simulate(small_model, modes, seed=3, feedback=False)

    def run_local(f, ks):
        return [f.step(float(rec.y[k][0]), int(modes[k]), int(modes[k - 1]) if k else None).zeta for k in ks]

    fresh = ReducedFilter(red[0])
    assert fresh.state() == {"zeta": None, "P": None}
    back = ReducedFilter(red[0])
    back.restore(fresh.state())
    np.testing.assert_array_equal(np.array(run_local(back, range(3))), np.array(run_local(ReducedFilter(red[0]),
                                                                                           range(3))))
    r = red[0].dim
    ints = {"zeta": [0] * r, "P": np.eye(r, dtype=int).tolist()}
    a, b = ReducedFilter(red[0]), ReducedFilter(red[0])
    a.restore(ints)
    b.restore({"zeta": np.zeros(r), "P": np.eye(r)})
    np.testing.assert_array_equal(np.array(run_local(a, range(1, 4))), np.array(run_local(b, range(1, 4))))

    led = CrossCovarianceLedger(small_model, red)
    assert led.state() == {"P": None}
    led2 = CrossCovarianceLedger(small_model, red)
    led2.restore(led.state())
    np.testing.assert_array_equal(led2.step(int(modes[0])), CrossCovarianceLedger(small_model, red).step(int(modes[0])))
    S = int(led.dims.sum())
    la, lb = CrossCovarianceLedger(small_model, red), CrossCovarianceLedger(small_model, red)
    la.restore({"P": np.eye(S, dtype=int).tolist()})
    lb.restore({"P": np.eye(S)})
    for k in range(1, 4):
        np.testing.assert_array_equal(la.step(int(modes[k]), int(modes[k - 1])),
                                      lb.step(int(modes[k]), int(modes[k - 1])))

    kf = CentralKF(small_model)
    assert kf.state() == {"x": None, "P": None}
    ka, kb = CentralKF(small_model), CentralKF(small_model)
    ka.restore({"x": [0] * small_model.n, "P": np.eye(small_model.n, dtype=int).tolist()})
    kb.restore({"x": np.zeros(small_model.n), "P": np.eye(small_model.n)})
    for k in range(1, 4):
        ea = ka.step(rec.y[k], int(modes[k]), int(modes[k - 1]), rec.u[k - 1])
        eb = kb.step(rec.y[k], int(modes[k]), int(modes[k - 1]), rec.u[k - 1])
        np.testing.assert_array_equal(ea.x, eb.x)


def test_central_step_with_input_equals_the_pure_functions(small_model):
    """CentralKF.step predicts with A x + B u_prev and updates as kf_predict then kf_update."""
    from mtd.filters import CentralKF, kf_predict, kf_update
    rng = np.random.default_rng(5)
    kf = CentralKF(small_model)
    x, P = small_model.x0, small_model.P0
    u_prev = np.zeros(small_model.n)  # set at the end of each step; read from k = 1 on
    for k in range(5):
        y = rng.standard_normal(small_model.m)
        u = rng.standard_normal(small_model.n)
        mode, prev = k % small_model.n_modes, (k - 1) % small_model.n_modes
        if k:
            x, P = kf_predict(x, P, small_model.A[prev], small_model.Q, small_model.B[prev] @ u_prev)
        x, P, _, z, _ = kf_update(x, P, y, small_model.C[mode], small_model.R)
        est = kf.step(y, mode, prev if k else None, u_prev if k else None)
        np.testing.assert_allclose(est.x, x, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(est.z, z, rtol=1e-9, atol=1e-12)
        u_prev = u


def test_kf_update_does_not_check_finiteness():
    """kf_update leaves finiteness to the boundaries (the wire refuses non-finite readings): a NaN
    reading gives NaN estimates and innovation instead of raising."""
    from mtd.filters import kf_update
    x, _P, _, z, _ = kf_update(np.zeros(2), np.eye(2), np.array([np.nan]), np.array([[1.0, 0.0]]), np.eye(1))
    assert np.isnan(x[0]) and np.isnan(z).all()


def test_central_step_with_no_sensor_is_the_prediction_and_used_is_reported(small_model):
    """With no sensor used the centralized filter predicts only (x = A x + B u, P = A P A^T + Q, empty
    innovation); otherwise the estimate names the sensors it used."""
    from mtd.filters import CentralKF, kf_predict
    kf = CentralKF(small_model)
    y = np.ones(small_model.m)
    first = kf.step(y, 0, None, None, used=np.array([0, 2]))
    assert list(first.used) == [0, 2] and first.z.shape == (2,)
    u = np.arange(small_model.n, dtype=float)
    x_ref, P_ref = kf_predict(first.x, first.P, small_model.A[0], small_model.Q, small_model.B[0] @ u)
    est = kf.step(y, 1, 0, u, used=np.array([], dtype=int))
    np.testing.assert_allclose(est.x, x_ref, rtol=1e-12)
    np.testing.assert_allclose(est.P, P_ref, rtol=1e-9, atol=1e-12)
    assert est.z.shape == (0,) and est.used.size == 0
    assert list(kf.step(y, 1, 1).used) == list(range(small_model.m))


def test_every_candidate_equals_a_central_filter_on_its_retained_sensors_with_skips_and_inputs(small_model):
    """On the small model, each candidate's r^T S^-1 r equals ||z||^2 of a CentralKF on its retained
    sensors, with inputs, through steps without readings (skip_step: both only predict) and in a batch
    of two streams (the second fed other readings). Its state estimate, mapped back, is the filter's
    projection onto what the retained sensors observe."""
    from mtd.filters import CentralKF
    from mtd.sim import simulate
    steps = 14
    modes = Schedule(b"\x09" * 16, small_model.n_modes, small_model.epoch_length).modes(steps)
    rec = simulate(small_model, modes, seed=8, feedback=False)
    rng = np.random.default_rng(0)
    bank = ExclusionBank(small_model, ExclusionConfig(q=2, windows=(1,), glr_window=2), batch=2)
    kfs = [[CentralKF(small_model) for _ in bank.candidates] for _ in range(2)]
    other = rec.y + rng.standard_normal(rec.y.shape)
    us = rng.standard_normal((steps, small_model.n))
    for k in range(steps):
        prev = int(modes[k - 1]) if k else None
        u_prev = us[k - 1] if k else None
        ys = (rec.y[k], other[k])
        if k in (4, 9):
            bank.skip_step(int(modes[k]), prev, None if u_prev is None else np.stack([u_prev, u_prev]))
            for b in range(2):
                for f in kfs[b]:
                    f.step(ys[b], int(modes[k]), prev, u_prev, used=np.array([], dtype=int))
            continue
        bank.step(int(modes[k]), prev, np.stack(ys), None if u_prev is None else np.stack([u_prev, u_prev]))
        for b in range(2):
            for c, K in enumerate(bank.candidates):
                used = np.array([s for s in range(small_model.m) if s not in K])
                est = kfs[b][c].step(ys[b], int(modes[k]), prev, u_prev, used=used)
                assert bank.last_sq[b, c] == pytest.approx(est.z @ est.z, rel=1e-7, abs=1e-9)
                Pi = bank._Pi[c]
                np.testing.assert_allclose(bank.x[c, :, b], Pi @ est.x, rtol=1e-6, atol=1e-8)


def test_covariance_share_keeps_the_newest_and_checks_the_base():
    """A share returns a stored value only for the same base object, keeps the newest `keep` unpinned
    entries (oldest evicted first) and every pinned one."""
    from mtd.exclusion import CovarianceShare
    share = CovarianceShare(keep=2)
    bases = [object() for _ in range(4)]
    for i in range(3):
        share.put(("k", i), bases[i], (i,))
    assert share.get(("k", 0), bases[0]) is None                       # evicted
    assert share.get(("k", 1), bases[1]) == (1,) and share.get(("k", 2), bases[2]) == (2,)
    assert share.get(("k", 1), bases[2]) is None                       # another base
    share.put(("p",), bases[3], ("pinned",), pinned=True)
    for i in range(3, 8):
        share.put(("k", i), bases[0], (i,))
    assert share.get(("p",), bases[3]) == ("pinned",)
    assert share.get(("k", 7), bases[0]) == (7,) and share.get(("k", 6), bases[0]) == (6,)
    assert share.get(("k", 5), bases[0]) is None


def test_evidence_lists_the_accepted_explanations_up_to_the_limit(small_model):
    """evidence() names the accepted candidates (at most `limit`), counts accepted and rejected, and
    carries alpha."""
    bank = ExclusionBank(small_model, ExclusionConfig(q=2, alpha=1e-4), batch=2)
    accepted = np.zeros((2, bank.n_candidates), dtype=bool)
    accepted[1, [1, 3, 4]] = True
    ev = bank.evidence(accepted, stream=1, limit=2)
    assert ev == {"accepted": [list(bank.candidates[1]), list(bank.candidates[3])], "n_accepted": 3,
                  "n_rejected": bank.n_candidates - 3, "alpha": 1e-4}
    assert bank.evidence(accepted)["n_accepted"] == 0
    assert len(bank.evidence(accepted, stream=1)["accepted"]) == 3
    wide = ExclusionBank(Model(**_model_kwargs(m=4)), ExclusionConfig(q=2), batch=1)
    assert wide.n_candidates == 11
    assert len(wide.evidence(np.ones((1, 11), dtype=bool))["accepted"]) == 8      # the default limit


def test_central_filter_and_ledger_checkpoints_resume_identically(small_model):
    """A CentralKF and a ledger checkpointed mid-run (and one checkpointed before its first step)
    continue exactly as the originals do."""
    from mtd.filters import CentralKF, CrossCovarianceLedger, reduce_all
    from mtd.sim import simulate
    red = reduce_all(small_model)
    modes = Schedule(b"\x0b" * 16, small_model.n_modes, small_model.epoch_length).modes(8)
    rec = simulate(small_model, modes, seed=4, feedback=False)
    kf, led = CentralKF(small_model), CrossCovarianceLedger(small_model, red)
    kf0, led0 = CentralKF(small_model), CrossCovarianceLedger(small_model, red)
    kf0.restore(CentralKF(small_model).state())
    led0.restore(CrossCovarianceLedger(small_model, red).state())
    for k in range(8):
        prev = int(modes[k - 1]) if k else None
        u = rec.u[k - 1] if k else None
        if k == 4:
            kf2, led2 = CentralKF(small_model), CrossCovarianceLedger(small_model, red)
            kf2.restore(kf.state())
            led2.restore(led.state())
        a = kf.step(rec.y[k], int(modes[k]), prev, u)
        b = kf0.step(rec.y[k], int(modes[k]), prev, u)
        np.testing.assert_array_equal(a.x, b.x)
        La, Lb = led.step(int(modes[k]), prev), led0.step(int(modes[k]), prev)
        np.testing.assert_array_equal(La, Lb)
        if k >= 4:
            c = kf2.step(rec.y[k], int(modes[k]), prev, u)
            np.testing.assert_array_equal(a.x, c.x)
            np.testing.assert_array_equal(a.P, c.P)
            np.testing.assert_array_equal(La, led2.step(int(modes[k]), prev))


def test_prev_mode_defaults_to_the_current_mode_after_the_first_step(small_model):
    """prev_mode None means the mode of this step propagated k-1 -> k (CentralKF and the reduced
    filter's gain), at the first step and later."""
    from mtd.filters import CentralKF, central_gain, local_gain, reduce_all
    y = np.linspace(-1, 1, small_model.m)
    a, b = CentralKF(small_model), CentralKF(small_model)
    for _ in range(3):
        ea, eb = a.step(y, 1), b.step(y, 1, 1)
        np.testing.assert_array_equal(ea.x, eb.x)
        np.testing.assert_array_equal(ea.P, eb.P)
    g = central_gain(small_model, np.eye(small_model.n), 1)
    assert g.prev_mode == 1
    np.testing.assert_array_equal(g.P_pred, central_gain(small_model, np.eye(small_model.n), 1, 1).P_pred)
    rm = reduce_all(small_model)[0]
    lg = local_gain(rm, np.eye(rm.dim), 1)
    assert lg.prev_mode == 1
    np.testing.assert_array_equal(lg.P_pred, local_gain(rm, np.eye(rm.dim), 1, 1).P_pred)


def test_restart_equals_a_fresh_bank_on_the_model_with_that_prior(small_model):
    """After restart(x, P, 0) a bank behaves exactly as a new bank of the model whose prior is
    N(x, P), fed the same readings from there: windows, GLR sums, estimates and identified set start
    afresh."""
    from mtd.sim import simulate
    steps, cut = 16, 7
    modes = Schedule(b"\x0d" * 16, small_model.n_modes, small_model.epoch_length).modes(steps)
    rec = simulate(small_model, modes, seed=6, feedback=False)
    y = rec.y + np.where(np.arange(small_model.m) == 1, 2.5, 0.0)        # a bias: windows fill up
    cfg = ExclusionConfig(q=1, windows=(1, 4), glr_window=3, alpha=1e-2)
    bank = ExclusionBank(small_model, cfg, batch=1)
    for k in range(cut):
        _acc, _ = bank.step(int(modes[k]), int(modes[k - 1]) if k else None, y[k][None],
                           rec.u[k - 1][None] if k else None)
    x_prior = np.arange(small_model.n, dtype=float) * 0.1
    P_prior = 2.0 * np.eye(small_model.n) + 0.1
    bank.restart(x_prior, P_prior, holdoff=0)
    assert not bank.identified.any()
    kw = {f: getattr(small_model, f) for f in ("A", "C", "Q", "R", "epoch_length", "B")}
    fresh = ExclusionBank(Model(**kw, x0=x_prior, P0=P_prior), cfg, batch=1)
    for k in range(cut, steps):
        prev = int(modes[k - 1]) if k > cut else None
        u = rec.u[k - 1][None] if k > cut else None
        a = bank.step(int(modes[k]), prev, y[k][None], u)
        b = fresh.step(int(modes[k]), prev, y[k][None], u)
        np.testing.assert_allclose(bank.last_sq, fresh.last_sq, rtol=1e-9, atol=1e-12)
        for w in cfg.windows:
            np.testing.assert_allclose(bank.last_stats[w], fresh.last_stats[w], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(bank.last_glr, fresh.last_glr, rtol=1e-9, atol=1e-12)
        assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
        np.testing.assert_allclose(bank.x, fresh.x, rtol=1e-9, atol=1e-12)


def test_a_first_step_without_readings_is_the_prior_then_a_prediction(small_model):
    """skip_step at k = 0 keeps the prior (x0, P0) as the step's estimate; the next step predicts
    from it, as a CentralKF that used no sensor at k = 0 does."""
    from mtd.filters import CentralKF
    bank = ExclusionBank(small_model, ExclusionConfig(q=0, windows=(1,), glr_window=0), batch=2)
    kf = CentralKF(small_model)
    y = np.linspace(0.5, 2.0, small_model.m)
    u = np.full(small_model.n, 0.3)
    bank.skip_step(0, None)
    kf.step(y, 0, None, None, used=np.array([], dtype=int))
    np.testing.assert_allclose(bank.P[0], small_model.P0)
    np.testing.assert_allclose(bank.x[0], np.stack([small_model.x0] * 2, axis=1))
    bank.step(1, 0, np.stack([y, y]), np.stack([u, u]))
    est = kf.step(y, 1, 0, u)
    np.testing.assert_allclose(bank.last_sq[:, 0], [est.z @ est.z] * 2, rtol=1e-9)


def test_fuse_gls_shapes_used_and_rank_tolerance():
    """fuse_gls without sensors returns an n x n NaN covariance and the prediction (or an empty
    estimate without one); it reports the sensors used; rank_rtol decides whether a weak column
    counts as observed."""
    n = 3
    pred = np.array([0.5, -1.0, 2.0])
    out = fuse_gls([], [], np.zeros((0, 0)), prediction=pred)
    assert out.P.shape == (n, n) and np.isnan(out.P).all() and out.x.shape == (n,)
    empty = fuse_gls([], [], np.zeros((0, 0)))
    assert empty.x.shape == (0,) and empty.P.shape == (0, 0)
    T_blocks = [np.eye(n)[:, :1], np.eye(n)[:, 1:2], 1e-11 * np.eye(n)[:, 2:3]]
    P = np.eye(3)
    zetas = [np.array([1.0]), np.array([2.0]), np.array([3e-11])]
    assert fuse_gls(T_blocks, zetas, P, used=(4, 5, 6)).used == (4, 5, 6)
    assert fuse_gls(T_blocks, zetas, P).degraded                       # default: 1e-11 is below 1e-9
    assert not fuse_gls(T_blocks, zetas, P, rank_rtol=1e-13).degraded


def test_paper_form_equals_gls_when_several_sensors_miss_directions():
    """The paper's MVUB formula (W, Q, nuisance zeta^uo) equals GLS when every sensor misses a
    different subspace of its own dimension (random orthonormal T_o, T_uo)."""
    from mtd.fusion import fuse_paper
    rng = np.random.default_rng(21)
    n = 4
    T_o, T_uo = [], []
    for r in (3, 2, 3):
        Qm = np.linalg.qr(rng.standard_normal((n, n)))[0]
        T_o.append(Qm[:, :r])
        T_uo.append(Qm[:, r:])
    dims = [t.shape[1] for t in T_o]
    slices, off = [], 0
    for d in dims:
        slices.append(slice(off, off + d))
        off += d
    M = rng.standard_normal((off, off))
    P = M @ M.T + 0.3 * np.eye(off)
    zetas = [rng.standard_normal(d) for d in dims]
    eps = 1e-3
    x_paper, cov_paper = fuse_paper(T_o, T_uo, zetas, P, slices, eps=eps)
    gls = fuse_gls(T_o, zetas, P, eps=eps)
    np.testing.assert_allclose(x_paper, gls.x, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(cov_paper, gls.P, rtol=1e-6, atol=1e-9)


def test_quarantine_events_and_restored_masks_carry_the_right_values():
    """Operator readmission records the step, NaN statistic and threshold, and clears the clean count
    (a later operator quarantine waits the full readmit_after); a restored mask of 0/1 integers is a
    mask; the sensor count is kept."""
    import math
    from mtd.fusion import Quarantine
    q = Quarantine(3, readmit_after=2)
    assert q.m == 3
    q.quarantine(1, 0, "operator")
    (ev,) = q.readmit(2, 0)
    assert ev.step == 2 and math.isnan(ev.statistic) and math.isnan(ev.threshold)
    q.quarantine(3, 0, "operator")
    quiet = np.zeros(3, dtype=bool)
    assert q.update(4, quiet, np.zeros(3), np.ones(3)) == []                   # one clean step of two
    assert [(e.sensor, e.action) for e in q.update(5, quiet, np.zeros(3), np.ones(3))] == [(0, "readmit")]
    r = Quarantine(3)
    r.restore({"quarantined": [0, 1, 0], "run": [0, 0, 0], "clean": [0, 0, 0]})
    assert list(r.active) == [0, 2]


def test_prior_weight_scales_the_prior_mean_per_stream(small_model):
    """prior_weight (B,) scales x0 at the first step, stream by stream (0: the attack signal alone,
    from a zero prior), through step() as through update_means(): each stream equals a bank of the
    model whose x0 is w x0."""
    cfg = ExclusionConfig(q=1, windows=(1,), glr_window=0)
    y = np.stack([np.linspace(-1, 1, small_model.m)] * 2)
    w = np.array([0.0, 0.5])
    bank = ExclusionBank(small_model, cfg, batch=2)
    bank.step(0, None, y, None, prior_weight=w)
    kw = {f: getattr(small_model, f) for f in ("A", "C", "Q", "R", "P0", "epoch_length", "B")}
    for b in range(2):
        ref = ExclusionBank(Model(**kw, x0=w[b] * small_model.x0), cfg, batch=1)
        ref.step(0, None, y[b][None], None)
        np.testing.assert_allclose(bank.last_sq[b], ref.last_sq[0], rtol=1e-12)
        np.testing.assert_allclose(bank.x[:, :, b], ref.x[:, :, 0], rtol=1e-12, atol=1e-15)


def test_banks_sharing_covariances_equal_unshared_banks(small_model):
    """Banks of one model (the share's contract: variants of one run) with the same and with
    different candidate lists, on one CovarianceShare, give exactly what each gives alone; the default
    batch is one stream."""
    from mtd.exclusion import CovarianceShare
    from mtd.sim import simulate
    modes = Schedule(b"\x0e" * 16, small_model.n_modes, small_model.epoch_length).modes(6)
    rec = simulate(small_model, modes, seed=9, feedback=False)
    share = CovarianceShare()
    cfg = ExclusionConfig(q=1, windows=(1, 2), glr_window=2, alpha=1e-2)
    setups = [(small_model, [(), (0,)]), (small_model, [(1,), (2,)]), (small_model, [(), (0,)])]
    shared = [ExclusionBank(mdl, cfg, candidates=c, share=share) for mdl, c in setups]
    alone = [ExclusionBank(mdl, cfg, candidates=c) for mdl, c in setups]
    assert alone[0].batch == 1 and alone[0].identified.shape == (1, small_model.m)
    for k in range(6):
        prev = int(modes[k - 1]) if k else None
        u = rec.u[k - 1][None] if k else None
        for a, b in zip(shared, alone, strict=True):
            ra, rb = a.step(int(modes[k]), prev, rec.y[k][None], u), b.step(int(modes[k]), prev, rec.y[k][None], u)
            np.testing.assert_array_equal(a.last_sq, b.last_sq)
            np.testing.assert_array_equal(ra[0], rb[0])
