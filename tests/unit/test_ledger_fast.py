"""The cross-covariance ledger (dense and block forms) against a frozen copy of the original dense step.

``DenseLedger`` below is the original O(S^3) implementation, copied here so that it stays an
independent reference whatever happens to ``mtd.filters``. Both forms of ``CrossCovarianceLedger`` are
checked against it (the form is forced per instance through ``DENSE_MAX``), over many steps with random
modes and random ``updated`` masks, plus the invariants: exact symmetry, positive semi-definiteness,
diagonal blocks and gains equal to those of the independent ``ReducedFilter`` of each sensor.
"""

import numpy as np
import pytest

from mtd.filters import CrossCovarianceLedger, ReducedFilter, reduce_all, warmup_spread
from mtd.model import Model, paper_model

RTOL = 1e-12


# --- the frozen reference -------------------------------------------------------------------------

def _joseph(P_pred, K, C, R):
    IKC = np.eye(P_pred.shape[0]) - K @ C
    P = IKC @ P_pred @ IKC.T + K @ R @ K.T
    return 0.5 * (P + P.T)


class DenseLedger:
    """Frozen copy of the original ``CrossCovarianceLedger`` (dense stacked recursion)."""

    def __init__(self, model, reduced):
        self.model = model
        self.reduced = reduced
        self.dims = np.array([rm.dim for rm in reduced])
        self.offsets = np.concatenate([[0], np.cumsum(self.dims)])
        self.slices = [slice(int(self.offsets[i]), int(self.offsets[i + 1])) for i in range(len(reduced))]
        self.T = np.hstack([rm.T_o for rm in reduced])
        self.Qbar = self.T.T @ model.Q @ self.T
        self.Abar = np.zeros((model.n_modes, self.T.shape[1], self.T.shape[1]))
        self.Cbar = np.zeros((model.n_modes, len(reduced), self.T.shape[1]))
        for s, rm in enumerate(reduced):
            self.Abar[:, self.slices[s], self.slices[s]] = rm.A
            self.Cbar[:, s, self.slices[s]] = rm.c
        self.P = None
        self.gains = None

    @property
    def size(self):
        return int(self.T.shape[1])

    def prior(self):
        return self.T.T @ self.model.P0 @ self.T

    def step(self, mode, prev_mode=None, updated=None):
        if self.P is None:
            P_pred = self.prior()
        else:
            A = self.Abar[prev_mode if prev_mode is not None else mode]
            P_pred = A @ self.P @ A.T + self.Qbar
        m = len(self.reduced)
        upd = np.ones(m, dtype=bool) if updated is None else np.asarray(updated, dtype=bool)
        C = self.Cbar[mode]
        Kbar = np.zeros((self.size, m))
        for s in range(m):
            if upd[s]:
                sl = self.slices[s]
                c = C[s, sl]
                Pss = P_pred[sl, sl]
                Kbar[sl, s] = Pss @ c / (c @ Pss @ c + self.model.R[s, s])
        self.P = _joseph(P_pred, Kbar, C, self.model.R)
        self.gains = Kbar.sum(axis=1)
        return self.P


# --- models ---------------------------------------------------------------------------------------

def _random_block_model(rng, n_modes=3):
    """Random block upper triangular dynamics; each sensor reads a random subset of the blocks (maybe
    none: a blind sensor, r_s = 0), so the reduced dimensions are irregular (no period)."""
    sizes = rng.integers(1, 4, rng.integers(2, 5))
    n = int(sizes.sum())
    edges = np.concatenate([[0], np.cumsum(sizes)])
    m = int(rng.integers(4, 10))
    A = np.zeros((n_modes, n, n))
    for j in range(n_modes):
        for i in range(len(sizes)):
            for k in range(i, len(sizes)):
                blk = rng.uniform(-1, 1, (sizes[i], sizes[k]))
                A[j, edges[i]:edges[i + 1], edges[k]:edges[k + 1]] = blk * (0.6 if i == k else 0.4)
    C = np.zeros((n_modes, m, n))
    for s in range(m):
        read = rng.random(len(sizes)) < 0.5
        if s == 0:
            read[:] = True
        if s == 1:
            read[:] = False
        for i in np.flatnonzero(read):
            C[:, s, edges[i]:edges[i + 1]] = rng.uniform(0.2, 1.0, (n_modes, sizes[i]))
    U = rng.uniform(0, 1, (n, n))
    V = rng.uniform(0, 1, (m, m))
    return Model(A=A, C=C, Q=U @ U.T + 0.1 * np.eye(n), R=V @ V.T + 0.1 * np.eye(m),
                 x0=rng.standard_normal(n), P0=np.eye(n), epoch_length=4)


