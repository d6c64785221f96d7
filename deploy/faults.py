"""Fault injection for a running deployment, as data, and checkers that judge the recorded history.

Shape (after Blockade and Jepsen): a fault is a frozen value (:class:`Fault`: which service or link,
what, when, for how long); an injector turns it into *actions* (:class:`Action`: a verb and its
arguments: a launcher call, an HTTP request to Toxiproxy, an ``ip`` command) and hands each to an
injected *executor*, so a unit test can check the exact actions with a recording executor and no
process. :func:`run_timeline` applies a list of faults at their times and records every injection
and heal, with wall-clock stamps, into a :class:`History`; after the run the history also holds the
fusion recording, the plant recording (ground truth), the audit log and the launcher's events.
Checkers (``check_*``) read only the history and return :class:`Check` values with figures; nothing
is judged by sleeping and peeking.

Fault kinds (``Fault.kind``):

=============  ===================================================  ==================================
kind           applied                                              healed (after ``duration_s``)
=============  ===================================================  ==================================
``kill``       SIGKILL the instance's process group (a crash)       start it again, wait until ready
``stop``       SIGSTOP (a hang, a slow consumer)                    SIGCONT
``latency``    Toxiproxy latency + jitter toxics on its link        remove the toxics
``partition``  Toxiproxy ``timeout: 0`` toxics (blackhole)          remove them (closes the link)
``netns``      ``ip link set <veth> down`` (namespace partition)    ``ip link set <veth> up``
``mesh``       the veth pair between two hosts' namespaces down     both ends up again
               (target ``"a:b"``; :class:`MeshInjector`)
=============  ===================================================  ==================================
"""

from __future__ import annotations

import signal
import sqlite3
import subprocess
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from itertools import pairwise
from pathlib import Path
from typing import Any

from mtd.report import read_jsonl

__all__ = [
    "Fault", "Action", "History", "Check", "ProcessInjector", "LinkInjector", "NetnsInjector", "MeshInjector",
    "run_timeline", "load_history", "check_no_honest_quarantine", "check_audit_exactly_once",
    "check_modes_agree", "check_estimates_continue", "check_recovery", "check_quarantine_intact",
    "check_clock_not_stalled", "check_schedule_events", "check_rerouted", "check_fused_again", "figures",
    "FAULT_KINDS",
]

FAULT_KINDS = ("kill", "stop", "latency", "partition", "netns", "mesh")


@dataclass(frozen=True)
class Fault:
    """One fault: ``kind`` on ``target`` (an instance name, or the instance whose link is faulted),
    ``at_s`` seconds after the timeline starts, healed ``duration_s`` later (``None``: never)."""

    kind: str
    target: str
    at_s: float = 0.0
    duration_s: float | None = None
    params: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.kind not in FAULT_KINDS:
            raise ValueError(f"fault kind must be one of {FAULT_KINDS}, got {self.kind!r}")
        if self.at_s < 0 or (self.duration_s is not None and self.duration_s < 0):
            raise ValueError(f"fault times must be >= 0, got at_s={self.at_s}, duration_s={self.duration_s}")

    @property
    def label(self) -> str:
        extra = ",".join(f"{k}={v}" for k, v in sorted(self.params.items()))
        dur = "" if self.duration_s is None else f" {self.duration_s:g}s"
        return f"{self.kind}({self.target}{', ' + extra if extra else ''}){dur}"


@dataclass(frozen=True)
class Action:
    """One thing an executor does: ``verb`` with ``args`` (e.g. ``("kill", ("victim", 9))``,
    ``("http", ("POST", "/proxies/victim/toxics", {...}))``, ``("run", (["ip", "link", ...],))``)."""

    verb: str
    args: tuple[Any, ...] = ()


Executor = Callable[[Action], Any]


