"""Unit tests for mtd.eavesdrop: each inference finds the mode where the wire gives it away, and only there."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from mtd import eavesdrop, wire
from mtd.control import lqr_gains
from mtd.model import paper_model
from mtd.schedule import Schedule
from mtd.seal import SealKey, seal
from mtd.sim import simulate

KEY = SealKey(b"\x01" * 32, b"\x02" * 32)


@pytest.fixture(scope="module")
def run():
    model = paper_model(0)
    modes = Schedule(b"\x03" * 32, model.n_modes, model.epoch_length, model.n).modes(300)
    return model, modes, simulate(model, modes, seed=1, feedback=True)


def _fused_messages(rec, *, sealed: bool) -> list[eavesdrop.Observation]:
    """The fused estimates of a run as the old wire format carried them (x and u in one body)."""
    out = []
    for k in range(1, len(rec.modes) - 1):
        body = {"x": rec.x_fused[k], "has_u": True, "u": rec.u[k]}
        env = wire.Envelope("fused", "fusion", k, k, k // 30, body)
        payload = seal(env, KEY) if sealed else wire.encode(env, KEY.mac)
        out.append(eavesdrop.observe(payload, "mtd/demo/fusion/estimate", float(k)))
    return out


def test_plaintext_estimates_give_every_mode_away(run) -> None:
    """On the pre-sealing wire (x and u readable), u = -L(j) x names the mode of every step."""
    model, modes, rec = run
    # u_k = -L(mode_k) x_fused_k: what fusion computed at step k and the plant applied next.
    predicted = eavesdrop.plaintext_modes(_fused_messages(rec, sealed=False), lqr_gains(model))
    truth = {k: int(modes[k]) for k in predicted}
    result = eavesdrop.score(predicted, truth, model.n_modes)
    assert result["steps"] > 250 and result["accuracy"] > 0.99 and not result["at_chance"], result


def test_sealed_estimates_give_nothing(run) -> None:
    """The same messages sealed: nothing to read, so no step is predicted."""
    model, _, rec = run
    obs = _fused_messages(rec, sealed=True)
    assert all(o.body is None for o in obs)
    assert eavesdrop.plaintext_modes(obs, lqr_gains(model)) == {}


def _synthetic(modes: np.ndarray, size_of_mode, delay_of_mode, rng) -> list[eavesdrop.Observation]:
    obs = []
    for k, j in enumerate(modes):
        t0 = 10.0 * k
        obs.append(eavesdrop.Observation(t0, "input", "mtd/d/plant/input", "input", "plant", k, k, 0, 100, 80, None))
        obs.append(eavesdrop.Observation(t0 + delay_of_mode(j, rng), "fused", "mtd/d/fusion/estimate", "fused",
                                         "fusion", k, k, 0, 300, size_of_mode(j), None))
    return obs


@pytest.mark.parametrize(("what", "size", "delay", "leaks"), [
    ("size", lambda j: 256 + 64 * (j % 2), lambda j, r: r.exponential(1e-3), True),
    ("timing", lambda j: 256, lambda j, r: 1e-3 * (1 + j) + r.normal(0, 2e-4), True),
    ("neither", lambda j: 256, lambda j, r: r.exponential(1e-3), False),
])
def test_traffic_classifier_finds_mode_dependent_sizes_or_timing(what, size, delay, leaks) -> None:
    """A body size or a delay that depends on the mode is found (accuracy far above chance); when
    neither does, the cross-validated classifier scores within chance."""
    rng = np.random.default_rng(5)
    N, l = 20, 4
    modes = np.repeat(rng.integers(0, l, 60), N)
    obs = _synthetic(modes, size, delay, rng)
    steps, X = eavesdrop.metadata_features(obs)
    truth = {k: int(j) for k, j in enumerate(modes)}
    scored, loglik = eavesdrop.supervised_loglik(steps, X, truth, l, N)
    result = eavesdrop.score(eavesdrop.per_step_modes(scored, loglik), truth, l)
    epochs = eavesdrop.score(eavesdrop.per_epoch_modes(scored, loglik, N), {k // N: j for k, j in truth.items()}, l)
    assert result["steps"] == len(modes) and epochs["steps"] == 60
    if leaks:  # the size leak tells 2 groups of modes apart: at best half right
        assert result["accuracy"] > 0.4 and not result["at_chance"], (what, result)
        assert epochs["accuracy"] > 0.4 and not epochs["at_chance"], (what, epochs)
    else:
        assert result["at_chance"] and epochs["at_chance"], (what, result, epochs)


def test_observe_reads_headers_and_only_plaintext_bodies() -> None:
    """observe() returns the header and sizes of any envelope, the body only when it is not sealed."""
    env = wire.Envelope("reading", "plant", 5, 7, 0, {"y": 1.5})
    sealed = eavesdrop.observe(seal(env, KEY), "mtd/x/plant/reading/s3", 1.0)
    plain = eavesdrop.observe(wire.encode(env, KEY.mac), "mtd/x/plant/reading/s3", 1.0)
    assert sealed is not None and plain is not None
    assert (sealed.kind, sealed.step, sealed.seq, sealed.body) == ("reading", 7, 5, None)
    assert sealed.body_size == len(msgpack.unpackb(seal(env, KEY), raw=False)["b"]["c"])
    assert plain.body == {"y": 1.5}
    assert eavesdrop.observe(b"\xc1garbage", "mtd/x/plant/input", 1.0) is None
    assert [eavesdrop.stream_kind(k) for k in ("mtd/d/sensor/c1/estimates", "mtd/d/fusion/control",
                                               "mtd/d/tampered/s5", "mtd/d/admin/readmit",
                                               "mtd/d/sensor/s1/estimate")] == \
        ["estimate", "control", "tampered", "other", "other"]


def test_score_bound() -> None:
    """Accuracy, chance and the 3-sigma bound: sqrt(p (1 - p) / n) with p = 1/l."""
    truth = {k: k % 4 for k in range(400)}
    always_zero = {k: 0 for k in truth}
    r = eavesdrop.score(always_zero, truth, 4)
    assert r["accuracy"] == 0.25 and r["chance"] == 0.25
    assert r["standard_error"] == pytest.approx((0.25 * 0.75 / 400) ** 0.5)
    assert r["at_chance"]
    assert not eavesdrop.score(truth, truth, 4)["at_chance"]
    assert eavesdrop.score({}, truth, 4)["steps"] == 0


def test_permutation_pvalue_separates_a_leak_from_drift() -> None:
    """Traffic that drifts over the run (alike within an epoch, unrelated to the mode) gives no small
    p-value; a mode-dependent delay gives the smallest the shuffles can."""
    rng = np.random.default_rng(11)
    N, l = 10, 4
    modes = np.repeat(rng.integers(0, l, 40), N)
    drift = np.repeat(rng.normal(0, 1e-3, 40), N)  # one offset per epoch, mode-blind
    obs_drift = _synthetic(modes, lambda j: 256, lambda j, r: 2e-3, rng)
    obs_drift = [o if o.kind != "fused" else eavesdrop.Observation(o.t + 5e-3 + drift[o.step], *list(o.__dict__.values())[1:])
                 for o in obs_drift]
    truth = {k: int(j) for k, j in enumerate(modes)}
    steps, X = eavesdrop.metadata_features(obs_drift)
    assert eavesdrop.permutation_pvalue(steps, X, truth, l, N, n_perm=50)["p_epoch"] > 0.01
    obs_leak = _synthetic(modes, lambda j: 256, lambda j, r: 1e-3 * (1 + j) + r.normal(0, 2e-4), rng)
    steps, X = eavesdrop.metadata_features(obs_leak)
    r = eavesdrop.permutation_pvalue(steps, X, truth, l, N, n_perm=50)
    assert r["p_step"] == r["p_epoch"] == pytest.approx(1 / 51)


def test_shuffle_scorer_equals_refitting_and_the_default_test_can_fail() -> None:
    """The permutation test's fast scorer gives the scores of supervised_loglik + per_step_modes /
    per_epoch_modes refitted from the rows, for the true labelling and shuffled ones; and with the
    default number of shuffles a mode-dependent delay gets p below ALPHA (so the verdict can fail)."""
    rng = np.random.default_rng(5)
    N, l = 10, 4
    modes = np.repeat(rng.integers(0, l, 30), N)
    truth = {k: int(j) for k, j in enumerate(modes)}
    obs = _synthetic(modes, lambda j: 200 + 8 * (j % 2), lambda j, r: 1e-3 + r.normal(0, 1e-3), rng)
    steps, X = eavesdrop.metadata_features(obs)
    scorer = eavesdrop._ShuffleScorer(steps, X, set(truth), l, N, 5)
    epochs = sorted({k // N for k in truth})
    for trial in range(4):
        labels = rng.permutation([truth[e * N] for e in epochs]) if trial else [truth[e * N] for e in epochs]
        mapping = dict(zip(epochs, (int(v) for v in labels), strict=True))
        t = {k: mapping[k // N] for k in truth}
        scored, loglik = eavesdrop.supervised_loglik(steps, X, t, l, N)
        slow = (eavesdrop.score(eavesdrop.per_step_modes(scored, loglik), t, l)["accuracy"],
                eavesdrop.score(eavesdrop.per_epoch_modes(scored, loglik, N), mapping, l)["accuracy"])
        assert scorer.accuracies(mapping) == pytest.approx(slow, abs=1e-12), trial
    r = eavesdrop.permutation_pvalue(steps, X, truth, l, N)
    assert r["permutations"] == eavesdrop.PERMUTATIONS and r["p_step"] == pytest.approx(1 / 1000)
    assert r["p_step"] < eavesdrop.ALPHA
