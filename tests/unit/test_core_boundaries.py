"""Boundaries of the core that golden numbers miss: each test is a brute-force or closed-form reference
for one rule that a plausible slip would break (window eviction, warm-up degrees of freedom, the
step -> epoch map, the scale of fusion's eps, model validation). Issue 12 lists these rules among the
hand-made mutants that the suite let through."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2

from mtd.detect import CentralDetector, SensorDetectors
from mtd.fusion import gls_gain
from mtd.model import Model, ModelError
from mtd.schedule import Schedule


def _brute_sensor_windows(z: np.ndarray, valid: np.ndarray, window: int, alpha: float):
    """Per sensor: the sum of z^2 over its last ``window`` *valid* samples, and chi2.isf(alpha, count)."""
    steps, m = z.shape
    stats, thr = np.zeros((steps, m)), np.full((steps, m), np.inf)
    for s in range(m):
        seen: list[float] = []
        for k in range(steps):
            if valid[k, s]:
                seen.append(z[k, s] ** 2)
            last = seen[-window:]
            stats[k, s] = sum(last)
            if last:
                thr[k, s] = chi2.isf(alpha, len(last))
    return stats, thr


@pytest.mark.parametrize("window", [1, 3, 5])
def test_sensor_window_equals_brute_force_with_gaps(window):
    """Statistic and threshold at every step equal a recomputation from the valid samples: the oldest
    sample leaves the window exactly when it is full, and until then the threshold uses as many degrees
    of freedom as samples seen (so alpha holds during warm-up)."""
    rng = np.random.default_rng(window)
    steps, m, alpha = 40, 4, 1e-3
    z = rng.standard_normal((steps, m)) * rng.choice([1.0, 8.0], size=(steps, m), p=[0.8, 0.2])
    valid = rng.random((steps, m)) > 0.25
    det = SensorDetectors(m, window, alpha)
    ref_s, ref_t = _brute_sensor_windows(z, valid, window, alpha)
    for k in range(steps):
        alarms, stats, thr = det.update(z[k], valid[k])
        np.testing.assert_allclose(stats, ref_s[k], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(thr, ref_t[k], rtol=1e-12)
        np.testing.assert_array_equal(alarms, (ref_s[k] > ref_t[k]) & valid[k])


def test_a_large_sample_leaves_the_window_after_exactly_window_steps():
    det = SensorDetectors(1, 3, 1e-3)
    stats = [det.update(np.array([z]))[1][0] for z in (10.0, 0.0, 0.0, 0.0)]
    assert stats[:3] == [100.0, 100.0, 100.0] and stats[3] == 0.0


def test_central_window_equals_brute_force_with_varying_dimension():
    """Sum of ||z||^2 over the last ``window`` steps against chi2.isf(alpha, sum of their dimensions)."""
    rng = np.random.default_rng(7)
    window, alpha = 3, 4.2e-4
    det = CentralDetector(window, alpha)
    hist: list[np.ndarray] = []
    for k in range(30):
        z = rng.standard_normal(int(rng.integers(0, 6))) * (5.0 if k % 7 == 0 else 1.0)
        hist.append(z)
        last = hist[-window:]
        dof = sum(v.size for v in last)
        stat = sum(float(v @ v) for v in last)
        alarm, s, g = det.update(z)
        if dof == 0:
            assert (alarm, s, g) == (False, 0.0, np.inf)
            continue
        assert s == pytest.approx(stat, rel=1e-12, abs=1e-12)
        assert g == pytest.approx(chi2.isf(alpha, dof), rel=1e-12)
        assert alarm == (stat > chi2.isf(alpha, dof))


@pytest.mark.parametrize("N", [1, 2, 30])
def test_step_to_epoch_boundaries(N):
    """Step k is in epoch floor(k / N): the last step of an epoch and the first of the next differ."""
    s = Schedule(b"b" * 16, 7, N, allow_short_epochs=True)
    for e in range(6):
        first, last = e * N, e * N + N - 1
        assert s.epoch_of(first) == e and s.epoch_of(last) == e and s.epoch_start(e) == first
        assert s.mode_at(first) == s.mode_at(last) == s.mode_of_epoch(e)
        assert s.epoch_of(last + 1) == e + 1
    modes = s.modes(6 * N, start=N)
    np.testing.assert_array_equal(modes, [s.mode_of_epoch(1 + i // N) for i in range(6 * N)])


def test_fusion_gain_does_not_depend_on_the_scale_of_the_covariance():
    """eps is relative to P (the paper's P~ = P + eps I with eps scaled to P's diagonal): scaling every
    covariance by c leaves the gain unchanged and scales the fused covariance by c. An absolute eps
    would regularise small covariances far more than large ones."""
    rng = np.random.default_rng(3)
    n, m, r = 4, 3, 3
    T_blocks = [rng.standard_normal((n, r)) for _ in range(m)]
    F = rng.standard_normal((m * r, m * r))
    P = F @ F.T + 1e-3 * np.eye(m * r)
    base = gls_gain(T_blocks, P)
    for c in (1e-8, 1e6):
        scaled = gls_gain(T_blocks, c * P)
        np.testing.assert_allclose(scaled.G, base.G, rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(scaled.P / c, base.P, rtol=1e-7, atol=1e-12)


def _valid_model_kwargs(l=2, n=3, m=2):
    return dict(A=np.stack([np.eye(n)] * l), C=np.ones((l, m, n)), Q=np.eye(n), R=np.eye(m),
                x0=np.zeros(n), P0=np.eye(n), epoch_length=6)


@pytest.mark.parametrize("field,value,match", [
    ("A", np.zeros((2, 3, 4)), r"A must have shape \(l, n, n\)"),
    ("A", np.zeros((0, 3, 3)), r"A must have shape \(l, n, n\)"),
    ("C", np.ones((3, 2, 3)), r"incompatible dimensions of C; expected \(2, m, 3\)"),
    ("epoch_length", True, "epoch_length must be a positive integer"),
    ("epoch_length", 0, "epoch_length must be a positive integer"),
    ("epoch_length", 2.5, "epoch_length must be a positive integer"),
])
def test_model_refuses_inconsistent_dimensions(field, value, match):
    kwargs = _valid_model_kwargs()
    Model(**kwargs)  # the base is valid
    kwargs[field] = value
    with pytest.raises(ModelError, match=match):
        Model(**kwargs)


def test_model_sensor_names_must_match_and_be_unique():
    kwargs = _valid_model_kwargs()
    assert Model(**kwargs).sensor_names == ("s0", "s1")
    with pytest.raises(ModelError, match="must have 2 entries"):
        Model(**kwargs, sensor_names=("a",))
    with pytest.raises(ModelError, match="unique"):
        Model(**kwargs, sensor_names=("a", "a"))
