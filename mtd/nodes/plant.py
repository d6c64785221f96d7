"""The plant as a node: the simulated physical world and the run's clock; no I/O.

Per step k: the mode of k's switching command (the plant never guesses one: with the command
missing it halts and queries, ``plant.schedule_exhausted`` after ``STALL_S``), ``plant/input`` (the
input u_{k-1} applied to reach x_k) and one ``plant/reading/<sensor>`` per sensor, then

- lockstep: waits for ``fusion/control`` of step k and advances with its u (``wait_fusion_s`` > 0
  bounds the wait: ``Stop(3)``);
- realtime: advances at the next tick of ``rate`` with the newest fused input of a step <= k, or
  holds the previous one. The input's age (k minus the step it was computed for) is in every truth
  record (``u_age``); an input older than ``STALE_AGE`` steps is said once (``plant.stale_input``,
  WARNING) and its end too (``plant.input_fresh``): feedback on a held input is a delay the loop may
  not survive (docs/bench.md "Soak").

A state that is no longer finite (an unstable mode run with no or stale input grows past float64)
ends the run: ``plant.diverged`` and ``Stop(4)``.

Truth ``(k, mode, x_k, u_k)`` is a ``Record`` only, written after the next step's messages are out.
It answers ``plant/history/input/<first>/<last>`` with the input messages it published (the last
``HISTORY`` steps) to a query sealed by a node that reads the input. docs/services.md "plant".
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
import numpy as np

from mtd import wire
from mtd.model import Model
from mtd.plant import Plant
from mtd.seal import seal

from .actions import Action, Done, Message, Publish, Record, Reply, Stop
from .base import Node, SeqFn
from .protocol import Keychain, ModeBook, Topics, input_body, parse_control

__all__ = ["PlantNode", "PlantSettings", "HISTORY", "STALL_S"]

NODE = "plant"
HISTORY = 4096      # steps of published inputs kept for plant/history/input queries
STALE_AGE = 1       # an applied input older than this many steps is reported (plant.stale_input)
STALL_S = 0.5       # waiting this long for a switching command is reported as schedule_exhausted


@dataclass(frozen=True, kw_only=True)
class PlantSettings:
    steps: int = 0
    lockstep: bool = True
    rate: float = 20.0
    lead: int = 2
    wait_fusion_s: float = 0.0


class PlantNode(Node):
    """The plant's state (``Plant``), its clock and what it published."""

    role = "plant"

    def __init__(self, model: Model, plant: Plant, keys: Keychain, topics: Topics, settings: PlantSettings,
                 next_seq: SeqFn) -> None:
        super().__init__(next_seq)
        self.model, self.plant, self.keys, self.topics, self.cfg = model, plant, keys, topics, settings
        N = model.epoch_length
        # The plant's queries for a missing epoch are sealed with its query key: they are how a
        # restarted scheduler learns the epoch of a plant that halted because the commands ran out.
        self.book = ModeBook(keys, self.receiver, epoch_length=N, lead=settings.lead, n_modes=model.n_modes,
                             topics=topics,
                             sign_query=lambda e, reached: keys.sealed_query(NODE, self.next_seq(), e * N, e,
                                                                              reached=reached))
        self.control_keys = keys.ring("control", "fusion")
        self.input_key = keys.key("input", "write")
        self.reading_keys = [keys.key(f"transducer/{s}", "write") for s in range(model.m)]
        self.fused_u: dict[int, np.ndarray | None] = {}
        self.plans: dict[int, np.ndarray] = {}          # step j -> planned inputs for j+1.. sent with j's control
        self.plan: tuple[int, np.ndarray] | None = None  # (j, plan) of the newest control applied (realtime)
        self.history: dict[int, bytes] = {}
        self.k = 0
        self.mode_k: int | None = None
        self.u_prev: np.ndarray | None = None
        self.x_k = plant.x.copy()
        self.phase = "emit"                  # emit step k, or wait to advance past it
        self.wait_since = 0.0
        self.next_tick: float | None = None
        self.stall_since: float | None = None
        self.stall_noted = False
        self.truth_pending: list[Record] = []
        self.u_from: int | None = None       # the step the applied input was computed for
        self.stale_since: int | None = None  # first step of the current stretch of stale input
        self.input_ages = {"none": 0, "0": 0, "1": 0, "older": 0}  # steps applied per input age

    def subscriptions(self) -> list[tuple[str, str]]:
        return [(self.topics.switch, "switch"), (self.topics.control, "control")]

    def queryables(self) -> list[tuple[str, str]]:
        return [(self.topics.input_histories, "history")]

    def publish_keys(self) -> list[str]:
        """Every key the plant publishes on (the runtime checks they have subscribers before step 0)."""
        return [self.topics.input] + [self.topics.reading(name) for name in self.model.sensor_names]

    def start(self, now: float) -> list[Action]:
        self._emit(*self.book.prime(0, now))
        return self._take()

    def primed(self, now: float) -> bool:
        return not self.book.missing(0)

    # ------------------------------------------------------------------ messages
    def _handle(self, msg: Message, now: float) -> None:
        if msg.tag == "switch":
            self.book.offer(msg.payload)
        elif msg.tag == "control":
            env = self.receiver.accept(msg.payload, self.control_keys, expect_type="control", stream="fusion/control",
                                       shapes={"u": (self.model.p,)}, source="fusion")
            if env is not None:
                try:
                    self.fused_u[env.step], plan = parse_control(env.body, self.model.p)
                    if plan is not None:
                        self.plans[env.step] = plan
                except wire.WireError as err:
                    self.receiver.reject("field", "fusion/control", str(err))
        elif msg.tag == "query:history" and msg.query_id is not None:
            self._answer_history(msg)
        elif msg.tag.startswith("reply:"):
            self.book.on_reply_tag(msg.tag[len("reply:"):], msg.payload)

    def _answer_history(self, msg: Message) -> None:
        # plant/history/input/<first>/<last>: the input messages as published (sealed, byte-identical),
        # only to a query sealed by a node that reads the input (a sensor or fusion).
        try:
            first, last = (int(x) for x in msg.key.rsplit("/", 2)[-2:])
        except ValueError:
            first, last = 0, -1
        if not msg.payload:
            self.receiver.reject("unauthenticated", "plant/history", "query without a sealed envelope")
            first, last = 0, -1
        elif self.receiver.accept(msg.payload, self.keys.query_key, expect_type="query",
                                  stream="plant/history") is None:
            first, last = 0, -1
        assert msg.query_id is not None  # a Message from a query carries its id
        for j in range(max(first, 0), min(last, first + HISTORY) + 1):
            if j in self.history:
                self._emit(Reply(msg.query_id, msg.key, self.history[j]))
        self._emit(Done(msg.query_id))

    # ------------------------------------------------------------------ clock
    @property
    def period(self) -> float:
        return 1.0 / self.cfg.rate

    def wait_s(self, now: float) -> float:
        if self.cfg.lockstep or self.next_tick is None or self.phase != "wait":
            return 0.05
        return min(0.05, max(0.0, self.next_tick - now))

    def due(self, now: float) -> list[Action]:
        while self.finished is None:
            if self.phase == "emit" and not self._emit_step(now):
                break
            if self.phase == "wait" and not self._advance(now):
                break
        return self._take()

    def _flush_truth(self) -> None:
        self._emit(*self.truth_pending)
        self.truth_pending.clear()

    def _stop(self, code: int) -> None:
        self.finished = code
        self._emit(Stop(code))

    def _note_stall(self, now: float) -> None:
        k, N = self.k, self.model.epoch_length
        if self.stall_since is None:
            self.stall_since = now
        if now - self.stall_since >= STALL_S and not self.stall_noted:
            # The commands ran out (the scheduler down longer than its lead): say so once.
            self.stall_noted = True
            self._log("plant.schedule_exhausted", logging.ERROR, step=k, epoch=k // N,
                      waited_s=round(now - self.stall_since, 3))
            self._flush_truth()
            self._emit(Record({"event": "schedule_exhausted", "k": k, "epoch": k // N}, at=now))

    def _emit_step(self, now: float) -> bool:
        """Publish step k's input and readings; False while it cannot (done, or no command yet)."""
        k, N, p = self.k, self.model.epoch_length, self.model.p
        if self.cfg.steps and k >= self.cfg.steps:
            self._flush_truth()
            self._stop(0)
            return False
        mode = self.book.mode(k)
        if mode is None:
            self.book.advance(k)
            self._emit(*self.book.need(k, now))
            self._note_stall(now)
            return False
        if self.stall_since is not None:
            if self.stall_noted:
                waited = now - self.stall_since
                self._log("plant.schedule_restored", logging.WARNING, step=k, waited_s=round(waited, 3))
                self._flush_truth()
                self._emit(Record({"event": "schedule_restored", "k": k, "epoch": k // N, "waited_s": waited}, at=now))
                self.next_tick = now  # the clock halted: do not rush through the missed ticks
            self.stall_since, self.stall_noted = None, False
        self.book.advance(k)
        self.mode_k = mode
        y = self.plant.read(mode)
        self.x_k = self.plant.x.copy()
        if not (np.isfinite(y).all() and np.isfinite(self.x_k).all()):
            # The simulated plant's state overflowed float64: the plant is wrecked and no reading of it
            # exists. Say so and stop with exit code 4 (not a traceback on the first unsendable number).
            self._log("plant.diverged", logging.ERROR, step=k,
                      why="the plant's state is no longer finite (it grew past float64): the plant is wrecked")
            self._flush_truth()
            self._emit(Record({"event": "plant_diverged", "k": k, "epoch": k // N}, at=now))
            self._stop(4)
            return False
        e = k // N
        payload = seal(wire.Envelope("input", NODE, self.next_seq(), k, e, input_body(self.u_prev, p)), self.input_key)
        self.history[k] = payload
        self.history.pop(k - HISTORY, None)
        block = self.cfg.lockstep
        readings = [seal(wire.Envelope("reading", NODE, self.next_seq(), k, e, {"y": float(y[s])}), self.reading_keys[s])
                    for s in range(self.model.m)]
        self._emit(Publish(self.topics.input, payload, block))
        self._emit(*(Publish(self.topics.reading(name), r, block) for name, r in zip(self.model.sensor_names, readings, strict=True)))
        self._flush_truth()
        self.phase, self.wait_since = "wait", now
        if not self.cfg.lockstep:
            self.next_tick = now if self.next_tick is None else self.next_tick
            self.next_tick += self.period
            if now - self.next_tick > 5 * self.period:
                self.next_tick = now  # the process was frozen or starved: slip, do not burst
        return True

    def _advance(self, now: float) -> bool:
        """Apply the input and move to k+1; False while waiting for it."""
        k = self.k
        if self.cfg.lockstep:
            if k not in self.fused_u:
                if self.cfg.wait_fusion_s and now - self.wait_since > self.cfg.wait_fusion_s:
                    self._log("plant.fusion_timeout", logging.ERROR, step=k)
                    self._stop(3)
                return False
            u = self.fused_u.pop(k)
            self.plans.pop(k, None)
            self.u_from, source = k, "fused"
        else:
            assert self.next_tick is not None
            if now < self.next_tick:
                return False
            u, source = self._realtime_input(k)
        assert self.mode_k is not None
        age = self._note_input_age(k)
        self.plant.advance(self.mode_k, u)
        self.truth_pending.append(Record({"k": k, "mode": self.mode_k, "x": self.x_k, "u": u, "u_age": age,
                                          "u_source": source}, at=now))
        self.u_prev = u
        self.k = k + 1
        self.phase = "emit"
        return True

    def _realtime_input(self, k: int) -> tuple[np.ndarray | None, str]:
        """The input applied at step k in real time, and where it came from:

        - ``fused``: the control computed for k;
        - ``plan``: the newest control is for a step j < k (late, or k's is missing) and planned
          u_{k|j} (``mtd.control.input_plan``): that, not u_j, which was computed for x_j;
        - ``held``: nothing planned that far (or no plan sent): the previous input, as before plans;
        - ``none``: no control yet."""
        ready = [j for j in self.fused_u if j <= k]
        if ready:
            j = max(ready)
            u = self.fused_u[j]
            plan = self.plans.get(j)
            self.plan = (j, plan) if plan is not None else None
            self.u_from = j
            for i in ready:
                del self.fused_u[i]
                self.plans.pop(i, None)
            if j == k:
                return u, "fused"
        if self.plan is not None and 1 <= k - self.plan[0] <= len(self.plan[1]):
            j, plan = self.plan
            self.u_from = j
            self._log("plant.late_input", logging.DEBUG, step=k, applied_from="plan", planned_at=j)
            return plan[k - j - 1].copy(), "plan"
        if ready:      # a late control without a plan for k: its input, as before plans
            return u, "fused"
        self._log("plant.late_input", logging.DEBUG, step=k, applied_from="held")
        return self.u_prev, "held" if self.u_prev is not None else "none"

    def _note_input_age(self, k: int) -> int | None:
        """Age of the input applied at step k (None before any came); says when it goes stale and back."""
        age = None if self.u_from is None else k - self.u_from
        self.input_ages["none" if age is None else str(age) if age <= 1 else "older"] += 1
        if age is not None and age > STALE_AGE and self.stale_since is None:
            self.stale_since = k
            self._log("plant.stale_input", logging.WARNING, step=k, age=age, input_of=self.u_from)
        elif self.stale_since is not None and (age is None or age <= STALE_AGE):
            self._log("plant.input_fresh", step=k, stale_steps=k - self.stale_since)
            self.stale_since = None
        return age

    def stop(self, now: float) -> list[Action]:
        self._log("plant.stopping", steps_done=self.k, rejected=self.receiver.rejects.as_dict(),
                  input_ages=dict(self.input_ages))
        self._flush_truth()
        return self._take()