class ProcessInjector:
    """Process faults through the launcher (``deploy.launcher.Deployment``).

    The default executor calls the deployment's methods; pass ``executor`` to record actions instead.
    """

    def __init__(self, deployment: Any = None, executor: Executor | None = None) -> None:
        self.deployment = deployment
        self.executor = executor or self._execute

    def _execute(self, action: Action) -> Any:
        dep = self.deployment
        if action.verb == "kill":
            name, sig = action.args
            return dep.kill(name, sig, wait=True)
        if action.verb == "start":
            (name,) = action.args
            pid = dep.start(name, wait=True, timeout=30)
            return pid
        if action.verb == "stop":
            return dep.stop(action.args[0])
        if action.verb == "cont":
            return dep.cont(action.args[0])
        raise ValueError(f"unknown process action {action.verb!r}")

    def apply(self, fault: Fault) -> list[Action]:
        if fault.kind == "kill":
            actions = [Action("kill", (fault.target, int(fault.params.get("signal", signal.SIGKILL))))]
        elif fault.kind == "stop":
            actions = [Action("stop", (fault.target,))]
        else:
            raise ValueError(f"not a process fault: {fault.kind}")
        for a in actions:
            self.executor(a)
        return actions

    def heal(self, fault: Fault) -> list[Action]:
        actions = [Action("start", (fault.target,))] if fault.kind == "kill" else [Action("cont", (fault.target,))]
        for a in actions:
            self.executor(a)
        return actions


class LinkInjector:
    """Link faults on one Toxiproxy proxy per target (``deploy.toxiproxy.Toxiproxy``). The proxy of a
    target is named like the target; toxics act on both directions."""

    def __init__(self, toxiproxy: Any) -> None:
        self.toxiproxy = toxiproxy

    def _toxics(self, fault: Fault) -> list[tuple[str, str, dict[str, Any], str]]:
        if fault.kind == "latency":
            attrs = {"latency": int(fault.params.get("latency_ms", 30)), "jitter": int(fault.params.get("jitter_ms", 10))}
            kind = "latency"
        elif fault.kind == "partition":
            attrs, kind = {"timeout": 0}, "timeout"
        else:
            raise ValueError(f"not a link fault: {fault.kind}")
        return [(f"{fault.kind}_{stream}", kind, attrs, stream) for stream in ("downstream", "upstream")]

    def apply(self, fault: Fault) -> list[Action]:
        return [self.toxiproxy.add_toxic(fault.target, name, kind, attrs, stream=stream)
                for name, kind, attrs, stream in self._toxics(fault)]

    def heal(self, fault: Fault) -> list[Action]:
        return [self.toxiproxy.remove_toxic(fault.target, name) for name, _, _, _ in self._toxics(fault)]


class NetnsInjector:
    """Partition of a network namespace: the host end of its veth pair goes down, then up again."""

    def __init__(self, veth: str, executor: Executor | None = None) -> None:
        self.veth = veth
        self.executor = executor or _run_action

    def apply(self, fault: Fault) -> list[Action]:
        actions = [Action("run", (["ip", "link", "set", self.veth, "down"],))]
        for a in actions:
            self.executor(a)
        return actions

    def heal(self, fault: Fault) -> list[Action]:
        actions = [Action("run", (["ip", "link", "set", self.veth, "up"],))]
        for a in actions:
            self.executor(a)
        return actions


class MeshInjector:
    """Partition between two hosts of a namespace mesh (``deploy.netns.NetnsMesh``): the target
    ``"a:b"`` names the hosts; both ends of their veth pair go down, then up again. Their routers lose
    each other after the lease; the others' links stay up, so the router mesh may route around it."""

    def __init__(self, mesh: Any, executor: Executor | None = None) -> None:
        self.mesh = mesh
        self.executor = executor or mesh.executor

    @staticmethod
    def hosts(fault: Fault) -> tuple[str, str]:
        a, sep, b = fault.target.partition(":")
        if not sep or not a or not b:
            raise ValueError(f"a mesh fault's target is 'hostA:hostB', got {fault.target!r}")
        return a, b

    def apply(self, fault: Fault) -> list[Action]:
        actions = self.mesh.partition_actions(*self.hosts(fault))
        for a in actions:
            self.executor(a)
        return actions

    def heal(self, fault: Fault) -> list[Action]:
        actions = self.mesh.heal_actions(*self.hosts(fault))
        for a in actions:
            self.executor(a)
        return actions


