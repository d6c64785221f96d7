import numpy as np
import pytest

from mtd.filters import CrossCovarianceLedger, ReducedFilter, reduce_all
from mtd.fusion import Quarantine, fuse_gls, fuse_paper, lost_subspace
from mtd.observability import subspaces
from mtd.plant import Plant


@pytest.mark.parametrize("seed", range(6))
def test_gls_form_equals_paper_form(seed, make_structured_model):
    """The GLS fusion equals the paper's (W^T Q^-1 W)^-1 W^T Q^-1 y_hat on random models."""
    rng = np.random.default_rng(seed)
    model = make_structured_model(rng)
    subs = subspaces(model.A, model.C)
    reduced = reduce_all(model, subs)
    ledger = CrossCovarianceLedger(model, reduced)
    modes = rng.integers(0, 2, 6)
    for k, mode in enumerate(modes):
        P = ledger.step(mode, modes[k - 1] if k else None)
    zetas = [rng.standard_normal(rm.dim) for rm in reduced]
    eps = 1e-6
    g = fuse_gls([rm.T_o for rm in reduced], zetas, P, eps=eps)
    x_p, P_p = fuse_paper([s.T_o for s in subs], [s.T_uo for s in subs], zetas, P, ledger.slices, eps=eps)
    np.testing.assert_allclose(g.x, x_p, rtol=1e-7, atol=1e-8)
    np.testing.assert_allclose(g.P, P_p, rtol=1e-7, atol=1e-9)


def test_fused_covariance_matches_monte_carlo(small_model):
    """The fused covariance equals the empirical covariance of Monte Carlo fused errors (fixed modes)."""
    reduced = reduce_all(small_model)
    modes = np.array([0, 1, 1, 0, 1, 0, 0, 1, 1, 0])
    ledger = CrossCovarianceLedger(small_model, reduced)
    for k, mode in enumerate(modes):
        P = ledger.step(mode, modes[k - 1] if k else None)
    T_blocks = [rm.T_o for rm in reduced]
    P_theory = fuse_gls(T_blocks, [np.zeros(rm.dim) for rm in reduced], P).P
    runs = 3000
    errs = np.zeros((runs, small_model.n))
    for r in range(runs):
        plant = Plant(small_model, np.random.default_rng(1000 + r))
        filters = [ReducedFilter(rm) for rm in reduced]
        for k, mode in enumerate(modes):
            y = plant.read(mode)
            for f in filters:
                f.step(y[f.rm.sensor], mode, modes[k - 1] if k else None)
            x = plant.x
            plant.advance(mode, None)
        errs[r] = x - fuse_gls(T_blocks, [f.zeta for f in filters], P).x
    emp = errs.T @ errs / runs
    se = np.sqrt((np.outer(np.diag(P_theory), np.diag(P_theory)) + P_theory ** 2) / runs)
    assert np.max(np.abs(emp - P_theory) / se) < 5.0
    assert abs(errs.mean(axis=0)).max() < 5 * np.sqrt(np.diag(P_theory).max() / runs)


def test_fusion_is_no_better_than_centralized_and_close_on_paper(paper):
    """tr P_fused >= tr P_kf (the KF is optimal) and the gap is small on the paper model."""
    from mtd.analysis import covariance_traces

    modes = np.random.default_rng(1).integers(0, 7, 120)
    res = covariance_traces(paper, modes)
    kf, fu = np.array(res["kf_trace"]), np.array(res["fusion_trace"])
    assert np.all(fu >= kf * (1 - 1e-6))
    assert fu.mean() / kf.mean() < 1.05


def test_degraded_when_remaining_sensors_miss_a_subspace(small_model):
    """Fusing only sensor 1 (blind to block 1) is flagged degraded and reports the lost subspace."""
    reduced = reduce_all(small_model)
    ledger = CrossCovarianceLedger(small_model, reduced)
    P = ledger.step(0)
    sl = ledger.slices[1]
    pred = np.array([1.0, 2.0, 3.0, 4.0])
    res = fuse_gls([reduced[1].T_o], [np.array([7.0, 8.0])], P[sl, sl], prediction=pred)
    assert res.degraded
    lost = lost_subspace([reduced[1].T_o], 4)
    assert lost.shape == (4, 2)
    np.testing.assert_allclose(lost @ lost.T, np.diag([1.0, 1.0, 0.0, 0.0]), atol=1e-12)
    # Along the lost subspace the estimate is the prediction; on the observed part, the measurement.
    np.testing.assert_allclose(res.x[:2], pred[:2], atol=1e-12)
    np.testing.assert_allclose(res.x[2:], [7.0, 8.0], atol=1e-12)


def test_quarantine_strikes_and_operator_readmission():
    """A sensor is quarantined after `strikes` consecutive alarms and stays out until readmitted."""
    q = Quarantine(3, strikes=2)
    thr = np.ones(3)
    assert q.update(0, np.array([True, False, False]), thr * 2, thr) == []
    ev = q.update(1, np.array([True, False, False]), thr * 2, thr)
    assert [(e.sensor, e.action) for e in ev] == [(0, "quarantine")]
    q.update(2, np.zeros(3, bool), thr, thr)
    assert q.quarantined[0]
    assert [e.action for e in q.readmit(3, 0)] == ["readmit"]
    assert not q.quarantined[0]


def test_quarantine_policy_readmission_needs_clean_steps():
    """With readmit_after set, a quarantined sensor comes back only after that many clean steps."""
    q = Quarantine(1, readmit_after=3)
    one = np.ones(1)
    q.update(0, np.array([True]), one, one)
    for k in range(1, 3):
        assert q.update(k, np.array([False]), one, one) == [] and q.quarantined[0]
    assert [e.action for e in q.update(3, np.array([False]), one, one)] == ["readmit"]
