"""Observed state that outlives a process: per-instance records and ``<run_dir>/state.json``.

The process that starts an instance is its parent, so only it learns the exit code; everything else
it knows (pid with its start time, when it started, was ready and exited, restart counts, where its
latest start begins in its log) is written to ``state.json`` after each change, so that another
process (``ps``, ``kill``, ``down`` from another shell) can work on the same deployment.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from deploy.launcher.errors import TAIL_LINES
from deploy.launcher.procfs import is_running, own_identity

__all__ = [
    "STATE_FORMAT",
    "InstanceRecord",
    "RunState",
    "atomic_write_json",
    "now_iso",
    "read_json",
    "tail",
]

STATE_FORMAT = "mtd-deploy-state/1"


@dataclasses.dataclass
class InstanceRecord:
    """What the launcher knows about one instance's current or last process.

    ``supervised``: the restart policy applies (False after ``down``, or for a record read from the
    state file); ``popen``: the process handle, only in the process that started it.
    """

    pid: int | None = None
    start_ticks: int | None = None
    started_at: float | None = None
    ready_at: float | None = None
    exited_at: float | None = None
    returncode: int | None = None
    restarts: int = 0
    auto_restarts: int = 0
    supervised: bool = False
    log_offset: int = 0
    scan_pos: int = 0
    popen: subprocess.Popen[bytes] | None = dataclasses.field(default=None, repr=False)

    SAVED = ("pid", "start_ticks", "started_at", "ready_at", "exited_at", "returncode", "restarts",
             "auto_restarts", "log_offset")

    def to_json(self) -> dict[str, Any]:
        return {key: getattr(self, key) for key in self.SAVED}

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> InstanceRecord:
        return cls(**{key: data[key] for key in cls.SAVED if key in data})


def atomic_write_json(path: Path, data: Any) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(data, indent=1, sort_keys=True))
    os.replace(tmp, path)


def read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def tail(path: Path, lines: int = TAIL_LINES) -> str:
    """The last ``lines`` lines of a (log) file; "" if it does not exist."""
    try:
        with path.open("rb") as handle:
            handle.seek(0, os.SEEK_END)
            size = handle.tell()
            handle.seek(max(0, size - 64 * 1024))
            data = handle.read()
    except FileNotFoundError:
        return ""
    return "\n".join(data.decode("utf-8", "replace").splitlines()[-lines:])


def now_iso() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime()) + f".{int(time.time() * 1000) % 1000:03d}Z"


class RunState:
    """The records of one deployment's instances, its phase and its supervisor, kept in step with
    ``state.json``.

    ``phase``: down, starting, up, failed, exited. ``token``: the handshake of ``up -d`` (the
    detached parent waits for its own token). The object writes the file only while it owns the
    deployment (it is the supervisor or the parent of some instance): a read-only ``ps`` from another
    shell must not overwrite the owner's newer state.
    """

    def __init__(self, path: Path, header: Mapping[str, str]) -> None:
        self.path = path
        self.header = dict(header)  # deployment, source, router: written as they are
        self.records: dict[str, InstanceRecord] = {}
        self.phase = "down"
        self.token = ""
        self.error = ""
        self.supervisor: tuple[int, int | None] | None = None  # (pid, start ticks) of a live supervisor
        self.is_supervisor = False
        self.load()

    def load(self) -> None:
        data = read_json(self.path)
        if not isinstance(data, dict) or data.get("format") != STATE_FORMAT:
            return
        for name, item in data.get("instances", {}).items():
            if isinstance(item, dict):
                self.records[name] = InstanceRecord.from_json(item)
        sup = data.get("supervisor")
        if isinstance(sup, dict) and is_running(sup.get("pid"), sup.get("start_ticks")):
            self.supervisor = (sup["pid"], sup.get("start_ticks"))
        self.phase = data.get("phase", "down")
        self.token = data.get("token", "")
        self.error = data.get("error", "")

    def reload(self) -> None:
        """Re-read the file, keeping the records of processes this object is the parent of."""
        if self.is_supervisor:
            return
        owned = {n: r for n, r in self.records.items() if r.popen is not None}
        self.records = dict(owned)
        self.supervisor = None
        self.load()
        self.records.update(owned)

    def owns(self) -> bool:
        return self.is_supervisor or any(rec.popen is not None for rec in self.records.values())

    def save(self, *, force: bool = False) -> None:
        """Write ``state.json`` (only while this object owns the deployment, unless ``force``)."""
        if not force and not self.owns():
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        sup = None
        if self.supervisor is not None:
            sup = {"pid": self.supervisor[0], "start_ticks": self.supervisor[1]}
        pid, ticks = own_identity()
        atomic_write_json(
            self.path,
            {
                "format": STATE_FORMAT,
                **self.header,
                "phase": self.phase,
                "token": self.token,
                "error": self.error,
                "updated_at": time.time(),
                "launcher": {"pid": pid, "start_ticks": ticks},
                "supervisor": sup,
                "instances": {name: rec.to_json() for name, rec in self.records.items()},
            },
        )

    def live_supervisor(self) -> int | None:
        """Pid of the recorded supervisor if it is still running."""
        if self.supervisor is not None and is_running(*self.supervisor):
            return self.supervisor[0]
        return None

    def claim_supervisor(self, token: str) -> None:
        """Record this process as the supervisor (the caller checked that no other one runs)."""
        self.supervisor = own_identity()
        self.is_supervisor = True
        self.token = token
        self.phase = "starting"
        self.save()
