import numpy as np
import pytest

from mtd.design import (check_theorem_det, design_report, first_identification, stealthy_guess,
                        time_varying_observability, unambiguously_identified)
from mtd.model import Model


def test_paper_model_passes_every_check(paper):
    """The generated paper model meets all recommendations and fusion's assumptions."""
    checks = design_report(paper)
    assert [c.name for c in checks if not c.ok] == []
    assert any("exact" in c.method for c in checks) and any("tolerance" in c.method for c in checks)


def test_wrong_guess_identified_within_2n_minus_1_steps(paper):
    """With disjoint spectra an attack along a wrong guessed mode is identified by t <= 2n - 1."""
    rng = np.random.default_rng(0)
    worst = 0
    for _ in range(150):
        s = int(rng.integers(paper.m))
        i, j = rng.choice(paper.n_modes, 2, replace=False)
        true_modes = np.full(2 * paper.n, i)
        x0, x1 = rng.standard_normal(paper.n), rng.standard_normal(paper.n)
        clean = time_varying_observability(paper.A, paper.C[:, s], true_modes) @ x0
        d = time_varying_observability(paper.A, paper.C[:, s], np.full(2 * paper.n, j)) @ x1
        t = first_identification(clean + d, paper.A, paper.C[:, s], true_modes)
        assert t is not None and t <= 2 * paper.n - 1
        worst = max(worst, t)
        # Without attack the same test never fires.
        assert not unambiguously_identified(clean, paper.A, paper.C[:, s], true_modes)[0]


def test_correct_guess_is_not_identified(paper):
    """An attack along the true mode sequence (the oracle) stays in Im O(s, t)."""
    rng = np.random.default_rng(1)
    modes = np.repeat(rng.integers(0, 7, 2), 30)
    for s in range(paper.m):
        y = time_varying_observability(paper.A, paper.C[:, s], modes) @ rng.standard_normal(paper.n)
        assert not unambiguously_identified(y, paper.A, paper.C[:, s], modes)[0]


@pytest.fixture
def shared_eigenvalue_model():
    """Two modes sharing eigenvalue 0.9 with eigenvector e1, which the sensor sees in both modes."""
    A = np.array([np.diag([0.9, 1.2]), np.diag([0.9, 0.5])])
    C = np.array([[[1.0, 1.0]], [[1.0, 1.0]]])
    return Model(A=A, C=C, Q=np.eye(2), R=np.eye(1), x0=np.zeros(2), P0=np.eye(2), epoch_length=4)


def test_theorem_det_reports_the_shared_eigenvalue(shared_eigenvalue_model):
    """The check names (sensor, true, guessed) for both orders of the modes sharing an eigenvalue."""
    check = check_theorem_det(shared_eigenvalue_model)
    assert not check.ok
    named = {(s["sensor"], s["true_mode"], s["guessed_mode"]) for s in check.evidence["stealthy"]}
    assert named == {("s0", 0, 1), ("s0", 1, 0)}
    assert check.evidence["stealthy"][0]["stealthy"][0]["eigenvalue"][0] == pytest.approx(0.9)


def test_stealthy_wrong_guess_really_goes_unidentified(shared_eigenvalue_model):
    """An attack built from the shared eigenvector, along the wrong mode, is never identified."""
    m = shared_eigenvalue_model
    true_modes = np.zeros(40, int)
    d = time_varying_observability(m.A, m.C[:, 0], np.ones(40, int)) @ np.array([1.0, 0.0])
    clean = time_varying_observability(m.A, m.C[:, 0], true_modes) @ np.array([0.3, -0.2])
    assert first_identification(clean + d, m.A, m.C[:, 0], true_modes) is None
    # The same wrong guess along the non-shared eigenvector is identified quickly.
    d2 = time_varying_observability(m.A, m.C[:, 0], np.ones(40, int)) @ np.array([0.0, 1.0])
    assert first_identification(clean + d2, m.A, m.C[:, 0], true_modes) <= 3


def test_shared_eigenvalue_invisible_to_sensor_is_not_stealthy():
    """A shared eigenvalue whose eigenvector the sensor cannot see admits no stealthy guess."""
    A = np.array([np.diag([0.9, 1.2]), np.diag([0.9, 0.5])])
    C = np.array([[[0.0, 1.0]], [[0.0, 1.0]]])
    m = Model(A=A, C=C, Q=np.eye(2), R=np.eye(1), x0=np.zeros(2), P0=np.eye(2), epoch_length=4)
    assert not stealthy_guess(m, 0, 0, 1)[0]