def _run_action(action: Action) -> Any:
    if action.verb != "run":
        raise ValueError(f"unknown action {action.verb!r}")
    (argv,) = action.args
    return subprocess.run(list(argv), check=True, capture_output=True, text=True, timeout=10)


# --------------------------------------------------------------------------------------------------
# History
# --------------------------------------------------------------------------------------------------


@dataclass
class History:
    """Everything judged after a run. ``faults``: one dict per fault (label, kind, target, injected,
    healed, actions); ``fusion``/``plant``: the JSONL records (per step); ``plant_events``: plant records
    that are events (``schedule_exhausted``, ``schedule_restored``); ``audit``: rows of the audit log;
    ``launcher``: the launcher's events; ``attacked``: the attacked sensors; ``epoch_length``."""

    attacked: tuple[int, ...] = ()
    epoch_length: int = 30
    faults: list[dict[str, Any]] = field(default_factory=list)
    fusion: list[dict[str, Any]] = field(default_factory=list)
    fusion_final: list[dict[str, Any]] = field(default_factory=list)
    plant: list[dict[str, Any]] = field(default_factory=list)
    plant_events: list[dict[str, Any]] = field(default_factory=list)
    audit: list[dict[str, Any]] = field(default_factory=list)
    launcher: list[dict[str, Any]] = field(default_factory=list)
    notes: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {"attacked": list(self.attacked), "epoch_length": self.epoch_length, "faults": self.faults,
                "plant_events": self.plant_events, "audit": self.audit, "launcher": self.launcher,
                "notes": self.notes, "fusion_steps": len(self.fusion), "plant_steps": len(self.plant)}


def run_timeline(faults: Sequence[Fault], injectors: Mapping[str, Any], history: History, *,
                 clock: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] = time.sleep,
                 wall: Callable[[], float] = time.time, settle_s: float = 0.0) -> History:
    """Apply each fault at ``at_s`` and heal it ``duration_s`` later; record what was done and when.

    ``injectors`` maps a fault kind to its injector (``apply(fault)``/``heal(fault)`` -> actions).
    ``settle_s``: how long to keep going after the last heal. Injection times are wall-clock
    (``time.time()``) so they line up with the services' recordings.
    """
    start = clock()
    plan: list[tuple[float, str, int]] = []
    for i, f in enumerate(faults):
        plan.append((f.at_s, "apply", i))
        if f.duration_s is not None:
            plan.append((f.at_s + f.duration_s, "heal", i))
    plan.sort(key=lambda item: (item[0], item[1] != "heal"))
    entries = [{"label": f.label, "kind": f.kind, "target": f.target, "params": dict(f.params),
                "planned_duration_s": f.duration_s, "injected": None, "healed": None, "healed_done": None,
                "actions": []} for f in faults]
    history.faults.extend(entries)
    for at, what, i in plan:
        delay = start + at - clock()
        if delay > 0:
            sleep(delay)
        fault, entry = faults[i], entries[i]
        injector = injectors[fault.kind]
        t0 = wall()
        actions = injector.apply(fault) if what == "apply" else injector.heal(fault)
        entry["injected" if what == "apply" else "healed"] = t0
        if what == "heal":
            entry["healed_done"] = wall()
        entry["actions"].extend([a.verb, list(_plain(a.args))] for a in actions)
    if settle_s > 0:
        sleep(settle_s)
    return history


def _plain(value: Any) -> Any:
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    return str(value)


