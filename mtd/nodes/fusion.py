"""Fusion as a node: collects each step's estimates, detects, quarantines, fuses, controls; no I/O.

For step k it collects the entries of the sensor hosts' ``sensor/<h>/estimates`` messages (one per
host and step, :mod:`mtd.wire.estimates`) for the m sensors and ``plant/input`` k, until all
arrived (lockstep) or ``deadline_s`` after the first message of step k (realtime: a deadline miss;
the missing sensors are absent for the defender, which keeps the covariance bookkeeping equal to an
in-process run fed the same delivered data). Then ``Defender.step`` and, in this order: the
checkpoint (with the step's events), the audit rows, ``fusion/control`` (the plant waits on it in
lockstep), ``fusion/estimate``, ``fusion/event``, the next step's data-independent part
(``Defender.prepare``), the step's record. The protocol rules are docs/services.md "fusion".

Missing things become queries and the node waits in state: the mode of a step (``sched/epoch/<e>``,
retried every 0.5 s) and, in realtime, a lost input (``plant/history/input``, waited for at most
``INPUT_WAIT_S``; without it the step uses fusion's own last u, as a deadline miss).

Without a checkpoint, a fusion that finds the plant ``resync_after`` steps or more ahead of it (and has
fused nothing from data) joins the run at the plant's step (:meth:`FusionNode._join`: the ledger
rebuilt from the modes, the rest afresh). A sensor whose filter restarted from its prior (``since``)
has its ledger blocks reset and is held out for ``resync_warmup`` steps, then fused again
(:meth:`FusionNode._hold_out`). docs/services.md "Known gaps" says why and what was measured.

A host message authenticates all its entries with the host's one key; fusion's key file says which
sensors each host owns (:meth:`Keychain.hosts`). An entry for a sensor the host does not own (or one
named twice) is refused: counted as ``unknown_source``, logged, and audited (action ``refused``,
reason ``not_owned`` or ``repeated``, the host in the detail); the host's other entries stand. The
replay window is the host's stream (``sensor/<h>``).
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from typing import Any

import numpy as np

from mtd import wire
from mtd.control import input_plan
from mtd.defender import Defender, DefenderConfig, StepResult
from mtd.filters import ReducedModel, warmup_spread
from mtd.journal import LedgerJournal
from mtd.model import Model
from mtd.seal import seal
from mtd.wire.estimates import HostLayout, parse_estimates

from .actions import Action, Audit, Checkpoint, Message, Publish, Query, Record, Stop
from .base import TIMER_ROUNDING_S, Node, SeqFn
from .protocol import Keychain, ModeBook, Topics, control_body, finite_or_zero, ordinal, parse_input

__all__ = ["FusionNode", "FusionSettings", "ACCEPTED_SENT", "NodeConfigError"]

NODE = "fusion"
#: Accepted explanations sent in the fused estimate, at most (a fixed-size array, so that the body's
#: size does not follow how many are accepted).
ACCEPTED_SENT = 16
#: Realtime: how long a step waits for the reply to its query of a lost input.
INPUT_WAIT_S = 0.2
#: A fusion without a checkpoint whose first plant input is at this step or later joined a run under
#: way: it fuses from there on (:meth:`FusionNode._join`) instead of fusing every step it missed with no
#: data (the sensors' rule, mtd.nodes.sensor.RESYNC_AFTER).
RESYNC_AFTER = 50
#: ... rebuilding the ledger by its recursion over at most this many steps before (it forgets its start
#: geometrically: about 1e-13 after 100 steps of the paper model).
RESYNC_WARMUP = 256
#: A rebuilt ledger farther than this from a shorter rebuild (mtd.filters.warmup_spread) is said to be so.
RESYNC_SPREAD = 1e-9
#: A fresh fusion whose sensors are far ahead waits this long at most for a plant input to say where the
#: run is, before it fuses the steps it missed with no data.
JOIN_WAIT_S = 2.0


class NodeConfigError(ValueError):
    """A node cannot run with the keys or model it was given (the message says what to do)."""


@dataclass(frozen=True, kw_only=True)
class FusionSettings:
    """What the fusion node needs of its service's options."""

    defender: DefenderConfig
    lockstep: bool = True
    deadline_s: float = 0.2
    steps: int = 0
    lead: int = 2
    journal_horizon: int = 1024
    checkpoint: bool = False     # emit a Checkpoint after every step, before its audit and publications
    #: the exclusion bank's candidate attacked sets (None: every set of <= q sensors; grid models: unions
    #: of <= q trust units, mtd.grid.unit_candidates)
    candidates: tuple[tuple[int, ...], ...] | None = None
    #: without a checkpoint, join a run whose plant is at this step or later (RESYNC_AFTER)
    resync_after: int = RESYNC_AFTER
    resync_warmup: int = RESYNC_WARMUP
    #: with feedback: steps of planned inputs sent with each control (mtd.control.input_plan; 0: none)
    plan_steps: int = 0


