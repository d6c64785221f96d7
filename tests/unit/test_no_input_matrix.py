"""A model without an input matrix B (the paper's own setting) runs in error form, in both experiments."""

import json
import subprocess
import sys

import numpy as np
import pytest

from mtd.experiment_identify import run_modes
from mtd.model import Model, load_model, save_model
from mtd.sim import AttackSpec, error_form, simulate
from mtd.sim_batch import simulate_batch

GUESS = AttackSpec("guess", (5, 6, 7, 8, 9), 2.0)


def _without_b(model: Model) -> Model:
    return Model(A=model.A, C=model.C, Q=model.Q, R=model.R, x0=model.x0, P0=model.P0,
                 epoch_length=model.epoch_length, sensor_names=model.sensor_names)


@pytest.fixture(scope="module")
def no_b(tmp_path_factory):
    from mtd.model import paper_model

    path = tmp_path_factory.mktemp("nob") / "paper_no_b.npz"
    save_model(_without_b(paper_model(0)), path)
    model = load_model(path)
    assert model.B is None
    return path, model


def test_error_form_keeps_the_state_of_the_size_of_the_error(no_b):
    """x_{k+1} = A (x - x_hat) + w: finite and bounded over the whole horizon, no input matrix needed."""
    _, model = no_b
    virtual, gains = error_form(model)
    np.testing.assert_array_equal(virtual.B[0], np.eye(model.n))
    np.testing.assert_array_equal(gains, model.A)
    modes, seed = run_modes(model, 0, 0, 240)
    normal = simulate(model, modes, seed=seed)
    assert np.abs(normal.x).max() < 100 and np.abs(normal.y).max() < 100      # the noise's size (open loop: ~1e10)
    rec = simulate(model, modes, seed=seed, attack=GUESS)
    assert np.all(np.isfinite(rec.x)) and np.all(np.isfinite(rec.x_fused)) and np.all(np.isfinite(rec.z))
    # under attack the state follows the (attack-driven) estimation error, nothing more
    assert np.abs(rec.x).max() <= 10 * (1 + np.abs(rec.err_fused).max())
    with pytest.raises(ValueError, match="without an input matrix"):
        error_form(virtual)


def test_errors_equal_the_open_loop_where_it_is_finite(no_b):
    """Errors and residues equal the literal open loop u = 0 (the full-state form) on a short horizon."""
    _, model = no_b
    modes, seed = run_modes(model, 0, 1, 40)
    for attack in (None, GUESS):
        err = simulate(model, modes, seed=seed, attack=attack)
        full = simulate(model, modes, seed=seed, attack=attack, feedback=False)
        assert np.abs(full.x).max() > 5 * np.abs(err.x).max()     # the open loop grows; the error form not
        for a, b in ((err.err_fused, full.err_fused), (err.err_kf, full.err_kf), (err.z, full.z)):
            assert np.max(np.abs(a - b)) <= 1e-6 * max(1.0, np.max(np.abs(b)))
        np.testing.assert_array_equal(err.quarantined, full.quarantined)


def test_errors_equal_the_model_with_b_over_the_whole_horizon(no_b, paper):
    """Over 240 steps the error form's errors equal those of the same model with B = I and LQR feedback."""
    _, model = no_b
    modes, seed = run_modes(model, 0, 2, 240)
    for attack in (None, GUESS):
        err = simulate(model, modes, seed=seed, attack=attack)
        lqr = simulate(paper, modes, seed=seed, attack=attack)
        for a, b in ((err.err_fused, lqr.err_fused), (err.err_kf, lqr.err_kf), (err.z, lqr.z)):
            assert np.max(np.abs(a - b)) <= 1e-8 * max(1.0, np.max(np.abs(b)))
        np.testing.assert_array_equal(err.quarantined, lqr.quarantined)
        assert not np.allclose(err.x, lqr.x)          # different (virtual) inputs, same errors


def test_batch_runs_the_error_form_too(no_b):
    """mtd.sim_batch gives the per-scenario numbers on a model without B."""
    _, model = no_b
    modes, seed = run_modes(model, 0, 0, 60)
    attacks = [None, GUESS, AttackSpec("oracle", (5, 6, 7, 8, 9), 2.0)]
    ref = [simulate(model, modes, seed=seed, attack=a) for a in attacks]
    new = simulate_batch(model, modes, seed=seed, attacks=attacks)
    for r, b in zip(ref, new, strict=True):
        for f in ("x", "x_fused", "x_kf", "u"):
            a_, b_ = getattr(r, f), getattr(b, f)
            assert np.max(np.abs(a_ - b_) / np.maximum(1.0, np.abs(a_))) <= 1e-9, f
        np.testing.assert_array_equal(r.quarantined, b.quarantined)


@pytest.mark.parametrize("experiment,args", [
    ("paper", ["--runs", "2", "--horizon", "60"]),
    ("identify", ["--runs", "1", "--horizon", "40", "--kappa", "2"]),
])
def test_both_experiments_accept_a_model_without_b(no_b, tmp_path, experiment, args):
    """`mtd experiment paper|identify --model FILE` with no B: runs (error form), numbers finite."""
    path, _ = no_b
    out = tmp_path / experiment
    proc = subprocess.run([sys.executable, "-m", "cli", "experiment", experiment, "--model", str(path),
                           "--workers", "1", "--out", str(out), *args], capture_output=True, text=True,
                          timeout=600, check=False)
    assert proc.returncode == 0, proc.stderr
    assert "no input matrix" not in proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert "error form" in summary["settings"]["input"]
    numbers = []

    def walk(x):
        if isinstance(x, dict):
            for v in x.values():
                walk(v)
        elif isinstance(x, list):
            for v in x:
                walk(v)
        elif isinstance(x, float):
            numbers.append(x)

    walk({k: v for k, v in summary.items() if k != "_distributions"})
    assert numbers and all(np.isfinite(v) for v in numbers if v is not None)
    if experiment == "paper":
        assert summary["normal"]["mse_fusion"] < 100
