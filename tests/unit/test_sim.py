import json
import subprocess
import sys

import numpy as np

from mtd.experiment import PaperSettings, run_paper
from mtd.schedule import Schedule
from mtd.sim import AttackSpec, simulate


def _modes(paper, steps=240, secret=b"s" * 16):
    return Schedule(secret, paper.n_modes, paper.epoch_length, paper.n).modes(steps)


def test_normal_run_quarantines_nothing_and_fusion_is_close_to_kf(paper):
    """Without attack no sensor is quarantined and the fused MSE is within a few % of the KF's."""
    rec = simulate(paper, _modes(paper), seed=3)
    assert not rec.quarantined.any()
    mse_f = np.mean(np.sum(rec.err_fused ** 2, axis=1))
    mse_k = np.mean(np.sum(rec.err_kf ** 2, axis=1))
    assert mse_f / mse_k < 1.2


def test_guessing_attacker_is_identified_and_honest_sensors_kept(paper):
    """A guessing attacker on the C2 sensors is identified; no honest sensor is quarantined."""
    rec = simulate(paper, _modes(paper), seed=4, attack=AttackSpec("guess"))
    assert rec.identify_step() is not None
    assert rec.honest_quarantined() == []
    assert rec.first_alarm() is not None and rec.first_alarm() <= rec.identify_step()


def test_oracle_destabilizes_fusion_with_normal_residues(paper):
    """The leaked-schedule attacker grows the fused error by orders of magnitude."""
    rec = simulate(paper, _modes(paper), seed=5, attack=AttackSpec("oracle"))
    e = np.linalg.norm(rec.err_fused, axis=1)
    assert e[-1] / e[0] > 100
    z = rec.z[30:, 5:]
    assert abs(z.mean()) < 0.2 and 0.7 < z.var() < 1.3


def test_feedback_does_not_change_estimation_errors(paper):
    """Errors and residues are the same with and without feedback (u is known to every filter)."""
    modes = _modes(paper, 60)
    a = simulate(paper, modes, seed=6, attack=AttackSpec("guess"), feedback=True)
    b = simulate(paper, modes, seed=6, attack=AttackSpec("guess"), feedback=False)
    np.testing.assert_allclose(a.err_fused, b.err_fused, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(a.z, b.z, rtol=1e-6, atol=1e-6)
    assert np.abs(b.x).max() > np.abs(a.x).max()


def test_small_experiment_summary(paper):
    """The experiment's summary has the fields users read, with honest percentiles."""
    summary, _figs = run_paper(paper, PaperSettings(runs=3, horizon=120, workers=1))
    for key in ("mse_kf", "mse_fusion", "false_quarantines"):
        assert key in summary["normal"]
    for key in ("error_growth", "alarm_rate_attacked", "alarm_rate_honest"):
        assert key in summary["oracle"]
    assert {"median", "p90"} <= set(summary["guess"]["detect_steps"])
    assert summary["design_check"]["ok"]
    json.dumps(summary)


def test_cli_generate_check_analyze(tmp_path):
    """mtd model generate, design check (exit 0) and analyze covariance work end to end."""
    model = tmp_path / "m.npz"
    run = lambda *a: subprocess.run([sys.executable, "-m", "cli", *a], capture_output=True, text=True,
                                    timeout=120, check=False)
    assert run("model", "generate", "--paper", "--seed", "0", "--out", str(model)).returncode == 0
    r = run("design", "check", str(model), "--json")
    assert r.returncode == 0 and json.loads(r.stdout)["ok"]
    modes = tmp_path / "modes.txt"
    modes.write_text("\n".join(["0"] * 30 + ["3"] * 30))
    out = tmp_path / "cov.json"
    assert run("analyze", "covariance", str(model), "--modes", str(modes), "--json", str(out)).returncode == 0
    res = json.loads(out.read_text())
    assert len(res["kf_trace"]) == 60 and res["reduced_dims"] == [12, 9, 6, 6, 3] * 2
    modes.write_text("0\n9\n")
    r = run("analyze", "covariance", str(model), "--modes", str(modes), "--json", str(out))
    assert r.returncode == 2 and "mode index 9 at step 1" in r.stderr


def test_defender_checkpoint_resumes_identically(paper):
    """A defender restored from a checkpoint gives the same estimates and decisions as the original."""
    from mtd.attacks import Attacker, make_policy
    from mtd.defender import Defender, DefenderConfig
    from mtd.filters import ReducedFilter, reduce_all
    from mtd.plant import Plant

    modes = _modes(paper, 80)
    reduced = reduce_all(paper)
    plant = Plant(paper, np.random.default_rng(0))
    att = Attacker(make_policy("guess", paper, (5, 6, 7, 8, 9), rng=np.random.default_rng(1)))
    filters = [ReducedFilter(rm) for rm in reduced]
    a = Defender(paper, DefenderConfig(feedback=True), reduced)
    b = None
    u = None
    for k, mode in enumerate(modes):
        prev = modes[k - 1] if k else None
        y = plant.read(mode)
        y[5:] = att.tamper(k, y[5:])
        est = {s: (e.zeta, e.z) for s, f in enumerate(filters) for e in [f.step(y[s], mode, prev, u)]}
        ra = a.step(k, mode, prev, u, est, y)
        if k == 40:
            b = Defender(paper, DefenderConfig(feedback=True), reduced)
            b.restore(json.loads(json.dumps(a.checkpoint(), default=lambda o: o.tolist())))
        elif b is not None:
            rb = b.step(k, mode, prev, u, est, y)
            np.testing.assert_allclose(rb.x_fused, ra.x_fused, rtol=1e-12, atol=1e-12)
            assert rb.quarantined == ra.quarantined and rb.central_alarm == ra.central_alarm
        plant.advance(mode, ra.u)
        u = ra.u
    assert a.quarantine.quarantined[5:].any()