def _read_jsonl(path: Path) -> list[dict[str, Any]]:
    """The records of a recording, none if the service never wrote one."""
    return read_jsonl(path) if path.exists() else []


def load_history(history: History, run_dir: Path, launcher_events: Sequence[Any] = ()) -> History:
    """Fill ``history`` from the run folder (fusion.jsonl, plant.jsonl, audit.sqlite) and launcher events."""
    fusion = _read_jsonl(run_dir / "fusion.jsonl")
    history.fusion = [r for r in fusion if "k" in r]
    history.fusion_final = [r for r in fusion if r.get("final")]
    plant = _read_jsonl(run_dir / "plant.jsonl")
    history.plant = [r for r in plant if "x" in r]
    history.plant_events = [r for r in plant if "event" in r]
    db = run_dir / "audit.sqlite"
    if db.exists():
        with sqlite3.connect(db) as conn:
            conn.row_factory = sqlite3.Row
            history.audit = [dict(r) for r in conn.execute("SELECT * FROM audit ORDER BY id")]
    history.launcher = [{"time": e.time, "instance": e.instance, "kind": e.kind, "pid": e.pid, "detail": e.detail}
                        for e in launcher_events]
    return history


# --------------------------------------------------------------------------------------------------
# Checkers
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Check:
    name: str
    ok: bool
    detail: str
    figures: Mapping[str, Any] = field(default_factory=dict)


def _fresh(history: History, max_age_s: float = 1.0) -> list[dict[str, Any]]:
    """Fusion records produced within ``max_age_s`` of their plant step (not a later catch-up)."""
    t_plant = {r["k"]: r.get("t") for r in history.plant}
    out = []
    for r in history.fusion:
        tp = t_plant.get(r["k"])
        if tp is None or r.get("t") is None or r["t"] - tp <= max_age_s:
            out.append(r)
    return out


def honest(history: History, m: int = 10) -> set[int]:
    return set(range(m)) - set(history.attacked)


def check_no_honest_quarantine(history: History) -> Check:
    """No honest sensor is ever quarantined (fusion records and audit log)."""
    bad = {s for r in history.fusion for s in r["quarantined"] if s not in history.attacked}
    bad |= {row["sensor"] for row in history.audit if row["action"] == "quarantine"
            and row["sensor"] is not None and row["sensor"] not in history.attacked}
    identified = set(history.fusion[-1]["quarantined"]) if history.fusion else set()
    return Check("no honest quarantine", not bad, f"honest quarantined {sorted(bad)}; "
                 f"attacked identified {sorted(identified & set(history.attacked))}",
                 {"honest_quarantines": len(bad), "attacked_identified": len(identified & set(history.attacked))})


def check_audit_exactly_once(history: History) -> Check:
    """Each (step, sensor, action, reason) at most once in the audit log, each recorded event in it, and
    no sensor quarantined twice (no readmission happens in the fault suite)."""
    keys = [(r["step"], r["sensor"], r["action"], r["reason"]) for r in history.audit]
    dups = len(keys) - len(set(keys))
    recorded = {tuple(e) for r in history.fusion for e in r["events"]}
    missing = sorted(recorded - set(keys))
    quarantines = [r["sensor"] for r in history.audit if r["action"] == "quarantine"]
    twice = sorted({s for s in quarantines if quarantines.count(s) > 1})
    ok = dups == 0 and not missing and not twice
    return Check("audit exactly once", ok, f"{len(keys)} rows, {dups} duplicates, {len(missing)} recorded events "
                 f"missing, quarantined twice {twice}", {"audit_rows": len(keys), "audit_duplicates": dups})


def check_modes_agree(history: History) -> Check:
    """Fusion used the plant's mode at every step it processed."""
    plant_mode = {r["k"]: r["mode"] for r in history.plant}
    bad = [r["k"] for r in history.fusion if r["k"] in plant_mode and plant_mode[r["k"]] != r["mode"]]
    return Check("modes agree", not bad, f"{len(bad)} steps where fusion's mode differs from the plant's",
                 {"mode_disagreements": len(bad)})


