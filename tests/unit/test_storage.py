"""Files at rest: sealed checkpoints, chained audit rows, the sync policy, on the virtual and the real disk."""

from __future__ import annotations

import hashlib
import hmac
import logging
import os
import sqlite3

import msgpack
import numpy as np
import pytest

from mtd.dst.disk import PowerCut, VirtualDisk
from mtd.keys import default_nodes, node_keys, storage_key
from mtd.storage import (
    GENESIS,
    AuditFile,
    CheckpointError,
    CheckpointStore,
    Store,
    audit_fields,
    durable_replace,
    open_checkpoint,
    seal_checkpoint,
    verify_chain,
)
from services.checkpoint import FileDisk
from services.recording import AuditLog, verify_audit

KEY = hashlib.sha256(b"storage key of the tests").digest()
ROOT = bytes(range(32))


def _row(k: int, sensor: int | None = 1, action: str = "alarm") -> dict[str, object]:
    return {"step": k, "sensor": sensor, "action": action, "reason": "chi2", "statistic": 50.0 + k,
            "threshold": 41.66, "detail": ""}


def _state(seed: int) -> dict[str, object]:
    rng = np.random.default_rng(seed)
    return {"next_k": seed, "P": rng.normal(size=(3, 3)), "mask": np.array([True, False]), "none": None}


# ---- checkpoint codec


def test_a_sealed_checkpoint_comes_back_bit_for_bit_with_its_audit_head():
    """seal -> open returns the same arrays (bit for bit) and the audit head it was written with."""
    from mtd.storage import AuditHead
    state = _state(3)
    loaded = open_checkpoint(KEY, seal_checkpoint(KEY, state, AuditHead(7, b"\x01" * 32)))
    got, head = loaded.state, loaded.audit
    np.testing.assert_array_equal(got["P"], state["P"])
    assert got["P"].dtype == np.float64 and got["mask"].dtype == bool and got["none"] is None
    assert head == AuditHead(7, b"\x01" * 32)


def test_every_flipped_bit_of_a_checkpoint_is_refused():
    """Flipping any one byte of the file (header, tag or payload) makes it refused, never obeyed."""
    raw = seal_checkpoint(KEY, _state(1))
    for i in range(len(raw)):
        bad = bytearray(raw)
        bad[i] ^= 0x10
        with pytest.raises(CheckpointError):
            open_checkpoint(KEY, bytes(bad))


def test_a_checkpoint_under_other_keys_an_unsealed_one_and_garbage_are_refused_with_what_they_are():
    raw = seal_checkpoint(KEY, _state(1))
    with pytest.raises(CheckpointError, match="MAC does not verify"):
        open_checkpoint(bytes(32), raw)
    old = msgpack.packb({"version": 1, "next_k": 5}, use_bin_type=True)   # what the last release wrote
    with pytest.raises(CheckpointError, match="unsealed checkpoint of an older release"):
        open_checkpoint(KEY, old)
    with pytest.raises(CheckpointError, match="not a checkpoint"):
        open_checkpoint(KEY, b"\xc1garbage")


def test_the_tag_is_the_documented_hmac():
    """An independent HMAC over label || magic || payload equals the stored tag."""
    raw = seal_checkpoint(KEY, _state(2))
    magic, tag, payload = raw[:8], raw[8:40], raw[40:]
    assert hmac.compare_digest(tag, hmac.new(KEY, b"mtd/checkpoint\x00" + magic + payload, hashlib.sha256).digest())


# ---- durable replace on the virtual disk


def test_a_host_crash_at_any_point_of_a_replace_leaves_the_old_or_the_new_checkpoint():
    """Power cut before each of the 4 disk operations of the second save: the old state comes back;
    once save returned, the new one survives."""
    for cut in range(1, 6):
        disk = VirtualDisk()
        store = CheckpointStore(disk, "ckpt", KEY)
        store.save(_state(1))
        disk.cut_at = disk.ops + cut
        try:
            store.save(_state(2))
            finished = True
        except PowerCut:
            finished = False
        disk.power_loss(np.random.default_rng(cut))
        loaded = store.load()
        assert loaded.refused is None and loaded.state is not None
        assert loaded.state["next_k"] == (2 if finished else 1), cut
        assert finished == (cut == 5)


