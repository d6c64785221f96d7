"""Unit tests of the recovery pieces the fault suite relies on (no processes): ledger journal replay,
checkpoint files, skip ranges, the audit log's exactly-once rule."""

from __future__ import annotations

import sqlite3

import numpy as np
import pytest

from mtd.filters import CrossCovarianceLedger, reduce_all
from mtd.model import paper_model
from services import checkpoint
from services.checkpoint import SkipRanges
from mtd.journal import LedgerJournal
from services.recording import AuditLog

pytestmark = pytest.mark.faults

KEY = bytes(range(32))


@pytest.fixture(scope="module")
def model():
    return paper_model(0)


def _run(ledger, steps, masks, journal=None):
    for k, mask in zip(range(steps), masks, strict=True):
        mode, prev = k // 30 % 7, (k - 1) // 30 % 7 if k else None
        if journal is not None:
            journal.replay()
            journal.record(k, mode, prev, mask)
        ledger.step(mode, prev, mask)


def test_replay_after_correction_equals_a_ledger_that_knew_all_along(model):
    """Correcting a wrong 'updated' guess for steps long past gives the ledger of a run told the truth."""
    reduced = reduce_all(model)
    steps, m = 75, model.m
    truth = [np.ones(m, bool) for _ in range(steps)]
    for k in range(40, 70):
        truth[k][3] = False                  # sensor 3 skipped 40..69 (an outage)
    guessed = [np.ones(m, bool) for _ in range(steps)]
    ref = CrossCovarianceLedger(model, reduced)
    _run(ref, steps, truth)
    led = CrossCovarianceLedger(model, reduced)
    journal = LedgerJournal(led, m, horizon=128, snapshot_every=16)
    _run(led, steps, guessed, journal)
    assert not np.allclose(led.P, ref.P)
    for k in range(40, 70):
        assert journal.correct(k, 3, False) == "changed"
    assert journal.correct(40, 3, False) == "same"
    assert journal.replay() > 0
    np.testing.assert_allclose(led.P, ref.P, rtol=0, atol=1e-12)


def test_correction_older_than_the_horizon_is_reported(model):
    """A step that fell out of the journal cannot be corrected: 'too_old', and a future step is 'future'."""
    led = CrossCovarianceLedger(model, reduce_all(model))
    journal = LedgerJournal(led, model.m, horizon=32, snapshot_every=8)
    _run(led, 100, [np.ones(model.m, bool)] * 100, journal)
    assert journal.correct(10, 0, False) == "too_old"
    assert journal.correct(500, 0, False) == "future"
    assert journal.oldest is not None and journal.oldest >= 100 - 32 - 8


def test_journal_state_round_trips_through_a_checkpoint_file(model, tmp_path):
    """A journal restored from a checkpoint file replays a later correction like the original."""
    reduced = reduce_all(model)
    led = CrossCovarianceLedger(model, reduced)
    journal = LedgerJournal(led, model.m, horizon=64, snapshot_every=16)
    _run(led, 90, [np.ones(model.m, bool)] * 90, journal)
    checkpoint.save(tmp_path / "c.ckpt", {"journal": journal.state(), "ledger": led.state()}, KEY)
    state = checkpoint.load(tmp_path / "c.ckpt", KEY)
    led2 = CrossCovarianceLedger(model, reduced)
    journal2 = LedgerJournal(led2, model.m, horizon=64, snapshot_every=16)
    journal2.restore(state["journal"], state["ledger"])
    np.testing.assert_array_equal(led2.P, led.P)
    for j in (80, 81):
        journal.correct(j, 2, False)
        journal2.correct(j, 2, False)
    journal.replay()
    journal2.replay()
    np.testing.assert_array_equal(led2.P, led.P)


def test_checkpoint_save_is_atomic_and_exact(tmp_path):
    """Arrays come back bit for bit; the tmp file never remains; a missing file reads as None."""
    path = tmp_path / "x.ckpt"
    assert checkpoint.load(path, KEY) is None
    a = np.random.default_rng(0).normal(size=(4, 3))
    checkpoint.save(path, {"a": a, "n": None, "l": [1, 2.5], "b": np.array([True, False])}, KEY)
    got = checkpoint.load(path, KEY)
    np.testing.assert_array_equal(got["a"], a)
    assert got["n"] is None and got["l"] == [1, 2.5] and got["b"].dtype == bool
    assert not (tmp_path / "x.ckpt.tmp").exists()
    path.write_bytes(b"\xc1garbage")
    with pytest.raises(checkpoint.CheckpointError, match="not a checkpoint"):
        checkpoint.load(path, KEY)


def test_skip_ranges_merge_and_report_unclipped():
    """Consecutive skips merge into one range; a report keeps a long range's true start."""
    r = SkipRanges()
    for k in [3, 4, 5, 9, 700, 701]:
        r.add(k)
    assert r.ranges == [[3, 5], [9, 9], [700, 701]]
    assert r.report(702, 512) == [[700, 701]]
    r2 = SkipRanges()
    for k in range(10, 800):
        r2.add(k)
    assert r2.report(801, 512) == [[10, 799]]
    assert 500 in r2 and 5 not in r2


def test_audit_log_keeps_each_event_once(tmp_path):
    """Appending the same (step, sensor, action, reason) twice writes one row; rows stay append-only."""
    db = tmp_path / "audit.sqlite"
    log = AuditLog(db)
    assert log.append(step=5, sensor=7, action="quarantine", reason="chi2", statistic=50.0, threshold=41.6)
    assert not log.append(step=5, sensor=7, action="quarantine", reason="chi2", statistic=50.0, threshold=41.6)
    assert log.append(step=5, sensor=None, action="alarm", reason="central")
    assert not log.append(step=5, sensor=None, action="alarm", reason="central")
    log.close()
    with sqlite3.connect(db) as conn:
        assert conn.execute("SELECT COUNT(*) FROM audit").fetchone()[0] == 2
        with pytest.raises(sqlite3.DatabaseError, match="append-only"):
            conn.execute("DELETE FROM audit")
