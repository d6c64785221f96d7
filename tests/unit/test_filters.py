import numpy as np
import pytest

from mtd.filters import (CentralKF, CrossCovarianceLedger, ReducedFilter, joseph, kf_gain, kf_predict,
                         kf_update, reduce_all)
from mtd.model import Model
from mtd.plant import Plant


def batch_estimate(model: Model, modes, ys, used=None):
    """Information-form batch MAP estimate of x_0..x_k (independent of the recursive filter)."""
    n = model.n
    K = len(modes)
    idx = np.arange(model.m) if used is None else np.asarray(used)
    H = np.zeros((n * K, n * K))
    g = np.zeros(n * K)
    P0i = np.linalg.inv(model.P0)
    H[:n, :n] += P0i
    g[:n] += P0i @ model.x0
    Qi = np.linalg.inv(model.Q)
    for i in range(K - 1):
        A = model.A[modes[i]]
        a, b = slice(i * n, (i + 1) * n), slice((i + 1) * n, (i + 2) * n)
        # ||x_{i+1} - A x_i||^2_{Q^-1}
        H[a, a] += A.T @ Qi @ A
        H[a, b] -= A.T @ Qi
        H[b, a] -= Qi @ A
        H[b, b] += Qi
    for i in range(K):
        C = model.C[modes[i]][idx]
        Ri = np.linalg.inv(model.R[np.ix_(idx, idx)])
        a = slice(i * n, (i + 1) * n)
        H[a, a] += C.T @ Ri @ C
        g[a] += C.T @ Ri @ ys[i][idx]
    cov = np.linalg.inv(H)
    mean = cov @ g
    return mean[-n:], cov[-n:, -n:]


def run_plant(model, modes, seed):
    plant = Plant(model, np.random.default_rng(seed))
    ys = []
    for mode in modes:
        ys.append(plant.read(mode))
        plant.advance(mode, None)
    return ys


@pytest.mark.parametrize("seed", range(4))
def test_central_kf_equals_batch_information_form(small_model, seed):
    """The centralized filter's estimate and covariance equal the batch information-form solution."""
    rng = np.random.default_rng(seed)
    modes = rng.integers(0, small_model.n_modes, 12)
    ys = run_plant(small_model, modes, seed)
    kf = CentralKF(small_model)
    for k, mode in enumerate(modes):
        est = kf.step(ys[k], mode, modes[k - 1] if k else None)
    x_b, P_b = batch_estimate(small_model, modes, ys)
    np.testing.assert_allclose(est.x, x_b, rtol=1e-8, atol=1e-9)
    np.testing.assert_allclose(est.P, P_b, rtol=1e-8, atol=1e-10)


def test_central_kf_subset_equals_batch(small_model):
    """Using only a subset of sensors equals the batch estimate from those sensors alone."""
    modes = np.array([0, 1, 1, 0, 1, 0, 0, 1])
    ys = run_plant(small_model, modes, 7)
    kf = CentralKF(small_model)
    for k, mode in enumerate(modes):
        est = kf.step(ys[k], mode, modes[k - 1] if k else None, used=np.array([0, 2]))
    x_b, _P_b = batch_estimate(small_model, modes, ys, used=[0, 2])
    np.testing.assert_allclose(est.x, x_b, rtol=1e-8, atol=1e-9)


def test_joseph_equals_standard_form_with_optimal_gain(small_model):
    """With the optimal gain, the Joseph form equals (I - K C) P^-."""
    P = small_model.P0 * 2.0
    C, R = small_model.C[0], small_model.R
    K, _ = kf_gain(P, C, R)
    np.testing.assert_allclose(joseph(P, K, C, R), (np.eye(4) - K @ C) @ P, atol=1e-12)