def check_estimates_continue(history: History, t_from: float, t_to: float, *, max_gap_s: float = 1.0) -> Check:
    """During [t_from, t_to] fusion kept publishing fresh estimates: no gap longer than ``max_gap_s``."""
    times = sorted(r["t"] for r in _fresh(history) if t_from <= r["t"] <= t_to)
    gaps = [b - a for a, b in zip([t_from, *times], [*times, t_to], strict=True)]
    worst = max(gaps) if gaps else t_to - t_from
    degraded = sum(1 for r in history.fusion if t_from <= r["t"] <= t_to and r["degraded"])
    return Check("fused estimate continues", worst <= max_gap_s,
                 f"longest gap {worst:.2f} s during the fault; {degraded} degraded steps",
                 {"longest_gap_s": round(worst, 3), "degraded_steps": degraded})


def check_recovery(history: History, t_back: float, *, within_steps: int | None = None,
                   plant_time: bool = False) -> Check:
    """After ``t_back`` (fault healed and the service ready), fusion is at full strength again: a fresh
    record that uses every honest sensor, within one epoch (``within_steps``) of steps.

    ``plant_time``: judge the data path instead of fusion's pace: the first plant step taken at or after
    ``t_back`` that fusion fused with every honest sensor, whenever fusion recorded it, within
    ``within_steps`` plant steps; ``recovery_s`` is then measured in the plant's time and fusion's lag
    on that step is the figure ``fusion_lag_s`` (a loaded machine makes fusion lag; that is not the
    network's recovery)."""
    full = honest(history)
    within = within_steps if within_steps is not None else history.epoch_length
    if plant_time:
        return _recovery_in_plant_time(history, t_back, full, within)
    after = [r for r in _fresh(history) if r["t"] >= t_back]
    if not after:
        return Check("full strength within one epoch", False, "no fresh fused estimate after recovery",
                     {"recovery_s": None, "recovery_steps": None})
    k0 = after[0]["k"]
    first = next((r for r in after if full <= set(r["used"])), None)
    if first is None:
        return Check("full strength within one epoch", False,
                     f"honest sensors never all used again after step {k0}", {"recovery_s": None,
                                                                               "recovery_steps": None})
    steps = first["k"] - k0
    secs = first["t"] - t_back
    return Check("full strength within one epoch", steps <= within,
                 f"all honest sensors used again {secs:.2f} s / {steps} steps after the fault ended "
                 f"(limit {within} steps)", {"recovery_s": round(secs, 3), "recovery_steps": steps})


def _recovery_in_plant_time(history: History, t_back: float, full: set[int], within: int) -> Check:
    name = "full strength within one epoch (plant time)"
    t_plant = {r["k"]: r["t"] for r in history.plant if "t" in r}
    k_back = next((r["k"] for r in history.plant if r.get("t", 0) >= t_back), None)
    first = next((r for r in sorted(history.fusion, key=lambda r: r["k"])
                  if k_back is not None and r["k"] >= k_back and full <= set(r["used"])), None)
    if first is None or first["k"] not in t_plant:
        return Check(name, False, "no plant step after the fault ended was fused with every honest sensor",
                     {"recovery_s": None, "recovery_steps": None, "fusion_lag_s": None})
    steps = first["k"] - k_back
    secs = t_plant[first["k"]] - t_back
    lag = first["t"] - t_plant[first["k"]]
    return Check(name, steps <= within,
                 f"the first step fused with all honest sensors was taken {secs:.2f} s / {steps} steps after the "
                 f"fault ended (limit {within} steps); fusion recorded it {lag:.2f} s after the plant's step",
                 {"recovery_s": round(secs, 3), "recovery_steps": steps, "fusion_lag_s": round(lag, 3)})