def test_without_the_directory_sync_a_host_crash_brings_the_old_file_back():
    """The twin models the rename that was not made durable: the reason durable_replace ends with fsync_dir."""
    disk = VirtualDisk()
    durable_replace(disk, "ckpt", b"old")
    disk.write("ckpt.tmp", b"new")
    disk.fsync("ckpt.tmp")
    disk.rename("ckpt.tmp", "ckpt")
    assert disk.read("ckpt") == b"new"
    disk.power_loss(np.random.default_rng(0))
    assert disk.read("ckpt") == b"old"


def test_a_disk_that_ignores_fsync_loses_everything_at_a_host_crash():
    disk = VirtualDisk(honour_fsync=False)
    durable_replace(disk, "ckpt", b"x")
    disk.power_loss(np.random.default_rng(0))
    assert disk.read("ckpt") is None


# ---- the audit chain


def _chain_reference(key: bytes, rows: list[tuple[object, ...]]) -> list[bytes]:
    """The chain computed independently of mtd.storage.row_mac."""
    prev, out = GENESIS, []
    for fields in rows:
        prev = hmac.new(key, b"mtd/audit\x00" + prev + msgpack.packb(list(fields), use_bin_type=True),
                        hashlib.sha256).digest()
        out.append(prev)
    return out


def test_audit_file_rows_carry_the_documented_chain_and_a_changed_or_removed_row_is_named():
    disk = VirtualDisk()
    log = AuditFile(disk, "audit", KEY, clock=lambda: 1.5)
    for k in range(6):
        assert log.add(_row(k))
    assert not log.add(_row(3))                    # the same event again: not appended
    log.sync()
    scan = log.scan()
    assert [r["step"] for r in scan.rows] == list(range(6)) and not scan.problems
    fields = [audit_fields({**_row(k), "time": 1.5}) for k in range(6)]
    assert scan.macs == _chain_reference(KEY, fields)
    # changed at rest: row 2's statistic; only row 2 fails
    stored = list(zip(fields, scan.macs, strict=True))
    changed = list(stored)
    changed[2] = ((*fields[2][:5], 99.0, *fields[2][6:]), scan.macs[2])
    assert [(p.index, p.kind) for p in verify_chain(KEY, changed).problems] == [(2, "tampered")]
    # removed: row 2 gone; the row after it fails its chain
    removed = stored[:2] + stored[3:]
    assert [(p.index, p.kind) for p in verify_chain(KEY, removed).problems] == [(2, "tampered")]
    assert [r["step"] for r in verify_chain(KEY, removed).rows] == [0, 1, 4, 5]


def test_unsynced_audit_rows_are_lost_at_a_host_crash_and_a_torn_last_row_is_dropped_and_said():
    """Synced rows survive; of the unsynced ones a prefix may remain, cut short: it is dropped when
    the log is opened (audit.torn), the file rewritten without it, and new rows chain on."""
    torn_seen = 0
    for seed in range(30):
        disk = VirtualDisk()
        log = AuditFile(disk, "audit", KEY, clock=lambda: 0.0)
        for k in range(3):
            log.add(_row(k))
        log.sync()
        for k in range(3, 6):
            log.add(_row(k))                       # never synced
        disk.power_loss(np.random.default_rng(seed))
        store = Store(None, reopened := AuditFile(disk, "audit", KEY, clock=lambda: 0.0))
        _, logs = store.resume(reopened.opened)
        steps = [r["step"] for r in reopened.scan().rows]
        assert steps[:3] == [0, 1, 2] and steps == list(range(len(steps))) and len(steps) <= 6
        if reopened.opened.torn_bytes:
            torn_seen += 1
            assert [lg.event for lg in logs] == ["audit.torn"]
        else:
            assert logs == []
        assert reopened.add(_row(10))
        reopened.sync()
        again = AuditFile(disk, "audit", KEY, clock=lambda: 0.0).opened
        assert not again.problems and again.rows[-1]["step"] == 10
    assert torn_seen > 10                          # most crashes cut a row somewhere


# ---- the policy