@pytest.mark.parametrize("sensor", [0, 1, 2])
def test_reduced_filter_equals_full_order_filter_on_that_sensor(small_model, sensor):
    """zeta_hat = T_o^T x_hat and P_s = T_o^T P T_o, where x_hat is a full-order filter on sensor s alone."""
    reduced = reduce_all(small_model)
    rm = reduced[sensor]
    rng = np.random.default_rng(3)
    modes = rng.integers(0, 2, 20)
    ys = run_plant(small_model, modes, 11)
    rf = ReducedFilter(rm)
    full = CentralKF(small_model)
    for k, mode in enumerate(modes):
        prev = modes[k - 1] if k else None
        est = rf.step(ys[k][sensor], mode, prev)
        fe = full.step(ys[k], mode, prev, used=np.array([sensor]))
        np.testing.assert_allclose(est.zeta, rm.T_o.T @ fe.x, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(rf.P, rm.T_o.T @ fe.P @ rm.T_o, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(est.z, fe.z[0], rtol=1e-9, atol=1e-9)


def test_reduced_dimensions_follow_structure(small_model, paper):
    """Sensor 1 of sys432 misses block 1; the paper's sensors see 12, 9, 6, 6, 3 states per group."""
    assert [rm.dim for rm in reduce_all(small_model)] == [4, 2, 4]
    assert [rm.dim for rm in reduce_all(paper)] == [12, 9, 6, 6, 3] * 2


def test_ledger_diagonal_equals_each_local_filter(paper):
    """The stacked ledger's diagonal blocks equal every reduced filter's own covariance, step by step."""
    reduced = reduce_all(paper)
    ledger = CrossCovarianceLedger(paper, reduced)
    filters = [ReducedFilter(rm) for rm in reduced]
    modes = np.random.default_rng(0).integers(0, 7, 40)
    for k, mode in enumerate(modes):
        prev = modes[k - 1] if k else None
        ledger.step(mode, prev)
        for s, f in enumerate(filters):
            est = f.step(0.0, mode, prev)
            np.testing.assert_allclose(ledger.block(s, s), f.P, rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(ledger.gains[ledger.slices[s]], est.gain, rtol=1e-9, atol=1e-12)


def test_ledger_cross_covariance_matches_monte_carlo(small_model):
    """The ledger's cross-covariances match the empirical covariance of simulated local errors."""
    reduced = reduce_all(small_model)
    modes = np.array([0, 1, 0, 0, 1, 1, 0, 1, 0, 1])
    ledger = CrossCovarianceLedger(small_model, reduced)
    for k, mode in enumerate(modes):
        P = ledger.step(mode, modes[k - 1] if k else None)
    runs = 4000
    errs = np.zeros((runs, ledger.size))
    for r in range(runs):
        plant = Plant(small_model, np.random.default_rng(r))
        filters = [ReducedFilter(rm) for rm in reduced]
        for k, mode in enumerate(modes):
            y = plant.read(mode)
            for f in filters:
                f.step(y[f.rm.sensor], mode, modes[k - 1] if k else None)
            x = plant.x
            if k < len(modes) - 1:
                plant.advance(mode, None)
        errs[r] = np.concatenate([f.rm.T_o.T @ x - f.zeta for f in filters])
    emp = errs.T @ errs / runs
    # Entry-wise standard error of a sample covariance: sqrt((P_ii P_jj + P_ij^2) / runs).
    se = np.sqrt((np.outer(np.diag(P), np.diag(P)) + P ** 2) / runs)
    assert np.max(np.abs(emp - P) / se) < 5.0


def test_predict_with_input_adds_bu():
    """kf_predict adds B u to the mean and leaves the covariance unchanged."""
    x, P = kf_predict(np.ones(2), np.eye(2), 2 * np.eye(2), np.eye(2), Bu=np.array([1.0, -1.0]))
    np.testing.assert_allclose(x, [3.0, 1.0])
    np.testing.assert_allclose(P, 5 * np.eye(2))


def test_kf_update_whitened_innovation_norm():
    """z^T z equals r^T S^-1 r for the innovation r."""
    P, C, R = np.eye(3), np.array([[1.0, 2.0, 0.0], [0.0, 1.0, 1.0]]), np.array([[1.0, 0.3], [0.3, 2.0]])
    y = np.array([1.0, -2.0])
    _, _, _, z, S = kf_update(np.zeros(3), P, y, C, R)
    np.testing.assert_allclose(z @ z, y @ np.linalg.solve(S, y))


def test_skip_is_a_prediction_and_the_ledger_follows_it(paper):
    """A sensor that misses a reading predicts only, and the ledger with updated=False matches it."""
    reduced = reduce_all(paper)
    ledger = CrossCovarianceLedger(paper, reduced)
    filters = [ReducedFilter(rm) for rm in reduced]
    modes = np.random.default_rng(2).integers(0, 7, 12)
    for k, mode in enumerate(modes):
        prev = modes[k - 1] if k else None
        updated = np.ones(paper.m, bool)
        if k in (4, 5):
            updated[3] = False
        ledger.step(mode, prev, updated)
        for s, f in enumerate(filters):
            if updated[s]:
                f.step(0.5, mode, prev)
            else:
                f.skip(mode, prev)
            np.testing.assert_allclose(ledger.block(s, s), f.P, rtol=1e-9, atol=1e-12)


def test_filter_state_round_trip_resumes_identically(small_model):
    """A filter restored from its checkpoint continues exactly like the original."""
    rm = reduce_all(small_model)[0]
    a, b = ReducedFilter(rm), ReducedFilter(rm)
    a.step(1.0, 0)
    a.step(-0.5, 1, 0)
    b.restore(a.state())
    np.testing.assert_allclose(a.step(0.3, 1, 1).zeta, b.step(0.3, 1, 1).zeta, rtol=0, atol=0)
