"""Defender paths the mutation run found unchecked after tests/unit/test_defender_invariants.py: what a
restored defender knows of the last step, which prepared parts a step reuses, and identification by
exclusion inside a step (docs/mutation.md). Small model, a few steps each."""

from __future__ import annotations

import numpy as np
import pytest

from mtd.defender import Defender, DefenderConfig
from mtd.exclusion import ExclusionConfig
from mtd.filters import CentralKF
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


def _six_sensor_model():
    """n = 2, m = 6 sensors each seeing the whole state: 22 candidate sets of at most 2 sensors."""
    from mtd.model import Model

    rng = np.random.default_rng(11)
    A = np.array([[[0.9, 0.2], [0.0, 0.8]], [[0.7, -0.1], [0.3, 0.9]]])
    C = rng.uniform(0.5, 1.5, (2, 6, 2))
    return Model(A=A, C=C, Q=0.1 * np.eye(2), R=np.eye(6), x0=np.zeros(2), P0=np.eye(2), epoch_length=4,
                 B=np.eye(2))


def test_the_accepted_explanations_listed_are_the_first_sixteen():
    """22 explanations accepted in a clean run: n_accepted counts all, ``accepted`` lists the first
    16 in candidate order."""
    from mtd.filters import ReducedFilter, reduce_all
    from mtd.plant import Plant

    model = _six_sensor_model()
    d = Defender(model, DefenderConfig(exclusion=ExclusionConfig(q=2, glr_window=5)))
    filters = [ReducedFilter(rm) for rm in reduce_all(model)]
    plant = Plant(model, np.random.default_rng(0))
    for k in range(3):
        mode, prev = k % 2, (k - 1) % 2 if k else None
        y = plant.read(mode)
        est = {s: (e.zeta, e.z) for s, f in enumerate(filters) for e in [f.step(float(y[s]), mode, prev)]}
        res = d.step(k, mode, prev, None, est, y)
        plant.advance(mode, None)
    bank = d.exclusion
    A = np.flatnonzero(d._accepted)
    assert bank.n_candidates == 22 and res.n_accepted == len(A) > 16
    assert res.accepted == tuple(bank.candidates[c] for c in A[:16])


def test_a_checkpoint_of_plain_integer_lists_restores_float_estimates(small_model):
    """A checkpoint read back from JSON may hold integers: the restored estimates are float arrays
    and the next step predicts from them as from floats."""
    inputs = _run_inputs(small_model, 6, 1, bias=(0, 0), lose=0.0, skip=0.0)
    cfg = DefenderConfig(exclusion=ExclusionConfig(q=1))
    a = Defender(small_model, cfg)
    for row in inputs[:3]:
        a.step(*row)
    state = a.checkpoint()
    state["last"]["x_fused"] = [1, -2, 3, 0]
    state["last"]["x_resilient"] = [2, 0, -1, 1]
    b, c = Defender(small_model, cfg), Defender(small_model, cfg)
    b.restore(state)
    c.restore({**state, "last": {**state["last"], "x_fused": np.array([1.0, -2.0, 3.0, 0.0]),
                                 "x_resilient": np.array([2.0, 0.0, -1.0, 1.0])}})
    assert b.last.x_fused.dtype == float and b.last.x_resilient.dtype == float
    for row in inputs[3:]:
        rb, rc = b.step(*row), c.step(*row)
        np.testing.assert_array_equal(rb.x_fused, rc.x_fused)
        np.testing.assert_array_equal(rb.x_resilient, rc.x_resilient)


