"""mtd.memo.Memo: inside ``with memo:`` the filters' data-independent parts and opened messages are
looked up, and every number must be what the computation gives outside it, bit for bit; a message
that does not open under the receiver's keys is refused as ever."""

import numpy as np
import pytest

from mtd.attacks import Attacker, make_policy
from mtd.control import lqr_gains
from mtd.defender import Defender, DefenderConfig
from mtd.filters import CrossCovarianceLedger, ReducedFilter, central_gain, local_gain, reduce_all
from mtd.fusion import gls_gain, lost_subspace
from mtd.memo import Memo, active, array_key
from mtd import seal
from mtd.plant import Plant
from mtd.schedule import Schedule
from mtd.seal import SealKey
from mtd.wire import Envelope, WireError
from tests.unit.defender_run import local_estimates, step_fields


def _run(model, reduced, seed, T=120):
    """A defender and the sensors' filters under a guessing attacker, lost readings and messages and
    an operator readmission: every step's results (fields, decisions, local estimates)."""
    rng = np.random.default_rng(seed)
    modes = Schedule(b"m" * 16, model.n_modes, model.epoch_length, model.n).modes(T)
    plant = Plant(model, np.random.default_rng(seed))
    att = Attacker(make_policy("guess", model, (5, 6, 7, 8, 9), rng=np.random.default_rng(seed + 10)))
    filters = [ReducedFilter(rm) for rm in reduced]
    d = Defender(model, DefenderConfig(feedback=True), reduced)
    u, out = None, []
    for k, mode in enumerate(modes):
        mode, prev = int(mode), (int(modes[k - 1]) if k else None)
        y = plant.read(mode)
        y[5:] = att.tamper(k, y[5:])
        updated, est = local_estimates(filters, y, mode, prev, u, rng)
        if k == 80:
            d.readmit(k, 6)
        res = d.step(k, mode, prev, u, est, y, updated=updated)
        out.append((step_fields(res), (res.used, res.quarantined, res.degraded, res.central_alarm),
                    [(e.sensor, e.action, e.reason) for e in res.events], [v[0] for v in est.values()]))
        if k + 1 < T:
            d.prepare(int(modes[k + 1]), mode)
        plant.advance(mode, res.u)
        u = res.u
    assert d.quarantine.quarantined[5:].any(), "the scenario must quarantine (fused sets change)"
    return out


def _assert_same(a, b):
    assert len(a) == len(b)
    for (fa, da, ea, za), (fb, db, eb, zb) in zip(a, b, strict=True):
        for x, y in zip(fa, fb, strict=True):
            assert np.array_equal(x, y, equal_nan=True)
            assert x.tobytes() == y.tobytes()
        assert da == db and ea == eb
        assert all(np.asarray(x).tobytes() == np.asarray(y).tobytes() for x, y in zip(za, zb, strict=True))


def test_a_run_inside_the_memo_equals_the_run_outside_bit_for_bit(paper):
    """Fusion, the centralized baseline, detectors and the sensors' filters give the same bytes with
    and without the memo; a second identical run inside it computes (almost) nothing again."""
    reduced = reduce_all(paper)
    plain = _run(paper, reduced, 0)
    memo = Memo()
    with memo:
        first = _run(paper, reduced, 0)
        misses = memo.misses
        second = _run(paper, reduced, 0)
    _assert_same(plain, first)
    _assert_same(plain, second)
    assert misses > 0
    assert memo.misses == misses, "the second run found every data-independent part in the memo"
    assert memo.hits > misses


def test_a_different_run_shares_only_what_is_equal(paper):
    """Another seed (other losses, so other masks) inside a warm memo still equals its run outside."""
    reduced = reduce_all(paper)
    memo = Memo()
    with memo:
        _run(paper, reduced, 0)
        before = memo.misses
        other = _run(paper, reduced, 1)
    _assert_same(_run(paper, reduced, 1), other)
    assert memo.misses > before