def test_nothing_is_durable_before_the_barrier_and_everything_after_it():
    """Rows and the checkpoint wait for the barrier (the runtime's, before anything is sent)."""
    disk = VirtualDisk()
    store = Store(CheckpointStore(disk, "ckpt", KEY), AuditFile(disk, "audit", KEY, clock=lambda: 0.0))
    store.audit(_row(0))
    store.checkpoint({"next_k": 1})
    disk.power_loss(np.random.default_rng(5))             # before the barrier: both gone
    reopened = AuditFile(disk, "audit", KEY, clock=lambda: 0.0)
    assert Store(CheckpointStore(disk, "ckpt", KEY), reopened).resume(reopened.opened)[0] is None
    assert reopened.scan().rows == []
    store = Store(CheckpointStore(disk, "ckpt", KEY), reopened)
    store.audit(_row(0))
    store.checkpoint({"next_k": 1})
    store.barrier()
    disk.power_loss(np.random.default_rng(5))             # after it: both there
    reopened = AuditFile(disk, "audit", KEY, clock=lambda: 0.0)
    state, logs = Store(CheckpointStore(disk, "ckpt", KEY), reopened).resume(reopened.opened)
    assert state == {"next_k": 1} and logs == [] and [r["step"] for r in reopened.scan().rows] == [0]


def test_a_crash_between_the_checkpoint_and_the_commit_loses_no_row():
    """The checkpoint carries the rows not yet committed; a resume appends them again."""
    disk = VirtualDisk()
    store = Store(CheckpointStore(disk, "ckpt", KEY), AuditFile(disk, "audit", KEY, clock=lambda: 0.0))
    for k in range(3):
        store.audit(_row(k))
    store.checkpoint({"next_k": 3})
    disk.cut_at = disk.ops + 5                             # write, fsync, rename, fsync dir; then the rows' fsync
    with pytest.raises(PowerCut):
        store.barrier()
    disk.power_loss(np.random.default_rng(0))
    reopened = AuditFile(disk, "audit", KEY, clock=lambda: 0.0)
    state, logs = Store(CheckpointStore(disk, "ckpt", KEY), reopened).resume(reopened.opened)
    assert state == {"next_k": 3}
    assert [r["step"] for r in reopened.scan().rows] == [0, 1, 2]
    survived = len(reopened.opened.rows)                   # the unsynced append may have kept a prefix
    assert survived < 3
    assert [lg.fields["rows"] for lg in logs if lg.event == "audit.recovered"] == [3 - survived]


def test_an_audit_log_that_lost_rows_the_checkpoint_saw_is_said():
    disk = VirtualDisk()
    store = Store(CheckpointStore(disk, "ckpt", KEY), AuditFile(disk, "audit", KEY, clock=lambda: 0.0))
    for k in range(3):
        store.audit(_row(k))
    store.barrier()                                        # rows 0-2 durable
    store.checkpoint({"next_k": 3})
    store.barrier()                                        # the checkpoint's head: 3 rows
    disk.write("audit", disk.read("audit")[:100])          # rolled back / cut at rest
    reopened = AuditFile(disk, "audit", KEY, clock=lambda: 0.0)
    state, logs = Store(CheckpointStore(disk, "ckpt", KEY), reopened).resume(reopened.opened)
    assert state == {"next_k": 3}
    assert "audit.behind_checkpoint" in [lg.event for lg in logs]


def test_a_tampered_checkpoint_is_refused_in_one_event_and_nothing_is_restored():
    disk = VirtualDisk()
    CheckpointStore(disk, "ckpt", KEY).save({"next_k": 9})
    disk.tamper("ckpt", 50, 3)
    state, logs = Store(CheckpointStore(disk, "ckpt", KEY), None).resume()
    assert state is None
    assert [(lg.event, lg.fields["start"]) for lg in logs] == [("checkpoint.refused", "fresh")]
    assert "MAC does not verify" in logs[0].fields["why"]


# ---- the real disk


