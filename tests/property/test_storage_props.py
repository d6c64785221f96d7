"""Properties of the audit chain: exactly the rows an edit at rest touches are refused, no others."""

from __future__ import annotations

import hashlib

from hypothesis import given, settings
from hypothesis import strategies as st

from mtd.storage import GENESIS, audit_fields, row_mac, verify_chain

KEY = hashlib.sha256(b"property key").digest()

rows_st = st.lists(
    st.fixed_dictionaries({
        "step": st.integers(0, 10_000), "time": st.floats(0, 1e9, allow_nan=False),
        "sensor": st.one_of(st.none(), st.integers(0, 99)), "action": st.sampled_from(["quarantine", "alarm"]),
        "reason": st.sampled_from(["chi2", "central", "exclusion"]),
        "statistic": st.one_of(st.none(), st.floats(-1e6, 1e6, allow_nan=False)),
        "threshold": st.one_of(st.none(), st.floats(0, 1e3, allow_nan=False)), "detail": st.text(max_size=8),
    }), min_size=2, max_size=12)


def _chain(rows: list[dict[str, object]]) -> list[tuple[tuple[object, ...], bytes]]:
    out, prev = [], GENESIS
    for row in rows:
        fields = audit_fields(row)
        prev = row_mac(KEY, prev, fields)
        out.append((fields, prev))
    return out


@settings(max_examples=60, deadline=None)
@given(rows_st, st.data())
def test_an_untouched_chain_verifies_and_a_changed_row_alone_is_refused(rows, data):
    stored = _chain(rows)
    assert not verify_chain(KEY, stored).problems
    i = data.draw(st.integers(0, len(stored) - 1))
    fields, mac = stored[i]
    changed = (fields[0] + 1, *fields[1:])                  # the step, moved by one
    edited = stored[:i] + [(changed, mac)] + stored[i + 1:]
    scan = verify_chain(KEY, edited)
    assert [p.index for p in scan.problems] == [i]
    assert len(scan.rows) == len(rows) - 1


@settings(max_examples=60, deadline=None)
@given(rows_st, st.data())
def test_a_removed_row_breaks_the_next_one_only_and_swapped_rows_break_three(rows, data):
    stored = _chain(rows)
    n = len(stored)
    i = data.draw(st.integers(0, n - 2))
    removed = stored[:i] + stored[i + 1:]
    assert [p.index for p in verify_chain(KEY, removed).problems] == [i]     # the row now at i
    swapped = stored[:i] + [stored[i + 1], stored[i]] + stored[i + 2:]
    expected = [j for j in (i, i + 1, i + 2) if j < n]
    assert [p.index for p in verify_chain(KEY, swapped).problems] == expected