def test_the_ledger_in_both_forms_equals_its_run_outside(paper):
    """The dense and the block form are different arithmetic: each is memoized apart and equals
    itself outside the memo."""
    reduced = reduce_all(paper)
    rng = np.random.default_rng(3)
    steps = [(int(rng.integers(paper.n_modes)), int(rng.integers(paper.n_modes)), rng.random(paper.m) > 0.2)
             for _ in range(30)]

    def run(form):
        led = CrossCovarianceLedger(paper, reduced)
        led.DENSE_MAX = np.inf if form == "dense" else -1
        return [(led.step(mode, prev, mask).copy(), led.gains.copy()) for mode, prev, mask in steps]

    with Memo() as memo:
        inside = {form: run(form) for form in ("dense", "blocks")}
    assert memo.hits == 0      # the forms never share an entry
    for form in ("dense", "blocks"):
        for (P, g), (Q, h) in zip(run(form), inside[form], strict=True):
            assert P.tobytes() == Q.tobytes() and g.tobytes() == h.tobytes()


def test_a_restored_copy_of_a_covariance_hits_and_results_are_read_only(paper):
    """Keys are covariance bytes, not identities: a checkpoint's copy finds the entry. The shared
    arrays are read-only, the caller's own arrays (covariance, sensor set, lost subspace) are not."""
    reduced = reduce_all(paper)
    with Memo() as memo:
        a = CrossCovarianceLedger(paper, reduced)
        a.step(0)
        b = CrossCovarianceLedger(paper, reduced)
        b.restore(a.state())
        a.step(1, 0)
        b.step(1, 0)
        assert memo.hits == 1 and a.P is b.P
        assert not a.P.flags.writeable and not a.gains.flags.writeable
        Pc = np.array(central_gain(paper, None, 0).P)
        used = np.array([0, 1, 2])
        g = central_gain(paper, Pc, 1, 0, used)
        assert g.base is Pc and Pc.flags.writeable and used.flags.writeable
        assert not g.K.flags.writeable and not g.P.flags.writeable
        blocks = [reduced[s].T_o for s in (0, 1)]
        lost = lost_subspace(blocks, paper.n)
        idx = np.concatenate([np.arange(a.slices[s].start, a.slices[s].stop) for s in (0, 1)])
        fg = gls_gain(blocks, a.P[np.ix_(idx, idx)], used=(0, 1), lost=lost)
        assert fg.degraded and lost.flags.writeable and not fg.G.flags.writeable
        with pytest.raises(ValueError, match="read-only"):
            a.P[0, 0] = 1.0


def test_gains_inside_equal_gains_outside_for_every_function(paper):
    """central_gain, local_gain, gls_gain and lqr_gains: equal bytes in and out of the memo, on
    covariances of a real run, every sensor set size, the prior (P None), and one covariance and mode
    reached from two previous modes."""
    reduced = reduce_all(paper)
    led = CrossCovarianceLedger(paper, reduced)
    Ps = [None]
    for k in range(12):
        Ps.append(led.step(k % paper.n_modes, (k - 1) % paper.n_modes if k else None).copy())
    rng = np.random.default_rng(0)
    cases = []
    for P in Ps:
        used = np.sort(rng.choice(paper.m, size=int(rng.integers(0, paper.m + 1)), replace=False))
        mode, prev = int(rng.integers(paper.n_modes)), int(rng.integers(paper.n_modes))
        # the same covariance and mode after another mode: another gain
        cases += [(P, used, mode, prev, False), (P, used, mode, (prev + 1) % paper.n_modes, True)]

    def compute():
        out = []
        central_P = None
        for P, used, mode, prev, advance in cases:
            g = central_gain(paper, central_P, mode, prev, used)
            central_P = g.P if advance else central_P
            out += [g.P_pred, g.P] + ([g.K, g.L] if used.size else [])
            for rm in reduced[:4]:
                lg = local_gain(rm, None if P is None else P[led.slices[rm.sensor], led.slices[rm.sensor]], mode, prev)
                out += [lg.K, lg.P, lg.P_pred, np.array([lg.S])]
            if P is not None and used.size:
                idx = np.concatenate([np.arange(led.slices[s].start, led.slices[s].stop) for s in used])
                fg = gls_gain([reduced[s].T_o for s in used], P[np.ix_(idx, idx)], used=tuple(int(s) for s in used))
                out += [fg.G, fg.P] + ([fg.H] if fg.H is not None else [])
        out.append(lqr_gains(paper))
        return out

    outside = compute()
    with Memo() as memo:
        inside = compute()
        again = compute()
    assert memo.misses > 0 and memo.hits >= memo.misses
    for a, b, c in zip(outside, inside, again, strict=True):
        assert np.asarray(a).tobytes() == np.asarray(b).tobytes() == np.asarray(c).tobytes()