def check_quarantine_intact(history: History, t_back: float) -> Check:
    """The first fused record after ``t_back`` (a restarted fusion) has the quarantine set of the last
    record before the fault, and says it resumed."""
    before = [r for r in history.fusion if r["t"] < t_back]
    after = [r for r in history.fusion if r["t"] >= t_back]
    if not before or not after:
        return Check("quarantine set intact", False, "no records on both sides of the restart")
    q0, q1 = set(before[-1]["quarantined"]), set(after[0]["quarantined"])
    resumed = bool(after[0].get("resumed"))
    gap = after[0]["k"] - before[-1]["k"] - 1
    return Check("quarantine set intact", q0 <= q1 and resumed,
                 f"before {sorted(q0)}, after resume {sorted(q1)}, resumed flag {resumed}, resumed at step "
                 f"{after[0]['k']} ({gap} steps after the last one recorded before)", {"resume_gap_steps": gap})


def check_clock_not_stalled(history: History, t_from: float, t_to: float, *, max_gap_s: float = 0.25) -> Check:
    """The plant (the physical clock) kept stepping during [t_from, t_to]: no gap over ``max_gap_s``."""
    times = sorted(r["t"] for r in history.plant if t_from <= r["t"] <= t_to)
    gaps = [b - a for a, b in pairwise(times)]
    worst = max(gaps) if gaps else t_to - t_from
    return Check("plant not stalled", worst <= max_gap_s and len(times) > 1,
                 f"longest gap between plant steps {worst * 1000:.0f} ms during the fault ({len(times)} steps)",
                 {"plant_longest_gap_s": round(worst, 3)})


def check_schedule_events(history: History, *, expect_exhausted: bool) -> Check:
    """Commands ran out (the plant raised ``schedule_exhausted`` and later ``schedule_restored``) exactly
    when expected."""
    ex = [e for e in history.plant_events if e["event"] == "schedule_exhausted"]
    re_ = [e for e in history.plant_events if e["event"] == "schedule_restored"]
    stall = sum(e.get("waited_s", 0.0) for e in re_)
    if expect_exhausted:
        ok = bool(ex) and len(re_) >= len(ex)
        detail = f"{len(ex)} schedule_exhausted, {len(re_)} schedule_restored events; clock halted {stall:.2f} s"
    else:
        ok = not ex
        detail = f"no switching command ran out ({len(ex)} schedule_exhausted events)"
    return Check("schedule exhaustion " + ("raised" if expect_exhausted else "never happens"), ok, detail,
                 {"schedule_stall_s": round(stall, 3)})


def check_rerouted(history: History, t_from: float, t_to: float) -> Check:
    """While a link is down from ``t_from`` to ``t_to``, fusion gets back to full strength (every honest
    sensor used) and stays there until ``t_to``: the data found another path. Judged per plant step
    taken in that window (whenever fusion recorded it), so fusion's own lag does not count. Figures:
    ``reroute_s`` (plant time from the fault to the first full-strength step after the last one short of
    an honest sensor; 0 if none was short), ``steps_short`` (steps short of an honest sensor)."""
    full = honest(history)
    t_plant = {r["k"]: r["t"] for r in history.plant if "t" in r}
    during = sorted((r for r in history.fusion if r["k"] in t_plant and t_from < t_plant[r["k"]] <= t_to),
                    key=lambda r: r["k"])
    short = [r for r in during if not full <= set(r["used"])]
    after = [r for r in during if not short or r["k"] > short[-1]["k"]]
    if not during or not after:
        return Check("rerouted during the partition", False,
                     f"fusion was short of an honest sensor until the link came back ({len(short)} of "
                     f"{len(during)} steps during the {t_to - t_from:.1f} s partition)",
                     {"reroute_s": None, "steps_short": len(short)})
    secs = t_plant[after[0]["k"]] - t_from if short else 0.0
    return Check("rerouted during the partition", True,
                 f"every honest sensor fused again from the step taken {secs:.2f} s after the link went down until "
                 f"it came back ({len(short)} of {len(during)} steps short before that)",
                 {"reroute_s": round(secs, 3), "steps_short": len(short)})


