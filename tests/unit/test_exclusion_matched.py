"""The matched-subspace GLR of the exclusion bank (issue 10): statistic, false-rejection bound, soundness."""

import numpy as np
import pytest
from scipy.stats import chi2

from mtd.defender import Defender, DefenderConfig
from mtd.exclusion import ExclusionBank, ExclusionConfig
from mtd.observability import subspaces
from mtd.plant import Plant
from mtd.schedule import Schedule
from mtd.sim import AttackSpec, simulate


def _modes(model, steps, seed):
    return Schedule(bytes([seed + 1]) * 16, model.n_modes, model.epoch_length, model.n).modes(steps)


def test_config_splits_alpha_three_ways():
    """With the matched test on, the three budgets add up to alpha; off, nothing changes."""
    c = ExclusionConfig(alpha=1e-6, matched=True, matched_share=0.25)
    assert c.alpha_matched == pytest.approx(0.25e-6)
    assert c.alpha_chi2 + c.alpha_glr + c.alpha_matched == pytest.approx(1e-6)
    off = ExclusionConfig(alpha=1e-6)
    assert off.alpha_matched == 0.0 and off.alpha_chi2 + off.alpha_glr == pytest.approx(1e-6)
    alone = ExclusionConfig(alpha=1e-6, windows=(), glr_window=0, matched=True)
    assert alone.alpha_matched == pytest.approx(1e-6) and alone.alpha_chi2 == alone.alpha_glr == 0.0
    with pytest.raises(ValueError):
        ExclusionConfig(matched=True, matched_share=1.0)


def test_matched_statistic_against_least_squares(small_model):
    """Per candidate, guess g and retained sensor s, the statistic is ||P_H z||^2: the projection of
    the stacked whitened innovations since the epoch start onto the span of the candidate filter's
    response to C^s(g) A(g)^t T_s^o xi, computed here by brute force (least squares on the stacked
    responses, which come from a bank run on each basis signal alone, zero prior, by linearity)."""
    model = small_model
    n, m, l, N = model.n, model.m, model.n_modes, model.epoch_length
    cands = [(), (0,), (1,), (2,)]
    cfg = ExclusionConfig(q=1, alpha=1e-3, windows=(), glr_window=1, matched=True)
    bank = ExclusionBank(model, cfg, candidates=cands, batch=1)
    subs = subspaces(model.A, model.C)
    basis = [(g, s, j) for g in range(l) for s in range(m) for j in range(subs[s].T_o.shape[1])]
    ref_bank = ExclusionBank(model, ExclusionConfig(q=1, windows=(), glr_window=1), candidates=cands,
                             batch=len(basis))
    T = N + 6                                   # through one epoch boundary
    modes = _modes(model, T, 3)
    plant = Plant(model, np.random.default_rng(5))
    z_hist, h_hist = [], []
    xs = np.stack([subs[s].T_o[:, j] for _, s, j in basis], axis=1)  # (n, basis)
    for k in range(T):
        if k % N == 0:
            xs = np.stack([subs[s].T_o[:, j] for _, s, j in basis], axis=1)
            ref_bank.x = None if k == 0 else ref_bank.x * 0.0
        mode, prev = int(modes[k]), (int(modes[k - 1]) if k else None)
        y = plant.read(mode)
        y[2] += 0.7 * np.sin(k)                 # some attack so that the statistics are not all small
        Yb = np.zeros((len(basis), m))
        for b, (g, s, _) in enumerate(basis):
            Yb[b, s] = model.C[g][s] @ xs[:, b]
        for b, (g, _, _) in enumerate(basis):
            xs[:, b] = model.A[g] @ xs[:, b]
        bank.advance_covariance(mode, prev)
        x_pred = bank.x0[:, :, None] if bank.x is None else bank.A[bank._prev] @ bank.x
        r = (y[None, :, None] - bank._Cm @ x_pred) * bank._retained[:, :, None]
        z = (bank._Wh @ r)[:, :, 0]
        bank.update_means(y[None])
        ref_bank.advance_covariance(mode, prev)
        xp = None if ref_bank.x is None else ref_bank.A[ref_bank._prev] @ ref_bank.x
        if xp is None:
            xp = np.zeros((len(cands), n, len(basis)))
        rb = (Yb.T[None] - ref_bank._Cm @ xp) * ref_bank._retained[:, :, None]
        ref_bank.x = xp + ref_bank._K @ rb
        H = ref_bank._Wh @ rb                   # (cands, m, basis)
        if k % N == 0:
            z_hist, h_hist = [], []
        z_hist.append(z)
        h_hist.append(H)
        plant.advance(mode, None)
        Z = np.concatenate(z_hist, axis=1)      # (cands, m * steps)
        for c in range(len(cands)):
            for g in range(l):
                for s in range(m):
                    cols = [b for b, (gg, ss, _) in enumerate(basis) if gg == g and ss == s]
                    Hc = np.concatenate([h[c][:, cols] for h in h_hist], axis=0)
                    if not np.any(Hc):
                        ref = 0.0
                    else:
                        coef = np.linalg.lstsq(Hc, Z[c], rcond=1e-10)[0]
                        ref = float(np.sum((Hc @ coef) ** 2))
                    # (G + delta I)^-1 with delta = 1e-10 tr(G) / r_s: never above the exact statistic,
                    # and below it only along directions with eigenvalues near delta
                    got = bank.last_matched_stat[c, g, s, 0]
                    assert got <= ref * (1 + 1e-6) + 1e-10
                    assert got == pytest.approx(ref, rel=1e-3, abs=1e-8)