def test_outside_a_block_nothing_is_looked_up_and_blocks_nest():
    """The default is no memo; ``with`` sets it for its block only, and blocks nest."""
    assert active() is None
    outer, inner = Memo(), Memo()
    with outer:
        assert active() is outer
        with inner:
            assert active() is inner
        assert active() is outer
    assert active() is None


def test_least_recently_used_entries_go_first():
    """Past max_entries the entry used longest ago is dropped; a hit makes an entry recent."""
    memo = Memo(max_entries=2)
    calls = []

    def make(v):
        def compute():
            calls.append(v)
            return np.array([v])
        return compute

    memo.get("a", make(1))
    memo.get("b", make(2))
    memo.get("a", make(1))          # hit: "a" is now the most recent
    memo.get("c", make(3))          # drops "b"
    assert len(memo) == 2
    memo.get("a", make(1))
    memo.get("b", make(2))          # computed again
    assert calls == [1, 2, 3, 2]
    assert (memo.hits, memo.misses) == (2, 4)


def test_a_failing_computation_is_not_stored():
    memo = Memo()

    def fails():
        raise np.linalg.LinAlgError("not positive definite")

    for _ in range(2):
        with pytest.raises(np.linalg.LinAlgError):
            memo.get("k", fails)
    assert len(memo) == 0 and memo.misses == 2


def test_array_keys_tell_shape_dtype_and_bytes_apart():
    a = np.arange(4.0)
    assert array_key(a) == array_key(a.copy())
    assert array_key(a) != array_key(a.reshape(2, 2))
    assert array_key(a) != array_key(a.view(np.int64))
    assert array_key(None) is None


def test_bad_size_is_refused():
    with pytest.raises(ValueError, match="max_entries"):
        Memo(max_entries=0)


def test_fusion_gains_of_other_bases_on_one_covariance_are_not_confused(paper):
    """The key holds the T blocks by value: the same covariance and sensor set with other bases
    (here the negated ones, G changes sign) is another entry."""
    reduced = reduce_all(paper)
    led = CrossCovarianceLedger(paper, reduced)
    P = led.step(0)
    idx = np.concatenate([np.arange(led.slices[s].start, led.slices[s].stop) for s in (0, 1, 2)])
    blocks = [reduced[s].T_o for s in (0, 1, 2)]
    bases = [blocks, [-T for T in blocks]]
    outside = [gls_gain(b, P[np.ix_(idx, idx)], used=(0, 1, 2)).G for b in bases]
    with Memo():
        inside = [gls_gain(b, P[np.ix_(idx, idx)], used=(0, 1, 2)).G for b in bases]
    assert not np.array_equal(outside[0], outside[1])
    for a, b in zip(outside, inside, strict=True):
        assert a.tobytes() == b.tobytes()


KEY = SealKey(bytes(range(32)), b"\xa5" * 32)
OTHER = SealKey(bytes(range(32)), b"\x5a" * 32)   # same MAC key, another AEAD key


def _payload(step=40):
    return seal.seal(Envelope("input", "plant", 7, step, 4, {"has_u": True, "u": np.arange(3.0)}), KEY)