def _num(x: float | None) -> float | None:
    """A finite float, or None (the wire refuses NaN/Inf; an operator readmission has no statistic)."""
    if x is None:
        return None
    x = float(x)
    return x if np.isfinite(x) else None


def _plain(value: Any) -> Any:
    """A notice's detail as wire values: numpy scalars and arrays to Python, non-finite floats to None."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, np.ndarray)):
        return [_plain(v) for v in (value.tolist() if isinstance(value, np.ndarray) else value)]
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return _num(float(value))
    return value if value is None or isinstance(value, str) else str(value)


def _accepted_array(accepted: tuple[tuple[int, ...], ...], q: int) -> np.ndarray:
    """(ACCEPTED_SENT, q) int64: each accepted explanation's sensors, padded with -1."""
    out = np.full((ACCEPTED_SENT, max(q, 1)), -1, dtype=np.int64)
    for row, expl in enumerate(accepted[:ACCEPTED_SENT]):
        out[row, :len(expl)] = expl
    return out


def audit_row(k: int, body: dict[str, Any]) -> dict[str, Any]:
    """The audit-log row of one event body."""
    row = {"step": k, "sensor": body.get("sensor"), "action": body["action"], "reason": body["reason"],
           "statistic": body.get("statistic"), "threshold": body.get("threshold")}
    if body.get("evidence"):
        row["detail"] = json.dumps(body["evidence"], separators=(",", ":"))
    elif body.get("requested_by"):
        row["detail"] = json.dumps({"requested_by": body["requested_by"], "requested_at": body.get("requested_at")},
                                   separators=(",", ":"))
    return row