def test_prepare_before_the_first_step_changes_nothing(small_model):
    """prepare() called before any step (a service that starts by preparing step 0) gives step 0
    exactly as without it, the candidate filters included."""
    inputs = _run_inputs(small_model, 3, 1, bias=(0, 0), lose=0.0, skip=0.0)
    cfg = DefenderConfig(exclusion=ExclusionConfig(q=1))
    a, b = Defender(small_model, cfg), Defender(small_model, cfg)
    a.prepare(inputs[0][1], inputs[0][1])
    assert a._prepared_k is None and a._prepared == (inputs[0][1], inputs[0][1])
    for row in inputs[:2]:
        ra, rb = a.step(*row), b.step(*row)
        np.testing.assert_array_equal(ra.x_fused, rb.x_fused)
        np.testing.assert_array_equal(a.exclusion.x, b.exclusion.x)
        np.testing.assert_array_equal(a.exclusion.P, b.exclusion.P)


def test_prepared_steps_after_a_restore_keep_the_matched_tests_epoch_position(small_model):
    """Restored mid-epoch (the bank's own step count starts again) and prepared at once, a prepared
    step tells the bank which step it is for: with the matched test (anchored at the epoch start) the statistics of a
    defender that prepares equal those of one that does not, and its ledger gains too."""
    cfg = DefenderConfig(exclusion=ExclusionConfig(q=1, matched=True, glr_window=5))
    inputs = _run_inputs(small_model, 22, 4, bias=(0, 0), lose=0.0, skip=0.0)
    src = Defender(small_model, cfg)
    for row in inputs[:11]:
        src.step(*row)
    state = src.checkpoint()
    a, b = Defender(small_model, cfg), Defender(small_model, cfg)
    a.restore(state)
    b.restore(state)
    a.prepare(inputs[11][1], inputs[10][1])          # before the first step after the restore
    for i, row in enumerate(inputs[11:], start=11):
        ra, rb = a.step(*row), b.step(*row)
        np.testing.assert_array_equal(ra.x_fused, rb.x_fused)
        np.testing.assert_array_equal(a.exclusion.last_ratio, b.exclusion.last_ratio)
        np.testing.assert_array_equal(a.exclusion.last_matched, b.exclusion.last_matched)
        np.testing.assert_array_equal(a.ledger.gains, b.ledger.gains)
        if i + 1 < len(inputs):
            a.prepare(inputs[i + 1][1], row[1])



def test_safe_control_engages_strictly_above_the_radius(small_model):
    """With the radius set to exactly the rho of a resilient step, that step keeps the nominal input
    (rho > radius is required); with a radius just below, the policy acts. Each safe notice carries
    its step."""
    from mtd.control import lqr_gains

    inputs = _run_inputs(small_model, 20, 3, bias_sensor=0, bias=(4, 20), ramp=0.5, lose=0.0, skip=0.0)

    def run(radius):
        cfg = DefenderConfig(feedback=True, exclusion=ExclusionConfig(q=1, glr_window=10),
                             resilient=ResilientConfig(release=3, safe_policy="zero", safe_radius=radius))
        d = Defender(small_model, cfg)
        return [d.step(*row) for row in inputs]

    first = run(1e-9)
    k0 = next(r.k for r in first if r.safe == "zero")
    rho = first[k0].resilient_radius
    at = run(rho)[k0]
    L = lqr_gains(small_model)
    assert at.safe is None and at.resilient_radius == rho
    np.testing.assert_allclose(at.u, -L[inputs[k0][1]] @ at.x_resilient, rtol=1e-12)
    below = run(np.nextafter(rho, 0.0))[k0]
    assert below.safe == "zero" and not below.u.any()
    assert [(n.step, n.kind) for n in below.notices if n.kind.startswith("safe")] == [(k0, "safe_on")]


def test_a_restored_safe_policy_without_a_resilient_configuration_is_released(small_model):
    """A checkpoint that says the safe policy was acting, restored into a defender with feedback but no
    resilient estimate: the next step releases it (safe_off, policy None), once."""
    inputs = _run_inputs(small_model, 4, 1, bias=(0, 0), lose=0.0, skip=0.0)
    d = Defender(small_model, DefenderConfig(feedback=True))
    d.step(*inputs[0])
    state = d.checkpoint()
    state["resilient"]["safe"] = True
    e = Defender(small_model, DefenderConfig(feedback=True))
    e.restore(state)
    res = e.step(*inputs[1])
    assert [(n.step, n.kind, n.detail["policy"]) for n in res.notices] == [(1, "safe_off", None)]
    assert np.isnan(res.notices[0].detail["rho"]) and res.safe is None
    assert e.step(*inputs[2]).notices == []