def test_a_message_opened_again_with_the_same_key_bytes_is_looked_up():
    """Another receiver's key object with the same bytes finds the message opened before; the body is
    the one opening it outside the memo gives."""
    payload = _payload()
    outside = seal.open_sealed(payload, {"plant": KEY}, expect_type="input", shapes={"u": (3,)})
    with Memo() as memo:
        a = seal.open_sealed(payload, {"plant": KEY}, expect_type="input", shapes={"u": (3,)})
        b = seal.open_sealed(payload, {"plant": SealKey(KEY.mac, KEY.aead)}, expect_type="input", shapes={"u": (3,)})
    assert (memo.hits, memo.misses) == (1, 1) and a is b
    assert (a.type, a.source, a.seq, a.step, a.epoch) == (outside.type, outside.source, outside.seq, outside.step,
                                                         outside.epoch)
    assert a.body["has_u"] is outside.body["has_u"] and a.body["u"].tobytes() == outside.body["u"].tobytes()
    assert not a.body["u"].flags.writeable


def test_forged_bytes_and_other_keys_are_refused_inside_the_memo_too():
    """A copy with one flipped byte, a receiver holding another AEAD key, a wrong expected type and a
    wrong shape all raise, every time, after the genuine message was opened; nothing is stored."""
    payload = _payload()
    forged = bytearray(payload)
    forged[-40] ^= 1
    with Memo() as memo:
        seal.open_sealed(payload, {"plant": KEY}, expect_type="input")
        for _ in range(2):
            with pytest.raises(WireError, match="tag|decrypt"):
                seal.open_sealed(bytes(forged), {"plant": KEY}, expect_type="input")
            with pytest.raises(WireError, match="does not open"):
                seal.open_sealed(payload, {"plant": OTHER}, expect_type="input")
            with pytest.raises(WireError, match="expected type"):
                seal.open_sealed(payload, {"plant": KEY}, expect_type="reading")
            with pytest.raises(WireError) as info:
                seal.open_sealed(payload, {"plant": KEY}, expect_type="input", shapes={"u": (4,)})
            assert info.value.reason == "shape"
    assert len(memo) == 1 and memo.hits == 0


def test_keys_given_as_a_function_are_not_looked_up():
    """A callable keyring cannot be named by value: such opens are computed every time."""
    payload = _payload()
    with Memo() as memo:
        for _ in range(2):
            assert seal.open_sealed(payload, {"plant": KEY}.get, expect_type="input").step == 40
    assert len(memo) == 0 and memo.hits == 0


def test_an_estimates_body_is_parsed_once_per_object_step_and_layout():
    """The same body object (one opened message, shared) is parsed once; another object with equal
    content, another step and a body that fails are computed (the failure every time), and each
    caller gets its own lists with the entries parsing outside the memo gives."""
    from mtd.wire.estimates import HostLayout, estimates_body, parse_estimates
    layout = HostLayout((0, 1), (2, 3))
    est = {0: {"zeta": np.array([1.0, 2.0]), "z": 0.5, "y": 1.5, "updated": True, "since": 0, "skipped": []},
           1: {"zeta": np.array([3.0, 4.0, 5.0]), "z": -0.5, "y": 2.5, "updated": False, "since": 0, "skipped": []}}
    body = estimates_body(layout, 9, est)
    bad = {**body, "z": body["z"][:1]}
    outside = parse_estimates(body, 9, layout)
    with Memo() as memo:
        a = parse_estimates(body, 9, layout)
        b = parse_estimates(body, 9, layout)
        parse_estimates(dict(body), 9, layout)
        parse_estimates(body, 10, layout)
        for _ in range(2):
            with pytest.raises(WireError):
                parse_estimates(bad, 9, layout)
    assert (memo.hits, memo.misses) == (1, 5)

    def plain(parsed):
        entries, refused = parsed
        return [(e.sensor, e.zeta.tobytes(), e.z, e.y, e.updated, e.since, e.skipped) for e in entries], refused

    assert plain(a) == plain(b) == plain(outside) and len(a[0]) == 2
    assert a[0] is not b[0] and a[1] is not b[1]