class FusionNode(Node):
    """Fusion's state and decisions. ``defender`` and ``journal`` hold the mathematics' state."""

    role = "fusion"

    def __init__(self, model: Model, reduced: list[ReducedModel], keys: Keychain, topics: Topics,
                 settings: FusionSettings, next_seq: SeqFn) -> None:
        super().__init__(next_seq)
        self.model, self.reduced, self.topics, self.cfg = model, reduced, topics, settings
        m = model.m
        hosts = keys.hosts("read")
        owner = {s: h for h, ids in hosts.items() for s in ids}
        missing = [i for i in range(m) if i not in owner]
        if missing or len(owner) != sum(map(len, hosts.values())) or max(owner, default=-1) >= m:
            raise NodeConfigError(f"fusion.key does not give each of the {m} sensors exactly one host (no host for "
                                  f"{missing}; hosts {dict(sorted(hosts.items()))}): run mtd keys init for a "
                                  f"deployment of {m} sensors")
        self.keys = keys
        #: first step of the current stretch of non-finite estimates (None: the last one was finite)
        self.nonfinite_since: int | None = None
        self.defender = Defender(model, settings.defender, reduced,
                                 candidates=None if settings.candidates is None else list(settings.candidates))
        # width of the accepted-explanations array: the largest candidate set (q sensors, or q units' meters)
        self.excl_q = (max(map(len, self.defender.exclusion.candidates), default=0)
                       if self.defender.exclusion is not None else 0)
        self.book = ModeBook(keys, self.receiver, epoch_length=model.epoch_length, lead=settings.lead,
                             n_modes=model.n_modes, topics=topics, sign_query=self._epoch_query)
        self.index = {name: i for i, name in enumerate(model.sensor_names)}
        # One key, layout (owned sensors, body shapes) and replay window per sensor host.
        self.hosts = hosts
        self.host_keys = {h: keys.ring(f"estimates/{h}", f"sensor-{h}") for h in hosts}
        self.layouts = {h: HostLayout(ids, tuple(reduced[i].dim for i in ids)) for h, ids in hosts.items()}
        self.host_shapes = {h: lay.shapes() for h, lay in self.layouts.items()}
        self.plant_keys = keys.ring("input", "plant")
        # The operator's commands come from the operator's tool or from the console acting on its behalf.
        self.operator_keys = {who: keys.key("admin") for who in ("operator", "console")}
        self.fused_key, self.control_key, self.event_key = (keys.key(s, "write") for s in ("fused", "control", "event"))
        # Collected messages, by step.
        self.estimates: dict[int, dict[int, tuple[np.ndarray, float, float, bool]]] = {}
        self.inputs: dict[int, np.ndarray | None] = {}
        self.first_seen: dict[int, float] = {}
        self.input_asked: dict[int, float] = {}     # step -> until when its history query is awaited
        self.next_input_query = -float("inf")
        self.newest_input = -1
        self.readmit_requests: list[tuple[int, int, str]] = []
        # Progress and counters.
        self.next_k = 0
        self.last_u: np.ndarray | None = None
        self.late = 0
        self.deadline_misses = 0
        # Skips and the ledger journal (docs/services.md "Update mask", "Ledger journal and replay").
        self.journal = LedgerJournal(self.defender.ledger, m, horizon=settings.journal_horizon)
        self.applied_through = [-1] * m             # skip ranges of sensor s applied up to this step
        self.future_skips: list[set[int]] = [set() for _ in range(m)]   # steps >= next_k s reported skipped
        # Sensors whose ledger blocks are reset (a filter restarted from its prior, or a correction too
        # old for the journal) and not fused until the blocks forgot it: sensor -> first step fused
        # again (None: the reset is still to be applied at the next step). ``since_seen``: the restart
        # step each sensor last reported, so that a report is acted on once.
        self.held_out: dict[int, int | None] = {}
        self.since_seen: dict[int, int] = {}
        self._hold_reasons: dict[int, tuple[str, dict[str, Any]]] = {}
        self.last_reset: dict[int, int] = {}
        self._resync_bodies: list[dict[str, Any]] = []
        self.late_from: list[list[int]] = []        # (step, sensor) of estimates after their step was done
        self.corrections: list[list[int]] = []      # (step, sensor) whose mask was corrected to "skipped"
        self.pending_events: list[dict[str, Any]] = []   # rows of the step being checkpointed
        self.resumed = False
        # Joining a run under way (no checkpoint): whether a step was fused with data yet, the step joined at.
        self.restored = False
        self.fused_data = False
        self.joining: int | None = None
        self._joined: list[int] | None = None      # [first warm-up step, step joined], for the next record
        self._join_wait_from: float | None = None   # when a fresh fusion began to wait for the plant's step

    # ------------------------------------------------------------------ queries
    def _query_payload(self, step: int) -> bytes:
        return self.keys.sealed_query(NODE, self.next_seq(), step, step // self.model.epoch_length)

    def _epoch_query(self, e: int, _reached: bool) -> bytes:
        return self._query_payload(e * self.model.epoch_length)

    # ------------------------------------------------------------------ checkpoint
    def checkpoint_state(self) -> dict[str, Any]:
        return {"version": 1, "next_k": self.next_k, "last_u": self.last_u, "defender": self.defender.checkpoint(),
                "journal": self.journal.state(), "applied_through": list(self.applied_through),
                "future_skips": [sorted(j for j in js if j >= self.next_k) for js in self.future_skips],
                "held_out": [[s, -1 if j is None else j] for s, j in sorted(self.held_out.items())],
                "since_seen": sorted(self.since_seen.items()), "last_reset": sorted(self.last_reset.items()),
                "late": self.late,
                "deadline_misses": self.deadline_misses,
                "pending_events": [dict(r) for r in self.pending_events]}

    def _checkpoint(self) -> None:
        if self.cfg.checkpoint:
            self._emit(Checkpoint(self.checkpoint_state()))

    def restore(self, state: dict[str, Any]) -> list[Action]:
        """Resume from a checkpoint: the state, and the last step's events audited again (a no-op for
        those that made it: the audit log keeps each event once)."""
        self.defender.restore(state["defender"])
        self.journal.restore(state["journal"], state["defender"]["ledger"])
        self.next_k = int(state["next_k"])
        self.last_u = state["last_u"]
        self.applied_through = [int(x) for x in state["applied_through"]]
        self.future_skips = [{int(j) for j in js} for js in state["future_skips"]]
        # (a checkpoint from before the hold-out kept sensors "unsynced" for good: reset them now)
        held = state.get("held_out", [[x, -1] for x in state.get("unsynced", [])])
        self.held_out = {int(s): None if int(j) < 0 else int(j) for s, j in held}
        self.since_seen = {int(s): int(j) for s, j in state.get("since_seen", [])}
        self.last_reset = {int(s): int(j) for s, j in state.get("last_reset", [])}
        self.late, self.deadline_misses = int(state["late"]), int(state["deadline_misses"])
        self.resumed = self.restored = True
        self._emit(*(Audit(ev) for ev in state["pending_events"]))
        quarantined = self.defender.quarantine.state()["quarantined"].nonzero()[0].tolist()
        self._log("fusion.resumed", next_step=self.next_k, quarantined=list(quarantined),
                  reaudited=len(state["pending_events"]), journal_from=self.journal.oldest)
        return self._take()

    # ------------------------------------------------------------------ start
    def subscriptions(self) -> list[tuple[str, str]]:
        t = self.topics
        return [(t.switch, "switch"), (t.input, "input"), (t.estimates, "estimate"), (t.admin, "admin")]

    def start(self, now: float) -> list[Action]:
        self._log("fusion.detector", describe=self.defender.detectors.describe())
        self._log("fusion.detector", describe=self.defender.central_detector.describe(self.model.m))
        self._emit(*self.book.prime(self.next_k, now))
        return self._take()

    def primed(self, now: float) -> bool:
        return not self.book.missing(self.next_k)

    # ------------------------------------------------------------------ messages
    def _handle(self, msg: Message, now: float) -> None:
        if msg.tag == "switch":
            self.book.offer(msg.payload)
        elif msg.tag == "input":
            self._on_input(msg.payload, now)
        elif msg.tag == "estimate":
            self._on_estimate(msg.key, msg.payload, now)
        elif msg.tag == "admin":
            self._on_admin(msg.key, msg.payload)
        elif msg.tag == "reply:inputs":
            self._on_input_reply(msg.payload)
        elif msg.tag.startswith("reply:"):
            self.book.on_reply_tag(msg.tag[len("reply:"):], msg.payload)

    def _seen(self, k: int, now: float) -> bool:
        if k < self.next_k:
            self.late += 1
            return False
        self.first_seen.setdefault(k, now)
        return True

    def _on_input(self, payload: bytes, now: float) -> None:
        env = self.receiver.accept(payload, self.plant_keys, expect_type="input", stream="plant/input",
                                   shapes={"u": (self.model.p,)}, source="plant")
        if env is None:
            return
        try:
            u = parse_input(env.body)
        except wire.WireError as err:
            self.receiver.reject("field", "plant/input", str(err))
            return
        self.book.advance(env.step)
        self.newest_input = max(self.newest_input, env.step)
        if self._seen(env.step, now):
            self.inputs[env.step] = u

    def _on_input_reply(self, payload: bytes) -> None:
        # The byte-identical plant/input of a step asked for: it bypasses the replay window (an old
        # message is what was asked for) and must be for a step still to come.
        env = self.receiver.accept(payload, self.plant_keys, expect_type="input", stream="plant/history/input",
                                   shapes={"u": (self.model.p,)}, source="plant", replay=False)
        if env is None:
            return
        try:
            u = parse_input(env.body)
        except wire.WireError as err:
            self.receiver.reject("field", "plant/history/input", str(err))
            return
        if env.step >= self.next_k:
            self.inputs.setdefault(env.step, u)

    def _on_estimate(self, key: str, payload: bytes, now: float) -> None:
        parts = key.split("/")
        host = parts[-2] if len(parts) >= 2 else None
        if host not in self.layouts:
            self.receiver.reject("unknown_source", key, "estimates of an unknown sensor host")
            return
        stream = f"sensor/{host}"
        env = self.receiver.accept(payload, self.host_keys[host], expect_type="estimate", stream=stream,
                                   shapes=self.host_shapes[host], source=f"sensor-{host}")
        if env is None:
            return
        try:
            entries, refused = parse_estimates(env.body, env.step, self.layouts[host])
        except wire.WireError as err:
            self.receiver.reject(err.reason, stream, str(err))
            return
        for s, why in refused:
            self._refuse(env.step, host, s, why)
        seen = bool(entries) and self._seen(env.step, now)
        for e in entries:
            s = e.sensor
            if e.since > 0 and self.since_seen.get(s) != e.since:
                # The sensor's filter restarted from the prior (a restart without checkpoint, or it
                # diverged): its cross-covariances with the others are unknown until the ledger forgets.
                self.since_seen[s] = e.since
                self._hold_out(s, env.step, "sensor_restarted", since=e.since)
            self._learn_skips(s, env.step, e.updated, e.skipped)
            if seen:
                self.estimates.setdefault(env.step, {})[s] = (np.array(e.zeta), e.z, e.y, e.updated)
            else:
                self.late_from.append([env.step, s])

    def _refuse(self, k: int, host: str, s: int, why: str) -> None:
        """An authenticated host message names sensor ``s`` it does not own (or twice): the entry is
        refused, counted, logged and audited (once per step, sensor and reason: the audit log's index)."""
        detail = f"host {host} sent an entry for sensor {s} ({why})"
        self.receiver.reject("unknown_source", f"sensor/{host}", detail)
        sensor = s if 0 <= s < self.model.m else None
        self._emit(Audit({"step": k, "sensor": sensor, "action": "refused", "reason": why, "statistic": None,
                          "threshold": None, "detail": json.dumps({"host": host, "sensor": s}, separators=(",", ":"))}))

    def _learn_skips(self, s: int, k: int, updated: bool, ranges: list[tuple[int, int]]) -> None:
        """What sensor s says it did: at step k (``updated``) and in the ``skipped`` ranges."""
        steps = [(k, updated)] if k < self.next_k else []
        for a, b in ranges:
            if b <= self.applied_through[s]:
                continue
            steps.extend((j, False) for j in range(max(a, self.applied_through[s] + 1), b + 1))
            self.applied_through[s] = b
        for j, upd in steps:
            if j >= self.next_k:
                if not upd:
                    self.future_skips[s].add(j)
                continue
            result = self.journal.correct(j, s, upd)
            if result == "changed" and not upd:
                self.corrections.append([j, s])
            elif result == "too_old" and s not in self.held_out and j >= self.last_reset.get(s, -1):
                # (a correction for a step before the sensor's last reset changes nothing: the reset wiped it)
                self._hold_out(s, j, "journal_too_old", journal_from=self.journal.oldest)

    def _hold_out(self, s: int, k: int, why: str, **detail: Any) -> None:
        """Reset sensor s's ledger blocks at the next step fused and fuse it again ``resync_warmup``
        steps later (the recursion forgets where the blocks restarted; about 1e-13 after 100 steps of
        the paper model): the sensor's re-synchronization. Said when asked and when applied."""
        self.held_out[s] = None
        self._log("fusion.sensor_held_out", logging.WARNING, sensor=s, step=k, why=why, **detail)
        self._hold_reasons[s] = (why, {str(key): _plain(v) for key, v in detail.items()})

    def _apply_resets(self, k: int) -> tuple[int, ...]:
        """The resets asked for since the last step, applied before step k: the blocks, the audit row
        and the event (action ``resync``), and the step from which each sensor is fused again."""
        resets = tuple(sorted(s for s, j in self.held_out.items() if j is None))
        for s in resets:
            self.defender.reset_sensor(s)
            self.held_out[s] = k + self.cfg.resync_warmup
            self.last_reset[s] = k
            why, detail = self._hold_reasons.pop(s, ("sensor_restarted", {}))
            body = {"step": k, "sensor": s, "sensor_name": self.model.sensor_names[s], "action": "resync",
                    "reason": why, "statistic": None, "threshold": None,
                    "evidence": {**detail, "fused_again_at": k + self.cfg.resync_warmup}}
            self._resync_bodies.append(body)
        return resets

    def _held(self, k: int) -> set[int]:
        """Sensors not fused at step k (held out; released from the step they may be fused again)."""
        for s in [s for s, j in self.held_out.items() if j is not None and k >= j]:
            del self.held_out[s]
            self._log("fusion.sensor_fused_again", sensor=s, step=k)
        return set(self.held_out)

    def _on_admin(self, key: str, payload: bytes) -> None:
        if key != self.topics.readmit:
            self.receiver.reject("admin_key", key, "unknown admin command")
            return
        env = self.receiver.accept(payload, self.operator_keys, expect_type="admin", stream="admin/readmit")
        if env is None:
            return
        raw, who = env.body.get("sensor"), env.body.get("operator", "")
        s = ordinal(raw)
        if s is None or not s < self.model.m:
            self.receiver.reject("field", "admin/readmit", f"bad sensor {raw!r}")
            return
        if not isinstance(who, str) or len(who) > 64:
            self.receiver.reject("field", "admin/readmit", "operator must be a str of at most 64 characters")
            return
        # Who asked: the sending node (operator tool or console) and the person it names, if any.
        self.readmit_requests.append((env.step, s, f"{env.source}:{who}" if who else env.source))

    # ------------------------------------------------------------------ steps
    @property
    def done(self) -> bool:
        return self.cfg.steps != 0 and self.next_k >= self.cfg.steps

    def _complete(self, k: int) -> bool:
        return k in self.inputs and len(self.estimates.get(k, {})) == self.model.m

    def _ready(self, k: int, now: float) -> bool:
        if self._complete(k):
            return True
        if self.cfg.lockstep:
            return False
        started = [t for j, t in self.first_seen.items() if j >= k]
        return bool(started) and now - min(started) >= self.cfg.deadline_s

    def wait_s(self, now: float) -> float:
        """Until the next timer: a realtime deadline of a pending step (fused at its deadline, not at
        the next poll), the end of a wait for a lost input; else 50 ms (a message wakes the runtime
        anyway; the mode book's 0.5 s retries need no finer clock)."""
        timers = [0.05]
        if self._join_wait_from is not None and not self.fused_data:
            timers.append(self._join_wait_from + JOIN_WAIT_S - now)
        if not self.cfg.lockstep:
            started = [t for j, t in self.first_seen.items() if j >= self.next_k]
            if started:
                timers.append(min(started) + self.cfg.deadline_s - now)
            timers += [t - now for t in self.input_asked.values()]
        # Only timers not yet past (within float rounding: "now - t0 >= d" and "t0 + d - now <= 0" can
        # disagree in the last bit): one that passed earlier was acted on by the last due(), and a step
        # that waits for its mode must not make the runtime poll without pause.
        return max(0.0, min(t for t in timers if t > -TIMER_ROUNDING_S))

    def _input_or_wait(self, k: int, now: float) -> bool:
        """Realtime, input k missing at k's deadline: ask the plant's history (at most every 0.2 s) and
        wait up to INPUT_WAIT_S for the reply. True when step k may go on (with or without it)."""
        if k in self.inputs or self.cfg.lockstep:
            return True
        if k in self.input_asked:
            return now >= self.input_asked[k]
        if self.newest_input <= k or now < self.next_input_query:
            return True
        self.next_input_query = now + INPUT_WAIT_S
        last = self.newest_input - 1
        for j in range(k, last + 1):
            self.input_asked[j] = now + INPUT_WAIT_S
        self._emit(Query(self.topics.input_history(k, last), self._query_payload(k), "inputs", INPUT_WAIT_S))
        return False

    def due(self, now: float) -> list[Action]:
        self._readmissions()
        if (self.joining is None and not self.restored and not self.fused_data
                and self.newest_input - self.next_k >= self.cfg.resync_after):
            self.joining = self.newest_input
        if self.joining is None and self._waiting_for_the_plant(now):
            return self._take()
        if self.joining is not None and not self._join(max(self.joining, self.newest_input), now):
            return self._take()
        while not self.done and self._ready(self.next_k, now):
            k = self.next_k
            if not self._input_or_wait(k, now):
                break
            mode, prev = self.book.mode(k), (self.book.mode(k - 1) if k else None)
            if mode is None or (k and prev is None):
                self._emit(*self.book.need(k, now))
                break
            self._step(k, mode, prev, now)
        if self.done:
            self._emit(Stop(0))
        return self._take()

    def _waiting_for_the_plant(self, now: float) -> bool:
        """A fresh fusion (no checkpoint, nothing fused from data) holding estimates ``resync_after``
        steps or more ahead of its next step, but no plant input that far: the run is under way and the
        plant's inputs are late or lost. It waits (at most JOIN_WAIT_S) for one to join at, instead of
        fusing every step it missed with no data. The sensors' steps only make it wait: a sensor host
        must not choose where fusion joins."""
        if (self.restored or self.fused_data or not self.estimates
                or max(self.estimates) - self.next_k < self.cfg.resync_after):
            return False
        if self._join_wait_from is None:
            self._join_wait_from = now
            self._log("fusion.waiting_for_plant", logging.WARNING, next_step=self.next_k,
                      sensors_at=max(self.estimates), newest_input=self.newest_input)
        return now - self._join_wait_from < JOIN_WAIT_S

    def _join(self, k0: int, now: float) -> bool:
        """Join a run under way at step ``k0``, having no checkpoint: the newest plant input seen when
        the modes it needs are in (the trusted plant, not a sensor host, says where the run is, and a
        replayed old input cannot hold fusion back: the live plant's newer ones move k0 on).

        The ledger depends only on the modes (and update masks): it is rebuilt by its recursion from the
        prior over the ``resync_warmup`` steps before k0, every sensor taken as updated, and recorded in
        the journal, so skips the sensors report for those steps are replayed as usual (those reported
        before the join too). Everything that depends on data starts afresh (:meth:`Defender.rejoin`);
        skips before the warm-up are ignored (the recursion forgot them). Waits for the modes of those
        epochs (queries); False until it has joined. Said in the log, the audit log and a
        ``fusion/event`` (action ``resync``, reason ``no_checkpoint``)."""
        N, m = self.model.epoch_length, self.model.m
        first = max(0, k0 - self.cfg.resync_warmup)
        missing = [e for e in range(first // N, k0 // N + 1) if e not in self.book.modes]
        if missing:
            for e in missing:
                self._emit(*self.book.ask(e, now))
            return False
        modes = {j: self.book.mode(j) for j in range(first, k0)}
        steps = [(int(modes[j]), int(modes[j - 1]) if j > first else None) for j in range(first, k0)]  # type: ignore[arg-type]
        ones = np.ones(m, dtype=bool)
        # (a fusion that already fused steps with no data, from step 0, starts its ledger and journal again)
        self.defender.ledger.P = self.defender.ledger.gains = None
        self.journal = LedgerJournal(self.defender.ledger, m, horizon=self.cfg.journal_horizon)
        for j, (mode, prev) in zip(range(first, k0), steps, strict=True):
            self.journal.record(j, mode, prev, ones)
            self.defender.ledger.step(mode, prev, ones)
        # From step 0 the rebuild is the exact recursion; later, its distance from a shorter rebuild.
        P = self.defender.ledger.P
        spread = 0.0 if first == 0 or P is None else warmup_spread(self.model, self.reduced, steps, P)
        self.defender.rejoin()
        self.next_k, self.joining, self.fused_data = k0, None, True
        self.last_u = None              # (a fusion that fused steps with no data: their inputs mean nothing)
        self._joined = [first, k0]
        # Skips the sensors reported before the join, for warm-up steps: corrections (replayed at the next
        # step); older ones are forgotten with the recursion's start.
        for s in range(m):
            for j in sorted(x for x in self.future_skips[s] if first <= x < k0):
                self.journal.correct(j, s, False)
            self.future_skips[s] = {x for x in self.future_skips[s] if x >= k0}
        self.applied_through = [max(a, first - 1) for a in self.applied_through]
        for table in (self.estimates, self.inputs, self.first_seen):
            for j in [j for j in table if j < k0]:
                del table[j]
        converged = spread <= RESYNC_SPREAD
        self._log("fusion.joined", logging.WARNING if converged else logging.ERROR, step=k0, warmup=k0 - first,
                  spread=spread, why="no checkpoint: joined the run under way; quarantine and detector windows "
                  "start empty" + ("" if converged else "; the rebuilt ledger may not have converged"))
        body = {"step": k0, "sensor": None, "action": "resync", "reason": "no_checkpoint", "statistic": _num(spread),
                "threshold": RESYNC_SPREAD, "evidence": {"warmup": k0 - first, "spread": _num(spread)}}
        self._emit(Audit(audit_row(k0, body)))
        self._publish_event(k0, body)
        return True

    def _readmissions(self) -> None:
        k = self.next_k
        bodies = [{"step": k, "sensor": ev.sensor, "sensor_name": self.model.sensor_names[ev.sensor],
                   "action": ev.action, "reason": ev.reason, "statistic": _num(ev.statistic),
                   "threshold": _num(ev.threshold), "requested_at": k_req, "requested_by": who}
                  for k_req, s, who in self.readmit_requests for ev in self.defender.readmit(k, s)]
        self.readmit_requests.clear()
        if not bodies:
            return
        self.pending_events = [audit_row(k, body) for body in bodies]
        self._checkpoint()
        self._emit(*(Audit(audit_row(k, body)) for body in bodies))
        for body in bodies:
            self._publish_event(k, body)

    def _publish_event(self, k: int, body: dict[str, Any]) -> None:
        env = wire.Envelope("event", NODE, self.next_seq(), k, k // self.model.epoch_length, body)
        self._emit(Publish(self.topics.event, seal(env, self.event_key), block=True))
        self._log("fusion.event", **body)

    def _mask(self, k: int, got: dict[int, Any]) -> np.ndarray:
        """Which sensors updated at k: a message says so; for a missing one, what it reported in its
        skipped ranges so far, else "updated" (a lost or late message; corrected later by replay)."""
        mask = np.ones(self.model.m, dtype=bool)
        for s in range(self.model.m):
            mask[s] = got[s][3] if s in got else k not in self.future_skips[s]
            self.future_skips[s].discard(k)
        return mask

    def _step(self, k: int, mode: int, prev: int | None, now: float) -> None:
        m = self.model.m
        got = self.estimates.pop(k, {})
        complete = k in self.inputs and len(got) == m
        if not complete:
            self.deadline_misses += 1
        input_missing = k not in self.inputs
        u_prev = self.inputs.pop(k) if not input_missing else self.last_u
        mask = self._mask(k, got)
        replayed = self.journal.replay()
        self._resync_bodies = []
        resets = tuple(sorted(s for s, j in self.held_out.items() if j is None))
        self.journal.record(k, mode, prev, mask, resets=resets)
        self._apply_resets(k)
        held = self._held(k)
        use = {s: v for s, v in got.items() if v[3] and s not in held}
        est = {s: (use[s][0], use[s][1]) for s in sorted(use)}
        y = np.full(m, np.nan)
        for s in use:
            y[s] = use[s][2]
        res = self.defender.step(k, mode, prev, u_prev, est, y, updated=mask)
        events = self._resync_bodies + self._events(k, res)
        self.last_u = res.u
        self.first_seen.pop(k, None)
        self.input_asked = {j: t for j, t in self.input_asked.items() if j > k}
        self.next_k = k + 1
        # Checkpoint (with this step's events) before auditing: a crash in between re-audits them on
        # resume, and the audit log's unique index keeps each event exactly once.
        self.pending_events = [audit_row(k, ev) for ev in events]
        self._checkpoint()
        self._emit(*(Audit(audit_row(k, ev)) for ev in events))
        self._publish_step(k, res, events)
        for s in self.defender.ledger.unbounded():
            # a sensor silent for thousands of steps: its blocks restart (at the next step) before they
            # overflow and turn the whole ledger into NaN (CrossCovarianceLedger.unbounded)
            if s not in self.held_out:
                self._hold_out(s, k, "ledger_unbounded")
        # Off the critical path: the next step's data-independent part (ledger, fusion and centralized
        # gains, exclusion covariances), assuming every sensor delivers.
        if (next_mode := self.book.mode(k + 1)) is not None:
            self.defender.prepare(next_mode, mode)
        extra = {"deadline_miss": not complete, "missing": sorted(set(range(m)) - set(got)),
                 "input_missing": input_missing, "skipped": [int(s) for s in np.flatnonzero(~mask)],
                 "replayed": replayed, "held": sorted(held), "resets": list(resets)}
        self._emit(Record(self._record(k, mode, res, extra), at=now))
        self.late_from.clear()
        self.corrections.clear()
        self.resumed = False
        self._joined = None
        self.fused_data = self.fused_data or bool(use)

    def _events(self, k: int, res: StepResult) -> list[dict[str, Any]]:
        names = self.model.sensor_names
        events = [{"step": k, "sensor": ev.sensor, "sensor_name": names[ev.sensor], "action": ev.action,
                   "reason": ev.reason, "statistic": _num(ev.statistic), "threshold": _num(ev.threshold),
                   **({"evidence": ev.evidence} if ev.evidence else {})}
                  for ev in res.events]
        if res.central_alarm:
            events.append({"step": k, "sensor": None, "action": "alarm", "reason": "central",
                           "statistic": float(res.central_stat), "threshold": float(res.central_threshold)})
        # The defender's own mode changes: resilient estimate on/off (with the accepted explanations),
        # safe control on/off, float64 precision lost/back.
        events += [{"step": nt.step, "sensor": None, "action": nt.kind, "reason": "defender",
                    "statistic": None, "threshold": None, "evidence": _plain(nt.detail)}
                   for nt in res.notices]
        return events

    def _plan(self, k: int, res: StepResult) -> np.ndarray | None:
        """The inputs planned for k+1.. (mtd.control.input_plan) as far as the schedule is known and at
        most ``plan_steps``; None without feedback, while the safe policy acts (its inputs are not the
        nominal law), or when the plan is not finite (the wire could not carry it)."""
        H, L = self.cfg.plan_steps, self.defender.L
        if H <= 0 or res.u is None or L is None or res.safe:
            return None
        modes = []
        for j in range(k, k + H + 1):
            mode = self.book.mode(j)
            if mode is None:
                break
            modes.append(mode)
        if len(modes) < 2:
            return None
        plan = input_plan(self.model, L, self._published(res), res.u, modes)
        return plan if np.isfinite(plan).all() else None

    def _published(self, res: StepResult) -> np.ndarray:
        return res.x_resilient if res.x_resilient is not None else res.x_fused

    def _publish_step(self, k: int, res: StepResult, events: list[dict[str, Any]]) -> None:
        N, p = self.model.epoch_length, self.model.p
        P, P_ok = finite_or_zero(res.P_fused)
        stats, _ = finite_or_zero(res.stats)
        thr, _ = finite_or_zero(res.thresholds)
        body = {"x": res.x_fused, "P": P, "P_finite": P_ok, "x_kf": res.x_kf,
                "used": list(res.used), "quarantined": list(res.quarantined), "degraded": bool(res.degraded),
                "stats": stats, "thresholds": thr, "central_alarm": bool(res.central_alarm),
                "central_stat": _num(res.central_stat), "central_threshold": _num(res.central_threshold),
                # The estimate the attacked set cannot drive (docs/identification.md), what the feedback
                # acts on: x itself outside the window between alarm and identification.
                "x_resilient": finite_or_zero(self._published(res))[0], "resilient": bool(res.resilient),
                "resilient_source": res.resilient_source, "resilient_radius": _num(res.resilient_radius),
                "n_accepted": int(res.n_accepted), "accepted": _accepted_array(res.accepted, self.excl_q),
                "safe": res.safe or "", "precision_lost": bool(res.precision_lost)}
        block = self.cfg.lockstep
        if not (np.isfinite(res.x_fused).all() and np.isfinite(res.x_kf).all()
                and (res.u is None or np.isfinite(res.u).all())):
            # Nothing the wire cannot carry is sent, and fusion does not stop on numbers it computed:
            # the plant and observers see the step missing (the plant holds its input and counts it),
            # the local record keeps the numbers. Said once per stretch of such steps.
            if self.nonfinite_since is None:
                self.nonfinite_since = k
                self._log("fusion.nonfinite", logging.ERROR, step=k,
                          why="the fused estimate or the input is not finite: not published")
            for ev in events:
                self._publish_event(k, ev)
            return
        if self.nonfinite_since is not None:
            self._log("fusion.finite_again", logging.WARNING, step=k, since=self.nonfinite_since)
            self.nonfinite_since = None
        # The plant's input first (lockstep waits on it), then the estimate for observers.
        control = wire.Envelope("control", NODE, self.next_seq(), k, k // N,
                                control_body(res.u, p, self._plan(k, res), self.cfg.plan_steps))
        self._emit(Publish(self.topics.control, seal(control, self.control_key), block=block))
        fused = wire.Envelope("fused", NODE, self.next_seq(), k, k // N, body)
        self._emit(Publish(self.topics.fused, seal(fused, self.fused_key), block=block))
        for ev in events:
            self._publish_event(k, ev)

    def _record(self, k: int, mode: int, res: StepResult, extra: dict[str, Any]) -> dict[str, Any]:
        return {
            "k": k, "mode": mode, "x_fused": res.x_fused, "x_kf": res.x_kf,
            "used": list(res.used), "quarantined": list(res.quarantined), "degraded": bool(res.degraded),
            "stats": res.stats, "thresholds": res.thresholds, "central_stat": float(res.central_stat),
            "central_alarm": bool(res.central_alarm), "u": res.u, "deadline_miss": extra["deadline_miss"],
            "x_resilient": self._published(res), "resilient": bool(res.resilient),
            "resilient_source": res.resilient_source, "resilient_radius": _num(res.resilient_radius),
            "n_accepted": int(res.n_accepted), "safe": res.safe, "precision_lost": bool(res.precision_lost),
            "notices": [[nt.step, nt.kind] for nt in res.notices],
            "missing": extra["missing"], "input_missing": extra["input_missing"], "skipped": extra["skipped"],
            "unsynced": extra["held"], "resets": extra["resets"], "late_from": list(self.late_from),
            "corrections": list(self.corrections), "replayed": extra["replayed"], "resumed": self.resumed,
            "events": [[ev.step, ev.sensor, ev.action, ev.reason] for ev in res.events],
            "joined": self._joined,
            "rejected": self.receiver.rejects.as_dict(), "late": self.late,
        }

    def stop(self, now: float) -> list[Action]:
        totals: dict[str, Any] = {"steps_done": self.next_k, "deadline_misses": self.deadline_misses, "late": self.late,
                  "rejected": self.receiver.rejects.as_dict(), "ledger_replays": self.journal.replays}
        self._log("fusion.stopping", **totals)
        self._emit(Record({"final": True, **totals}))
        return self._take()