def _permuted(model, rng):
    """The same model with its sensors in a random order: the block sizes lose their period."""
    perm = rng.permutation(model.m)
    return Model(A=model.A, C=model.C[:, perm], Q=model.Q, R=model.R[np.ix_(perm, perm)], x0=model.x0,
                 P0=model.P0, epoch_length=model.epoch_length, B=model.B)


def _with_blind_sensors(model, every=5, which=4):
    """Sensor ``which`` of every group reads nothing (r_s = 0): a periodic layout with an empty class."""
    C = model.C.copy()
    C[:, which::every] = 0.0
    return Model(A=model.A, C=C, Q=model.Q, R=model.R, x0=model.x0, P0=model.P0,
                 epoch_length=model.epoch_length, B=model.B)


_CACHE: dict = {}


def _model(name):
    if name not in _CACHE:
        if name == "paper":
            model = paper_model(0)
        elif name == "paper20":
            model = paper_model(0, sensor_groups=4)
        elif name == "paper100":
            model = paper_model(0, sensor_groups=20)
        elif name == "paper20-permuted":
            model = _permuted(paper_model(0, sensor_groups=4), np.random.default_rng(7))
        elif name == "paper20-blind":
            model = _with_blind_sensors(paper_model(0, sensor_groups=4))
        elif name.startswith("rand-"):
            model = _random_block_model(np.random.default_rng(int(name[5:])))
        else:
            raise KeyError(name)
        _CACHE[name] = (model, reduce_all(model))
    return _CACHE[name]


def _ledger(model, reduced, form):
    led = CrossCovarianceLedger(model, reduced)
    if form == "dense":
        led.DENSE_MAX = np.inf
    elif form == "blocks":
        led.DENSE_MAX = -1
    return led


def _schedule(model, steps, seed):
    """Random modes, random prev_mode (sometimes None after k = 0) and random ``updated`` masks."""
    rng = np.random.default_rng(seed)
    modes = rng.integers(0, model.n_modes, steps)
    out = []
    for k in range(steps):
        prev = None if k == 0 or rng.random() < 0.05 else int(modes[k - 1])
        u = rng.random()
        if u < 0.15:
            mask = None
        elif u < 0.2:
            mask = np.zeros(model.m, dtype=bool)
        elif u < 0.3:
            mask = np.ones(model.m, dtype=bool)
        else:
            mask = rng.random(model.m) < rng.uniform(0.3, 0.95)
        out.append((int(modes[k]), prev, mask))
    return out


def _assert_close(P, P_ref):
    np.testing.assert_allclose(P, P_ref, rtol=RTOL, atol=RTOL * np.abs(P_ref).max())


# --- agreement with the reference -----------------------------------------------------------------

def _seed(name, form):
    return sum(map(ord, name + form))


CASES = [("paper", "auto", 200), ("paper", "dense", 120), ("paper", "blocks", 200),
         ("paper20", "auto", 120), ("paper20", "dense", 60),
         ("paper100", "auto", 40),
         ("paper20-permuted", "blocks", 80), ("paper20-blind", "blocks", 80), ("paper20-blind", "dense", 40)]
CASES += [(f"rand-{seed}", form, 150) for seed in range(6) for form in ("dense", "blocks")]