def test_file_disk_replace_syncs_file_and_directory_and_leaves_no_tmp(tmp_path, monkeypatch):
    calls: list[int] = []
    real = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (calls.append(fd), real(fd))[1])
    CheckpointStore(FileDisk(tmp_path), "c.ckpt", KEY).save({"a": 1})
    assert len(calls) == 2                         # the tmp file, then the directory
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.ckpt"]
    calls.clear()
    CheckpointStore(FileDisk(tmp_path, fsync=False), "c.ckpt", KEY).save({"a": 2})
    assert calls == []
    assert CheckpointStore(FileDisk(tmp_path), "c.ckpt", KEY).load().state == {"a": 2}


def test_file_disk_appends_and_fsyncs_the_open_file(tmp_path):
    disk = FileDisk(tmp_path)
    log = AuditFile(disk, "audit.log", KEY, clock=lambda: 2.0)
    log.add(_row(0))
    log.add(_row(1))
    log.sync()
    disk.close()
    reopened = AuditFile(FileDisk(tmp_path), "audit.log", KEY, clock=lambda: 0.0)
    assert [r["step"] for r in reopened.scan().rows] == [0, 1]


# ---- SQLite audit log


def test_sqlite_rows_verify_and_a_row_changed_or_deleted_at_rest_is_reported(tmp_path):
    db = tmp_path / "audit.sqlite"
    log = AuditLog(db, KEY)
    for k in range(5):
        log.add(_row(k))
    log.close()
    scan, ids = verify_audit(db, KEY)
    assert not scan.problems and [r["step"] for r in scan.rows] == list(range(5)) and ids == [1, 2, 3, 4, 5]
    with sqlite3.connect(db) as conn:              # someone with the file and the sqlite3 shell
        conn.execute("DROP TRIGGER audit_no_update")
        conn.execute("DROP TRIGGER audit_no_delete")
        conn.execute("UPDATE audit SET reason = 'operator' WHERE step = 1")
        conn.execute("DELETE FROM audit WHERE step = 3")
    scan, ids = verify_audit(db, KEY)
    assert [(ids[p.index], p.kind) for p in scan.problems] == [(2, "tampered"), (5, "tampered")]
    assert [r["step"] for r in scan.rows] == [0, 2]
    assert [r["step"] for r in verify_audit(db, bytes(32))[0].rows] == []     # other keys: nothing verifies


def test_sqlite_group_commit_shows_rows_only_after_sync(tmp_path):
    db = tmp_path / "audit.sqlite"
    log = AuditLog(db, KEY, group_commit=True)
    log.add(_row(0))
    with sqlite3.connect(db) as other:
        assert other.execute("SELECT COUNT(*) FROM audit").fetchone()[0] == 0
    log.sync()
    with sqlite3.connect(db) as other:
        assert other.execute("SELECT COUNT(*) FROM audit").fetchone()[0] == 1
    assert log.head().rows == 1 and log.head().mac == log.scan().macs[0]
    log.close()


def test_an_audit_log_of_the_older_release_is_kept_its_rows_read_as_unsealed(tmp_path):
    db = tmp_path / "audit.sqlite"
    with sqlite3.connect(db) as conn:               # the schema before this release: no mac column
        conn.execute("CREATE TABLE audit (id INTEGER PRIMARY KEY AUTOINCREMENT, step INTEGER NOT NULL, "
                     "time REAL NOT NULL, sensor INTEGER, action TEXT NOT NULL, reason TEXT NOT NULL, "
                     "statistic REAL, threshold REAL, detail TEXT)")
        conn.execute("INSERT INTO audit (step, time, sensor, action, reason) VALUES (0, 1.0, 2, 'quarantine', 'chi2')")
    log = AuditLog(db, KEY)
    log.add(_row(1))
    log.close()
    scan, _ = verify_audit(db, KEY)
    assert [(p.index, p.kind) for p in scan.problems] == [(0, "unsealed")]
    assert [r["step"] for r in scan.rows] == [1]


# ---- the key


def test_the_storage_key_is_per_process_and_follows_every_key_it_holds():
    nodes = default_nodes(3)
    keys = {n: node_keys(ROOT, n, nodes) for n in ("fusion", "sensor-0", "sensor-1")}
    fusion = storage_key(keys["fusion"])
    assert len(fusion) == 32 and fusion == storage_key(node_keys(ROOT, "fusion", nodes))
    host = storage_key(keys["sensor-0"], keys["sensor-1"])
    assert host == storage_key(keys["sensor-1"], keys["sensor-0"])           # order of the files: no matter
    assert len({fusion, host, storage_key(keys["sensor-0"]), storage_key(keys["sensor-1"])}) == 4
    assert storage_key(node_keys(bytes(32), "fusion", nodes)) != fusion        # another root
    with pytest.raises(ValueError, match="at least one"):
        storage_key()


