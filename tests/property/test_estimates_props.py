"""The sensor host's estimates body (mtd/wire/estimates.py): round trip, fixed size, strict parsing."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mtd import wire
from mtd.nodes.protocol import SkipRanges
from mtd.seal import SealKey, open_sealed, seal
from mtd.wire.estimates import SKIP_BYTES, SKIP_HORIZON, HostLayout, estimates_body, parse_estimates

KEY = SealKey(bytes(range(32)), bytes(range(32, 64)))


@st.composite
def host_steps(draw):
    """A host layout, a step k, and for a subset of its sensors an estimate with a skip history
    built by SkipRanges exactly as the sensor node builds it."""
    n = draw(st.integers(1, 6))
    ids = tuple(sorted(draw(st.sets(st.integers(0, 40), min_size=n, max_size=n))))
    dims = tuple(draw(st.lists(st.integers(1, 4), min_size=n, max_size=n)))
    k = draw(st.integers(0, 3 * SKIP_HORIZON))
    entries = {}
    for s, dim in zip(ids, dims, strict=True):
        if not draw(st.booleans()):
            continue
        skips = SkipRanges()
        for j in sorted(draw(st.sets(st.integers(0, k), max_size=30))):
            skips.add(j)
        if draw(st.booleans()) and k > SKIP_HORIZON:   # a long stretch reaching back beyond the window
            lo = draw(st.integers(0, k - SKIP_HORIZON - 1))
            skips = SkipRanges([[lo, k - SKIP_HORIZON + draw(st.integers(0, 3))]])
        updated = k not in skips
        zeta = np.array(draw(st.lists(st.floats(-1e6, 1e6), min_size=dim, max_size=dim)))
        entries[s] = {"zeta": zeta, "z": draw(st.floats(-50, 50)) if updated else 0.0,
                      "y": draw(st.floats(-50, 50)) if updated else 0.0, "updated": updated,
                      "since": draw(st.sampled_from([0, 0, k])), "skipped": skips.report(k, SKIP_HORIZON)}
    return HostLayout(ids, dims), k, entries


@settings(max_examples=200, deadline=None)
@given(host_steps())
def test_round_trip_through_seal_and_parse(case):
    """Every present entry comes back exactly (zeta, z, y, updated, since and the skip ranges that
    SkipRanges.report gave: ends within the horizon, the first start unclipped); no one else."""
    layout, k, entries = case
    body = estimates_body(layout, k, entries)
    env = open_sealed(seal(wire.Envelope("estimate", "sensor-h", 1, k, 0, body), KEY), {"sensor-h": KEY},
                      expect_type="estimate", shapes=layout.shapes())
    got, refused = parse_estimates(env.body, k, layout)
    assert refused == []
    assert [e.sensor for e in got] == [s for s in layout.ids if s in entries]
    for e in got:
        want = entries[e.sensor]
        np.testing.assert_array_equal(e.zeta, want["zeta"])
        assert (e.z, e.y, e.updated, e.since) == (want["z"], want["y"], want["updated"], want["since"])
        assert e.skipped == [tuple(r) for r in want["skipped"]]


@settings(max_examples=100, deadline=None)
@given(host_steps(), host_steps())
def test_the_sealed_size_depends_on_the_host_only(a, b):
    """Two messages of one host, whatever their numbers, skips and present entries, have equal sizes."""
    layout, k, entries = a
    _, _k2, other = b
    # the other draw's entries re-cast onto this layout (same sensors, this layout's dimensions)
    other = {s: {**e, "zeta": np.resize(e["zeta"], dim), "skipped": [r for r in e["skipped"] if r[1] <= k]}
             for (s, dim), e in zip(zip(layout.ids, layout.dims, strict=True), other.values(), strict=False)}
    sizes = {len(seal(wire.Envelope("estimate", "sensor-h", 2**40, kk, kk // 30, estimates_body(layout, kk, ee)), KEY))
             for kk, ee in ((k, entries), (k, other), (k, {}))}
    assert len(sizes) == 1


def _layout():
    return HostLayout((3, 7), (2, 1))


def _body(k=600, **change):
    e = {"z": 0.5, "y": 1.0, "updated": True, "since": 0, "skipped": []}
    body = estimates_body(_layout(), k, {3: {**e, "zeta": np.array([1.0, 2.0])}, 7: {**e, "zeta": np.array([3.0])}})
    body.update(change)
    return body


def test_entries_for_sensors_the_host_does_not_own_are_refused_the_rest_stands():
    """An entry naming a sensor outside the layout, or one already named, is returned as refused."""
    got, refused = parse_estimates(_body(ids=np.array([9, 7])), 600, _layout())
    assert [e.sensor for e in got] == [7] and refused == [(9, "not_owned")]
    got, refused = parse_estimates(_body(ids=np.array([7, 7]), zeta=np.array([[1.0, 0.0], [3.0, 0.0]])), 600, _layout())
    assert [e.sensor for e in got] == [7] and refused == [(7, "repeated")]


@pytest.mark.parametrize(("change", "reason", "match"), [
    ({"ids": np.array([3.0, 7.0])}, "field", "'ids' must be an array of <i8"),
    ({"present": np.array([1, 1], dtype=np.uint8)}, "field", "'present' must be an array of \\|b1"),
    ({"zeta": np.zeros((2, 3))}, "shape", "'zeta': expected shape \\(2, 2\\)"),
    ({"zeta": np.array([[1.0, 2.0], [3.0, 0.5]])}, "field", "sensor 7: zeta is padded with non-zeros"),
    ({"since": np.array([-1, 0])}, "field", "since must be >= 0"),
    ({"skip_from": np.array([4, -1])}, "field", "skip_from 4 without skipped steps"),
    ({"extra": 1}, "field", "estimates body fields"),
])
def test_a_defective_body_is_refused_whole(change, reason, match):
    """Wrong types, shapes, padding, since or skip report: the whole message is refused with a reason."""
    with pytest.raises(wire.WireError, match=match) as info:
        parse_estimates(_body(**change), 600, _layout())
    assert info.value.reason == reason


def test_skip_reports_that_contradict_themselves_are_refused():
    """A first range start after its bits, a start before the window for a range that does not reach
    its start, bits past step k, or steps before 0: refused."""
    bits = np.zeros((2, SKIP_BYTES), dtype=np.uint8)
    bits[0, 50] = 1                                     # step 600 - 512 + 400 = 488
    for skip_from in (489, 10):
        with pytest.raises(wire.WireError, match="does not start the first range"):
            parse_estimates(_body(skipped=bits, skip_from=np.array([skip_from, -1])), 600, _layout())
    assert parse_estimates(_body(skipped=bits, skip_from=np.array([488, -1])), 600, _layout())[0][0].skipped == \
        [(488, 488)]
    past = np.zeros((2, SKIP_BYTES), dtype=np.uint8)
    past[0, -1] = 0x80                                  # bit 519 > H
    with pytest.raises(wire.WireError, match="bits past step k"):
        parse_estimates(_body(skipped=past, skip_from=np.array([0, -1])), 600, _layout())
    early = np.zeros((2, SKIP_BYTES), dtype=np.uint8)
    early[0, 0] = 1                                     # step k - 512 < 0 at k = 100
    with pytest.raises(wire.WireError, match="before 0"):
        parse_estimates(_body(k=100, skipped=early, skip_from=np.array([0, -1])), 100, _layout())


def test_the_builder_refuses_what_the_host_cannot_send():
    """An entry for a sensor outside the layout or a zeta of the wrong length is a caller's bug."""
    with pytest.raises(ValueError, match="not one of the host's"):
        estimates_body(_layout(), 0, {4: {"zeta": np.zeros(1), "z": 0.0, "y": 0.0, "updated": True, "since": 0}})
    with pytest.raises(ValueError, match="expected \\(1,\\)"):
        estimates_body(_layout(), 0, {7: {"zeta": np.zeros(2), "z": 0.0, "y": 0.0, "updated": True, "since": 0}})
