import numpy as np
import pytest

from mtd.exclusion import ExclusionBank, ExclusionConfig, candidate_sets, count_candidates
from mtd.filters import CentralKF
from mtd.schedule import Schedule
from mtd.sim import AttackSpec, simulate


def _modes(paper, steps, seed):
    return Schedule(bytes([seed + 1]) * 16, paper.n_modes, paper.epoch_length, paper.n).modes(steps)


def test_candidate_enumeration():
    """All sets of size <= q, the empty set first; the count is sum_k C(m, k)."""
    c = candidate_sets(10, 5)
    assert c[0] == () and len(c) == count_candidates(10, 5) == 638 and len(set(c)) == 638


@pytest.mark.parametrize("retained", [(0, 1, 2, 3, 4), (3, 4, 8, 9), (0, 2, 5, 6, 7, 8, 9)])
def test_candidate_statistic_equals_centralized_filter_on_retained_sensors(paper, retained):
    """Each candidate's r^T S^-1 r equals the innovation norm of a full KF on its retained sensors,
    also when the retained sensors do not observe the whole state (the projection is exact)."""
    K = tuple(s for s in range(paper.m) if s not in retained)
    bank = ExclusionBank(paper, ExclusionConfig(q=len(K)), candidates=[K], batch=1)
    modes = _modes(paper, 40, 0)
    rec = simulate(paper, modes, seed=3, attack=AttackSpec("guess"), feedback=False)
    kf = CentralKF(paper)
    for k in range(40):
        prev = int(modes[k - 1]) if k else None
        bank.step(int(modes[k]), prev, rec.y[k][None], None)
        est = kf.step(rec.y[k], int(modes[k]), prev, used=np.array(retained))
        assert bank.last_sq[0, 0] == pytest.approx(est.z @ est.z, rel=1e-6, abs=1e-8)


def test_no_identification_in_normal_operation(paper):
    """Without attack nothing is identified over several runs (the true explanation is the empty set)."""
    for seed in range(3):
        modes = _modes(paper, 240, seed)
        rec = simulate(paper, modes, seed=seed)
        bank = ExclusionBank(paper, batch=1)
        for k in range(240):
            bank.step(int(modes[k]), int(modes[k - 1]) if k else None, rec.y[k][None],
                      rec.u[k - 1][None] if k else None)
        assert not bank.identified.any()


@pytest.mark.parametrize("policy", ["guess", "oracle", "bias", "ramp", "replay"])
def test_no_honest_sensor_flagged_under_any_policy(paper, policy):
    """Whatever the attack on the C2 sensors, only attacked sensors are ever identified; an attack that
    is not consistent with the true dynamics (all but the oracle) gets some of them identified, and
    the oracle none (the honest and the attacked groups each explain the data: module docstring)."""
    modes = _modes(paper, 150, 1)
    start = 40 if policy == "replay" else 0
    rec = simulate(paper, modes, seed=2, attack=AttackSpec(policy, (5, 6, 7, 8, 9), 2.0, start))
    bank = ExclusionBank(paper, batch=1)
    for k in range(150):
        bank.step(int(modes[k]), int(modes[k - 1]) if k else None, rec.y[k][None],
                  rec.u[k - 1][None] if k else None)
    found = set(np.flatnonzero(bank.identified[0]))
    assert found <= {5, 6, 7, 8, 9}
    if policy == "oracle":
        assert found == set()
    else:
        assert found, f"{policy}: nothing identified in 150 steps"
    if policy == "guess":
        assert found == {5, 6, 7, 8, 9}


def test_guessing_attacker_identified_faster_than_per_sensor_test(paper):
    """On the same run, exclusion identifies all five attacked sensors, before the paper's detector."""
    modes = _modes(paper, 240, 2)
    rec = simulate(paper, modes, seed=1, attack=AttackSpec("guess"))
    bank = ExclusionBank(paper, batch=1)
    when = None
    for k in range(240):
        bank.step(int(modes[k]), int(modes[k - 1]) if k else None, rec.y[k][None],
                  rec.u[k - 1][None] if k else None)
        if when is None and bank.identified[0, 5:].all():
            when = k
    assert when is not None and when < rec.identify_step()