# ---- the runtime


class _Node:
    role = "fusion"

    def __init__(self) -> None:
        self.restored: list[dict[str, object]] = []

    def restore(self, state: dict[str, object]) -> list[object]:
        self.restored.append(state)
        return []


def test_the_runtime_refuses_a_tampered_checkpoint_and_says_so(tmp_path, caplog):
    from services.common import Shutdown
    from services.runtime import Runtime, Sinks

    path = tmp_path / "fusion.ckpt"
    CheckpointStore(FileDisk(tmp_path), path.name, KEY).save({"next_k": 4})
    logger = logging.getLogger("test.storage")
    node = _Node()
    Runtime(node, None, logger=logger, deployment="t", node_id="fusion", shutdown=Shutdown(()),  # type: ignore[arg-type]
            sinks=Sinks(checkpoint=path, key=KEY)).resume()
    assert node.restored == [{"next_k": 4}]
    raw = bytearray(path.read_bytes())
    raw[-1] ^= 1
    path.write_bytes(bytes(raw))
    node = _Node()
    with caplog.at_level(logging.INFO, logger="test.storage"):
        Runtime(node, None, logger=logger, deployment="t", node_id="fusion", shutdown=Shutdown(()),  # type: ignore[arg-type]
                sinks=Sinks(checkpoint=path, key=KEY)).resume()
    assert node.restored == []
    assert [r.getMessage() for r in caplog.records] == ["checkpoint.refused"]
    with pytest.raises(ValueError, match="storage key"):
        Runtime(node, None, logger=logger, deployment="t", node_id="fusion", shutdown=Shutdown(()),  # type: ignore[arg-type]
                sinks=Sinks(checkpoint=path))



def test_mtd_audit_verify_names_the_row_changed_at_rest(tmp_path, capsys):
    from cli.main import main
    from mtd.keys import init_keys, load_node_keys

    init_keys(tmp_path / "keys", default_nodes(3))
    key_file = tmp_path / "keys" / "fusion.key"
    db = tmp_path / "audit.sqlite"
    log = AuditLog(db, storage_key(load_node_keys(key_file)))
    for k in range(3):
        log.add(_row(k))
    log.close()
    assert main(["audit", "verify", str(db), "--key-file", str(key_file)]) == 0
    assert "3 of 3 rows verify" in capsys.readouterr().out
    with sqlite3.connect(db) as conn:
        conn.execute("DROP TRIGGER audit_no_update")
        conn.execute("UPDATE audit SET statistic = 0 WHERE id = 2")
    assert main(["audit", "verify", str(db), "--key-file", str(key_file)]) == 1
    out = capsys.readouterr().out
    assert "row id 2 (position 1): tampered" in out and "2 of 3 rows verify; 1 refused" in out
    assert main(["audit", "verify", str(db), "--key-file", str(tmp_path / "keys" / "sensor-0.key")]) == 1


def test_the_durability_benchmark_times_real_writes_that_read_back(tmp_path):
    """bench.durability's step writes the checkpoints and rows it claims to (both variants)."""
    from bench.durability import KEY as BENCH_KEY
    from bench.durability import run_variant

    for variant in ("fsync", "no-fsync"):
        folder = tmp_path / variant
        f_times, s_times = run_variant(folder, variant, 4, _state(1), _state(2))
        assert len(f_times) == len(s_times) == 4 and min(f_times + s_times) > 0
        assert CheckpointStore(FileDisk(folder), "fusion.ckpt", BENCH_KEY).load().state["next_k"] == 1
        assert CheckpointStore(FileDisk(folder), "sensors.ckpt", BENCH_KEY).load().state["next_k"] == 2
        scan, _ = verify_audit(folder / "audit.sqlite", BENCH_KEY)
        assert [r["step"] for r in scan.rows] == [0, 1, 2, 3] and not scan.problems
