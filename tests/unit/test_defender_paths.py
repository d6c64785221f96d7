"""Defender paths the mutation run found unchecked after tests/unit/test_defender_invariants.py: what a
restored defender knows of the last step, which prepared parts a step reuses, and identification by
exclusion inside a step (docs/mutation.md). Small model, a few steps each."""

from __future__ import annotations

import numpy as np
import pytest

from mtd.defender import Defender, DefenderConfig
from mtd.exclusion import ExclusionConfig
from mtd.resilient import ResilientConfig
from test_defender_invariants import _run_inputs


def test_a_restored_last_step_knows_only_the_checkpointed_estimates(small_model):
    """After restore, ``last`` carries the step number and the fused (and published) estimate; every
    other number of that step is unknown (NaN, of its shape), no alarm, nothing used or quarantined."""
    inputs = _run_inputs(small_model, 5, 1, bias=(0, 0), lose=0.0, skip=0.0)
    a = Defender(small_model, DefenderConfig())
    for row in inputs:
        a.step(*row)
    b = Defender(small_model, DefenderConfig())
    b.restore(a.checkpoint())
    last, n, m = b.last, small_model.n, small_model.m
    assert last.k == 4 and last.x_fused.dtype == float
    np.testing.assert_array_equal(last.x_fused, a.last.x_fused)
    for name, shape in [("P_fused", (n, n)), ("x_kf", (n,)), ("P_kf", (n, n)), ("z", (m,)), ("stats", (m,)),
                        ("thresholds", (m,))]:
        value = getattr(last, name)
        assert value.shape == shape and np.isnan(value).all(), name
    assert last.alarms.shape == (m,) and last.alarms.dtype == bool and not last.alarms.any()
    assert np.isnan(last.central_stat) and np.isnan(last.central_threshold) and last.central_alarm is False
    assert (last.used, last.quarantined, last.degraded) == ((), (), False)
    np.testing.assert_array_equal(last.x_resilient, a.last.x_resilient)
    assert last.x_resilient.dtype == float
    assert b._prepared is None and b._next is None and b._accepted is None


def test_restore_forgets_what_was_prepared_and_accepted(small_model):
    """A defender that had prepared its next step and accepted explanations, restored from an older
    checkpoint: nothing prepared is used, the accepted set is unknown, every explanation alive."""
    cfg = DefenderConfig(exclusion=ExclusionConfig(q=1))
    inputs = _run_inputs(small_model, 8, 1, bias=(0, 0), lose=0.0, skip=0.0)
    d = Defender(small_model, cfg)
    for row in inputs[:3]:
        d.step(*row)
    state = d.checkpoint()
    d.step(*inputs[3])
    d.prepare(inputs[4][1], inputs[3][1])
    d._res_alive[:] = False
    d.restore(state)
    assert d._prepared is None and d._next is None and d._accepted is None
    assert d._res_alive.shape == (d.exclusion.n_candidates,) and d._res_alive.all()
    assert d.last.k == 2


