"""The planned inputs that fusion sends with each control, and what the plant does with them.

mtd.control.input_plan against a closed form, a noiseless loop and a delayed noisy loop; the control
body on the wire (constant size, refused when malformed); the plant node applying a plan while no
newer control arrives.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from mtd import wire
from mtd.control import input_plan, lqr_gains
from mtd.dst.run import ROOT, small_model
from mtd.keys import default_nodes, node_keys
from mtd.model import Model, paper_model
from mtd.nodes.actions import Message, Record
from mtd.nodes.protocol import MAX_PLAN, Keychain, Topics, control_body, parse_control
from mtd.seal import open_sealed, seal, seal_switch

TOPICS = Topics("plan-test")


@pytest.fixture(scope="module")
def paper() -> Model:
    return paper_model(0)


def _modes(rng: np.random.Generator, model: Model, n: int) -> list[int]:
    return [int(j) for j in rng.integers(0, model.n_modes, n)]


def test_the_plan_equals_the_closed_loop_transition_products(paper):
    """u_{k+i|k} = -L(j_{k+i}) Phi_i (A(j_k) x_hat + B(j_k) u), Phi_i the product of the closed-loop
    matrices A - B L of the modes in between: the same numbers as the step-by-step recursion."""
    rng = np.random.default_rng(1)
    L = lqr_gains(paper)
    for _ in range(5):
        modes = _modes(rng, paper, 13)
        x_hat, u = rng.standard_normal(paper.n), rng.standard_normal(paper.p)
        plan = input_plan(paper, L, x_hat, u, modes)
        assert plan.shape == (12, paper.p)
        x1 = paper.A[modes[0]] @ x_hat + paper.B[modes[0]] @ u
        Phi = np.eye(paper.n)
        for i in range(1, 13):
            expected = -L[modes[i]] @ Phi @ x1
            np.testing.assert_allclose(plan[i - 1], expected, rtol=1e-10, atol=1e-12 * np.abs(expected).max())
            j = modes[i]
            Phi = (paper.A[j] - paper.B[j] @ L[j]) @ Phi


def test_without_noise_the_plan_is_the_feedback_the_plant_would_have_got(paper):
    """With an exact estimate and no noise, applying u_k then the plan gives the same inputs and states
    as fresh feedback at every step: the plan only replaces the messages, not the law."""
    rng = np.random.default_rng(2)
    L = lqr_gains(paper)
    modes = _modes(rng, paper, 21)
    x = rng.standard_normal(paper.n) * 10
    u0 = -L[modes[0]] @ x
    plan = input_plan(paper, L, x, u0, modes)
    xs, u = x.copy(), u0
    for i in range(1, 21):
        xs = paper.A[modes[i - 1]] @ xs + paper.B[modes[i - 1]] @ u
        u = -L[modes[i]] @ xs                       # the feedback a fresh control would carry
        np.testing.assert_allclose(plan[i - 1], u, rtol=1e-9, atol=1e-9 * max(1.0, np.abs(u).max()))


def test_a_delayed_loop_with_a_plan_is_the_nominal_loop_plus_open_loop_noise(paper):
    """The plant hears from fusion every 20th step only (fusion stalled), with exact estimates then.
    With the plan, the state is exactly the nominal closed loop started at the last control plus the
    noise since, propagated open loop (linearity: the plan does not react to that noise); holding the
    last input instead (the behaviour before plans) runs the loop on an input computed for another
    state and diverges. Same noise for both."""
    L = lqr_gains(paper)
    rng = np.random.default_rng(3)
    modes = np.repeat(rng.integers(0, paper.n_modes, 20), paper.epoch_length)
    steps, gap = len(modes), 20
    noise = rng.multivariate_normal(np.zeros(paper.n), paper.Q, steps)
    peak = {}
    for policy in ("plan", "hold"):
        x = np.zeros(paper.n)
        u, plan, j = np.zeros(paper.p), None, 0
        x_nom = e = np.zeros(paper.n)
        worst = 0.0
        for k in range(steps - 1):
            if k % gap == 0:                  # a control reaches the plant: x_hat_k = x_k
                j, u = k, -L[modes[k]] @ x
                plan = input_plan(paper, L, x, u, list(modes[k:k + gap + 1]))
                x_nom, e = x.copy(), np.zeros(paper.n)
            elif policy == "plan":
                assert plan is not None
                u = plan[k - j - 1]
                np.testing.assert_allclose(x, x_nom + e, rtol=1e-9, atol=1e-9 * max(1.0, np.abs(x).max()))
            a = modes[k]
            u_nom = -L[a] @ x_nom if k % gap else u
            x_nom = paper.A[a] @ x_nom + paper.B[a] @ u_nom       # the nominal loop from the last control
            e = paper.A[a] @ e + noise[k]                          # the noise since, open loop
            x = paper.A[a] @ x + paper.B[a] @ u + noise[k]
            worst = max(worst, float(np.linalg.norm(x)))
        peak[policy] = worst
    assert peak["hold"] > 1e6 * peak["plan"], peak


def test_input_plan_needs_an_input_matrix_and_the_current_mode(paper):
    L = lqr_gains(paper)
    no_b = Model(A=paper.A, C=paper.C, Q=paper.Q, R=paper.R, x0=paper.x0, P0=paper.P0,
                 epoch_length=paper.epoch_length)
    with pytest.raises(ValueError, match="no input matrix B"):
        input_plan(no_b, L, np.zeros(paper.n), np.zeros(paper.p), [0, 1])
    with pytest.raises(ValueError, match="at least the current"):
        input_plan(paper, L, np.zeros(paper.n), np.zeros(paper.p), [])
    assert input_plan(paper, L, np.zeros(paper.n), np.zeros(paper.p), [3]).shape == (0, paper.p)


# --- the control body on the wire -------------------------------------------------------------------

@pytest.fixture(scope="module")
def keys():
    model = small_model()
    nodes = default_nodes(model.m)
    return model, {n: Keychain(node_keys(ROOT, n, nodes)) for n in nodes}


def _sealed(keys, step: int, body: dict) -> bytes:
    return seal(wire.Envelope("control", "fusion", 50 + step, step, 0, body), keys["fusion"].key("control", "write"))


def test_every_control_of_a_run_has_the_same_size_however_much_is_planned(keys):
    """plan always has H rows (plan_n says how many are real): the sealed size does not tell how far
    fusion knows the schedule, nor whether the safe policy acts. Round trip through seal/open."""
    model, ks = keys
    H, p = 8, model.p
    rng = np.random.default_rng(4)
    u = rng.standard_normal(p)
    sizes = set()
    for n in range(H + 1):
        plan = rng.standard_normal((n, p))
        payload = _sealed(ks, 3, control_body(u, p, plan if n else None, H))
        sizes.add(len(payload))
        env = open_sealed(payload, ks["plant"].ring("control", "fusion"), expect_type="control")
        got_u, got_plan = parse_control(env.body, p)
        np.testing.assert_array_equal(got_u, u)
        if n:
            np.testing.assert_array_equal(got_plan, plan)
        else:
            assert got_plan is None
    assert len(sizes) == 1, sizes
    # no input (feedback off): nothing planned, whatever is passed
    assert parse_control(control_body(None, p, rng.standard_normal((3, p)), H), p) == (None, None)
    # a sender without plans (horizon 0) is read as before
    u2, plan2 = parse_control(control_body(u, p), p)
    assert plan2 is None and np.array_equal(u2, u)


@pytest.mark.parametrize("change, match", [
    (lambda b: b.update(plan_n=9), "plan_n <= H"),
    (lambda b: b.update(plan_n=-1), "plan_n <= H"),
    (lambda b: b.update(plan_n=True), "plan_n must be an int"),
    (lambda b: b.update(plan_n=2.0), "plan_n must be an int"),
    (lambda b: b.update(plan=np.zeros((8, 3))), "plan must be"),
    (lambda b: b.update(plan=np.zeros(8)), "plan must be"),
    (lambda b: b.update(plan=np.zeros((MAX_PLAN + 1, 4)), plan_n=1), "plan must be"),
])
def test_a_malformed_plan_is_refused(change, match):
    p = 4
    body = control_body(np.ones(p), p, np.ones((8, p)), 8)
    change(body)
    with pytest.raises(wire.WireError, match=match):
        parse_control(body, p)


def test_control_body_refuses_a_horizon_past_the_limit():
    with pytest.raises(ValueError, match="at most"):
        control_body(np.ones(2), 2, np.ones((1, 2)), MAX_PLAN + 1)


# --- the plant node --------------------------------------------------------------------------------

def test_a_realtime_plant_applies_the_plan_of_its_newest_control_then_holds(keys):
    """Controls reach the plant for steps 0, 1 and 7 only, each with a 3-step plan. Steps 2-4 apply
    the plan of step 1's control (u_source "plan", age 1-3), steps 5 and 6 hold its last row (the plan
    ran out), step 7 applies its own control. A control that arrives late (for step 8, at step 9)
    gives step 9 its plan's first row, not its own input."""
    from mtd.nodes.plant import PlantNode, PlantSettings
    from mtd.plant import Plant

    model, ks = keys
    p = model.p
    node = PlantNode(model, Plant(model, np.random.default_rng(0)), ks["plant"], TOPICS,
                     PlantSettings(lockstep=False, rate=10.0), itertools.count(1).__next__)
    for e in range(2):
        node.on_message(Message("switch", TOPICS.switch,
                                seal_switch(epoch=e, mode=e % model.n_modes, start_step=e * model.epoch_length,
                                            epoch_length=model.epoch_length,
                                            key=ks["scheduler"].key("switch", "write"))), 0.0)

    def u_of(step: int) -> np.ndarray:
        return np.full(p, float(step))

    def plan_of(step: int) -> np.ndarray:
        return np.array([np.full(p, step + 0.1 * (i + 1)) for i in range(3)])

    arrives = {0: [0], 1: [1], 7: [7], 9: [8]}   # plant step -> controls delivered just before it
    records, t = [], 0.0
    for k in range(10):
        for j in arrives.get(k, []):
            node.on_message(Message("control", TOPICS.control, _sealed(ks, j, control_body(u_of(j), p, plan_of(j), 3))), t)
        out = node.due(t) + node.due(t + 0.1)
        records += [a.fields for a in out if isinstance(a, Record) and "k" in a.fields]
        t += 0.1
    by_k = {r["k"]: r for r in records}
    expect = {0: (0.0, "fused", 0), 1: (1.0, "fused", 0), 2: (1.1, "plan", 1), 3: (1.2, "plan", 2),
              4: (1.3, "plan", 3), 5: (1.3, "held", 4), 6: (1.3, "held", 5), 7: (7.0, "fused", 0),
              8: (7.1, "plan", 1), 9: (8.1, "plan", 1)}
    for k, (value, source, age) in expect.items():
        r = by_k[k]
        np.testing.assert_allclose(r["u"], np.full(p, value), err_msg=f"step {k}")
        assert (r["u_source"], r["u_age"]) == (source, age), (k, r["u_source"], r["u_age"])