@pytest.mark.parametrize("restored_at", [19, 20])
def test_a_restored_bank_counts_steps_from_the_run_not_from_its_restart(small_model, restored_at):
    """Restored mid-run (the first step after it complete, or incomplete: steps 20 and 21 lose a
    message): the bank is told each step's index
    (the matched test's epoch position), so its statistics equal a bank restarted by hand with the
    same prior and stepped with the run's step indices."""
    from mtd.exclusion import ExclusionBank

    ex = ExclusionConfig(q=1, matched=True, glr_window=5)
    cfg = DefenderConfig(exclusion=ex, resilient=None)
    inputs = _run_inputs(small_model, 30, 6, bias=(0, 0), lose=0.0, skip=0.0)
    src = Defender(small_model, cfg)
    for row in inputs[:restored_at]:
        src.step(*row)
    d = Defender(small_model, cfg)
    d.restore(src.checkpoint())
    twin = ExclusionBank(small_model, ex)
    twin.restart(src.last.x_fused, 100.0 * small_model.P0, 2 * small_model.epoch_length)
    compared = 0
    for k, mode, prev, u_prev, est, readings, updated in inputs[restored_at:]:
        d.step(k, mode, prev, u_prev, est, readings, updated)
        u = None if u_prev is None else np.asarray(u_prev, float)[None]
        if len(est) < small_model.m:
            twin.skip_step(mode, prev, u, k)
            continue
        twin.advance_covariance(mode, prev, k)
        twin.update_means(np.asarray(readings, float)[None], u)
        np.testing.assert_allclose(d.exclusion.last_matched, twin.last_matched, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(d.exclusion.x, twin.x, rtol=1e-12, atol=1e-12)
        compared += 1
    assert compared >= 6 and len(inputs[20][4]) < small_model.m and len(inputs[19][4]) == small_model.m


def test_two_sensors_identified_at_one_step_are_both_quarantined():
    """A ramp on sensors 1 and 4 of six (q = 2): the rule identifies both at the same step, and that
    step's events quarantine both, each stamped with that step."""
    from mtd.filters import ReducedFilter, reduce_all
    from mtd.plant import Plant

    model = _six_sensor_model()
    d = Defender(model, DefenderConfig(exclusion=ExclusionConfig(q=2, glr_window=5), resilient=None))
    filters = [ReducedFilter(rm) for rm in reduce_all(model)]
    plant = Plant(model, np.random.default_rng(0))
    events = []
    for k in range(14):
        mode, prev = (k // 4) % 2, ((k - 1) // 4) % 2 if k else None
        y = plant.read(mode)
        if k >= 3:
            y[[1, 4]] += 0.5 * (k - 2)
        est = {s: (e.zeta, e.z) for s, f in enumerate(filters) for e in [f.step(float(y[s]), mode, prev)]}
        res = d.step(k, mode, prev, None, est, y)
        assert all(e.step == k for e in res.events)
        events += [(k, e.sensor, e.reason, e.threshold) for e in res.events]
        plant.advance(mode, None)
    assert [e[1:] for e in events] == [(1, "exclusion", 22.0), (4, "exclusion", 22.0)]
    assert events[0][0] == events[1][0] and d.quarantine.quarantined.tolist() == [False, True, False, False, True, False]


@pytest.mark.parametrize("method, extra", [("centre", {"ball_iterations": 3}), ("likely", {}),
                                           ("lasso", {"lasso_level": 0.5}), ("median", {})])
def test_an_explanation_rejected_once_stays_out_while_the_estimate_is_on(method, extra):
    """Six sensors, q = 2, a ramp on sensor 1 and one outlier on sensor 5 (its reading only) while
    the resilient estimate is on: explanations rejected at the outlier's step are accepted again
    later, and stay out of the estimate until it goes off. At every step the published estimate and
    rho equal their definition (test_defender_invariants._resilient_reference), with the configured
    iterations of the ball and level of the lasso; each notice carries its step."""
    from mtd.filters import ReducedFilter, reduce_all
    from mtd.plant import Plant
    from test_defender_invariants import _resilient_reference

    model = _six_sensor_model()
    cfg = DefenderConfig(exclusion=ExclusionConfig(q=2, glr_window=5),
                         resilient=ResilientConfig(method=method, release=3, **extra))
    d = Defender(model, cfg)
    filters = [ReducedFilter(rm) for rm in reduce_all(model)]
    plant = Plant(model, np.random.default_rng(0))
    alive, on, narrower = None, False, 0
    for k in range(16):
        mode, prev = (k // 4) % 2, ((k - 1) // 4) % 2 if k else None
        y = plant.read(mode)
        if k >= 3:
            y[1] += 0.4 * (k - 2)
        est = {s: (e.zeta, e.z) for s, f in enumerate(filters) for e in [f.step(float(y[s]), mode, prev)]}
        readings = y.copy()
        if k == 9:
            readings[5] += 4.0
        pub = model.x0 if d.last is None else model.A[prev] @ d.last.x_resilient
        was_on = on
        res = d.step(k, mode, prev, None, est, readings)
        plant.advance(mode, None)
        on = res.resilient
        x, rho, _, alive_next, source, _X = _resilient_reference(d, res, alive, was_on, True, est, pub)
        alive = alive_next if (on or was_on) else None
        assert all(n.step == k for n in res.notices)
        if on:
            np.testing.assert_allclose(res.x_resilient, x, rtol=1e-10, atol=1e-10, err_msg=f"k={k}")
            assert res.resilient_radius == pytest.approx(rho, rel=1e-9) and res.resilient_source == source
            live = alive & d._accepted
            narrower += bool(live.any() and (live != d._accepted).any())
    assert narrower > 0


@pytest.mark.parametrize("method", ["centre", "likely"])
def test_no_explanation_left_publishes_the_prediction(small_model, method):
    """Two sensors quarantined at step 0 with q = 1: no candidate contains the quarantined set, the
    estimate is on from the first step and, with no explanation to build on, is the prediction of the
    last published estimate (x0 at step 0), with rho unknown."""
    from mtd.filters import ReducedFilter, reduce_all
    from mtd.plant import Plant

    cfg = DefenderConfig(exclusion=ExclusionConfig(q=1, glr_window=5), resilient=ResilientConfig(method=method))
    d = Defender(small_model, cfg)
    filters = [ReducedFilter(rm) for rm in reduce_all(small_model)]
    plant = Plant(small_model, np.random.default_rng(0))
    modes = [0, 0, 1, 1]
    x_pub = None
    for k, mode in enumerate(modes):
        prev = modes[k - 1] if k else None
        y = plant.read(mode)
        y[[1, 2]] += 1e3
        est = {s: (e.zeta, e.z) for s, f in enumerate(filters) for e in [f.step(float(y[s]), mode, prev)]}
        res = d.step(k, mode, prev, None, est, y)
        plant.advance(mode, None)
        assert res.quarantined == (1, 2) and res.n_accepted == 0 and res.resilient
        assert res.resilient_source == "prediction" and np.isnan(res.resilient_radius)
        want = small_model.x0 if x_pub is None else small_model.A[prev] @ x_pub
        np.testing.assert_allclose(res.x_resilient, want, rtol=1e-12, atol=1e-12)
        assert res.x_resilient.dtype == float
        x_pub = res.x_resilient
    assert [n.kind for n in d.last.notices] == []


def test_without_a_precision_tolerance_nothing_is_measured_or_withheld(small_model):
    """precision_tol None: margin 0 and precision never lost at every step, so the biased sensor is
    quarantined as without the guard."""
    inputs = _run_inputs(small_model, 12, 3)
    d = Defender(small_model, DefenderConfig(precision_tol=None))
    results = [d.step(*row) for row in inputs]
    assert all(r.precision_margin == 0.0 and r.precision_lost is False and r.notices == [] for r in results)
    assert d.quarantine.quarantined[1]


def test_no_previous_mode_means_the_current_one_at_any_step(small_model):
    """prev_mode None is read as "the same mode" (as the ledger and the centralized filter read it),
    also after step 0: the step equals the one given prev_mode = mode."""
    inputs = _run_inputs(small_model, 5, 2, bias=(0, 0), lose=0.0, skip=0.0)
    a, b = Defender(small_model, DefenderConfig()), Defender(small_model, DefenderConfig())
    for row in inputs[:3]:
        a.step(*row)
        b.step(*row)
    k, mode, _, u_prev, est, readings, updated = inputs[3]
    ra = a.step(k, mode, None, u_prev, est, readings, updated)
    rb = b.step(k, mode, mode, u_prev, est, readings, updated)
    np.testing.assert_array_equal(ra.x_fused, rb.x_fused)
    np.testing.assert_array_equal(ra.x_kf, rb.x_kf)


def test_an_old_checkpoint_without_the_published_estimate_predicts_from_the_fused_one(small_model):
    """A checkpoint from before the published estimate was kept: the published prediction (coasted
    on while the restored resilient estimate waits for the bank) is A x_fused + B u."""
    cfg = DefenderConfig(exclusion=ExclusionConfig(q=1))
    inputs = _run_inputs(small_model, 6, 2, bias=(0, 0), lose=0.0, skip=0.0)
    a = Defender(small_model, cfg)
    for row in inputs[:3]:
        a.step(*row)
    state = a.checkpoint()
    del state["last"]["x_resilient"]
    state["resilient"]["active"] = True
    b = Defender(small_model, cfg)
    b.restore(state)
    k, mode, prev, u_prev, est, readings, updated = inputs[3]
    est = {s: v for s, v in est.items() if s != 0}
    readings = readings.copy()
    readings[0] = np.nan
    res = b.step(k, mode, prev, u_prev, est, readings, updated)
    want = small_model.A[prev] @ a.last.x_fused + small_model.B[prev] @ u_prev
    assert res.resilient_source == "prediction"
    np.testing.assert_allclose(res.x_resilient, want, rtol=1e-12, atol=1e-12)


def test_precision_is_lost_strictly_above_the_tolerance(small_model):
    """A tolerance equal to a step's margin keeps precision at that step (margin > tol is lost); one
    just below loses it there, with a notice."""
    inputs = _run_inputs(small_model, 6, 2, bias=(0, 0), lose=0.0, skip=0.0)
    first = [Defender(small_model, DefenderConfig()).step(*inputs[0])][0]
    tol = first.precision_margin
    assert 0.0 < tol < 1e-10
    at = Defender(small_model, DefenderConfig(precision_tol=tol)).step(*inputs[0])
    assert at.precision_margin == tol and not at.precision_lost and at.notices == []
    below = Defender(small_model, DefenderConfig(precision_tol=float(np.nextafter(tol, 0.0)))).step(*inputs[0])
    assert below.precision_lost and [n.kind for n in below.notices] == ["precision_lost"]


def test_with_every_sensor_quarantined_no_margin_is_measured(small_model):
    """Every sensor quarantined: no reading enters a decision, the margin is 0 and the precision flag
    keeps its last value."""
    inputs = _run_inputs(small_model, 4, 2, bias=(0, 0), lose=0.0, skip=0.0)
    d = Defender(small_model, DefenderConfig())
    d.step(*inputs[0])
    for s in range(small_model.m):
        d.quarantine.quarantine(0, s, "operator")
    res = d.step(*inputs[1])
    assert res.precision_margin == 0.0 and res.precision_lost is False and res.used == ()
    d._precision_lost = True
    res = d.step(*inputs[2])
    assert res.precision_margin == 0.0 and res.precision_lost is True and res.notices == []


def test_chi2_quarantines_are_kept_beside_identification_by_exclusion(small_model):
    """With exclusion on, a step whose per-sensor detector quarantines has that event (reason chi2,
    the step's k, its statistic and threshold) in its events."""
    inputs = _run_inputs(small_model, 12, 3, bias=(6, 12), lose=0.0, skip=0.0)
    d = Defender(small_model, DefenderConfig(exclusion=ExclusionConfig(q=1), resilient=None))
    found = []
    for row in inputs:
        res = d.step(*row)
        for e in res.events:
            found.append((e.step, e.sensor, e.reason))
            if e.reason == "chi2":
                assert e.step == row[0] and e.statistic == res.stats[e.sensor] > e.threshold == res.thresholds[e.sensor]
    assert (6, 1, "chi2") in found


def test_restart_notices_carry_their_step(small_model):
    """exclusion_restart and central_restart notices are stamped with the step that says them."""
    inputs = _run_inputs(small_model, 5, 2, bias=(0, 0), lose=0.0, skip=0.0)
    d = Defender(small_model, DefenderConfig(exclusion=ExclusionConfig(q=1)))
    d.step(*inputs[0])
    d.step(*inputs[1])

    def failing(*a, **kw):
        raise np.linalg.LinAlgError("not positive definite")

    d.exclusion.advance_covariance = failing
    d.central.gain = failing
    res = d.step(*inputs[2])
    assert sorted((n.step, n.kind) for n in res.notices) == [(2, "central_restart"), (2, "exclusion_restart")]


def test_the_resilient_estimate_waits_while_precision_is_lost(small_model):
    """The step at which the estimate would go on (the true explanation's rejection is seen) has
    precision lost: it does not go on there, nor while precision stays lost; it goes on at the first
    step after, and the published estimate meanwhile is the fusion."""
    cfg = DefenderConfig(exclusion=ExclusionConfig(q=1, glr_window=10), resilient=ResilientConfig(release=3))
    inputs = _run_inputs(small_model, 20, 3, bias_sensor=0, bias=(4, 20), ramp=0.5, lose=0.0, skip=0.0)
    free = Defender(small_model, cfg)
    t = next(r.k for r in (free.step(*row) for row in inputs) if r.resilient)
    lost_steps = {t, t + 1}
    d = Defender(small_model, cfg)
    d._gate.horizon = 1
    d._precision = lambda k, *a: (0.0, k in lost_steps, np.zeros(small_model.m))
    res = [d.step(*row) for row in inputs]
    assert not any(r.resilient for r in res[:t + 2])
    assert all(np.array_equal(r.x_resilient, r.x_fused) for r in res[:t + 2])
    assert res[t + 2].resilient and [n.kind for n in res[t + 2].notices] == ["resilient_on"]


def test_a_widened_fusion_gain_is_the_gls_gain_at_exactly_that_eps(small_model):
    """The gain taken after widening eps is gls_gain at eps_rel x 1e3 or x 1e6 exactly (its
    weights depend on eps near the indefinite direction, to 1e-9 relative per 1e-6 of eps)."""
    from mtd.fusion import gls_gain

    d = Defender(small_model, DefenderConfig(eps_rel=1e-10))
    used = (0, 1, 2)
    idx, T_blocks, lost = d._layout(used)
    F = np.random.default_rng(1).standard_normal((len(idx), len(idx)))
    P = F @ F.T + np.eye(len(idx))
    w, V = np.linalg.eigh(P)
    for negative, scale in [(-1e-8, 1e3), (-1e-5, 1e6)]:
        Pi = V @ np.diag(np.r_[negative * w.max(), w[1:]]) @ V.T
        got = d._fusion_gain(Pi, used)
        want = gls_gain(T_blocks, Pi, eps_rel=1e-10 * scale, used=used, lost=lost)
        np.testing.assert_allclose(got.G, want.G, rtol=1e-13, atol=1e-13 * np.abs(want.G).max())
        np.testing.assert_allclose(got.P, want.P, rtol=1e-13, atol=1e-13 * np.abs(want.P).max())


def test_the_defender_fuses_in_the_coordinates_of_the_reduced_models_it_is_given(small_model):
    """Local filters on reduced models in rotated coordinates (T_o Q, Q orthogonal, the same observed
    subspaces): a defender given those reduced models fuses the same state estimate as one on the
    default coordinates with the default filters."""
    import dataclasses

    from mtd.filters import ReducedFilter, reduce_all, reduce_model
    from mtd.observability import subspaces
    from mtd.plant import Plant

    rng = np.random.default_rng(5)
    subs = subspaces(small_model.A, small_model.C)
    rotated = []
    for s, sub in enumerate(subs):
        Q, _ = np.linalg.qr(rng.standard_normal((sub.T_o.shape[1],) * 2))
        rotated.append(reduce_model(small_model, s, dataclasses.replace(sub, T_o=sub.T_o @ Q)))
    default = reduce_all(small_model)
    assert any(not np.allclose(a.T_o, b.T_o) for a, b in zip(rotated, default, strict=True))
    runs = []
    for reduced in (default, rotated):
        d = Defender(small_model, DefenderConfig(), reduced)
        filters = [ReducedFilter(rm) for rm in reduced]
        plant = Plant(small_model, np.random.default_rng(0))
        xs = []
        for k in range(6):
            mode, prev = k % 2, (k - 1) % 2 if k else None
            y = plant.read(mode)
            est = {s: (e.zeta, e.z) for s, f in enumerate(filters) for e in [f.step(float(y[s]), mode, prev)]}
            xs.append(d.step(k, mode, prev, None, est, y).x_fused)
            plant.advance(mode, None)
        runs.append(np.array(xs))
    np.testing.assert_allclose(runs[1], runs[0], rtol=1e-8, atol=1e-8)


def test_the_candidates_and_the_share_given_are_the_banks(small_model):
    """Candidate sets given (grid models: unions of trust units) are the bank's, in that order; two
    defenders given one share compute each step's candidate covariances once (the same object)."""
    from mtd.exclusion import CovarianceShare

    cands = [(), (2,), (0, 1)]
    d = Defender(small_model, DefenderConfig(exclusion=ExclusionConfig(q=2)), candidates=cands)
    assert d.exclusion.candidates == cands and d._cand_index == {(): 0, (2,): 1, (0, 1): 2}
    share = CovarianceShare()
    cfg = DefenderConfig(exclusion=ExclusionConfig(q=1))
    a, b = Defender(small_model, cfg, share=share), Defender(small_model, cfg, share=share)
    inputs = _run_inputs(small_model, 3, 1, bias=(0, 0), lose=0.0, skip=0.0)
    for row in inputs:
        a.step(*row)
        b.step(*row)
        assert a.exclusion.P is b.exclusion.P


def test_a_batch_gate_reads_flat_statistics_in_its_own_shape():
    """A (S, m) gate given flat (S m,) statistics, thresholds and alarms: the obeyed alarms come back
    flat, equal to the (S, m) call's row by row."""
    from mtd.resilient import PrecisionGate

    rng = np.random.default_rng(2)
    stats, thr = rng.uniform(0, 100, (2, 3)), np.full((2, 3), 25.0)
    alarms = stats > thr
    margins = np.array([[1e-4, 0.0, 3e-4], [0.0, 0.0, 0.0]])
    lost = np.array([True, False])
    flat_gate, gate = PrecisionGate((2, 3), 3, 4), PrecisionGate((2, 3), 3, 4)
    got, blind_flat = flat_gate.obey(0, lost, margins, alarms.ravel(), stats.ravel(), thr.ravel())
    want, blind = gate.obey(0, lost, margins, alarms, stats, thr)
    assert got.shape == (6,) and got.tolist() == want.ravel().tolist() and blind_flat.tolist() == blind.tolist()
    assert (alarms & ~want).any()


def test_a_checkpoint_without_resilient_state_restores_every_flag_off(small_model):
    """A checkpoint from before the resilient estimate (no "resilient" entry): estimate, safe policy
    and precision flags all off, every explanation alive (a boolean mask)."""
    cfg = DefenderConfig(exclusion=ExclusionConfig(q=1))
    d = Defender(small_model, cfg)
    state = d.checkpoint()
    del state["resilient"]
    e = Defender(small_model, cfg)
    e._res_active = e._safe_active = e._precision_lost = True
    e.restore(state)
    assert (e._res_active, e._res_clean, e._safe_active, e._precision_lost) == (False, 0, False, False)
    assert e._res_alive.dtype == bool and e._res_alive.all() and e._res_alive.shape == (e.exclusion.n_candidates,)
    assert e._gate.lost_at.dtype == np.int64 and int(e._gate.lost_at) == -1


def test_when_every_explanation_was_rejected_once_those_accepted_now_are_used(small_model):
    """A ramp on sensor 0 and one outlier in sensor 1's reading while the estimate is on: every
    explanation is rejected at some step, so none is accepted throughout; the estimate is then built
    on the explanations accepted at this step (here one), not left to the prediction."""
    cfg = DefenderConfig(exclusion=ExclusionConfig(q=1, glr_window=10), resilient=ResilientConfig(release=3))
    inputs = _run_inputs(small_model, 30, 3, bias_sensor=0, bias=(4, 30), ramp=0.5, lose=0.0, skip=0.0)
    inputs[14][5][1] += 8.0
    d = Defender(small_model, cfg)
    used_now = 0
    for row in inputs:
        res = d.step(*row)
        if res.resilient and d._accepted_fresh and not d._res_alive.any() and d._accepted.any():
            bank = d.exclusion
            c = int(np.flatnonzero(d._accepted & bank.full)[np.argmin(bank.last_ratio[0, d._accepted & bank.full])])
            np.testing.assert_array_equal(res.x_resilient, bank.x[c, :, 0])
            assert res.resilient_source == "likely"
            used_now += 1
    assert used_now >= 2


def test_a_restarted_centralized_baseline_uses_the_steps_mode_and_sensors(small_model):
    """The baseline restarted at a step where the mode changes and a message is lost: its first
    step is a fresh filter's on that step's mode and on the sensors that delivered."""
    inputs = _run_inputs(small_model, 12, 1, bias=(0, 0), lose=0.0, skip=0.0)
    t = next(k for k in range(1, 12) if inputs[k][1] != inputs[k][2])      # step 8 on this schedule
    d = Defender(small_model, DefenderConfig())
    for row in inputs[:t]:
        d.step(*row)

    def failing(*a, **kw):
        raise np.linalg.LinAlgError("not positive definite")

    d.central.gain = failing
    k, mode, prev, u_prev, est, readings, updated = inputs[t]
    est = {s: v for s, v in est.items() if s != 1}
    readings = readings.copy()
    readings[1] = np.nan
    res = d.step(k, mode, prev, u_prev, est, readings, updated)
    fresh = CentralKF(small_model).step(np.nan_to_num(readings), mode, prev, u_prev, used=np.array([0, 2]))
    np.testing.assert_allclose(res.x_kf, fresh.x, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(res.P_kf, fresh.P, rtol=1e-12, atol=1e-12)
    assert [n.kind for n in res.notices] == ["central_restart"] and res.used == (0, 2)


def test_the_per_sensor_window_counts_in_the_taint_horizon_with_exclusion_on(small_model):
    """With exclusion on, a per-sensor window longer than every exclusion window, the GLR window and
    the epoch is the horizon: its statistics remember a lost-precision step longest."""
    ex = ExclusionConfig(q=1, windows=(2,), glr_window=5)
    d = Defender(small_model, DefenderConfig(window=40, exclusion=ex))
    assert d._taint_horizon == 40 == d._gate.horizon