@pytest.mark.parametrize("name,form,steps", CASES)
def test_ledger_matches_frozen_dense_reference(name, form, steps):
    """P_k and the stacked gains agree with the original dense recursion to 1e-12 (relative to the
    largest entry), at every step, with random modes and update masks; P_k is exactly symmetric."""
    model, reduced = _model(name)
    led, ref = _ledger(model, reduced, form), DenseLedger(model, reduced)
    for mode, prev, mask in _schedule(model, steps, seed=_seed(name, form)):
        P = led.step(mode, prev, mask)
        P_ref = ref.step(mode, prev, mask)
        assert P is led.P and P.shape == (led.size, led.size)
        _assert_close(P, P_ref)
        assert np.array_equal(P, P.T)
        np.testing.assert_allclose(led.gains, ref.gains, rtol=RTOL,
                                   atol=RTOL * max(np.abs(ref.gains).max(), 1e-300))
        if mask is not None:
            for s in np.flatnonzero(~np.asarray(mask)):
                assert np.all(led.gains[led.slices[s]] == 0.0)


def test_block_and_dense_forms_agree_with_each_other():
    model, reduced = _model("paper20")
    a, b = _ledger(model, reduced, "dense"), _ledger(model, reduced, "blocks")
    for mode, prev, mask in _schedule(model, 80, seed=3):
        _assert_close(b.step(mode, prev, mask), a.step(mode, prev, mask))


def test_default_form_is_chosen_by_size():
    """Below DENSE_MAX the dense form runs, above it the block form (bench/ledger.py measures both)."""
    for name, blocks in (("paper", False), ("paper20", True)):
        model, reduced = _model(name)
        led = CrossCovarianceLedger(model, reduced)
        led.step(0)
        assert (led._blocks is not None) == blocks


# --- invariants -----------------------------------------------------------------------------------

@pytest.mark.parametrize("name,form,steps", [("paper", "auto", 120), ("paper", "blocks", 60),
                                             ("paper100", "auto", 30), ("paper20-permuted", "blocks", 40),
                                             ("rand-1", "blocks", 60), ("rand-2", "dense", 60)])
def test_ledger_invariants_against_local_filters(name, form, steps):
    """Diagonal blocks and gains equal each sensor's own reduced filter (predict-only when it did not
    update), P_k is exactly symmetric and positive semi-definite."""
    model, reduced = _model(name)
    led = _ledger(model, reduced, form)
    filters = [ReducedFilter(rm) for rm in reduced]
    rng = np.random.default_rng(11)
    for k, (mode, prev, mask) in enumerate(_schedule(model, steps, seed=5)):
        P = led.step(mode, prev, mask)
        upd = np.ones(model.m, bool) if mask is None else mask
        scale = np.abs(P).max()
        for s, f in enumerate(filters):
            if upd[s]:
                est = f.step(float(rng.standard_normal()), mode, prev)
                gain = est.gain
            else:
                f.skip(mode, prev)
                gain = np.zeros(reduced[s].dim)
            np.testing.assert_allclose(led.block(s, s), f.P, rtol=1e-10, atol=1e-12 * scale)
            np.testing.assert_allclose(led.gains[led.slices[s]], gain, rtol=1e-10, atol=1e-13)
        assert np.array_equal(P, P.T)
        if k % 10 == 0 or k == steps - 1:
            eig = np.linalg.eigvalsh(P)
            assert eig.min() >= -1e-12 * max(eig.max(), 1.0)


# --- public behaviour -----------------------------------------------------------------------------

@pytest.mark.parametrize("form", ["dense", "blocks"])
def test_public_attributes_are_unchanged(form):
    model, reduced = _model("paper20")
    led, ref = _ledger(model, reduced, form), DenseLedger(model, reduced)
    assert led.size == ref.size == int(sum(rm.dim for rm in reduced))
    np.testing.assert_array_equal(led.dims, ref.dims)
    np.testing.assert_array_equal(led.offsets, ref.offsets)
    assert led.slices == ref.slices
    for attr in ("T", "Qbar", "Abar", "Cbar"):
        np.testing.assert_array_equal(getattr(led, attr), getattr(ref, attr))
    np.testing.assert_array_equal(led.prior(), ref.prior())
    assert led.P is None and led.gains is None
    led.step(2)
    ref.step(2)
    for s1, s2 in ((0, 0), (1, 7), (19, 3)):
        np.testing.assert_allclose(led.block(s1, s2), ref.P[ref.slices[s1], ref.slices[s2]],
                                   rtol=RTOL, atol=RTOL * np.abs(ref.P).max())