# --- the fusion node -------------------------------------------------------------------------------

@pytest.mark.parametrize("epochs_known, planned", [((0, 1), 10), ((0,), 7)])
def test_realtime_fusion_sends_the_plan_as_far_as_it_knows_the_schedule(epochs_known, planned):
    """Step 0's control carries plan rows equal to input_plan on the published estimate and the modes
    of steps 0..H; with only epoch 0 known (8 steps) it plans 7 steps and pads the rest with zeros."""
    from mtd.filters import reduce_all
    from mtd.nodes.fusion import FusionNode, FusionSettings
    from mtd.defender import DefenderConfig
    from tests.unit.test_nodes import TOPICS as TOPICS_OF_NODES, _deliver_step0, _switch

    model = small_model()
    nodes = default_nodes(model.m)
    ks = {n: Keychain(node_keys(ROOT, n, nodes)) for n in nodes}
    setup = (model, reduce_all(model), ks)
    topics = TOPICS_OF_NODES       # the deployment the helpers of test_nodes seal for
    settings = FusionSettings(defender=DefenderConfig(feedback=True), lockstep=False, plan_steps=10)
    node = FusionNode(model, setup[1], ks["fusion"], topics, settings, itertools.count(1).__next__)
    mode_of = {0: 1, 1: 0}
    for e in epochs_known:
        node.on_message(Message("switch", topics.switch, _switch(ks, model, e, mode_of[e])), 0.0)
    _deliver_step0(node, setup)
    out = node.due(0.05)
    control = [a for a in out if getattr(a, "key", None) == topics.control]
    assert len(control) == 1
    env = open_sealed(control[0].payload, ks["plant"].ring("control", "fusion"), expect_type="control")
    assert env.body["plan"].shape == (10, model.p) and env.body["plan_n"] == planned
    _, plan = parse_control(env.body, model.p)
    res = node.defender.last
    modes = [mode_of[j // model.epoch_length] for j in range(planned + 1)]
    expected = input_plan(model, node.defender.L, res.x_resilient, res.u, modes)
    np.testing.assert_allclose(plan, expected, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(env.body["plan"][planned:], 0.0)
