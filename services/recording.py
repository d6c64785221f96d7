"""Recorders of the services: JSON-lines histories and the fusion's append-only SQLite audit log.

``JsonlRecorder`` writes one JSON object per line and flushes each line, so a killed process leaves a
readable prefix. numpy arrays become lists and numpy scalars plain numbers; floats are written with
``repr`` precision, so a float read back equals the float written (the equality test with the
in-process simulation relies on it). Non-finite floats are written as ``NaN``/``Infinity``, which
Python's ``json`` reads back.

``AuditLog`` is the append-only audit trail of alarms, quarantine decisions and operator actions
(DESIGN section 6): SQLite in WAL mode, one row per event, committed at once.
"""

from __future__ import annotations

import json
import sqlite3
import time
from pathlib import Path
from typing import Any, Self

import numpy as np

from mtd.report import read_jsonl  # re-exported: the reader of what JsonlRecorder writes

__all__ = ["JsonlRecorder", "AuditLog", "read_jsonl", "to_jsonable", "dumps_line"]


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
    detail TEXT
);
CREATE UNIQUE INDEX IF NOT EXISTS audit_once ON audit (step, COALESCE(sensor, -1), action, reason);
CREATE TRIGGER IF NOT EXISTS audit_no_update BEFORE UPDATE ON audit
BEGIN SELECT RAISE(ABORT, 'audit log is append-only'); END;
CREATE TRIGGER IF NOT EXISTS audit_no_delete BEFORE DELETE ON audit
BEGIN SELECT RAISE(ABORT, 'audit log is append-only'); END;
"""


class AuditLog:
    """Append-only SQLite audit log (WAL mode); triggers refuse UPDATE and DELETE.

    ``path=None`` keeps nothing. Each ``append`` commits, so an event survives a crash right after.
    An event is identified by (step, sensor, action, reason) (a unique index): appending it again is a
    no-op that returns False, which is how a fusion resumed from its checkpoint re-appends the events of
    its last checkpointed step without ever writing one twice.
    """

    def __init__(self, path: str | Path | None) -> None:
        self._db: sqlite3.Connection | None = None
        if path:
            Path(path).parent.mkdir(parents=True, exist_ok=True)
            self._db = sqlite3.connect(str(path))
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.executescript(_SCHEMA)
            self._db.commit()

    def append(self, *, step: int, sensor: int | None, action: str, reason: str,
               statistic: float | None = None, threshold: float | None = None, detail: str = "") -> bool:
        """Append one event; False if that event (step, sensor, action, reason) is already there."""
        if self._db is None:
            return True
        cur = self._db.execute(
            "INSERT OR IGNORE INTO audit (step, time, sensor, action, reason, statistic, threshold, detail) "
            "VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
            (step, time.time(), sensor, action, reason, statistic, threshold, detail),
        )
        self._db.commit()
        return cur.rowcount == 1

    def close(self) -> None:
        if self._db is not None:
            self._db.close()
            self._db = None
