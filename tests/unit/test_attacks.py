import inspect

import numpy as np
import pytest

from mtd.attacks import (Attacker, BiasAttack, PublicKnowledge, ReplayAttack, guess_attack, make_policy,
                         oracle_attack)


def test_kappa_sets_the_rms_initial_innovation_ratio(paper):
    """RMS over attacked sensors of d_0 / sigma_s equals kappa, with the attacker's own mode."""
    pub = PublicKnowledge.of(paper)
    K = (5, 6, 7, 8, 9)
    for kappa in (0.5, 2.0, 5.0):
        pol = guess_attack(pub, K, kappa=kappa, rng=np.random.default_rng(3))
        d0 = pol.injection(0)
        mode = pol.guesses[0]
        C = paper.C[mode][list(K)]
        sigma = np.sqrt(np.einsum("si,ij,sj->s", C, paper.P0, C) + np.diag(paper.R)[list(K)])
        assert np.sqrt(np.mean((d0 / sigma) ** 2)) == pytest.approx(kappa)


def test_policies_never_see_readings(paper):
    """Additive policies expose injection(k) only; the tampered reading is reading + injection."""
    pol = make_policy("guess", paper, (5, 6), rng=np.random.default_rng(0))
    assert list(inspect.signature(pol.injection).parameters) == ["k"]
    a = Attacker(pol)
    pol2 = make_policy("guess", paper, (5, 6), rng=np.random.default_rng(0))
    for k in range(40):
        y = np.random.default_rng(k).standard_normal(2) * 1e3
        np.testing.assert_allclose(a.tamper(k, y) - y, pol2.injection(k))


def test_guess_changes_only_at_epoch_boundaries(paper):
    """The guessing attacker picks one mode per epoch, known switching instants included."""
    pol = guess_attack(PublicKnowledge.of(paper), (5,), rng=np.random.default_rng(1))
    for k in range(300):
        pol.injection(k)
    assert sorted(pol.guesses) == list(range(10))


def test_oracle_follows_the_leaked_schedule(paper):
    """The oracle's injection is C(l_k) prod A(l_j) x0* along the true modes."""
    modes = np.repeat([3, 1, 4], 30)
    pol = oracle_attack(PublicKnowledge.of(paper), (5, 6), lambda e: int(modes[e * 30]),
                        rng=np.random.default_rng(2))
    x = pol.x0_star.copy()
    for k in range(90):
        np.testing.assert_allclose(pol.injection(k), paper.C[modes[k]][[5, 6]] @ x, rtol=1e-12)
        x = paper.A[modes[k]] @ x


def test_attack_starts_at_start(paper):
    """Before ``start`` the injection is zero."""
    pol = BiasAttack(PublicKnowledge.of(paper), (5,), start=10)
    assert np.all(pol.injection(9) == 0) and np.all(pol.injection(10) != 0)


def test_replay_plays_back_the_recording(paper):
    """Replay records the readings before start and plays them back in a loop."""
    a = Attacker(ReplayAttack((5,), start=3, record=2))
    outs = [a.tamper(k, np.array([float(k)])) for k in range(7)]
    assert [o[0] for o in outs] == [0.0, 1.0, 2.0, 1.0, 2.0, 1.0, 2.0]


def test_unknown_policy_is_a_clear_error(paper):
    """An unknown policy name lists the valid ones."""
    with pytest.raises(ValueError, match="choose from"):
        make_policy("teleport", paper, (5,), rng=np.random.default_rng(0))


def test_a_gap_in_the_steps_continues_the_same_attack(paper):
    """An attacker that missed readings (it was down) and is next asked for a later step injects what
    it would have injected had it been asked every step; going back in time is an error."""
    K = (5, 6, 7)
    every = guess_attack(PublicKnowledge.of(paper), K, rng=np.random.default_rng(4))
    gapped = guess_attack(PublicKnowledge.of(paper), K, rng=np.random.default_rng(4))
    ref = [every.injection(k) for k in range(200)]
    for k in [0, 1, 2, 166, 167, 199]:
        np.testing.assert_array_equal(gapped.injection(k), ref[k])
    assert gapped.guesses == every.guesses
    with pytest.raises(ValueError, match="back in time"):
        gapped.injection(150)
