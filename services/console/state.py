"""What the console shows, as a pure model: fed with what fusion publishes and records, it returns frames.

No sockets, no files, no clock of its own: the live service (``services.console.__main__``) feeds it
the opened ``fused`` and ``event`` bodies, the records of fusion's JSONL file, the plant's ground
truth and the audit rows, and asks for a frame when the :class:`Downsampler` says a push is due; the
replay (``services.console.replay``) feeds it a recorded run up to the step of the time slider. Both
send the same frames to the same page.

A frame is a JSON-ready dict (no NaN: non-finite numbers become ``None``)::

    {"state": {...what the page shows now...},
     "series": {"chi2": [[k, [stat_i], [threshold_i]], ...],
                "central": [[k, stat, threshold], ...],
                "error": [[k, fused, centralized, resilient], ...]},
     "reset": bool}

Series points are one per step, the newest ``window`` steps; a live client gets only the points newer
than the ones it already has (:meth:`Series.since`), a replay frame the whole window (``reset``).

Fields read (missing ones are simply not shown):

- ``fused`` body: ``x``, ``x_kf``, ``used``, ``quarantined``, ``degraded``, ``stats``, ``thresholds``,
  ``central_alarm``; if present also ``central_stat``, ``central_threshold``, ``resilient`` (bool),
  ``x_resilient``, ``resilient_source``, ``resilient_radius``, ``explanations`` or ``accepted`` (list of
  sensor lists), ``n_accepted``, ``safe``.
- ``event`` body: ``step``, ``sensor``, ``sensor_name``, ``action``, ``reason``, ``statistic``,
  ``threshold``, ``evidence`` (``accepted``, ``n_accepted``: the exclusion identifier's explanations),
  ``requested_by``, ``requested_at``, ``detail`` (``accepted`` of ``resilient_on``/``resilient_off``).
- fusion's record: ``k``, ``t``, ``central_stat`` (and ``central_threshold`` if present),
  ``deadline_miss``, ``missing``, ``input_missing``, ``rejected``, ``late``; in a replay also what the
  fused body carries (``x_fused`` for ``x``); the final record's totals.
- the plant's record: ``k``, ``x``.
- audit rows: ``id``, ``step``, ``time``, ``sensor``, ``action``, ``reason``, ``statistic``,
  ``threshold``, ``detail`` (JSON text).
"""

from __future__ import annotations

import json
import math
from collections import deque
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["Downsampler", "Series", "SensorView", "ConsoleState", "frame_since", "clean", "sig"]

STATUSES = ("trusted", "alarmed", "quarantined")
MAX_EVENTS = 50
MAX_AUDIT = 100


