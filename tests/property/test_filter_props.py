"""Property tests of the filter arithmetic on random small problems (hypothesis)."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from mtd.filters import kf_update
from mtd.fusion import fuse_gls

seeds = st.integers(0, 2 ** 32 - 1)
dims = st.integers(1, 5)


def _spd(rng, n, floor=0.05):
    U = rng.standard_normal((n, n))
    return U @ U.T + floor * np.eye(n)


@settings(max_examples=60, deadline=None)
@given(seeds, dims, dims)
def test_update_equals_information_form(seed, n, p):
    """P^-1 = P^-^-1 + C^T R^-1 C and x = P (P^-^-1 x^- + C^T R^-1 y), for any SPD P^-, R."""
    rng = np.random.default_rng(seed)
    P_pred, R = _spd(rng, n), _spd(rng, p)
    C = rng.standard_normal((p, n))
    x_pred, y = rng.standard_normal(n), rng.standard_normal(p)
    x, P, _, _z, _S = kf_update(x_pred, P_pred, y, C, R)
    info = np.linalg.inv(P_pred) + C.T @ np.linalg.solve(R, C)
    np.testing.assert_allclose(np.linalg.inv(P), info, rtol=1e-6, atol=1e-6 * np.abs(info).max())
    x_info = np.linalg.solve(info, np.linalg.solve(P_pred, x_pred) + C.T @ np.linalg.solve(R, y))
    np.testing.assert_allclose(x, x_info, rtol=1e-6, atol=1e-6 * (1 + np.abs(x_info).max()))
    assert np.all(np.linalg.eigvalsh(P) > -1e-10)
    np.testing.assert_allclose(P, P.T, atol=0)


@settings(max_examples=60, deadline=None)
@given(seeds, st.integers(2, 5), st.integers(2, 4))
def test_gls_fusion_is_unbiased_and_invariant_to_sensor_order(seed, n, m):
    """Fusing exact reduced states returns the state; permuting sensors changes nothing."""
    rng = np.random.default_rng(seed)
    T_blocks = []
    for _ in range(m):
        k = int(rng.integers(1, n + 1))
        Qm, _ = np.linalg.qr(rng.standard_normal((n, n)))
        T_blocks.append(Qm[:, :k])
    T_blocks.append(np.eye(n))  # at least one sensor sees everything
    x = rng.standard_normal(n)
    tot = sum(t.shape[1] for t in T_blocks)
    P = _spd(rng, tot)
    res = fuse_gls(T_blocks, [t.T @ x for t in T_blocks], P)
    np.testing.assert_allclose(res.x, x, rtol=1e-6, atol=1e-6)
    zetas = [rng.standard_normal(t.shape[1]) for t in T_blocks]
    a = fuse_gls(T_blocks, zetas, P)
    order = rng.permutation(len(T_blocks))
    offs = np.concatenate([[0], np.cumsum([t.shape[1] for t in T_blocks])])
    idx = np.concatenate([np.arange(offs[i], offs[i + 1]) for i in order])
    b = fuse_gls([T_blocks[i] for i in order], [zetas[i] for i in order], P[np.ix_(idx, idx)])
    np.testing.assert_allclose(a.x, b.x, rtol=1e-6, atol=1e-8)
