import numpy as np
import pytest
from scipy.stats import chi2

from mtd.detect import CentralDetector, SensorDetectors, chi2_threshold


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
