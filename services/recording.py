"""Recorders of the services: JSON-lines histories and the fusion's append-only SQLite audit log.

``JsonlRecorder`` writes one JSON object per line and flushes each line, so a killed process leaves a
readable prefix. numpy arrays become lists and numpy scalars plain numbers; floats are written with
``repr`` precision, so a float read back equals the float written (the equality test with the
in-process simulation relies on it). Non-finite floats are written as ``NaN``/``Infinity``, which
Python's ``json`` reads back.

``AuditLog`` is the append-only audit trail of alarms, quarantine decisions and operator actions
(DESIGN section 6): SQLite in WAL mode with ``synchronous=FULL`` (a commit is on disk when it
returns), one row per event. Each row carries in its ``mac`` column the chained tag of
:mod:`mtd.storage` (under the process's storage key), so a row changed or removed at rest is
reported by :meth:`AuditLog.scan` / :func:`verify_audit` and not kept. By default every append
commits; the runtime opens it with ``group_commit=True`` and commits at its barriers (before each
publication and checkpoint: one fsync per step that has rows; docs/faults.md "Durability"). A log
written by an older release (no ``mac`` column) gets the column; its old rows read as ``unsealed``.
"""

from __future__ import annotations

import json
import sqlite3
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Self

import numpy as np

from mtd.report import read_jsonl  # re-exported: the reader of what JsonlRecorder writes
from mtd.storage import AUDIT_FIELDS, GENESIS, AuditHead, AuditScan, audit_fields, row_mac, verify_chain

__all__ = ["JsonlRecorder", "AuditLog", "read_jsonl", "to_jsonable", "dumps_line", "verify_audit"]


def to_jsonable(value: Any) -> Any:
    """numpy arrays and scalars -> lists and numbers; tuples -> lists; mappings recursively."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, dict):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    return value


def _json_default(value: Any) -> Any:
    """``json.dumps`` hook: only called for what json cannot write itself (numpy arrays and scalars)."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"Object of type {type(value).__name__} is not JSON serializable")


def dumps_line(record: dict[str, Any]) -> str:
    """One compact JSON line, equal to ``json.dumps(to_jsonable(record), separators=(",", ":"))``.

    The C encoder walks the record and calls back into Python only for numpy values, instead of a
    Python-level copy of the whole record first (a fusion record: about 80 -> 65 us). Floats come
    out the same (``float.__repr__``, also for ``np.float64``); a mapping key json cannot write (a
    numpy integer) falls back to ``to_jsonable``. Records use str keys.
    """
    try:
        return json.dumps(record, separators=(",", ":"), default=_json_default)
    except TypeError:
        return json.dumps(to_jsonable(record), separators=(",", ":"))


class JsonlRecorder:
    """Append one JSON object per line to ``path`` (``None``: record nothing)."""

    def __init__(self, path: str | Path | None) -> None:
        self.path = Path(path) if path else None
        self._fh = None
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fh = open(self.path, "a", encoding="utf-8")  # noqa: SIM115 - closed in close()

    def write(self, record: dict[str, Any]) -> None:
        if self._fh is None:
            return
        self._fh.write(dumps_line(record) + "\n")
        self._fh.flush()

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()



_SCHEMA = """
CREATE TABLE IF NOT EXISTS audit (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    step INTEGER NOT NULL,
    time REAL NOT NULL,
    sensor INTEGER,
    action TEXT NOT NULL,
    reason TEXT NOT NULL,
    statistic REAL,
    threshold REAL,
    detail TEXT,
    mac BLOB
);
CREATE UNIQUE INDEX IF NOT EXISTS audit_once ON audit (step, COALESCE(sensor, -1), action, reason);
CREATE TRIGGER IF NOT EXISTS audit_no_update BEFORE UPDATE ON audit
BEGIN SELECT RAISE(ABORT, 'audit log is append-only'); END;
CREATE TRIGGER IF NOT EXISTS audit_no_delete BEFORE DELETE ON audit
BEGIN SELECT RAISE(ABORT, 'audit log is append-only'); END;
"""
_SELECT = f"SELECT id, {', '.join(AUDIT_FIELDS)}, mac FROM audit ORDER BY id"


