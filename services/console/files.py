"""The local files the console reads: JSON-lines recordings (tailed) and the audit log (read-only).

These are files of the operator's own host (docs/security.md, "Local files are not the wire"): the
plant's ground truth, fusion's recording and its SQLite audit log. The console only reads them.
"""

from __future__ import annotations

import json
import os
import sqlite3
from pathlib import Path
from typing import Any

__all__ = ["JsonlTail", "AuditReader"]

MAX_READ = 4 << 20   # bytes read per call: a console started late catches up in steps, never stalls


class JsonlTail:
    """The records appended to a JSON-lines file since the last call.

    A line still being written (no newline yet) is kept for the next call; a file that is not there
    yet is looked for again on the next call; a file that shrank or was replaced (a new run in the
    same folder) is read again from its start.
    """

    def __init__(self, path: str | Path | None) -> None:
        self.path = Path(path) if path else None
        self._fh: Any = None
        self._ino: int | None = None
        self._partial = b""

    def read_new(self) -> list[dict[str, Any]]:
        if self.path is None:
            return []
        try:
            st = os.stat(self.path)
        except FileNotFoundError:
            return []
        if self._fh is not None and (st.st_ino != self._ino or st.st_size < self._fh.tell()):
            self.close()
        if self._fh is None:
            try:
                self._fh = open(self.path, "rb")  # noqa: SIM115 - closed in close()
            except FileNotFoundError:
                return []
            self._ino, self._partial = st.st_ino, b""
        data = self._partial + self._fh.read(MAX_READ)
        *lines, self._partial = data.split(b"\n")
        out = []
        for line in lines:
            try:
                rec = json.loads(line)
            except (json.JSONDecodeError, UnicodeDecodeError):
                continue
            if isinstance(rec, dict):
                out.append(rec)
        return out

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None


_COLUMNS = ("id", "step", "time", "sensor", "action", "reason", "statistic", "threshold", "detail")


class AuditReader:
    """Rows of fusion's audit log (``services.recording.AuditLog``), opened read-only.

    ``newest(limit)``: the newest rows first; ``all()``: every row in order. A log that does not exist
    yet gives no rows (and is looked for again on the next call); it is never created or written.
    """

    def __init__(self, path: str | Path | None) -> None:
        self.path = Path(path) if path else None
        self._db: sqlite3.Connection | None = None

    def _open(self) -> sqlite3.Connection | None:
        if self._db is None and self.path is not None and self.path.exists():
            try:
                self._db = sqlite3.connect(f"{self.path.resolve().as_uri()}?mode=ro", uri=True,
                                           check_same_thread=False)
            except sqlite3.Error:
                self._db = None
        return self._db

    def _query(self, sql: str, args: tuple[Any, ...] = ()) -> list[dict[str, Any]]:
        db = self._open()
        if db is None:
            return []
        try:
            rows = db.execute(sql, args).fetchall()
        except sqlite3.Error:  # not yet created by fusion, or busy: try again next time
            self.close()
            return []
        return [dict(zip(_COLUMNS, r, strict=True)) for r in rows]

    def newest(self, limit: int = 100) -> list[dict[str, Any]]:
        """The newest ``limit`` rows, and the newest ``limit`` rows that are not centralized alarms
        (one per step while the attack is on: they would push the quarantines and readmissions out),
        merged, newest first."""
        cols = ", ".join(_COLUMNS)
        rows = self._query(f"SELECT {cols} FROM audit ORDER BY id DESC LIMIT ?", (int(limit),))
        rows += self._query(f"SELECT {cols} FROM audit WHERE NOT (action = 'alarm' AND sensor IS NULL) "
                            "ORDER BY id DESC LIMIT ?", (int(limit),))
        unique = {r["id"]: r for r in rows}
        return [unique[i] for i in sorted(unique, reverse=True)]

    def all(self) -> list[dict[str, Any]]:
        return self._query(f"SELECT {', '.join(_COLUMNS)} FROM audit ORDER BY id")

    def close(self) -> None:
        if self._db is not None:
            self._db.close()
            self._db = None
