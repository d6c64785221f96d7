"""The lockstep batch of scenarios (mtd.sim_batch) gives the numbers of mtd.sim.simulate per scenario."""

import numpy as np
import pytest

from mtd.control import lqr_gains
from mtd.defender import DefenderConfig
from mtd.exclusion import ExclusionConfig
from mtd.experiment import PaperSettings, run_paper
from mtd.experiment_identify import IdentifySettings, run_identify, run_modes, scenarios
from mtd.filters import reduce_all
from mtd.sim import AttackSpec, simulate
from mtd.sim_batch import simulate_batch

TOL = 1e-9
EXACT = ("alarms", "quarantined", "degraded", "central_alarm", "precision_lost", "believed_mode", "thresholds",
         "central_threshold")
CLOSE = ("x", "x_fused", "x_kf", "x_resilient", "tr_fused", "tr_kf", "central_stat", "y", "d", "u")


def _rel(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    return np.abs(a - b) / np.maximum(1.0, np.abs(a))


def assert_same_recording(ref, new, model):
    for f in EXACT:
        np.testing.assert_array_equal(getattr(ref, f), getattr(new, f), err_msg=f)
    for f in CLOSE:
        assert _rel(getattr(ref, f), getattr(new, f)).max(initial=0.0) <= TOL, f
    # z = (y - c zeta^-) / sqrt(S) is resolved by float64 only to about eps |y| / sigma: a quarantined
    # attacked sensor's filter keeps running on readings of 1e8 sigma, so z is compared on that scale
    # (it is the ordinary relative comparison while |y| is of the size of the noise).
    scale = 1.0 + np.abs(ref.y) / np.sqrt(np.diag(model.R))
    assert (np.abs(ref.z - new.z) / scale).max() <= TOL
    # the windowed statistics that decisions read (sensors not yet quarantined)
    active = ~np.vstack([np.zeros((1, model.m), bool), ref.quarantined[:-1]])
    assert _rel(ref.stats, new.stats)[active].max() <= TOL
    assert [(e.step, e.sensor, e.action, e.reason) for e in ref.events] == \
        [(e.step, e.sensor, e.action, e.reason) for e in new.events]
    assert [(e.step, e.kind) for e in ref.notices] == [(e.step, e.kind) for e in new.notices]


@pytest.mark.parametrize("run", [0, 1, 2])
def test_batch_equals_per_scenario_runs(paper, run):
    """Every scenario of the identify and paper experiments, batched, equals its own simulate() to 1e-9."""
    st = IdentifySettings()
    modes, plant_seed = run_modes(paper, 0, run, 150)
    attacks = [None if policy == "none" else AttackSpec(policy, st.attacked, kappa, start)
               for _, policy, kappa, start in scenarios(st)]
    reduced = reduce_all(paper)
    ref = [simulate(paper, modes, seed=plant_seed, attack=a, reduced=reduced) for a in attacks]
    new = simulate_batch(paper, modes, seed=plant_seed, attacks=attacks, reduced=reduced,
                         feedback_gains=lqr_gains(paper))
    assert any(r.events for r in ref)              # quarantines happen: the fused sets diverge
    for r, b in zip(ref, new, strict=True):
        assert_same_recording(r, b, paper)


def test_batch_open_loop_and_policies(paper):
    """Without feedback (the literal open loop, short horizon) and with the adaptive attacker too."""
    modes, plant_seed = run_modes(paper, 3, 0, 40)
    attacks = [None, AttackSpec("guess", (5, 6, 7, 8, 9), 5.0), AttackSpec("adaptive", (5, 6, 7, 8, 9), 2.0),
               AttackSpec("bias", (0, 1), 3.0, start=5)]
    ref = [simulate(paper, modes, seed=plant_seed, attack=a, feedback=False) for a in attacks]
    new = simulate_batch(paper, modes, seed=plant_seed, attacks=attacks, feedback=False)
    for r, b in zip(ref, new, strict=True):
        assert_same_recording(r, b, paper)
        assert not r.u.any()


def test_batch_with_exclusion_falls_back(paper):
    """A defender with identification by exclusion is run scenario by scenario (same result)."""
    cfg = DefenderConfig(exclusion=ExclusionConfig(q=1))
    modes, plant_seed = run_modes(paper, 0, 0, 6)
    attacks = [None, AttackSpec("guess", (5,), 2.0)]
    ref = [simulate(paper, modes, seed=plant_seed, attack=a, config=cfg) for a in attacks]
    new = simulate_batch(paper, modes, seed=plant_seed, attacks=attacks, config=cfg)
    for r, b in zip(ref, new, strict=True):
        assert_same_recording(r, b, paper)


def _assert_same_summary(a, b, skip=("elapsed_s", "time", "cost")):
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        for k in a:
            if k not in skip:
                _assert_same_summary(a[k], b[k], skip)
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b)
        for u, v in zip(a, b, strict=True):
            _assert_same_summary(u, v, skip)
    elif isinstance(a, float):
        assert a == b or abs(a - b) <= TOL * max(1.0, abs(a)), (a, b)
    elif isinstance(a, np.ndarray):
        assert _rel(a, b).max(initial=0.0) <= TOL
    else:
        assert a == b


def test_paper_experiment_reference_path_same_summary(paper):
    """`mtd experiment paper` batched and --reference give the same summary (1e-9)."""
    st = PaperSettings(runs=3, horizon=90, kappas=(2.0, 0.5), workers=1)
    ref, _ = run_paper(paper, st, reference=True)
    new, _ = run_paper(paper, st)
    _assert_same_summary(ref, new)


def test_identify_experiment_reference_path_same_summary(paper):
    """`mtd experiment identify` batched and --reference give the same summary (1e-9)."""
    st = IdentifySettings(runs=2, horizon=70, workers=1)
    ref = run_identify(paper, st, reference=True)
    new = run_identify(paper, st)
    _assert_same_summary(ref, new)
    assert new["time"]["simulation_s"] > 0 and new["time"]["exclusion_s"] > 0


def test_batch_equals_runs_past_float64_precision(paper):
    """Attacks beyond float64's resolution of the noise (the precision guard is on, only alarms that
    rounding cannot have made are obeyed): the batch takes the same decisions as each simulate()."""
    modes, plant_seed = run_modes(paper, 0, 3, 60)
    attacks = [AttackSpec("bias", (5, 6, 7, 8, 9), 1e11, 0), AttackSpec("guess", (5, 6, 7, 8, 9), 1e10, 10),
               AttackSpec("ramp", (5, 6), 1e9, 0), None]
    reduced = reduce_all(paper)
    ref = [simulate(paper, modes, seed=plant_seed, attack=a, reduced=reduced) for a in attacks]
    new = simulate_batch(paper, modes, seed=plant_seed, attacks=attacks, reduced=reduced,
                         feedback_gains=lqr_gains(paper))
    assert ref[0].precision_lost.any() and ref[1].precision_lost.any()
    assert ref[0].quarantined[0, 5:].all() and ref[1].quarantined[10, 5:].all()
    for r, b in zip(ref, new, strict=True):
        assert_same_recording(r, b, paper)
