"""Defender.prepare computes the next step's data-independent part ahead of the data; the results
must not depend on whether (or how well) it guessed the next step."""

import numpy as np
import pytest

from mtd.attacks import Attacker, make_policy
from mtd.defender import Defender, DefenderConfig
from mtd.filters import ReducedFilter, reduce_all
from mtd.plant import Plant
from mtd.schedule import Schedule
from tests.unit.defender_run import local_estimates, step_fields


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_prepared_steps_equal_unprepared_steps_exactly(paper, seed):
    """With a guessing attacker (quarantines), lost messages, skipped updates, an operator readmission
    and wrong guesses of the next mode, a defender that prepares every step gives bit-identical
    estimates, covariances, statistics and decisions to one that never prepares."""
    rng = np.random.default_rng(seed)
    T = 160
    modes = Schedule(b"k" * 16, paper.n_modes, paper.epoch_length, paper.n).modes(T)
    reduced = reduce_all(paper)
    plant = Plant(paper, np.random.default_rng(seed))
    att = Attacker(make_policy("guess", paper, (5, 6, 7, 8, 9), rng=np.random.default_rng(seed + 10)))
    filters = [ReducedFilter(rm) for rm in reduced]
    cfg = DefenderConfig(feedback=True)
    prepared, plain = Defender(paper, cfg, reduced), Defender(paper, cfg, reduced)
    u = None
    kinds = {"fit": 0, "miss": 0}
    for k, mode in enumerate(modes):
        mode = int(mode)
        prev = int(modes[k - 1]) if k else None
        y = plant.read(mode)
        y[5:] = att.tamper(k, y[5:])
        # a few sensors skip their update (lost reading), and a few messages are lost on the way
        updated, est = local_estimates(filters, y, mode, prev, u, rng)
        if k == 100:
            for d in (prepared, plain):
                d.readmit(k, 6)
        ra = prepared.step(k, mode, prev, u, est, y, updated=updated)
        rb = plain.step(k, mode, prev, u, est, y, updated=updated)
        for a, b in zip(step_fields(ra), step_fields(rb), strict=True):
            assert np.array_equal(a, b, equal_nan=True), k
        assert (ra.used, ra.quarantined, ra.degraded, ra.central_alarm) == (
            rb.used, rb.quarantined, rb.degraded, rb.central_alarm)
        assert [(e.sensor, e.action, e.reason) for e in ra.events] == [(e.sensor, e.action, e.reason) for e in rb.events]
        if k + 1 < T:
            # Usually the right next mode; sometimes a wrong one (a guess that must be thrown away).
            guess = int(modes[k + 1]) if rng.random() > 0.1 else (int(modes[k + 1]) + 1) % paper.n_modes
            kinds["fit" if guess == modes[k + 1] else "miss"] += 1
            prepared.prepare(guess, mode)
        plant.advance(mode, ra.u)
        u = ra.u
    assert prepared.quarantine.quarantined[5:].any(), "the scenario must quarantine"
    assert kinds["miss"] > 0 and kinds["fit"] > 100


def test_prepare_is_used_when_it_fits(paper):
    """A prepared step reuses the prepared gains (the point of prepare) instead of recomputing them."""
    modes = Schedule(b"k" * 16, paper.n_modes, paper.epoch_length, paper.n).modes(3)
    reduced = reduce_all(paper)
    d = Defender(paper, DefenderConfig(), reduced)
    filters = [ReducedFilter(rm) for rm in reduced]
    y = np.zeros(paper.m)
    for k in range(2):
        prev = int(modes[k - 1]) if k else None
        est = {s: (e.zeta, e.z) for s, f in enumerate(filters) for e in [f.step(0.0, int(modes[k]), prev)]}
        if k == 1:
            d.prepare(int(modes[1]), int(modes[0]))
            plan = d._next
        d.step(k, int(modes[k]), prev, None, est, y)
    assert d.ledger.P is plan.P and d.central.P is plan.central.P


def test_prepared_local_filter_equals_unprepared_exactly(paper):
    """ReducedFilter.prepare (the next gain, computed after publishing) changes nothing in the
    results, also when the guess of the next mode is wrong or a step is skipped in between."""
    rng = np.random.default_rng(3)
    modes = Schedule(b"k" * 16, paper.n_modes, paper.epoch_length, paper.n).modes(200)
    u = np.ones(paper.p) if paper.p else None
    for rm in reduce_all(paper):
        a, b = ReducedFilter(rm), ReducedFilter(rm)
        for k, mode in enumerate(modes):
            prev = int(modes[k - 1]) if k else None
            if rng.random() < 0.05:
                assert np.array_equal(a.skip(int(mode), prev, u), b.skip(int(mode), prev, u))
            else:
                y = float(rng.standard_normal())
                ea, eb = a.step(y, int(mode), prev, u), b.step(y, int(mode), prev, u)
                assert np.array_equal(ea.zeta, eb.zeta) and np.array_equal(ea.gain, eb.gain) and ea.z == eb.z
                assert np.array_equal(a.P, b.P)
            if k + 1 < len(modes):
                guess = int(modes[k + 1]) if rng.random() > 0.1 else (int(modes[k + 1]) + 1) % paper.n_modes
                a.prepare(guess, int(mode))


def test_a_ledger_block_that_is_not_positive_definite_does_not_end_fusion(small_model):
    """A long outage can leave the ledger's block of the fused sensors indefinite in float64 (a mesh
    test cut a host off for 3 s and fusion died in gls_gain's Cholesky). The gain then takes a larger
    eps (still unbiased) and says so; an indefinite block gives the prediction alone."""
    import numpy as np

    from mtd.defender import Defender, DefenderConfig
    from mtd.filters import reduce_all

    d = Defender(small_model, DefenderConfig(), reduce_all(small_model))
    used = tuple(range(small_model.m))
    idx, _, _ = d._layout(used)
    size = int(np.max(idx)) + 1 if len(idx) else 0
    rng = np.random.default_rng(0)
    F = rng.standard_normal((size, size))
    P = F @ F.T + np.eye(size)
    w, V = np.linalg.eigh(P)
    slightly = V @ np.diag(np.r_[-1e-6 * w.max(), w[1:]]) @ V.T        # a rounding-sized negative eigenvalue
    gain = d._fusion_gain(slightly, used)
    assert gain.G.shape[1] == len(idx) and "eps scaled by" in d._gain_trouble
    d._gain_trouble = None
    gain = d._fusion_gain(-np.eye(size), used)                        # hopeless: the prediction alone
    assert gain.G.shape[1] == 0 and gain.used == () and "prediction only" in d._gain_trouble
    d._gain_trouble = None
    assert d._fusion_gain(P, used).G.shape[1] == len(idx) and d._gain_trouble is None