def clean(value: Any) -> Any:
    """``value`` as JSON-ready plain data: numpy to lists and numbers, non-finite floats to None."""
    if isinstance(value, np.ndarray):
        return [clean(v) for v in value.tolist()]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {str(k): clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [clean(v) for v in value]
    return value


def sig(value: Any, digits: int = 4) -> float | None:
    """A number rounded to ``digits`` significant digits for display (None if missing or not finite)."""
    try:
        x = float(value)
    except (TypeError, ValueError):
        return None
    if not math.isfinite(x):
        return None
    return float(f"{x:.{digits}g}")


class Downsampler:
    """How often the page is told: at most one push every ``1 / max_hz`` seconds, the newest state wins.

    ``mark()`` says something changed; ``due(now)`` is True at most once per period and only if
    something changed since the last push, so a burst at 100 Hz becomes pushes at ``max_hz`` and the
    last change is always pushed (on the first ``due`` call after the period), never lost. Pure: the
    caller passes the clock.
    """

    def __init__(self, max_hz: float = 10.0) -> None:
        if not max_hz > 0:
            raise ValueError(f"max_hz must be > 0, got {max_hz!r}")
        self.period = 1.0 / max_hz
        self._last = -math.inf
        self._dirty = False
        self.marked = 0
        self.pushed = 0

    def mark(self) -> None:
        self._dirty = True
        self.marked += 1

    def due(self, now: float) -> bool:
        if self._dirty and now - self._last >= self.period:
            self._last, self._dirty = now, False
            self.pushed += 1
            return True
        return False

    def wait_s(self, now: float, cap: float) -> float:
        """How long the caller may sleep before the next push could be due (at most ``cap``)."""
        if not self._dirty:
            return cap
        return max(0.0, min(cap, self._last + self.period - now))


class Series:
    """The newest ``window`` points ``[k, ...]`` of one chart, in step order (a late step is dropped)."""

    def __init__(self, window: int) -> None:
        self.points: deque[list[Any]] = deque(maxlen=window)

    def add(self, point: list[Any]) -> None:
        if self.points and point[0] <= self.points[-1][0]:
            return
        self.points.append(point)

    def since(self, k: int | None) -> list[list[Any]]:
        """Points with a step after ``k`` (all of them for ``None``)."""
        if k is None:
            return list(self.points)
        out = []
        for p in reversed(self.points):
            if p[0] <= k:
                break
            out.append(p)
        out.reverse()
        return out

    @property
    def last_k(self) -> int | None:
        return self.points[-1][0] if self.points else None


@dataclass
class SensorView:
    """One row of the sensor table."""

    i: int
    name: str
    status: str = "trusted"
    since: int | None = None           # step the current status began
    reason: str | None = None          # why it is quarantined (chi2, exclusion...) or was readmitted
    statistic: float | None = None     # of the quarantine decision
    threshold: float | None = None
    requested_by: str | None = None    # who readmitted it
    stat: float | None = None          # the current test statistic and threshold
    limit: float | None = None
    used: bool = True

    def as_dict(self) -> dict[str, Any]:
        return {"i": self.i, "name": self.name, "status": self.status, "since": self.since,
                "reason": self.reason, "statistic": sig(self.statistic), "threshold": sig(self.threshold),
                "requested_by": self.requested_by, "stat": sig(self.stat), "limit": sig(self.limit),
                "used": self.used}


@dataclass
class _Rate:
    """Steps per second over the last ``span`` seconds of (time, step) pairs."""

    span: float = 2.0
    marks: deque[tuple[float, int]] = field(default_factory=deque)

    def add(self, t: float, k: int) -> None:
        self.marks.append((t, k))
        while len(self.marks) > 2 and self.marks[-1][0] - self.marks[0][0] > self.span:
            self.marks.popleft()

    def value(self) -> float | None:
        if len(self.marks) < 2:
            return None
        (t0, k0), (t1, k1) = self.marks[0], self.marks[-1]
        return (k1 - k0) / (t1 - t0) if t1 > t0 else None


def _ints(values: Any) -> list[int]:
    if not isinstance(values, (list, tuple, np.ndarray)):
        return []
    return [int(v) for v in values if isinstance(v, (int, np.integer)) and not isinstance(v, bool)]


def _floats(values: Any, m: int) -> list[float | None]:
    if not isinstance(values, (list, tuple, np.ndarray)) or len(values) != m:
        return [None] * m
    return [sig(v) for v in values]


def _explanations(value: Any, n: Any = None) -> list[list[int]] | None:
    """Explanations as sensor lists: from a list of lists (events), or from the fused estimate's
    fixed-size array (rows padded with -1, the first ``n_accepted`` rows used)."""
    if isinstance(value, np.ndarray) and value.ndim == 2:
        rows = value[: n if isinstance(n, int) else len(value)]
        return [[int(s) for s in row if s >= 0] for row in rows]
    if not isinstance(value, (list, tuple)):
        return None
    out = []
    for c in value:
        if isinstance(c, (list, tuple, np.ndarray)):
            out.append([s for s in _ints(c) if s >= 0])
    return out


def _norm(a: Any, b: Any) -> float | None:
    try:
        d = np.subtract(np.asarray(a, float), np.asarray(b, float))
    except (TypeError, ValueError):
        return None
    v = float(np.linalg.norm(d))
    return v if math.isfinite(v) else None


class ConsoleState:
    """Everything the page shows, built from what the console received and read.

    Parameters
    ----------
    names : sequence of str
        Sensor names, in index order (``m = len(names)``).
    window : int
        Steps kept per chart.
    mode : str
        ``"live"`` or ``"replay"`` (shown on the page).
    deployment : str
        Shown on the page.
    """

    def __init__(self, names: Sequence[str], *, window: int = 600, mode: str = "live", deployment: str = "") -> None:
        if window < 2:
            raise ValueError(f"window must be >= 2 steps, got {window}")
        self.names = tuple(str(n) for n in names)
        self.m = len(self.names)
        self.mode, self.deployment = mode, deployment
        self.sensors = [SensorView(i, n) for i, n in enumerate(self.names)]
        self.chi2, self.central, self.error = Series(window), Series(window), Series(window)
        self.step: int | None = None
        self.time: float | None = None
        self.fused_count = 0
        self.degraded = False
        self.central_now: dict[str, Any] = {"stat": None, "threshold": None, "alarm": False, "alarms": 0}
        self.central_threshold: float | None = None
        self.explanations: dict[str, Any] | None = None
        self.resilient: dict[str, Any] | None = None
        self.last_error: dict[str, Any] | None = None
        self.faults: dict[str, Any] = {"deadline_misses": 0, "late": 0, "missing": [], "input_missing": False,
                                       "rejected": {}, "records": 0, "record_step": None, "final": False}
        self.events: deque[dict[str, Any]] = deque(maxlen=MAX_EVENTS)
        self.audit: list[dict[str, Any]] = []
        self.audit_version = 0                                   # +1 whenever the audit view changes
        self.console: dict[str, Any] = {}
        self._rate = _Rate()
        self._estimates: dict[int, tuple[Any, Any, Any]] = {}   # k -> (x, x_kf, x_resilient) awaiting truth
        self._truth: dict[int, Any] = {}                         # k -> x awaiting the estimate
        self._pending_reason: dict[int, dict[str, Any]] = {}

    # ---- inputs ------------------------------------------------------------------------------

    def on_fused(self, k: int, body: Mapping[str, Any], t: float) -> None:
        """A fused estimate of step ``k`` (the opened body), received at wall time ``t``."""
        k = int(k)
        if self.step is not None and k <= self.step:
            return  # a late or repeated step: the page already moved on
        self.step, self.time = k, float(t)
        self.fused_count += 1
        self._rate.add(float(t), k)
        m = self.m
        quarantined = set(_ints(body.get("quarantined")))
        used = set(_ints(body.get("used")))
        stats, thr = _floats(body.get("stats"), m), _floats(body.get("thresholds"), m)
        for s in self.sensors:
            s.stat, s.limit, s.used = stats[s.i], thr[s.i], s.i in used
            if s.i in quarantined:
                if s.status != "quarantined":
                    self._enter_quarantine(s, k)
            else:
                if s.status == "quarantined":   # readmitted (the event says by whom, if it came)
                    s.status, s.since, s.statistic, s.threshold = "trusted", k, None, None
                    s.reason = s.reason if s.reason and s.reason.startswith("readmit") else "readmitted"
                alarmed = s.stat is not None and s.limit is not None and s.stat > s.limit
                new = "alarmed" if alarmed else "trusted"
                if new != s.status:
                    s.status, s.since = new, k
                    if new == "alarmed":
                        s.reason = "chi2"
        self.degraded = bool(body.get("degraded", False))
        if body.get("central_threshold") is not None:
            self.central_threshold = sig(body.get("central_threshold"))
        alarm = bool(body.get("central_alarm", False))
        self.central_now = {**self.central_now, "alarm": alarm, "alarms": self.central_now["alarms"] + alarm}
        if "central_stat" in body:
            self._central_point(k, body.get("central_stat"))
        self.chi2.add([k, stats, thr])
        self._fused_extras(k, body)
        x_res = body.get("x_resilient") if body.get("resilient") is not None else None
        self._estimates[k] = (body.get("x"), body.get("x_kf"), x_res)
        if k in self._truth:
            self._error(k, self._truth.pop(k))
        for j in [j for j in self._estimates if j < k - 4096]:
            del self._estimates[j]

    def _enter_quarantine(self, s: SensorView, k: int) -> None:
        s.status, s.since, s.requested_by = "quarantined", k, None
        pending = self._pending_reason.pop(s.i, None)
        if pending is not None:
            s.since = pending["step"] if pending["step"] is not None else k
            s.reason, s.statistic, s.threshold = pending["reason"], pending["statistic"], pending["threshold"]
        else:
            s.reason, s.statistic, s.threshold = None, s.stat, s.limit

    def _fused_extras(self, k: int, body: Mapping[str, Any]) -> None:
        acc = body.get("explanations", body.get("accepted"))
        expl = _explanations(acc, body.get("n_accepted"))
        if expl is not None:
            n = body.get("n_accepted")
            self.explanations = {"step": k, "accepted": expl[:16],
                                 "n_accepted": int(n) if isinstance(n, int) else len(expl), "from": "fused"}
        if "resilient" in body:
            self.resilient = {"step": k, "on": bool(body.get("resilient")),
                              "source": body.get("resilient_source") if isinstance(body.get("resilient_source"),
                                                                                    str) else None,
                              "radius": sig(body.get("resilient_radius")),
                              "safe": body.get("safe") if isinstance(body.get("safe"), str) else None}

    def on_event(self, body: Mapping[str, Any]) -> None:
        """An event (the opened ``event`` body, or an audit row in a replay)."""
        step = body.get("step")
        step = int(step) if isinstance(step, (int, np.integer)) and not isinstance(step, bool) else None
        action, reason = str(body.get("action", "")), str(body.get("reason", ""))
        sensor = body.get("sensor")
        sensor = int(sensor) if isinstance(sensor, (int, np.integer)) and not isinstance(sensor, bool) else None
        evidence = body.get("evidence") if isinstance(body.get("evidence"), Mapping) else {}
        detail = body.get("detail") if isinstance(body.get("detail"), Mapping) else {}
        who = body.get("requested_by") or detail.get("requested_by")
        ev = {"step": step, "sensor": sensor, "action": action, "reason": reason,
              "statistic": sig(body.get("statistic")), "threshold": sig(body.get("threshold")),
              "requested_by": who if isinstance(who, str) else None}
        self.events.appendleft(ev)
        accepted = _explanations(evidence.get("accepted", detail.get("accepted")))
        if accepted is not None:
            n = evidence.get("n_accepted", detail.get("n_accepted"))
            self.explanations = {"step": step, "accepted": accepted[:16],
                                 "n_accepted": int(n) if isinstance(n, int) else len(accepted),
                                 "from": f"event:{action}"}
        if action in ("resilient_on", "resilient_off"):
            self.resilient = {**(self.resilient or {}), "step": step, "on": action == "resilient_on"}
        if action == "alarm" and reason == "central" and ev["threshold"] is not None:
            self.central_threshold = ev["threshold"]
        if sensor is None or not 0 <= sensor < self.m:
            return
        s = self.sensors[sensor]
        if action == "quarantine":
            info = {"step": step, "reason": reason, "statistic": ev["statistic"], "threshold": ev["threshold"]}
            if s.status == "quarantined":
                s.reason, s.statistic, s.threshold = reason, ev["statistic"], ev["threshold"]
                if step is not None:
                    s.since = step
            elif self.step is not None and step is not None and step <= self.step:
                self._pending_reason[sensor] = info
                self._enter_quarantine(s, step)
            else:  # the event came before the fused estimate that shows it
                self._pending_reason[sensor] = info
        elif action == "readmit":
            self._pending_reason.pop(sensor, None)
            s.status, s.statistic, s.threshold = "trusted", None, None
            s.since = step if step is not None else s.since
            s.reason = f"readmit ({reason})"
            s.requested_by = ev["requested_by"]

    def on_record(self, rec: Mapping[str, Any], *, as_fused: bool = False) -> None:
        """A record of fusion's JSONL file; ``as_fused`` (a replay) also takes it as the fused estimate."""
        if rec.get("final"):
            self.faults.update(deadline_misses=int(rec.get("deadline_misses", self.faults["deadline_misses"])),
                               late=int(rec.get("late", self.faults["late"])), final=True)
            if isinstance(rec.get("rejected"), Mapping):
                self.faults["rejected"] = {str(k): int(v) for k, v in rec["rejected"].items()}
            return
        k = rec.get("k")
        if not isinstance(k, int):
            return
        f = self.faults
        f["records"] += 1
        f["record_step"] = k
        f["deadline_misses"] += bool(rec.get("deadline_miss"))
        f["missing"] = _ints(rec.get("missing"))
        f["input_missing"] = bool(rec.get("input_missing", False))
        if isinstance(rec.get("late"), int):
            f["late"] = rec["late"]
        if isinstance(rec.get("rejected"), Mapping):
            f["rejected"] = {str(r): int(n) for r, n in rec["rejected"].items()}
        if rec.get("central_threshold") is not None:
            self.central_threshold = sig(rec.get("central_threshold"))
        if as_fused:
            body = dict(rec)
            body["x"] = rec.get("x_fused")
            self.on_fused(k, body, float(rec.get("t", 0.0)))
            return
        # Live: the fused body carries no centralized statistic (yet); fusion's record of k does.
        if "central_stat" in rec:
            self._central_point(k, rec.get("central_stat"))

    def _central_point(self, k: int, stat: Any) -> None:
        if self.central.last_k is not None and k <= self.central.last_k:
            return
        self.central.add([k, sig(stat), self.central_threshold])
        self.central_now = {**self.central_now, "stat": sig(stat), "threshold": self.central_threshold,
                            "step": k}

    def on_truth(self, rec: Mapping[str, Any]) -> None:
        """A record of the plant's ground truth (``k``, ``x``)."""
        k = rec.get("k")
        if not isinstance(k, int) or "x" not in rec:
            return
        if k in self._estimates:
            self._error(k, rec["x"])
        elif self.step is None or k > self.step:
            self._truth[k] = rec["x"]
            for j in [j for j in self._truth if j < k - 4096]:
                del self._truth[j]

    def _error(self, k: int, x_true: Any) -> None:
        x, x_kf, x_res = self._estimates.pop(k)
        ef, ek = _norm(x_true, x), _norm(x_true, x_kf)
        er = _norm(x_true, x_res) if x_res is not None else None
        for j in [j for j in self._estimates if j < k]:
            del self._estimates[j]
        self.last_error = {"step": k, "fused": sig(ef), "central": sig(ek), "resilient": sig(er)}
        self.error.add([k, sig(ef), sig(ek), sig(er)])

    def set_audit(self, rows: Iterable[Mapping[str, Any]]) -> None:
        """The audit log, newest first: the newest ``MAX_AUDIT`` rows, and also the newest ``MAX_AUDIT``
        that are not centralized alarms (one per step during an attack; they would push the quarantines
        and readmissions off the page)."""
        out: list[dict[str, Any]] = []
        n_all = n_other = 0
        for r in rows:
            central = r.get("action") == "alarm" and r.get("sensor") is None
            if n_all >= MAX_AUDIT and (central or n_other >= MAX_AUDIT):
                if n_other >= MAX_AUDIT:
                    break
                continue
            n_all += 1
            n_other += not central
            detail = r.get("detail")
            parsed: Any = None
            if isinstance(detail, str) and detail:
                try:
                    parsed = json.loads(detail)
                except json.JSONDecodeError:
                    parsed = detail
            out.append({"id": r.get("id"), "step": r.get("step"), "time": clean(r.get("time")),
                        "sensor": r.get("sensor"), "action": r.get("action"), "reason": r.get("reason"),
                        "statistic": sig(r.get("statistic")), "threshold": sig(r.get("threshold")),
                        "detail": clean(parsed)})
        if out != self.audit:
            self.audit, self.audit_version = out, self.audit_version + 1

    # ---- output ------------------------------------------------------------------------------

    def view(self) -> dict[str, Any]:
        """The page's state (no series)."""
        return clean({
            "mode": self.mode, "deployment": self.deployment, "step": self.step, "time": self.time,
            "rate_hz": sig(self._rate.value(), 3), "received": self.fused_count, "names": list(self.names),
            "sensors": [s.as_dict() for s in self.sensors], "central": dict(self.central_now),
            "degraded": self.degraded, "explanations": self.explanations, "resilient": self.resilient,
            "error": self.last_error, "faults": dict(self.faults), "audit": list(self.audit),
            "events": list(self.events), "console": dict(self.console),
        })

    def snapshot(self) -> dict[str, Any]:
        """The state and the whole window of every chart, copied: safe to hand to another thread."""
        return {"state": self.view(), "series": {name: list(sr.points) for name, sr in self.series().items()},
                "audit_version": self.audit_version}

    def series(self) -> dict[str, Series]:
        return {"chi2": self.chi2, "central": self.central, "error": self.error}


def frame_since(snapshot: Mapping[str, Any], since: Mapping[str, int | None] | None) -> dict[str, Any]:
    """The frame one page gets from ``snapshot``: the chart points after the steps it already has
    (``since``: chart name -> last step, ``None``: it has nothing and gets everything, ``reset``).
    The audit rows are left out (the page keeps the ones it has) when ``since["audit"]`` is the
    snapshot's ``audit_version``: they change rarely and are the biggest part of the state."""
    series: dict[str, list[Any]] = {}
    for name, points in snapshot["series"].items():
        last = None if since is None else since.get(name)
        if last is None:
            series[name] = list(points)
            continue
        i = len(points)
        while i > 0 and points[i - 1][0] > last:
            i -= 1
        series[name] = points[i:]
    state = snapshot["state"]
    if since is not None and since.get("audit") == snapshot.get("audit_version"):
        state = {k: v for k, v in state.items() if k != "audit"}
    return {"state": state, "series": clean(series), "reset": since is None}
