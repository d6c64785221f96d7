"""The scheduler as a node: publishes each epoch's sealed switching command ``lead`` epochs ahead and
answers ``sched/epoch/<e>`` queries; no I/O.

- At start it listens ``startup_listen_s`` for ``plant/input`` (header only: it holds the input
  stream's MAC key, a ``verify`` grant) and resumes at that epoch, so a restarted or standby
  scheduler does not republish epochs 0..lead (receivers would count them as replays).
- Then it publishes up to ``current + lead``, where ``current`` is the epoch of the newest verified
  input, and every ``republish_s`` republishes ``current .. current + lead`` for late joiners.
- A query is answered when it carries a fresh sealed ``query`` envelope for that epoch from a node
  that may ask and ``0 <= e <= current + lead``; only the plant's queries for an epoch it has reached
  move ``current`` (a plant halted because the commands ran out sends no inputs, only queries).

Commands are deterministic bytes (``seal.seal_switch``: synthetic nonce), so a standby's copy equals
the primary's and receivers drop it as a duplicate. docs/services.md "scheduler".
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

from mtd.seal import seal_switch

from .actions import Action, Done, Message, Publish, Reply
from .base import Node, SeqFn
from .protocol import Keychain, Topics

__all__ = ["SchedulerNode", "SchedulerSettings"]


@dataclass(frozen=True, kw_only=True)
class SchedulerSettings:
    lead: int = 2
    republish_s: float = 0.5
    startup_listen_s: float = 0.3


class SchedulerNode(Node):
    """The schedule (``mode_of_epoch``) and how far it has been published."""

    role = "scheduler"

    def __init__(self, mode_of_epoch: Callable[[int], int], epoch_length: int, keys: Keychain, topics: Topics,
                 settings: SchedulerSettings, next_seq: SeqFn) -> None:
        super().__init__(next_seq)
        if settings.lead < 1:
            raise ValueError("lead must be >= 1")
        self.mode_of_epoch, self.N, self.keys, self.topics, self.cfg = mode_of_epoch, epoch_length, keys, topics, settings
        self.plant_keys = keys.ring("input", "plant", "verify")
        self.switch_key = keys.key("switch", "write")
        self.cache: dict[int, bytes] = {}
        self.current = 0
        self.published = -1
        self.listen_until: float | None = None
        self.resumed = False
        self.next_republish = 0.0
        self.prime_timeout_s = settings.startup_listen_s + 0.1

    def command(self, e: int) -> bytes:
        if e not in self.cache:
            self.cache[e] = seal_switch(epoch=e, mode=self.mode_of_epoch(e), start_step=e * self.N,
                                        epoch_length=self.N, key=self.switch_key)
        return self.cache[e]

    def subscriptions(self) -> list[tuple[str, str]]:
        # "ring:": read in batches (the Zenoh runtime drains a Rust-side ring every poll) instead of a
        # wake-up per step; only the newest verified input counts.
        return [(self.topics.input, "ring:input")]

    def queryables(self) -> list[tuple[str, str]]:
        return [(self.topics.epochs, "epoch")]

    def start(self, now: float) -> list[Action]:
        self.listen_until = now + self.cfg.startup_listen_s
        return self._take()

    def primed(self, now: float) -> bool:
        return self.listen_until is not None and now >= self.listen_until

    def _handle(self, msg: Message, now: float) -> None:
        if msg.tag == "ring:input":
            env = self.receiver.accept(msg.payload, self.plant_keys, expect_type="input", stream="plant/input",
                                       source="plant", header_only=True)
            if env is not None:
                self.current = max(self.current, env.step // self.N)
        elif msg.tag == "query:epoch" and msg.query_id is not None:
            self._answer(msg)

    def _query_source(self, payload: bytes, e: int) -> tuple[str, bool] | None:
        """The node that sent a query for epoch ``e``, if it carries its fresh sealed ``query`` envelope
        for that epoch; None (counted) otherwise."""
        if not payload:
            self.receiver.reject("unauthenticated", "sched/epoch", "query without a sealed envelope")
            return None
        env = self.receiver.accept(payload, self.keys.query_key, expect_type="query", stream="sched/epoch")
        if env is None:
            return None
        if env.epoch != e:
            self.receiver.reject("field", "sched/epoch", f"query envelope for epoch {env.epoch} on sched/epoch/{e}")
            return None
        return env.source, env.body.get("reached") is True

    def _answer(self, msg: Message) -> None:
        assert msg.query_id is not None
        try:
            e = int(msg.key.rsplit("/", 1)[-1])
        except ValueError:
            e = -1
        asked = self._query_source(msg.payload, e) if e >= 0 else None
        source = asked[0] if asked is not None else None
        if asked == ("plant", True):  # the plant is at epoch e (not asking ahead)
            self.current = max(self.current, e)
        if source is not None and 0 <= e <= self.current + self.cfg.lead:
            self._emit(Reply(msg.query_id, msg.key, self.command(e)))
        else:
            self._log("scheduler.query_refused", logging.WARNING, key=msg.key, current=self.current,
                      source=source or "-")
        self._emit(Done(msg.query_id))

    def _publish_up_to(self, last: int) -> None:
        for e in range(max(self.published + 1, last - self.cfg.lead), last + 1):
            self._emit(Publish(self.topics.switch, self.command(e), block=True))
        self.published = max(self.published, last)

    def wait_s(self, now: float) -> float:
        """Until the end of the start-up listening or the next republication (a verified input or a
        query is handled when it comes; the Zenoh runtime polls the input ring every 10 ms)."""
        if self.listen_until is not None and not self.resumed:
            return max(0.0, self.listen_until - now)
        return max(0.0, min(0.05, self.next_republish - now))

    def due(self, now: float) -> list[Action]:
        if not self.primed(now):
            return self._take()
        if not self.resumed:
            self.resumed = True
            self.published = self.current - 1
            self._publish_up_to(self.current + self.cfg.lead)
            self._log("scheduler.resumed", current=self.current, published=self.published)
            self.next_republish = now + self.cfg.republish_s
        if self.current + self.cfg.lead > self.published:
            self._publish_up_to(self.current + self.cfg.lead)
            self._log("scheduler.published", logging.DEBUG, up_to=self.published)
        if now >= self.next_republish:
            for e in range(self.current, self.published + 1):
                self._emit(Publish(self.topics.switch, self.command(e), block=True))
            self.next_republish = now + self.cfg.republish_s
        return self._take()

    def stop(self, now: float) -> list[Action]:
        self._log("scheduler.stopping", published=self.published, current=self.current,
                  rejected=self.receiver.rejects.as_dict())
        return self._take()