def _scan(db: sqlite3.Connection, key: bytes) -> tuple[AuditScan, list[int]]:
    rows = db.execute(_SELECT).fetchall()
    scan = verify_chain(key, ((r[1:-1], None if r[-1] is None else bytes(r[-1])) for r in rows))
    return scan, [int(r[0]) for r in rows]


def verify_audit(path: str | Path, key: bytes) -> tuple[AuditScan, list[int]]:
    """Every row of the audit log at ``path`` checked against its chained tag (opened read-only):
    the scan (verified rows, problems by position) and the row ids in the same order."""
    db = sqlite3.connect(f"{Path(path).resolve().as_uri()}?mode=ro", uri=True)
    try:
        return _scan(db, key)
    finally:
        db.close()


class AuditLog:
    """Append-only SQLite audit log (WAL mode); triggers refuse UPDATE and DELETE.

    ``path=None`` keeps nothing. An event is identified by (step, sensor, action, reason) (a unique
    index): appending it again is a no-op that returns False, which is how a fusion resumed from its
    checkpoint re-appends the events of its last checkpointed step without ever writing one twice.
    ``key``: the storage key that tags each row (None: rows without tag, which a reader reports as
    ``unsealed``; the services always pass one). ``fsync=False`` (``synchronous=OFF``) is the
    benchmark's baseline only.
    """

    def __init__(self, path: str | Path | None, key: bytes | None = None, *, group_commit: bool = False,
                 fsync: bool = True) -> None:
        self._db: sqlite3.Connection | None = None
        self.key, self.group_commit = key, group_commit
        self._head = AuditHead(0, GENESIS)
        if path:
            Path(path).parent.mkdir(parents=True, exist_ok=True)
            self._db = sqlite3.connect(str(path))
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute(f"PRAGMA synchronous={'FULL' if fsync else 'OFF'}")
            self._db.executescript(_SCHEMA)
            columns = {r[1] for r in self._db.execute("PRAGMA table_info(audit)")}
            if "mac" not in columns:   # a log of an older release: its rows stay, as unsealed
                self._db.execute("ALTER TABLE audit ADD COLUMN mac BLOB")
            self._db.commit()
            rows = int(self._db.execute("SELECT COUNT(*) FROM audit").fetchone()[0])
            last = self._db.execute("SELECT mac FROM audit WHERE mac IS NOT NULL ORDER BY id DESC LIMIT 1").fetchone()
            self._head = AuditHead(rows, GENESIS if last is None else bytes(last[0]))

    def append(self, *, step: int, sensor: int | None, action: str, reason: str,
               statistic: float | None = None, threshold: float | None = None, detail: str = "") -> bool:
        """Append one event; False if that event (step, sensor, action, reason) is already there."""
        if self._db is None:
            return True
        fields = audit_fields({"step": step, "time": time.time(), "sensor": sensor, "action": action,
                               "reason": reason, "statistic": statistic, "threshold": threshold, "detail": detail})
        mac = None if self.key is None else row_mac(self.key, self._head.mac, fields)
        cur = self._db.execute(
            f"INSERT OR IGNORE INTO audit ({', '.join(AUDIT_FIELDS)}, mac) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
            (*fields, mac),
        )
        added = cur.rowcount == 1
        if added:
            self._head = AuditHead(self._head.rows + 1, self._head.mac if mac is None else mac)
        if not self.group_commit:
            self._db.commit()
        return added

    def add(self, row: Mapping[str, Any]) -> bool:
        """:meth:`append` of a row mapping (the ``mtd.storage.AuditSink`` interface)."""
        return self.append(step=row["step"], sensor=row.get("sensor"), action=row["action"], reason=row["reason"],
                           statistic=row.get("statistic"), threshold=row.get("threshold"),
                           detail=row.get("detail") or "")

    def sync(self) -> None:
        """Commit what was appended (on disk when this returns: ``synchronous=FULL``)."""
        if self._db is not None:
            self._db.commit()

    def head(self) -> AuditHead:
        return self._head

    def scan(self) -> AuditScan:
        """Every row checked against its tag (needs the key)."""
        if self._db is None:
            return AuditScan()
        if self.key is None:
            raise ValueError("scan needs the storage key the rows were tagged with")
        return _scan(self._db, self.key)[0]

    def close(self) -> None:
        if self._db is not None:
            self._db.commit()
            self._db.close()
            self._db = None