def test_fewer_attacked_than_q(paper):
    """With two attacked sensors (q = 5), both and no honest sensor are identified."""
    modes = _modes(paper, 200, 3)
    rec = simulate(paper, modes, seed=4, attack=AttackSpec("guess", (2, 7), 3.0, 0))
    bank = ExclusionBank(paper, batch=1)
    for k in range(200):
        bank.step(int(modes[k]), int(modes[k - 1]) if k else None, rec.y[k][None],
                  rec.u[k - 1][None] if k else None)
    assert set(np.flatnonzero(bank.identified[0])) == {2, 7}


def test_config_validation():
    """Bad settings are clear errors."""
    with pytest.raises(ValueError, match="alpha"):
        ExclusionConfig(alpha=0.0)
    with pytest.raises(ValueError, match="windows"):
        ExclusionConfig(windows=(), glr_window=0)   # no test left at all
    ExclusionConfig(windows=(), glr_window=0, matched=True)   # the matched test alone is a test


def test_defender_option_quarantines_by_exclusion_with_evidence(paper):
    """With the exclusion option on, the defender quarantines the attacked sensors with reason
    'exclusion' and the accepted explanations as evidence, and never an honest one."""
    from mtd.defender import DefenderConfig

    modes = _modes(paper, 120, 2)
    rec = simulate(paper, modes, seed=1, attack=AttackSpec("guess"),
                   config=DefenderConfig(exclusion=ExclusionConfig()))
    ex = [e for e in rec.events if e.reason == "exclusion"]
    assert ex and all(e.sensor in (5, 6, 7, 8, 9) for e in ex)
    # The rule identifies only when something is accepted; the evidence says what and how much was rejected.
    assert all(e.evidence["n_accepted"] >= 1 and e.evidence["n_rejected"] >= 1 for e in ex)
    assert rec.honest_quarantined() == []
    assert set(rec.quarantined[-1].nonzero()[0]) == {5, 6, 7, 8, 9}


def test_restarted_bank_identifies_nothing_during_holdoff_and_stays_sound(paper):
    """After a restart mid-run the bank decides nothing for the hold-off, then flags only attacked sensors."""
    modes = _modes(paper, 200, 4)
    rec = simulate(paper, modes, seed=6, attack=AttackSpec("guess"))
    bank = ExclusionBank(paper, batch=1)
    for k in range(200):
        if k == 20:
            bank.restart(rec.x_fused[19], 100.0 * paper.P0, 60)
            assert not bank.identified.any()
        _, new = bank.step(int(modes[k]), int(modes[k - 1]) if k else None, rec.y[k][None],
                           rec.u[k - 1][None] if k else None)
        if 20 <= k < 80:
            assert not new.any()
    # the identified set of before the restart is forgotten, and found again after the hold-off
    assert set(np.flatnonzero(bank.identified[0])) == {5, 6, 7, 8, 9}


def test_prepared_covariances_give_identical_decisions(paper):
    """Computing the next step's covariances ahead (Defender.prepare) changes no number, also when a
    prepared step turns out to have a missing reading or different modes (the preparation is undone)."""
    from mtd.defender import Defender, DefenderConfig
    from mtd.filters import ReducedFilter, reduce_all

    modes = _modes(paper, 90, 5)
    rec = simulate(paper, modes, seed=7, attack=AttackSpec("guess"), feedback=False)
    reduced = reduce_all(paper)
    cfg = DefenderConfig(exclusion=ExclusionConfig())
    a, b = Defender(paper, cfg, reduced), Defender(paper, cfg, reduced)
    fa = [ReducedFilter(rm) for rm in reduced]
    for k in range(90):
        prev = int(modes[k - 1]) if k else None
        est = {s: (e.zeta, e.z) for s, f in enumerate(fa) for e in [f.step(rec.y[k][s], int(modes[k]), prev)]}
        if k == 40:
            est.pop(3)          # a missing estimate on a prepared step
        y = rec.y[k].copy()
        ra = a.step(k, int(modes[k]), prev, None, est, y)
        rb = b.step(k, int(modes[k]), prev, None, est, y)
        np.testing.assert_array_equal(ra.x_fused, rb.x_fused)
        assert [(e.step, e.sensor, e.reason) for e in ra.events] == [(e.step, e.sensor, e.reason) for e in rb.events]
        if k + 1 < 90:
            b.prepare(int(modes[k + 1]) if k != 60 else (int(modes[k + 1]) + 1) % 7, int(modes[k]))
    assert a.quarantine.quarantined[5:].any()