@pytest.mark.parametrize("change", ["none", "lost message", "other mode", "readmitted", "skipped update"])
def test_a_step_reuses_exactly_the_prepared_parts_that_fit(small_model, change):
    """prepare() then a step that fits: the prepared ledger posterior and centralized gain are the ones
    committed (the same objects). A lost message (another fused set): the ledger posterior is still the
    prepared one, the gains are recomputed for the sensors that delivered. Another mode: nothing is
    reused; nor when a sensor skipped its update (the ledger's mask differs). A readmitted sensor
    (another fused set at the same modes): as for a lost message."""
    inputs = _run_inputs(small_model, 6, 2, bias=(0, 0), lose=0.0, skip=0.0)
    d = Defender(small_model, DefenderConfig())
    for row in inputs[:3]:
        d.step(*row)
    if change == "readmitted":
        d.quarantine.quarantine(2, 1, "operator")
    k, mode, prev, u_prev, est, readings, updated = inputs[3]
    guess = (mode + 1) % small_model.n_modes if change == "other mode" else mode
    d.prepare(guess, prev)
    plan = d._next
    if change == "lost message":
        est = {s: v for s, v in est.items() if s != 0}
        readings = readings.copy()
        readings[0] = np.nan
    if change == "readmitted":
        d.readmit(3, 1)
    if change == "skipped update":
        updated = np.array([True, False, True])
    res = d.step(k, mode, prev, u_prev, est, readings, updated)
    assert d._next is None
    if change == "none":
        assert d.ledger.P is plan.P and d.central.P is plan.central.P and res.used == plan.used
    elif change in ("lost message", "readmitted"):
        assert d.ledger.P is plan.P and d.central.P is not plan.central.P and res.used != plan.used
    else:
        assert d.ledger.P is not plan.P and d.central.P is not plan.central.P and res.used == plan.used
    # whatever was reused, the numbers are those of a defender that never prepared
    fresh = Defender(small_model, DefenderConfig())
    for row in inputs[:3]:
        fresh.step(*row)
    if change == "readmitted":
        fresh.quarantine.quarantine(2, 1, "operator")
        fresh.readmit(3, 1)
    ref = fresh.step(k, mode, prev, u_prev, est, readings, updated)
    np.testing.assert_array_equal(res.x_fused, ref.x_fused)
    np.testing.assert_array_equal(res.P_kf, ref.P_kf)
    np.testing.assert_array_equal(d.ledger.P, fresh.ledger.P)


def _twin_bank_events(model, ex_cfg, inputs, blind_steps=()):
    """Identification by exclusion run by hand on a bank of its own: a complete step advances the
    covariances, updates the means and (unless blind) applies the rule; an incomplete one is skipped.
    Returns {step: [(sensor, n_rejected, n_candidates, evidence)]}."""
    from mtd.exclusion import ExclusionBank

    bank = ExclusionBank(model, ex_cfg)
    out = {}
    for k, mode, prev, u_prev, est, readings, _ in inputs:
        u = None if u_prev is None else np.asarray(u_prev, float)[None]
        if len(est) < model.m:
            bank.skip_step(mode, prev, u, k)
            continue
        bank.advance_covariance(mode, prev, k)
        acc = bank.update_means(np.asarray(readings, float)[None], u)
        if k in blind_steps:
            continue
        new = bank.identify(acc)
        if new.any():
            ev = bank.evidence(acc)
            out[k] = [(int(s), float(ev["n_rejected"]), float(bank.n_candidates), ev) for s in np.flatnonzero(new[0])]
    return out


@pytest.mark.parametrize("sensor", [0, 1, 2])
def test_identification_by_exclusion_equals_a_bank_run_by_hand(small_model, sensor):
    """A ramp on one sensor, some steps with a lost message: the defender's exclusion quarantines are
    the events of a bank run by hand on the same readings (step, sensor, n_rejected as statistic, the
    number of candidates as threshold, the bank's evidence)."""
    ex = ExclusionConfig(q=1, glr_window=10)
    inputs = _run_inputs(small_model, 34, 3, bias_sensor=sensor, bias=(4, 34), ramp=1.0, lose=0.05, skip=0.0)
    d = Defender(small_model, DefenderConfig(exclusion=ex, resilient=None))
    got = {}
    for row in inputs:
        res = d.step(*row)
        ev = [(e.sensor, e.statistic, e.threshold, e.evidence) for e in res.events if e.reason == "exclusion"]
        if ev:
            got[row[0]] = ev
        assert all(e.reason == "exclusion" for e in res.events)
    want = _twin_bank_events(small_model, ex, inputs)
    assert got.keys() == want.keys() and len(want) == 1
    for k in want:
        assert [g[:3] for g in got[k]] == [w[:3] for w in want[k]] and got[k][0][0] == sensor
        assert got[k][0][3] == want[k][0][3]


