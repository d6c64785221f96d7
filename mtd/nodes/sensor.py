"""A sensor host as a node: any number of sensors, each running its reduced-order Kalman filter; no I/O.

The host is the trust unit (DESIGN section 4, amended): host ``h`` (node ``sensor-<h>``) holds one
key file, and publishes for each step k **one** message on ``sensor/<h>/estimates`` with an entry per
hosted sensor (:mod:`mtd.wire.estimates`, a body of a size fixed by the host), sealed with its one
estimates key. Transducer readings stay one stream per sensor.

Sensor i reads ``plant/reading/<name_i>`` (source ``plant``), or ``tampered/<name_i>`` when it is
tampered (source ``transducer-<name_i>``), both under its transducer key, plus ``plant/input`` and
``sched/switch``. Messages are buffered by step; when reading k and input k are there and steps
before k are done, ``ReducedFilter.step(y, mode_k, mode_{k-1}, u_{k-1})`` and an estimate for step
k. A reading that will never come (a later one arrived on the same key, or a later input has been
here for ``skip_grace_s``) is skipped: ``ReducedFilter.skip`` and ``updated: false``; every
estimate carries the ``skipped`` ranges. A lost input is asked of the plant's history. The rules are
docs/services.md "sensor".

:meth:`SensorHost.due` computes every estimate that can be computed and holds each step's estimates
until every hosted sensor has settled that step (computed it, or passed it: a restart, a divergence);
then it returns the checkpoint followed by the step's one message (:meth:`SensorHost._publish`). The
readings of one step arrive one by one, so without the hold a host would send a message per partial
set. In realtime the hold ends after ``batch_wait_s`` (a sensor whose reading is late must not hold
back its host's healthy sensors, nor wait for its own skip grace): what is there goes out, and a
sensor that finishes step k afterwards goes in a further step-k message, with the entries already
sent marked not present. In lockstep every reading comes, so there is exactly one message per host
and step.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np

from mtd import wire
from mtd.filters import ReducedFilter, ReducedModel
from mtd.model import Model
from mtd.seal import seal
from mtd.wire.estimates import SKIP_HORIZON, HostLayout, estimates_body

from .actions import Action, Checkpoint, Message, Publish, Query
from .base import TIMER_ROUNDING_S, Node, SeqFn
from .protocol import Keychain, ModeBook, SkipRanges, Topics, parse_input, transducer_id

__all__ = ["SensorHost", "SensorSettings", "SKIP_REPORT_HORIZON", "RESYNC_AFTER"]

#: Skipped steps reported in each estimate: ranges that end within this many steps before it. Fusion
#: keeps at least this much ledger history (mtd/journal.py) to replay from.
SKIP_REPORT_HORIZON = SKIP_HORIZON
#: A sensor without a checkpoint whose first reading is beyond this step joined a run under way: it
#: starts there from the prior (and fusion stops fusing it) instead of predicting through every step
#: it missed. Below it, it skips the few missed steps as it would any lost reading.
RESYNC_AFTER = 50
#: A lost input is asked of the plant's history at most this often.
INPUT_QUERY_EVERY_S = 0.2


@dataclass(frozen=True, kw_only=True)
class SensorSettings:
    ids: tuple[int, ...]
    #: the host's name: node ``sensor-<host>``, key expression ``sensor/<host>/estimates``; default one
    #: sensor's own host, named by its index
    host: str | None = None
    tampered: tuple[int, ...] = ()
    lead: int = 2
    realtime: bool = False
    skip_grace_s: float = 0.05
    #: realtime: how long a step's estimates wait for the host's other sensors before they go out
    batch_wait_s: float = 0.002
    checkpoint: bool = False     # emit a Checkpoint before each round's publications


class SensorHost(Node):
    """The hosted sensors' filters and their bookkeeping (next step, skips, ``since``)."""

    role = "sensor"

    def __init__(self, model: Model, reduced: list[ReducedModel], keys: Keychain, topics: Topics,
                 settings: SensorSettings, next_seq: SeqFn) -> None:
        super().__init__(next_seq)
        ids = settings.ids
        for i in ids:
            if not 0 <= i < model.m:
                raise ValueError(f"sensor index {i} out of range 0..{model.m - 1}")
        if settings.host is None and len(ids) != 1:
            raise ValueError(f"a host of several sensors {ids} needs a host name (its key file sensor-<host>.key)")
        self.host = settings.host if settings.host is not None else str(ids[0])
        self.model, self.reduced, self.keys, self.topics, self.cfg = model, reduced, keys, topics, settings
        self.ids = ids
        self.node = f"sensor-{self.host}"    # the envelope source and the query key of the whole host
        self.asker = self.node
        owned = keys.hosts("write").get(self.host)
        if owned is None or set(owned) != set(ids):
            raise ValueError(f"the key file of host {self.host!r} " + (
                "grants no estimates stream of that host" if owned is None else
                f"owns sensors {list(owned)}, not {sorted(ids)}") + ": hosts are fixed when the keys are made "
                f"(mtd keys init --host {self.host}={','.join(map(str, sorted(ids)))} ...)")
        names = model.sensor_names
        self.book = ModeBook(keys, self.receiver, epoch_length=model.epoch_length, lead=settings.lead,
                             n_modes=model.n_modes, topics=topics,
                             sign_query=lambda e, _r: self._query_payload(e * model.epoch_length))
        self.plant_keys = keys.ring("input", "plant")
        self.layout = HostLayout(tuple(owned), tuple(reduced[i].dim for i in owned))
        self.estimate_key = keys.key(f"estimates/{self.host}", "write")
        self.estimates_topic = topics.estimates_of(self.host)
        self.transducer_keys = {i: ({transducer_id(names[i]): keys.key(f"transducer/{i}")} if i in settings.tampered
                                    else keys.ring(f"transducer/{i}", "plant")) for i in ids}
        self.filters = {i: ReducedFilter(reduced[i]) for i in ids}
        self.next_k = {i: 0 for i in ids}
        self.skips = {i: SkipRanges() for i in ids}
        self.skipped_total = {i: 0 for i in ids}
        self.resumed_from: dict[int, int] = {}
        # since[i]: the step from which sensor i's filter has run from the model's prior. 0 normally; a
        # sensor that joins a run under way without a checkpoint, or whose filter diverged, restarts
        # from the prior at the current step, and says so: fusion then stops fusing it (its cross-
        # covariances with the others are unknown) instead of replaying hundreds of predict-only steps.
        self.since = {i: 0 for i in ids}
        self.fresh = set(ids)               # filters that start from the prior in this process
        self.readings: dict[int, dict[int, float]] = {i: {} for i in ids}
        self.newest_reading = {i: -1 for i in ids}
        self.inputs: dict[int, np.ndarray | None] = {}
        self.input_seen: dict[int, float] = {}       # step -> when its input arrived
        self.newest_input = -1
        self.next_query = -float("inf")
        self.to_prepare: list[tuple[int, int]] = []  # (sensor, step) published since the last prepare
        self.held: dict[int, dict[int, dict[str, Any]]] = {}   # step -> sensor -> estimate not yet sent
        self.held_since: dict[int, float] = {}                 # step -> when its first estimate was held

    def _query_payload(self, step: int) -> bytes:
        return self.keys.sealed_query(self.asker, self.next_seq(), step, step // self.model.epoch_length)

    # ------------------------------------------------------------------ checkpoint
    def checkpoint_state(self) -> dict[str, Any]:
        return {"version": 1, "sensors": {
            str(i): {"next_k": self.next_k[i], "filter": self.filters[i].state(), "skipped": self.skips[i].ranges,
                     "skipped_total": self.skipped_total[i], "since": self.since[i]} for i in self.ids}}

    def restore(self, state: dict[str, Any]) -> list[Action]:
        for i in self.ids:
            st = state.get("sensors", {}).get(str(i))
            if st is None:
                continue
            self.filters[i].restore(st["filter"])
            self.next_k[i] = int(st["next_k"])
            self.skips[i] = SkipRanges(st["skipped"])
            self.skipped_total[i] = int(st.get("skipped_total", 0))
            self.since[i] = int(st.get("since", 0))
            self.resumed_from[i] = self.next_k[i]
        self.fresh = set(self.ids) - set(self.resumed_from)
        return self._take()

    # ------------------------------------------------------------------ start
    def subscriptions(self) -> list[tuple[str, str]]:
        t, names = self.topics, self.model.sensor_names
        subs = [(t.switch, "switch"), (t.input, "input")]
        subs += [(t.tampered(names[i]) if i in self.cfg.tampered else t.reading(names[i]), f"reading:{i}")
                 for i in self.ids]
        return subs

    def start(self, now: float) -> list[Action]:
        self._emit(*self.book.prime(min(self.next_k.values()), now))
        return self._take()

    def primed(self, now: float) -> bool:
        return not self.book.missing(min(self.next_k.values()))

    # ------------------------------------------------------------------ messages
    def _handle(self, msg: Message, now: float) -> None:
        if msg.tag == "switch":
            self.book.offer(msg.payload)
        elif msg.tag == "input":
            self._on_input(msg.payload, now, history=False)
        elif msg.tag == "reply:inputs":
            self._on_input(msg.payload, now, history=True)
        elif msg.tag.startswith("reading:"):
            self._on_reading(int(msg.tag.split(":", 1)[1]), msg.payload)
        elif msg.tag.startswith("reply:"):
            self.book.on_reply_tag(msg.tag[len("reply:"):], msg.payload)

    def _on_input(self, payload: bytes, now: float, *, history: bool) -> None:
        stream = "plant/history/input" if history else "plant/input"
        env = self.receiver.accept(payload, self.plant_keys, expect_type="input", stream=stream,
                                   shapes={"u": (self.model.p,)}, source="plant", replay=not history)
        if env is None:
            return
        try:
            u = parse_input(env.body)
        except wire.WireError as err:
            self.receiver.reject("field", stream, str(err))
            return
        if history:
            self.inputs.setdefault(env.step, u)
            return
        self.inputs[env.step] = u
        self.input_seen.setdefault(env.step, now)
        self.newest_input = max(self.newest_input, env.step)
        self.book.advance(env.step)

    def _on_reading(self, i: int, payload: bytes) -> None:
        if i not in self.filters:
            return
        name = self.model.sensor_names[i]
        if i in self.cfg.tampered:
            env = self.receiver.accept(payload, self.transducer_keys[i], expect_type="tampered",
                                       stream=f"tampered/{name}", source=transducer_id(name))
        else:
            env = self.receiver.accept(payload, self.transducer_keys[i], expect_type="reading",
                                       stream=f"plant/reading/{name}", source="plant")
        if env is None:
            return
        y = env.body.get("y")
        if not isinstance(y, float):
            self.receiver.reject("field", f"reading/{name}", "y must be a float")
            return
        self.newest_reading[i] = max(self.newest_reading[i], env.step)
        if i in self.fresh:
            self.fresh.discard(i)
            if env.step > RESYNC_AFTER:
                self.next_k[i] = self.since[i] = env.step
                self._log("sensor.resync", logging.WARNING, sensor=i, step=env.step,
                          why="joined a run under way without a checkpoint: starting from the prior")
        if env.step >= self.next_k[i]:
            self.readings[i][env.step] = y

    # ------------------------------------------------------------------ steps
    def wait_s(self, now: float) -> float:
        """Until a reading may be taken as lost (the grace after a later input), or the next query of
        a lost input may go; else 50 ms. Only timers not yet past count (``TIMER_ROUNDING_S``): one that
        passed earlier was acted on by the :meth:`due` that ran before this call (a grace that ran out
        while the step waits for a lost input's reply must not make the runtime poll without pause
        until the next query)."""
        timers = [0.05]
        for i in self.ids:
            later = [t for j, t in self.input_seen.items() if j > self.next_k[i]]
            if later and self.next_k[i] not in self.readings[i]:
                timers.append(min(later) + self.cfg.skip_grace_s - now)
        if any(k not in self.inputs and self.newest_input > k for k in self.next_k.values()):
            timers.append(self.next_query - now)
        if self.cfg.realtime:
            timers += [t + self.cfg.batch_wait_s - now for t in self.held_since.values()]
        return max(0.0, min(t for t in timers if t > -TIMER_ROUNDING_S))

    def _reading_lost(self, i: int, k: int, now: float) -> bool:
        """Reading k of sensor i will never come: one key keeps its order, so a reading of a later step
        means k was lost (or published before this process subscribed); or the input of a later step
        has been here for the grace period (the reading stream is silent, e.g. the attacker is down).
        Neither can happen in lockstep, where step k+1 starts only after every estimate of k."""
        if self.newest_reading[i] > k:
            return True
        later = [t for j, t in self.input_seen.items() if j > k]
        return bool(later) and now - min(later) >= self.cfg.skip_grace_s

    def _ask_inputs(self, k: int, now: float) -> None:
        """Input k is missing but a later one arrived: it was lost; ask the plant's history (rate-limited)."""
        if now < self.next_query:
            return
        wanted = [j for j in range(k, self.newest_input) if j not in self.inputs]
        if not wanted:
            return
        self.next_query = now + INPUT_QUERY_EVERY_S
        self._emit(Query(self.topics.input_history(wanted[0], wanted[-1]), self._query_payload(wanted[0]), "inputs",
                         0.3))
        self._log("sensor.inputs_asked", first=wanted[0], last=wanted[-1])

    def due(self, now: float) -> list[Action]:
        progress = True
        while progress:
            out = [est for i in self.ids if (est := self._advance(i, now)) is not None]
            progress = bool(out)
            for i, k, body in out:
                if body is not None:
                    self.held.setdefault(k, {})[i] = body
                    self.held_since.setdefault(k, now)
            self._forget()
        # A step goes out once every hosted sensor has settled it (realtime: or it waited batch_wait_s).
        ready = {k: self.held.pop(k) for k in sorted(self.held)
                 if all(i in self.held[k] or self.next_k[i] > k for i in self.ids)
                 or (self.cfg.realtime and now - self.held_since[k] >= self.cfg.batch_wait_s)}
        for k in ready:
            del self.held_since[k]
        if ready:
            self._publish(ready)
        # Off the critical path (every estimate that could be computed is out): the next step's gains,
        # which need only the modes of k+1 and k.
        for i, k in self.to_prepare:
            mode_k, mode_next = self.book.mode(k), self.book.mode(k + 1)
            if self.next_k[i] == k + 1 and mode_k is not None and mode_next is not None:
                self.filters[i].prepare(mode_next, mode_k)
        self.to_prepare.clear()
        return self._take()

    def _advance(self, i: int, now: float) -> tuple[int, int, dict[str, Any] | None] | None:
        """Step sensor i once if it can: ``(i, k, body)``; body None when its filter diverged and restarts
        (progress without a message); None when it must wait."""
        k = self.next_k[i]
        have_reading = k in self.readings[i]
        if not have_reading and not self._reading_lost(i, k, now):
            return None
        if k not in self.inputs:
            if self.newest_input > k:
                self._ask_inputs(k, now)
            return None
        mode, prev = self.book.mode(k), (self.book.mode(k - 1) if k else None)
        if mode is None or (k and prev is None):
            self._emit(*self.book.need(k, now))
            return None
        if have_reading:
            est = self.filters[i].step(self.readings[i].pop(k), mode, prev, self.inputs[k])
            # No gain: it depends on the modes only, and fusion computes it itself.
            body: dict[str, Any] = {"zeta": est.zeta, "z": float(est.z), "y": float(est.y), "updated": True}
        else:
            # Predict only (K = 0): fusion's ledger is told through updated/skipped below.
            zeta = self.filters[i].skip(mode, prev, self.inputs[k])
            self.skips[i].add(k)
            self.skipped_total[i] += 1
            body = {"zeta": zeta, "z": 0.0, "y": 0.0, "updated": False}
            self._log("sensor.skip", logging.DEBUG, sensor=i, step=k)
        if not (np.all(np.isfinite(body["zeta"])) and np.isfinite(body["z"]) and np.isfinite(body["y"])):
            # The filter diverged (numbers past float64): restart it from the prior at the next step
            # rather than die on the wire's refusal of NaN/Inf.
            self.filters[i] = ReducedFilter(self.reduced[i])
            self.next_k[i] = self.since[i] = k + 1
            self._log("sensor.diverged", logging.ERROR, sensor=i, step=k,
                      why="non-finite estimate: restarting from the prior")
            return i, k, None
        body["skipped"] = self.skips[i].report(k, SKIP_REPORT_HORIZON)
        body["since"] = self.since[i]
        self.next_k[i] = k + 1
        self.to_prepare.append((i, k))
        return i, k, body

    def _publish(self, by_step: dict[int, dict[int, dict[str, Any]]]) -> None:
        """Checkpoint first, then publish: a crash in between loses messages fusion never saw (it assumes
        "updated", which the checkpoint says too), never a state it used. One message per step, with
        an entry for each hosted sensor (those without an estimate of that step here: not present),
        sealed with the host's one estimates key."""
        N = self.model.epoch_length
        msgs = []
        for k in sorted(by_step):
            body = estimates_body(self.layout, k, by_step[k])
            env = wire.Envelope("estimate", self.node, self.next_seq(), k, k // N, body)
            msgs.append(Publish(self.estimates_topic, seal(env, self.estimate_key), block=not self.cfg.realtime))
        if self.cfg.checkpoint:
            self._emit(Checkpoint(self.checkpoint_state()))
        self._emit(*msgs)

    def _forget(self) -> None:
        done = min(self.next_k.values())
        for j in [j for j in self.inputs if j < done - 1]:
            del self.inputs[j]
            self.input_seen.pop(j, None)
        for i in self.ids:
            for j in [j for j in self.readings[i] if j < self.next_k[i]]:
                del self.readings[i][j]

    def stop(self, now: float) -> list[Action]:
        self._log("sensor.stopping", next_step=",".join(str(self.next_k[i]) for i in self.ids),
                  skipped=",".join(f"{i}:{self.skipped_total[i]}" for i in self.ids),
                  rejected=self.receiver.rejects.as_dict())
        return self._take()
