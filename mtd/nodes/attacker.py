"""The attacker as a node: tampers with the transducer streams of the compromised sensors; no I/O.

It holds the transducer keys of the compromised sensors only: it opens the true reading
``plant/reading/<s>``, and per step, once the readings of all compromised sensors are there, calls
``Attacker.tamper(k, y)`` once and publishes ``tampered/<s>`` (source ``transducer-<s>``, sealed with
the same key, BLOCK). A step complete for every sensor beyond the one it waits for means that one
will never come (one key keeps its order): it jumps. With a leaked key of the switch stream it also
overhears the switching commands (the leaked-secret case) and acts at step k only once it knows the
epochs it needs. docs/services.md "attacker".
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from mtd import wire
from mtd.attacks import Attacker
from mtd.model import Model
from mtd.seal import SealKey, open_sealed, seal, switch_mode

from .actions import Action, Message, Publish
from .base import Node, SeqFn
from .protocol import Keychain, Topics, transducer_id

__all__ = ["AttackerNode", "AttackerSettings"]

#: How often, at most, the attacker says what it waits for.
WAITING_NOTE_S = 2.0


@dataclass(frozen=True, kw_only=True)
class AttackerSettings:
    sensors: tuple[int, ...]
    start: int = 0


class AttackerNode(Node):
    """``make_attacker(leaked)`` builds the policy when first needed; ``leaked`` is the overheard
    schedule (``overheard[e]``) when ``switch_key`` is given, else ``leaked_schedule``."""

    role = "attacker"

    def __init__(self, model: Model, keys: Keychain, topics: Topics, settings: AttackerSettings,
                 make_attacker: Callable[[Callable[[int], int] | None], Attacker], next_seq: SeqFn, *,
                 leaked_schedule: Callable[[int], int] | None = None,
                 switch_key: Mapping[str, SealKey] | None = None) -> None:
        super().__init__(next_seq)
        for s in settings.sensors:
            if not 0 <= s < model.m:
                raise ValueError(f"sensor index {s} out of range 0..{model.m - 1}")
        self.model, self.topics, self.cfg = model, topics, settings
        self.sensors = settings.sensors
        self.reading_keys = {s: keys.ring(f"transducer/{s}", "plant") for s in self.sensors}
        self.tamper_keys = {s: keys.key(f"transducer/{s}", "write") for s in self.sensors}
        self.switch_key = switch_key
        self.overheard: dict[int, int] = {}
        self.leaked = self.overheard.__getitem__ if switch_key is not None else leaked_schedule
        self.make_attacker = make_attacker
        self.attacker: Attacker | None = None
        self.pending: dict[int, dict[int, float]] = {}
        self.next_k = 0
        self.waiting_note: float | None = None

    def subscriptions(self) -> list[tuple[str, str]]:
        names = self.model.sensor_names
        subs = [(self.topics.reading(names[s]), f"reading:{s}") for s in self.sensors]
        if self.switch_key is not None:
            subs.append((self.topics.switch, "switch"))
        return subs

    def _handle(self, msg: Message, now: float) -> None:
        if msg.tag == "switch":
            assert self.switch_key is not None
            try:
                env = open_sealed(msg.payload, self.switch_key)
                self.overheard.setdefault(env.epoch, switch_mode(env)[0])
            except wire.WireError:
                pass  # a forged or noisy command: nothing to learn
            return
        if not msg.tag.startswith("reading:"):
            return
        s = int(msg.tag.split(":", 1)[1])
        if s not in self.reading_keys:
            return
        name = self.model.sensor_names[s]
        got = self.receiver.accept(msg.payload, self.reading_keys[s], expect_type="reading",
                                   stream=f"plant/reading/{name}", source="plant")
        y = got.body.get("y") if got is not None else None
        if got is not None and isinstance(y, float) and got.step >= self.next_k:
            self.pending.setdefault(got.step, {})[s] = y

    def _knows(self, k: int) -> bool:
        """The policy can act at step k: no leaked commands needed, or the ones it needs overheard."""
        N = self.model.epoch_length
        return self.switch_key is None or (k // N in self.overheard and self.cfg.start // N in self.overheard)

    def wait_s(self, now: float) -> float:
        return 0.05

    def _full(self, j: int) -> bool:
        return len(self.pending.get(j, {})) == len(self.sensors)

    def due(self, now: float) -> list[Action]:
        while True:
            if not self._full(self.next_k):
                # Readings of one key arrive in order: a later step complete for every sensor means
                # next_k will never be (lost, or published before a restart). Jump to it. Cannot
                # happen in lockstep, where step k+1 waits for the tampered readings of k.
                later = [j for j in self.pending if j > self.next_k and self._full(j)]
                if not later:
                    break
                for j in [j for j in self.pending if j < min(later)]:
                    del self.pending[j]
                self._log("attacker.jump", from_step=self.next_k, to_step=min(later))
                self.next_k = min(later)
            k = self.next_k
            if not self._knows(k):
                self._note_waiting(k, now)
                break
            self._tamper(k)
        return self._take()

    def _note_waiting(self, k: int, now: float) -> None:
        if self.waiting_note is None:
            self.waiting_note = now + WAITING_NOTE_S
        if now >= self.waiting_note:  # say what it waits for, every 2 s at most
            self.waiting_note = now + WAITING_NOTE_S
            self._log("attacker.waiting", logging.WARNING, step=k, overheard=sorted(self.overheard)[:8],
                      pending=sorted(self.pending)[:8])

    def _tamper(self, k: int) -> None:
        if self.attacker is None:
            self.attacker = self.make_attacker(self.leaked)
        got = self.pending.pop(k)
        y = np.array([got[s] for s in self.sensors])
        tampered = self.attacker.tamper(k, y)
        N, names = self.model.epoch_length, self.model.sensor_names
        for s, value in zip(self.sensors, tampered, strict=True):
            if not np.isfinite(value):
                # An injection that grew past float64 cannot be sent; the sensor sees no tampered reading.
                self._log("attacker.nonfinite", logging.WARNING, step=k, sensor=int(s))
                continue
            env = wire.Envelope("tampered", transducer_id(names[s]), self.next_seq(), k, k // N, {"y": float(value)})
            self._emit(Publish(self.topics.tampered(names[s]), seal(env, self.tamper_keys[s]), block=True))
        self._log("attacker.step", logging.DEBUG, step=k)
        self.next_k = k + 1

    def stop(self, now: float) -> list[Action]:
        self._log("attacker.stopping", next_step=self.next_k, rejected=self.receiver.rejects.as_dict())
        return self._take()