@pytest.mark.parametrize("name,form", [("paper", "auto"), ("paper20", "auto"),
                                       ("paper20-permuted", "blocks")])
def test_state_restore_resumes_bit_for_bit(name, form):
    model, reduced = _model(name)
    sched = _schedule(model, 30, seed=9)
    a = _ledger(model, reduced, form)
    snap = None
    for k, (mode, prev, mask) in enumerate(sched):
        if k == 12:
            snap = a.state()
        a.step(mode, prev, mask)
    b = _ledger(model, reduced, form)
    b.restore(snap)
    assert b.gains is None
    for mode, prev, mask in sched[12:]:
        b.step(mode, prev, mask)
    np.testing.assert_array_equal(b.P, a.P)
    np.testing.assert_array_equal(b.gains, a.gains)
    c = _ledger(model, reduced, form)
    c.restore({"P": None})
    np.testing.assert_array_equal(c.step(*sched[0]), _ledger(model, reduced, form).step(*sched[0]))


@pytest.mark.parametrize("form", ["dense", "blocks"])
def test_outputs_are_fresh_and_a_put_back_posterior_replays_identically(form):
    """Each step returns a new array and leaves earlier ones untouched; putting an earlier posterior
    back (as ``Defender`` does after a look-ahead step) and stepping again gives the same result."""
    model, reduced = _model("paper20")
    led = _ledger(model, reduced, form)
    sched = _schedule(model, 6, seed=1)
    outs = []
    for mode, prev, mask in sched[:4]:
        outs.append((led.step(mode, prev, mask), led.gains))
    copies = [(P.copy(), g.copy()) for P, g in outs]
    assert len({id(P) for P, _ in outs}) == len(outs)
    saved = (led.P, led.gains)
    first = led.step(*sched[4])
    g_first = led.gains.copy()
    led.P, led.gains = saved
    again = led.step(*sched[4])
    assert again is not first
    np.testing.assert_array_equal(again, first)
    np.testing.assert_array_equal(led.gains, g_first)
    led.P = outs[0][0]                          # an older posterior, no longer among the latest ones
    older = led.step(*sched[1])
    np.testing.assert_array_equal(older, outs[1][0])
    for (P, g), (Pc, gc) in zip(outs, copies, strict=True):
        np.testing.assert_array_equal(P, Pc)
        np.testing.assert_array_equal(g, gc)


@pytest.mark.parametrize("form", ["dense", "blocks"])
def test_update_mask_semantics(form):
    """updated=None is all sensors; an all-False mask is the prediction alone (every K_s = 0)."""
    model, reduced = _model("paper20")
    a, b = _ledger(model, reduced, form), _ledger(model, reduced, form)
    np.testing.assert_array_equal(a.step(1, None, None), b.step(1, None, np.ones(model.m, bool)))
    np.testing.assert_array_equal(a.step(3, 1, None), b.step(3, 1, np.ones(model.m, bool)))
    P_prev = a.P
    P = a.step(4, 3, np.zeros(model.m, bool))
    assert np.all(a.gains == 0.0)
    A = a.Abar[3]
    P_pred = A @ P_prev @ A.T + a.Qbar
    _assert_close(P, 0.5 * (P_pred + P_pred.T))