def test_matched_false_rejection_rate_at_most_alpha(small_model):
    """Under H0 the true explanation (the empty set, no attack) is rejected by the matched test at
    most alpha per step (Monte Carlo with a large alpha: 24 streams x 150 steps, five epochs)."""
    model = small_model
    alpha = 0.05
    cfg = ExclusionConfig(q=0, windows=(), glr_window=0, alpha=alpha, matched=True)
    B, T = 24, 150
    bank = ExclusionBank(model, cfg, batch=B)
    plants = [Plant(model, np.random.default_rng(100 + s)) for s in range(B)]
    modes = _modes(model, T, 2)
    rejected = 0
    for k in range(T):
        y = np.stack([p.read(int(modes[k])) for p in plants])
        bank.advance_covariance(int(modes[k]), int(modes[k - 1]) if k else None)
        rejected += int((~bank.update_means(y)).sum())
        for p in plants:
            p.advance(int(modes[k]), None)
    rate = rejected / (B * T)
    assert rate <= alpha + 3 * np.sqrt(alpha / (B * T))
    # each single test is chi-square with at most r_s degrees of freedom: the largest guess/sensor
    # statistic stays below the threshold of the whole union most of the time
    assert bank.last_matched_stat.max() < chi2.isf(1e-9, 12)


def test_matched_rejects_the_guessing_attack_and_flags_no_honest_sensor(paper):
    """The guessing attacker on two C2 sensors (q = 2, so the true explanation is a candidate): with
    the matched test both attacked sensors and no honest one are identified, the true explanation is
    never rejected, and every other explanation is rejected by the end."""
    attacked = (5, 6)
    modes = _modes(paper, 60, 4)
    rec = simulate(paper, modes, seed=7, attack=AttackSpec("guess", attacked, 2.0, 0))
    cfg = ExclusionConfig(q=2, matched=True)
    bank = ExclusionBank(paper, cfg, batch=1)
    true = bank.candidates.index(attacked)
    for k in range(60):
        acc, _ = bank.step(int(modes[k]), int(modes[k - 1]) if k else None, rec.y[k][None],
                           rec.u[k - 1][None] if k else None)
        assert acc[0, true], f"the true explanation rejected at step {k}"
    assert set(np.flatnonzero(bank.identified[0])) == set(attacked)
    assert list(np.flatnonzero(acc[0])) == [true]
    assert bank.last_matched.shape == (1, bank.n_candidates)


def test_defender_with_matched_test_same_with_or_without_prepare(small_model):
    """Preparing the next step's covariances (and undoing them on a missing reading) leaves the
    matched test's decisions unchanged."""
    model = small_model
    cfg = DefenderConfig(exclusion=ExclusionConfig(q=1, matched=True), resilient=None)
    modes = _modes(model, 50, 0)
    rec = simulate(model, modes, seed=1, attack=AttackSpec("guess", (2,), 3.0, 0), feedback=False)
    out = []
    for prepare in (False, True):
        d = Defender(model, cfg)
        from mtd.filters import ReducedFilter, reduce_all
        sensors = [ReducedFilter(rm) for rm in reduce_all(model)]
        ratios = []
        for k in range(50):
            mode, prev = int(modes[k]), (int(modes[k - 1]) if k else None)
            est = {}
            for s, f in enumerate(sensors):
                if k == 20 and s == 1:
                    continue                    # a missing reading: the prepared step is undone
                e = f.step(rec.y[k][s], mode, prev, None)
                est[s] = (e.zeta, e.z)
            d.step(k, mode, prev, None, est, rec.y[k])
            if d.exclusion.last_matched is not None:
                ratios.append(d.exclusion.last_matched.copy())
            if prepare and k + 1 < 50:
                d.prepare(int(modes[k + 1]), mode)
        out.append((ratios, tuple(d.quarantine.quarantined)))
    assert len(out[0][0]) == len(out[1][0])
    for a, b in zip(out[0][0], out[1][0], strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12)
    assert out[0][1] == out[1][1]
