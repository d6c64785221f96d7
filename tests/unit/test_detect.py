import subprocess
import sys

import numpy as np
import pytest
from scipy.stats import chi2

from mtd.detect import CentralDetector, SensorDetectors, chi2_isf, chi2_ppf, chi2_threshold


def test_threshold_is_the_chi2_quantile():
    """gamma is chi2.isf(alpha, window): the paper's 6.9e-8 over 5 steps gives about 41.66."""
    d = SensorDetectors(10, 5, 6.9e-8)
    assert d.gamma == pytest.approx(chi2.isf(6.9e-8, 5))
    assert 41.5 < d.gamma < 41.8
    assert "chi2.isf(alpha, 5)" in d.describe() and "squared" in d.describe()


def test_false_alarm_rate_matches_alpha():
    """Under H0 the per-sensor alarm frequency at a full window is close to alpha."""
    rng = np.random.default_rng(0)
    det = SensorDetectors(50, 4, 0.01)
    alarms = 0
    steps = 4000
    for k in range(steps):
        a, _, _ = det.update(rng.standard_normal(50))
        if k >= 4:
            alarms += a.sum()
    rate = alarms / ((steps - 4) * 50)
    # Windowed alarms are correlated; a loose 30 % band still catches a wrong quantile.
    assert 0.007 < rate < 0.013


def test_missing_messages_keep_the_window():
    """A sensor without a message this step keeps its statistic and raises no alarm."""
    det = SensorDetectors(2, 3, 1e-3)
    det.update(np.array([1.0, 1.0]))
    a, s, _ = det.update(np.array([100.0, 1.0]), valid=np.array([False, True]))
    assert not a[0] and s[0] == pytest.approx(1.0) and s[1] == pytest.approx(2.0)


def test_central_detector_uses_total_degrees_of_freedom():
    """The centralized threshold uses the sum of the innovation dimensions in the window."""
    det = CentralDetector(3, 4.2e-4)
    det.update(np.zeros(10))
    _, _, thr = det.update(np.zeros(5))
    assert thr == pytest.approx(chi2.isf(4.2e-4, 15))


def test_bad_alpha_is_refused():
    """A false-alarm probability outside (0, 1) is a clear error."""
    with pytest.raises(ValueError, match="alpha must be a probability"):
        chi2_threshold(1.5, 3)


def test_windows_equal_brute_force_with_and_without_missing_messages():
    """Statistics and thresholds equal a brute-force window over each sensor's delivered residues,
    on steps where every sensor reports (the fast path) and where some do not, also once every
    window is full (constant thresholds) and after a sensor's window is cleared or a state restored
    into a detector whose windows were full."""
    rng = np.random.default_rng(3)
    m, w, alpha = 6, 4, 1e-3
    det = SensorDetectors(m, w, alpha)
    seen: list[list[float]] = [[] for _ in range(m)]
    for k in range(60):
        if k == 30:                       # sensor 2's filter restarted: its window starts empty
            det.clear(2)
            seen[2] = []
        if k == 32:                       # resume sensor 2's partial window in a detector that was full
            full = SensorDetectors(m, w, alpha)
            for _ in range(w):
                full.update(np.ones(m))
            full.restore(det.state())
            det = full
        z = rng.standard_normal(m) * 3
        valid = np.ones(m, bool) if k % 3 else rng.random(m) < 0.6
        for s in np.flatnonzero(valid):
            seen[s].append(z[s])
        alarms, stats, thr = det.update(z, None if valid.all() and k % 2 else valid)
        for s in range(m):
            last = seen[s][-w:]
            assert stats[s] == pytest.approx(sum(v * v for v in last), rel=1e-12, abs=0)
            assert thr[s] == (pytest.approx(chi2.isf(alpha, len(last)), rel=1e-12) if last else np.inf)
            assert alarms[s] == (bool(valid[s]) and stats[s] > thr[s])


@pytest.mark.parametrize("dof", [1, 2, 3, 5, 10, 30, 100, 720, 3000])
def test_chi2_quantiles_equal_scipy_stats(dof):
    """The quantiles computed through the incomplete gamma function equal scipy.stats.chi2's."""
    for alpha in (0.5, 0.05, 1e-3, 6.9e-8, 1e-12):
        assert chi2_isf(alpha, dof) == pytest.approx(chi2.isf(alpha, dof), rel=1e-13)
    for p in (0.5, 0.9, 0.99, 0.999):
        assert chi2_ppf(p, dof) == pytest.approx(chi2.ppf(p, dof), rel=1e-13)


def test_the_services_do_not_import_scipy_stats():
    """Importing scipy.stats takes about 1 s, twice what a service needs to start: the core gets its
    chi-square quantiles from scipy.special (fusion started in 2.0 s before, 0.6 s after)."""
    code = ("import sys, importlib\n"
            "for m in ('services.fusion.__main__', 'services.sensor.__main__', 'services.attacker.__main__',"
            " 'services.plant.__main__', 'services.scheduler.__main__'):\n"
            "    importlib.import_module(m)\n"
            "print('scipy.stats' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.strip() == "False", out.stderr
