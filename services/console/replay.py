"""The console's page over a recorded run: ``mtd report RUN_DIR --serve``, with a time slider.

A run folder holds ``fusion.jsonl`` (fusion's per-step record), ``plant.jsonl`` (ground truth),
``audit.sqlite`` (the audit log) and ``model.npz`` (sensor names; without it they are ``s0..``). The
frame at step K is the :class:`~services.console.state.ConsoleState` fed with every record up to K
(fusion's records taken as the fused estimates, the audit rows of steps up to K as the events), so
the page shows exactly what the live console would have shown at K, minus what only the wire
carried. No Zenoh, no key: the files are the operator's own.
"""

from __future__ import annotations

import json
import sys
from http import HTTPStatus
from pathlib import Path
from typing import Any

from services.console.files import AuditReader
from services.console.state import ConsoleState, frame_since

__all__ = ["RunReplay"]


def _read_jsonl(path: Path) -> list[dict[str, Any]]:
    out = []
    if not path.exists():
        return out
    with open(path, encoding="utf-8") as fh:
        for line in fh:
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue  # a torn last line of a killed process
            if isinstance(rec, dict):
                out.append(rec)
    return out


class RunReplay:
    """A recorded run as a console backend (``mode = "replay"``): ``frame(k)`` is the page at step k."""

    mode = "replay"
    hub = None

    def __init__(self, run_dir: str | Path, *, window: int = 600) -> None:
        self.run_dir = Path(run_dir)
        fusion = self.run_dir / "fusion.jsonl"
        if not fusion.exists():
            raise FileNotFoundError(f"{fusion} is missing: not a recorded run folder")
        recs = _read_jsonl(fusion)
        self.records = sorted((r for r in recs if isinstance(r.get("k"), int)), key=lambda r: r["k"])
        self.final = next((r for r in recs if r.get("final")), None)
        if not self.records:
            raise ValueError(f"{fusion} holds no step record")
        self.truth = {r["k"]: r for r in _read_jsonl(self.run_dir / "plant.jsonl") if isinstance(r.get("k"), int)}
        reader = AuditReader(self.run_dir / "audit.sqlite")
        self.audit = reader.all()
        reader.close()
        self._audit_at: dict[int, list[dict[str, Any]]] = {}
        for row in self.audit:
            if isinstance(row.get("step"), int):
                self._audit_at.setdefault(row["step"], []).append(row)
        m = len(self.records[0].get("stats", []))
        self.names = self._names(m)
        self.window = window
        self.first, self.last = self.records[0]["k"], self.records[-1]["k"]
        self._state: ConsoleState | None = None
        self._fed = 0          # records fed into _state
        self._at: int | None = None

    def _names(self, m: int) -> tuple[str, ...]:
        model = self.run_dir / "model.npz"
        if model.exists():
            try:
                from mtd.model import load_model

                names = tuple(load_model(model).sensor_names)
                if len(names) == m:
                    return names
            except (OSError, ValueError, KeyError):
                pass
        return tuple(f"s{i}" for i in range(m))

    def info(self) -> dict[str, Any]:
        meta: dict[str, Any] = {}
        if (self.run_dir / "run.json").exists():
            try:
                meta = json.loads((self.run_dir / "run.json").read_text())
            except json.JSONDecodeError:
                meta = {}
        return {"mode": "replay", "deployment": self.run_dir.name, "m": len(self.names), "names": list(self.names),
                "first": self.first, "last": self.last, "steps": len(self.records), "run": meta}

    def frame(self, k: int | None) -> dict[str, Any]:
        """The page at step ``k`` (clamped to the run; ``None``: the last step)."""
        k = self.last if k is None else max(self.first, min(self.last, int(k)))
        if self._state is None or self._at is None or k < self._at:
            self._state = ConsoleState(self.names, window=self.window, mode="replay", deployment=self.run_dir.name)
            self._fed = 0
        state = self._state
        while self._fed < len(self.records) and self.records[self._fed]["k"] <= k:
            rec = self.records[self._fed]
            self._fed += 1
            state.on_record(rec, as_fused=True)
            for row in self._audit_at.get(rec["k"], []):
                state.on_event(self._event(row))
            truth = self.truth.get(rec["k"])
            if truth is not None:
                state.on_truth(truth)
        if self._fed == len(self.records) and self.final is not None:
            state.on_record(self.final)
        self._at = k
        state.set_audit(reversed([r for r in self.audit if isinstance(r.get("step"), int) and r["step"] <= k]))
        return frame_since(state.snapshot(), None)

    @staticmethod
    def _event(row: dict[str, Any]) -> dict[str, Any]:
        detail: Any = {}
        if isinstance(row.get("detail"), str) and row["detail"]:
            try:
                detail = json.loads(row["detail"])
            except json.JSONDecodeError:
                detail = {}
        ev = {k: row.get(k) for k in ("step", "sensor", "action", "reason", "statistic", "threshold")}
        if isinstance(detail, dict):
            if "requested_by" in detail:
                ev["requested_by"] = detail["requested_by"]
            elif "accepted" in detail:
                ev["evidence"] = detail
            else:
                ev["detail"] = detail
        return ev

    def readmit(self, sensor: Any, operator: Any) -> tuple[int, dict[str, Any]]:
        return HTTPStatus.CONFLICT, {"ok": False, "error": "a recorded run: nothing to readmit"}


def serve_run(run_dir: Path, *, port: int = 8766, window: int = 600) -> int:
    """Serve the console's page over a recorded run until SIGINT/SIGTERM; print its address first.

    Returns the exit code (0; 2 if the port cannot be had)."""
    from services.common import Shutdown
    from services.console.server import ConsoleServer

    replay = RunReplay(run_dir, window=window)
    try:
        server = ConsoleServer(replay, port=port)
    except OSError as exc:
        print(f"mtd: error: cannot listen on 127.0.0.1:{port}: {exc}", file=sys.stderr)
        return 2
    shutdown = Shutdown()
    try:
        server.start()
        print(f"replay of {run_dir}: steps {replay.first}..{replay.last} (Ctrl-C stops)", flush=True)
        print(f"console: {server.url}", flush=True)
        while not shutdown.wait(0.5):
            pass
    finally:
        server.close()
        shutdown.restore()
    return 0
