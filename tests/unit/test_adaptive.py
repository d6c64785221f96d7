"""The adaptive attacker: a bank of per-mode Kalman filters over its own sensors (docs/adaptive.md)."""

import inspect

import numpy as np
import pytest

from mtd import sim
from mtd.attacks import AdaptiveAttack, Attacker, ModeBank, PublicKnowledge, make_policy, oracle_attack
from mtd.experiment_identify import model_variant
from mtd.model import Model
from mtd.plant import Plant

K = (5, 6, 7, 8, 9)


def _rotation(angle: float) -> np.ndarray:
    return np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])


def two_mode_model(noise: float, *, same: bool = False) -> Model:
    """sys222: 2 states, 2 sensors, two modes that differ in A (rotations by +0.3 and -0.8 rad, so the
    state neither dies out nor blows up: something to learn from) and in C (or not, with ``same``)."""
    A = np.array([_rotation(0.3), _rotation(-0.8)])
    C = np.array([[[1.0, 0.0], [0.0, 1.0]], [[0.3, 1.0], [1.0, -0.4]]])
    if same:
        A, C = A[[0, 0]], C[[0, 0]]
    return Model(A=A, C=C, Q=noise * np.eye(2), R=noise * np.eye(2), x0=np.array([3.0, -2.0]),
                 P0=np.eye(2), epoch_length=10)


def run_bank(model: Model, modes: np.ndarray, seed: int = 0) -> np.ndarray:
    """Posterior of the bank over all sensors of ``model`` at every step, open loop, shape (T, l)."""
    plant = Plant(model, np.random.default_rng(seed))
    bank = ModeBank(PublicKnowledge.of(model), tuple(range(model.m)))
    post = []
    for k, j in enumerate(modes):
        post.append(bank.observe(k, plant.read(int(j))))
        plant.advance(int(j), None)
    return np.array(post)


def test_single_mode_posterior_is_one(paper):
    """With one mode the posterior is exactly 1 at every step, whatever the readings."""
    one = model_variant(paper, n_modes=1)
    bank = ModeBank(PublicKnowledge.of(one), K)
    rng = np.random.default_rng(0)
    for k in range(70):
        assert bank.observe(k, rng.standard_normal(len(K)) * 10.0**rng.uniform(-3, 3)).tolist() == [1.0]


def test_separated_modes_are_learned_within_a_few_steps():
    """Well-separated modes and low noise: from the third step of every epoch the true mode has
    posterior > 0.99; the same test on two identical modes stays at the prior (so the check can fail)."""
    modes = np.repeat([0, 1, 1, 0, 1, 0], 10)
    post = run_bank(two_mode_model(1e-4), modes)
    tau = np.arange(len(modes)) % 10
    p_true = post[np.arange(len(modes)), modes]
    assert np.all(p_true[tau >= 2] > 0.99), p_true
    same = run_bank(two_mode_model(1e-4, same=True), modes)
    np.testing.assert_allclose(same, 0.5, atol=1e-12)


def test_posterior_restarts_at_each_epoch_start():
    """At an epoch start the posterior forgets the last epoch: it depends on that epoch's reading only."""
    model = two_mode_model(1e-2)
    post = run_bank(model, np.repeat([0, 1, 0], 10))
    assert post[9, 0] > 0.99 and post[19, 1] > 0.99
    # the step-10 posterior is the prior times one likelihood, not the 0.99 carried over
    assert post[10, 1] > 0.5


def test_the_policy_receives_only_its_own_true_readings(paper, monkeypatch):
    """In the simulation the policy's learner is fed exactly y^K_k (true, before tampering) and nothing
    else; the schedule handed to make_policy for the oracle is never consulted."""
    seen: list[tuple[int, np.ndarray]] = []
    plant_reads: list[np.ndarray] = []

    class RecordingPlant(sim.Plant):
        def read(self, mode):
            y = super().read(mode)
            plant_reads.append(y.copy())
            return y

    def spying_make_policy(name, model, sensors, **kw):
        def no_peeking(epoch):
            raise AssertionError("the adaptive policy asked for the schedule")

        kw["leaked_schedule"] = no_peeking
        pol = make_policy(name, model, sensors, **kw)
        real = pol.bank.observe

        def observe(k, y):
            seen.append((k, np.array(y)))
            return real(k, y)

        pol.bank.observe = observe
        return pol

    monkeypatch.setattr(sim, "make_policy", spying_make_policy)
    monkeypatch.setattr(sim, "Plant", RecordingPlant)
    modes = np.repeat([2, 5], 30)
    rec = sim.simulate(paper, modes, seed=3, attack=sim.AttackSpec("adaptive", K, 2.0, 5))
    assert [k for k, _ in seen] == list(range(60))
    for k, y in seen:
        assert y.shape == (len(K),)
        np.testing.assert_array_equal(y, plant_reads[k][list(K)])
    assert np.all(rec.d[:5] == 0) and np.all(rec.d[:, [0, 1, 2, 3, 4]] == 0) and np.any(rec.d[5:] != 0)
    assert list(inspect.signature(AdaptiveAttack.inject).parameters) == ["self", "k", "own_readings"]