def check_fused_again(history: History, t_back: float, *, within_s: float) -> Check:
    """After ``t_back`` (a healed link, a restarted router) the data path is back: the first plant step
    taken at or after ``t_back`` that fusion fused with a sensor (whenever fusion got to it) was taken
    within ``within_s`` seconds of ``t_back``. Judged in the plant's time, so a fusion that lags behind
    the plant (a loaded machine) does not hide or fake a path; its lag is a figure of its own.

    Figures: ``fused_again_s`` (plant time of that step minus ``t_back``), ``fused_again_steps`` (plant
    steps from ``t_back`` to it), ``fusion_lag_s`` (how long after the plant's step fusion recorded it)."""
    t_plant = {r["k"]: r["t"] for r in history.plant if "t" in r}
    k_back = next((r["k"] for r in history.plant if r.get("t", 0) >= t_back), None)
    first = next((r for r in sorted(history.fusion, key=lambda r: r["k"])
                  if k_back is not None and r["k"] >= k_back and r["used"]), None)
    if first is None or first["k"] not in t_plant:
        return Check("fused again", False, "no plant step after the fault ended was fused with a sensor",
                     {"fused_again_s": None, "fused_again_steps": None, "fusion_lag_s": None})
    secs = t_plant[first["k"]] - t_back
    lag = first["t"] - t_plant[first["k"]]
    steps = first["k"] - k_back
    return Check("fused again", secs <= within_s,
                 f"the first step fused with a sensor was taken {secs:.2f} s / {steps} steps after the fault ended "
                 f"(limit {within_s:g} s); fusion recorded it {lag:.2f} s after the plant's step",
                 {"fused_again_s": round(secs, 3), "fused_again_steps": steps, "fusion_lag_s": round(lag, 3)})


def figures(history: History, t_from: float | None = None, t_to: float | None = None) -> dict[str, Any]:
    """Figures of the run after ``t_from`` (default: the first fault) and before ``t_to`` (default: the
    end): steps without a fused estimate (plant steps with no fresh fusion record, or none using any
    sensor), messages lost (estimates that never reached fusion, plus readings a sensor never got and
    skipped), honest quarantines."""
    if t_from is None:
        t_from = min((f["injected"] for f in history.faults if f["injected"]), default=0.0)
    fresh = {r["k"]: r for r in _fresh(history)}
    plant_steps = [r["k"] for r in history.plant if r.get("t", 0) >= t_from and (t_to is None or r.get("t", 0) < t_to)]
    if plant_steps and t_to is None:
        plant_steps = plant_steps[:-5]  # the last steps may still be in flight when the run stopped
    without = sum(1 for k in plant_steps if k not in fresh or not fresh[k]["used"])
    first_k = plant_steps[0] if plant_steps else None
    last_k = plant_steps[-1] if plant_steps else None
    window = [r for r in history.fusion if first_k is not None and first_k <= r["k"] <= last_k]
    late = {(k, s) for r in history.fusion for k, s in r.get("late_from", [])}
    missing = {(r["k"], s) for r in window for s in r["missing"]}
    lost_est = len(missing - late)
    skipped = sum(len(r.get("skipped", [])) for r in window)
    corrected = sum(len(r.get("corrections", [])) for r in (history.fusion if t_to is None else window))
    honest_q = check_no_honest_quarantine(history).figures["honest_quarantines"]
    return {"steps_without_fused_estimate": without, "estimates_lost": lost_est,
            "readings_skipped": skipped + corrected, "honest_quarantines": honest_q,
            "plant_steps": len(plant_steps)}
