"""CentralKF against FilterPy (the library users know) and against its own frozen slower copy."""

import numpy as np
import pytest

from bench.filterpy import ReferenceCentralKF, central_run, filterpy_run, readings
from mtd.filters import CentralKF

filterpy = pytest.importorskip("filterpy")


@pytest.fixture(scope="module")
def run(paper):
    modes, ys, us = readings(paper, 200)
    return paper, modes, ys, us


@pytest.fixture(scope="module")
def paper():
    from mtd.model import paper_model

    return paper_model(0)


def test_central_kf_equals_filterpy_on_the_same_readings(run):
    """Estimates and covariances of CentralKF.step equal FilterPy's predict + update to 1e-9."""
    model, modes, ys, us = run
    xf, Pf = filterpy_run(model, modes, ys, us)
    xc, Pc = central_run(model, modes, ys, us)
    assert np.max(np.abs(xf - xc)) <= 1e-9 * max(1.0, np.max(np.abs(xf)))
    assert np.max(np.abs(Pf - Pc)) <= 1e-9 * np.max(np.abs(Pf))
    assert np.max(np.abs(xf)) > 1.0          # the readings carry signal, not zeros


def test_faster_central_kf_equals_the_frozen_copy(run):
    """The faster CentralKF computes the numbers of the copy frozen before it (1e-9), whitening included."""
    model, modes, ys, us = run
    new, ref = CentralKF(model), ReferenceCentralKF(model)
    for k in range(len(modes)):
        args = (ys[k], modes[k], modes[k - 1] if k else None, us[k - 1] if k else None)
        est = new.step(*args)
        x, P, z = ref.step(*args)
        assert np.max(np.abs(est.x - x)) <= 1e-9 * max(1.0, np.max(np.abs(x)))
        assert np.max(np.abs(est.P - P)) <= 1e-9 * np.max(np.abs(P))
        assert np.max(np.abs(est.z - z)) <= 1e-9 * max(1.0, np.max(np.abs(z)))
        np.testing.assert_array_equal(est.P, est.P.T)


@pytest.mark.parametrize("used", [[0, 2, 3, 7], [9], [1, 0, 5]])
def test_central_kf_subsets_equal_the_frozen_copy(run, used):
    """On a subset of the sensors (any order) too."""
    model, modes, ys, us = run
    new, ref = CentralKF(model), ReferenceCentralKF(model)
    for k in range(40):
        args = (ys[k], modes[k], modes[k - 1] if k else None, us[k - 1] if k else None)
        est = new.step(*args, used=np.array(used))
        x, P, z = ref.step(*args, used=np.array(used))
        assert np.max(np.abs(est.x - x)) <= 1e-9 * max(1.0, np.max(np.abs(x)))
        assert np.max(np.abs(est.z - z)) <= 1e-9 * max(1.0, np.max(np.abs(z)))
        assert np.max(np.abs(est.P - P)) <= 1e-9 * np.max(np.abs(P))