@pytest.mark.parametrize("form", ["dense", "blocks"])
def test_restored_asymmetric_covariance_is_handled_like_the_reference(form):
    """A restored P that is not symmetric: same result as the reference (which symmetrizes at the end)."""
    model, reduced = _model("paper20")
    rng = np.random.default_rng(4)
    base = DenseLedger(model, reduced)
    for mode, prev, mask in _schedule(model, 5, seed=2):
        base.step(mode, prev, mask)
    W = rng.standard_normal(base.P.shape)
    P_bad = base.P + 1e-3 * np.abs(base.P).max() * (W - W.T)
    led, ref = _ledger(model, reduced, form), DenseLedger(model, reduced)
    led.restore({"P": P_bad})
    ref.P = P_bad.copy()
    for mode, prev, mask in _schedule(model, 10, seed=8):
        _assert_close(led.step(mode, prev, mask), ref.step(mode, prev, mask))
        np.testing.assert_allclose(led.gains, ref.gains, rtol=RTOL, atol=RTOL * np.abs(ref.gains).max())


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("form", ["dense", "blocks"])
def test_sys432_models_match_reference(make_structured_model, seed, form):
    """The conftest's sys432-style random models (3 sensors, full R, one sensor misses a block)."""
    model = make_structured_model(np.random.default_rng(seed))
    reduced = reduce_all(model)
    led, ref = _ledger(model, reduced, form), DenseLedger(model, reduced)
    for mode, prev, mask in _schedule(model, 100, seed=seed):
        _assert_close(led.step(mode, prev, mask), ref.step(mode, prev, mask))
        assert np.array_equal(led.P, led.P.T)


def test_a_ledger_warmed_up_from_the_prior_forgets_its_start_and_says_how_far_it_may_be(paper):
    """A fusion joining a run at step k0 rebuilds the ledger over the steps before it from the prior
    (mtd.nodes.fusion._join). Against the exact recursion from step 0: after 256 steps it agrees to
    1e-12 and warmup_spread says so; after 10 it is far off, and warmup_spread is large too (it is
    the distance to a run of half the length, so it does not understate an unconverged one here)."""
    reduced = reduce_all(paper)
    rng = np.random.default_rng(5)
    N, k0 = paper.epoch_length, 600
    modes = rng.integers(0, paper.n_modes, k0 // N + 1).repeat(N)[:k0]
    exact = CrossCovarianceLedger(paper, reduced)
    for k in range(k0):
        exact.step(int(modes[k]), int(modes[k - 1]) if k else None)
    for warm, close in ((256, True), (10, False)):
        steps = [(int(modes[j]), int(modes[j - 1]) if j > k0 - warm else None) for j in range(k0 - warm, k0)]
        led = CrossCovarianceLedger(paper, reduced)
        for mode, prev in steps:
            led.step(mode, prev)
        err = np.abs(led.P - exact.P).max() / np.abs(exact.P).max()
        spread = warmup_spread(paper, reduced, steps, led.P)
        if close:
            assert err < 1e-12 and spread < 1e-9
        else:
            assert err > 1e-3 and spread > 1e-3


def test_reset_blocks_are_forgotten_within_the_hold_out(paper):
    """A sensor's blocks reset at step 300 (its filter restarted: own block the prior's, cross blocks
    0) and the ledger run on: after fusion's hold-out of 256 steps (mtd.nodes.fusion RESYNC_WARMUP) it
    agrees with the ledger that was never reset to 1e-12 (measured: 1e-16 from 50 steps on), so
    whatever the true cross-covariances were, the blocks are right again; 10 steps after the reset
    they are still off (1.8e-4). The reset leaves the other sensors' blocks alone and the stacked
    covariance positive semi-definite."""
    reduced = reduce_all(paper)
    rng = np.random.default_rng(9)
    N = paper.epoch_length
    modes = rng.integers(0, paper.n_modes, 600 // N + 1).repeat(N)[:600]
    kept, reset = CrossCovarianceLedger(paper, reduced), CrossCovarianceLedger(paper, reduced)
    s = 3
    for k in range(600):
        if k == 300:
            before = reset.P.copy()
            reset.reset_blocks([s])
            others = [i for i in range(paper.m) if i != s]
            idx = np.concatenate([np.arange(reset.offsets[i], reset.offsets[i + 1]) for i in others])
            assert np.array_equal(reset.P[np.ix_(idx, idx)], before[np.ix_(idx, idx)])
            assert np.linalg.eigvalsh(reset.P).min() >= -1e-9 * np.abs(reset.P).max()
        for led in (kept, reset):
            led.step(int(modes[k]), int(modes[k - 1]) if k else None)
        if k == 309:
            assert np.abs(reset.P - kept.P).max() / np.abs(kept.P).max() > 1e-6   # 1.8e-4 measured
    assert np.abs(reset.P - kept.P).max() / np.abs(kept.P).max() < 1e-12