def test_no_identification_by_exclusion_while_blind(small_model):
    """While the precision guard is blind the bank still filters (its means stay current) but the
    rule is not applied: the identification a bank run by hand makes inside the blind steps does not
    happen there; it happens at the first step after them, when the rejection still stands."""
    ex = ExclusionConfig(q=1, glr_window=10)
    inputs = _run_inputs(small_model, 30, 3, bias_sensor=1, bias=(4, 30), ramp=1.0, lose=0.0, skip=0.0)
    free = _twin_bank_events(small_model, ex, inputs)
    t = min(free)
    blind_steps = set(range(t - 1, t + 3))
    d = Defender(small_model, DefenderConfig(exclusion=ex, resilient=None))
    d._gate.horizon = 1          # blind exactly on the steps said lost
    d._precision = lambda k, *a: (0.0, k in blind_steps, np.zeros(small_model.m))
    got = []
    for row in inputs:
        got += [(row[0], e.sensor) for e in d.step(*row).events if e.reason == "exclusion"]
    assert got and got[0][0] not in blind_steps and got[0][0] > t
    assert got[0] == (min(_twin_bank_events(small_model, ex, inputs, blind_steps)), 1)


def test_a_restored_active_resilient_estimate_coasts_on_the_prediction(small_model):
    """Restored while the resilient estimate was on, before the bank has a complete step: the
    published estimate is the prediction of the last published one (A x + B u), source prediction;
    restored while off, the fusion is published."""
    cfg = DefenderConfig(exclusion=ExclusionConfig(q=1, glr_window=10), resilient=ResilientConfig(release=3))
    inputs = _run_inputs(small_model, 34, 3, bias_sensor=0, bias=(4, 34), ramp=0.5, lose=0.0, skip=0.0)
    a = Defender(small_model, cfg)
    for row in inputs[:14]:
        res = a.step(*row)
    assert res.resilient and not np.array_equal(res.x_resilient, res.x_fused)
    state = a.checkpoint()
    for active in (True, False):
        state["resilient"]["active"] = active
        b = Defender(small_model, cfg)
        b.restore(state)
        k, mode, prev, u_prev, est, readings, updated = inputs[14]
        # the first step after a restore has no complete bank step yet only if the readings are missing
        est = {s: v for s, v in est.items() if s != 2}
        readings = readings.copy()
        readings[2] = np.nan
        got = b.step(k, mode, prev, u_prev, est, readings, updated)
        if active:
            want = small_model.A[prev] @ a.last.x_resilient + small_model.B[prev] @ u_prev
            assert got.resilient and got.resilient_source == "prediction"
            np.testing.assert_allclose(got.x_resilient, want, rtol=1e-12, atol=1e-12)
        else:
            assert not got.resilient and got.resilient_source == "fusion"
            np.testing.assert_array_equal(got.x_resilient, got.x_fused)
    # no last estimate at all: the prior mean
    state["resilient"]["active"] = True
    state["last"] = None
    c = Defender(small_model, cfg)
    c.restore(state)
    got = c.step(0, inputs[0][1], None, None, est, readings, None)
    assert got.resilient and got.resilient_source == "prediction"
    np.testing.assert_array_equal(got.x_resilient, small_model.x0)


def test_a_bank_failing_before_any_step_restarts_from_the_prior_mean(small_model):
    """The candidate covariances failing at the very first step (no fused estimate yet): the bank
    restarts from x0, not from a last estimate that does not exist."""
    inputs = _run_inputs(small_model, 3, 1, bias=(0, 0), lose=0.0, skip=0.0)
    d = Defender(small_model, DefenderConfig(exclusion=ExclusionConfig(q=1)))

    def failing(*a, **kw):
        raise np.linalg.LinAlgError("not positive definite")

    d.exclusion.advance_covariance = failing
    res = d.step(*inputs[0])
    assert [n.kind for n in res.notices] == ["exclusion_restart"]
    bank = d.exclusion
    np.testing.assert_allclose(bank.x0, bank._Pi @ small_model.x0, rtol=1e-12)
    assert bank.holdoff == 2 * small_model.epoch_length


def test_robust_alarms_say_nothing_on_infinite_margins():
    """An infinite statistic against an infinite margin (inf - inf) is no alarm, and no numpy warning
    reaches the service's log."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        from mtd.resilient import robust_alarms

        out = robust_alarms(np.array([np.inf, 4.0]), np.array([1.0, 1.0]), 5, np.array([np.inf, 0.0]))
    assert out.tolist() == [False, True]