def test_attacker_wrapper_refuses_other_sensors_readings(paper):
    """Attacker.tamper takes the compromised sensors' readings only (a full reading vector is an error)."""
    a = Attacker(make_policy("adaptive", paper, K, rng=np.random.default_rng(0)))
    with pytest.raises(ValueError, match="compromised sensors"):
        a.tamper(0, np.zeros(paper.m))


class TrueModeBank:
    """A learner that always knows the true mode (posterior one-hot on it)."""

    def __init__(self, modes: np.ndarray, l: int):
        self.modes, self.l = modes, l

    def observe(self, k, y):
        p = np.zeros(self.l)
        p[self.modes[k]] = 1.0
        return p


@pytest.mark.parametrize("start", [0, 7])
def test_with_the_true_mode_the_attack_is_the_oracle(paper, start):
    """Fed the true mode at every step, the adaptive injection equals the oracle's (same rng)."""
    modes = np.repeat([3, 1, 4, 1], 30)
    pub = PublicKnowledge.of(paper)
    ad = AdaptiveAttack(pub, K, kappa=2.0, start=start, rng=np.random.default_rng(2),
                        bank=TrueModeBank(modes, paper.n_modes))
    orc = oracle_attack(pub, K, lambda e: int(modes[e * 30]), kappa=2.0, start=start,
                        rng=np.random.default_rng(2))
    for k in range(120):
        np.testing.assert_allclose(ad.inject(k, np.zeros(len(K))), orc.injection(k), rtol=1e-12, atol=0)


def test_threshold_silences_the_attack_until_confident(paper):
    """With a threshold the attacker injects in an epoch only from the first step its posterior
    reaches it, then to the epoch's end; x* keeps evolving while silent."""

    class Ramp:
        def observe(self, k, y):
            c = min(1.0, 0.2 + 0.1 * (k % 30))         # confidence grows within each epoch
            p = np.full(paper.n_modes, (1 - c) / (paper.n_modes - 1))
            p[0] = c
            return p

    pub = PublicKnowledge.of(paper)
    gated = AdaptiveAttack(pub, K, threshold=0.75, rng=np.random.default_rng(1), bank=Ramp())
    free = AdaptiveAttack(pub, K, threshold=0.0, rng=np.random.default_rng(1), bank=Ramp())
    for k in range(60):
        d, ref = gated.inject(k, np.zeros(len(K))), free.inject(k, np.zeros(len(K)))
        if k % 30 < 6:                                  # 0.2 + 0.1 * 6 = 0.8 >= 0.75 first at tau = 6
            assert np.all(d == 0)
        else:
            np.testing.assert_array_equal(d, ref)


def test_bank_steps_through_gaps_and_not_back(paper):
    """A missed step is predicted through; asking for an earlier step is an error."""
    bank = ModeBank(PublicKnowledge.of(paper), K)
    bank.observe(0, np.zeros(len(K)))
    p = bank.observe(45, np.zeros(len(K)))
    assert p.shape == (paper.n_modes,) and np.isclose(p.sum(), 1.0)
    with pytest.raises(ValueError, match="back in time"):
        bank.observe(44, np.zeros(len(K)))
    with pytest.raises(ValueError, match="input model"):
        ModeBank(PublicKnowledge.of(paper), K, input_model="psychic")


def test_model_variants(paper):
    """n_modes keeps the first modes; alike = 1 makes A and the attacked rows of C equal to mode 0's
    and leaves the other sensors' rows alone; the epoch length is replaced."""
    v = model_variant(paper, n_modes=3, alike=1.0, epoch_length=60)
    assert v.n_modes == 3 and v.epoch_length == 60 and v.B.shape[0] == 3
    for j in range(3):
        np.testing.assert_array_equal(v.A[j], paper.A[0])
        np.testing.assert_array_equal(v.C[j][list(K)], paper.C[0][list(K)])
        np.testing.assert_array_equal(v.C[j][:5], paper.C[j][:5])
    with pytest.raises(ValueError, match="alike"):
        model_variant(paper, alike=1.5)
