import numpy as np
import pytest

from mtd.model import PAPER_BLOCKS, Model, ModelError, load_model, paper_model, save_model


def test_save_load_round_trip(tmp_path, paper):
    """A saved model loads back with identical arrays and metadata."""
    path = tmp_path / "m.npz"
    save_model(paper, path)
    back = load_model(path)
    for name in ("A", "C", "Q", "R", "x0", "P0", "B"):
        np.testing.assert_array_equal(getattr(back, name), getattr(paper, name))
    assert back.epoch_length == 30 and back.sensor_names == paper.sensor_names


@pytest.mark.parametrize("field,value,match", [
    ("C", np.zeros((7, 10, 14)), r"incompatible dimensions of C; expected \(7, m, 15\) but found \(7, 10, 14\)"),
    ("Q", np.zeros((15, 14)), r"incompatible dimensions of Q; expected \(15, 15\)"),
    ("R", -np.eye(10), "R must be positive definite"),
    ("P0", np.triu(np.ones((15, 15))), "P0 is not symmetric"),
    ("x0", np.full(15, np.nan), "x0 has non-finite entries"),
    ("B", np.zeros((7, 14, 2)), "incompatible dimensions of B"),
])
def test_validation_names_the_bad_array(paper, field, value, match):
    """Validation errors name the offending array and the shape expected."""
    kwargs = dict(A=paper.A, C=paper.C, Q=paper.Q, R=paper.R, x0=paper.x0, P0=paper.P0, epoch_length=30, B=paper.B)
    kwargs[field] = value
    with pytest.raises(ModelError, match=match):
        Model(**kwargs)


def test_model_error_is_value_error(paper):
    """A bad model raises a ModelError that a caller catching ValueError gets, naming the array."""
    with pytest.raises(ValueError, match=r"incompatible dimensions of R; expected \(10, 10\)") as info:
        Model(A=paper.A, C=paper.C, Q=paper.Q, R=np.eye(9), x0=paper.x0, P0=paper.P0, epoch_length=30)
    assert type(info.value) is ModelError


def test_load_rejects_wrong_format(tmp_path):
    """A file without the mtd-model/1 format marker is refused with a clear error."""
    path = tmp_path / "bad.npz"
    np.savez(path, A=np.eye(2)[None])
    with pytest.raises(ModelError, match="format must be 'mtd-model/1'"):
        load_model(path)


def test_paper_generator_structure():
    """The generator follows the paper: block pattern, unstable distinct diagonal radii, C block rows."""
    m = paper_model(3)
    assert (m.n_modes, m.n, m.m, m.epoch_length) == (7, 15, 10, 30)
    pattern = np.zeros((5, 5), bool)
    for i, j in PAPER_BLOCKS:
        pattern[i - 1, j - 1] = True
    radii = []
    for j in range(7):
        for bi in range(5):
            for bj in range(5):
                blk = m.A[j, 3 * bi:3 * bi + 3, 3 * bj:3 * bj + 3]
                assert bool(np.any(blk != 0)) == pattern[bi, bj]
                if bi == bj:
                    radii.append(np.max(np.abs(np.linalg.eigvals(blk))))
                elif pattern[bi, bj]:
                    assert np.isclose(np.max(np.abs(np.linalg.eigvals(blk))), 0.5)
        for s in range(10):
            nz = np.flatnonzero(m.C[j, s])
            assert list(nz) == list(range(3 * (s % 5), 3 * (s % 5) + 3))
    radii = np.array(radii)
    assert radii.min() >= 1.02 - 1e-12 and radii.max() <= 1.10 + 1e-12
    assert len(np.unique(np.round(radii, 10))) == 35
    assert np.all(np.linalg.eigvalsh(m.R) > 0) and np.all(np.linalg.eigvalsh(m.Q) > -1e-12)


def test_paper_generator_is_deterministic():
    """The same seed gives the same model; another seed another one."""
    a, b, c = paper_model(5), paper_model(5), paper_model(6)
    np.testing.assert_array_equal(a.A, b.A)
    assert not np.allclose(a.A, c.A)
