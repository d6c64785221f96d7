"""The services' side of the protocol: the Zenoh-facing pieces, and the pure ones re-exported.

The pure protocol (key expressions, keychain, strict receiver, mode book, bodies) lives in
:mod:`mtd.nodes.protocol`, where the role nodes use it; this module re-exports it for the services
and adds what touches Zenoh, a clock or the environment:

- :class:`SeqSource`: per-source sequence numbers that keep increasing across restarts
  (``max(last + 1, time.time_ns())``).
- :class:`Inbox`: the only thing a Zenoh callback touches. The callback appends ``(tag, key, bytes)``
  to an unbounded ``queue.SimpleQueue``, rings a doorbell lock and returns (on the network thread
  itself, no Python thread in between); the service's main thread does all the work.
- :class:`Keychain` (reads ``MTD_INSECURE_PLAINTEXT``), :class:`Receiver` (logs rejections),
  :class:`ModeBook` with blocking queries on a session (for services that are not nodes yet).
- :func:`query_inputs` (a blocking query of the plant's input history) and :func:`raw_header`.
"""

from __future__ import annotations

import logging
import os
import queue
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any

import msgpack
import numpy as np
import zenoh

from mtd import seal, wire
from mtd.keys import NodeKeys
from mtd.nodes import protocol as _pure
from mtd.nodes.protocol import (
    SkipRanges,
    Topics,
    finite_or_zero,
    input_body,
    parse_ids,
    parse_input,
    parse_skipped,
    transducer_id,
)
from mtd.seal import SealKey
from services.common import log_event

__all__ = [
    "Keychain",
    "SWITCH_INTERVAL_S",
    "Topics",
    "SeqSource",
    "Inbox",
    "Receiver",
    "ModeBook",
    "SkipRanges",
    "input_body",
    "parse_input",
    "finite_or_zero",
    "raw_header",
    "transducer_id",
    "parse_ids",
    "query_inputs",
    "parse_skipped",
]

#: GIL switch interval of the services (``sys.setswitchinterval``, set in each service's ``main``).
#: Python's default is 5 ms: a thread that wants the GIL (the Zenoh network thread running an
#: :class:`Inbox` callback) may wait that long behind a main thread that computes. 0.5 ms bounds that
#: wait; it costs nothing when no other thread wants the GIL.
SWITCH_INTERVAL_S = 0.0005

#: Environment variable that turns sealing off in every service (``1``): INSECURE, benchmarks only.
INSECURE_PLAINTEXT_ENV = "MTD_INSECURE_PLAINTEXT"


class Keychain(_pure.Keychain):
    """:class:`mtd.nodes.protocol.Keychain` with bodies in the clear when ``MTD_INSECURE_PLAINTEXT=1``
    (INSECURE, only for measuring what sealing costs: bench.sealing), said loudly in the log."""

    def __init__(self, *node_keys: NodeKeys) -> None:
        plaintext = os.environ.get(INSECURE_PLAINTEXT_ENV) == "1"
        super().__init__(*node_keys, plaintext=plaintext)
        if plaintext:
            logging.getLogger("mtd").warning(
                "%s=1: message bodies go UNENCRYPTED (tagged only); any subscriber reads the schedule off "
                "them. For benchmarks only.", INSECURE_PLAINTEXT_ENV)


class Receiver(_pure.Receiver):
    """:class:`mtd.nodes.protocol.Receiver` whose rejections are logged (warning level: someone may be
    attacking) as ``msg=message.rejected reason=... stream=...``."""

    def __init__(self, logger: logging.Logger) -> None:
        self.logger = logger
        super().__init__(self._log_reject)

    def _log_reject(self, reason: str, stream: str, detail: str, total: int) -> None:
        log_event(self.logger, "message.rejected", level=logging.WARNING, reason=reason, stream=stream,
                  detail=detail, total=total)


class SeqSource:
    """Strictly increasing sequence numbers for one sender, also across restarts of the sender.

    ``next()`` returns ``max(last + 1, time.time_ns())``: a restarted sender starts above everything
    it sent before (as long as the clock does not step back by more than the run's message count).
    """

    def __init__(self) -> None:
        self._last = 0
        self._lock = threading.Lock()

    def next(self) -> int:
        with self._lock:
            self._last = max(self._last + 1, time.time_ns())
            return self._last


class Inbox:
    """Unbounded queue of ``(tag, key, payload)`` fed by Zenoh callbacks, drained by the main thread.

    The callback does one ``put_nowait`` on an unbounded ``queue.SimpleQueue`` and rings a doorbell
    (one ``Lock.release``): it never blocks, never calls Zenoh, and loses nothing (a slow service
    grows its queue instead of stalling others).

    The callback runs directly on the Zenoh network thread that received the sample
    (``zenoh.handlers.Callback(..., indirect=False)``), not on a Python thread of its own: the
    default (``indirect=True``) hands every sample to a per-subscriber Python thread first, which
    costs one more thread wake-up and GIL hand-off per message (two wake-ups instead of one before
    the main thread sees it). The network thread only ever waits for the GIL here, at most one
    switch interval (the services set it to 0.5 ms), and runs a few C calls under it.

    Why a doorbell instead of ``SimpleQueue.get(timeout=...)``: in CPython 3.11 that call can block
    *forever* when a signal interrupts its wait and the handler finishes after the deadline (the
    remaining time comes out negative, which the lock layer reads as "no timeout"; ``Lock.acquire``
    checks for that, ``SimpleQueue.get`` does not). A service idle in ``get`` then never sees the
    SIGINT that its own handler turned into a shutdown request: seen as a scheduler that ignored
    SIGINT after the plant had stopped (8 of 384 stops in a stress loop of schedulers under noise;
    ``tests/unit/test_inbox.py`` reproduces it in about a second). So the queue is only ever read with
    ``get_nowait`` and the waiting is ``Lock.acquire(timeout=...)``, which re-checks its deadline
    after every interruption. The doorbell is a lock held while nothing is announced; a producer
    releases it after each put (releasing an unheld lock, i.e. an announcement still pending,
    raises and is ignored). A wake-up may find the queue already drained; the loop then waits again.
    """

    def __init__(self) -> None:
        self._q: queue.SimpleQueue[tuple[str, str, bytes]] = queue.SimpleQueue()
        self._bell = threading.Lock()
        self._bell.acquire()

    def callback(self, tag: str) -> Callable[[zenoh.Sample], None]:
        put = self.put

        def on_sample(sample: zenoh.Sample) -> None:
            put((tag, str(sample.key_expr), sample.payload.to_bytes()))

        return on_sample

    def put(self, item: tuple[str, str, bytes]) -> None:
        """Add an item and ring the doorbell; safe from any thread (what every callback does)."""
        self._q.put_nowait(item)
        try:
            self._bell.release()
        except RuntimeError:  # already rung and not yet answered
            pass

    def subscribe(self, session: zenoh.Session, key: str, tag: str) -> Any:
        """Declare a subscriber on ``key`` whose samples land here tagged ``tag``."""
        return session.declare_subscriber(key, zenoh.handlers.Callback(self.callback(tag), indirect=False))

    def get(self, timeout: float) -> tuple[str, str, bytes] | None:
        """The oldest item, waiting up to ``timeout`` seconds for one; ``None`` when none came."""
        get_nowait, wait = self._q.get_nowait, self._bell.acquire
        deadline = time.monotonic() + timeout
        while True:
            try:
                return get_nowait()
            except queue.Empty:
                pass
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                return None
            wait(timeout=remaining)  # rung or timed out: look again either way

    def get_nowait(self) -> tuple[str, str, bytes] | None:
        try:
            return self._q.get_nowait()
        except queue.Empty:
            return None


def raw_header(payload: bytes) -> tuple[int, Mapping[str, Any]] | None:
    """Step and body of an envelope *without* verifying its tag, or ``None`` if it does not parse.

    Only for nodes that by design hold no key for the stream: the attacker reading the transducer
    stream, the eavesdropper, and the benchmark's observer. Never use this where the content drives a
    filter or a clock.
    """
    try:
        doc = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception:  # noqa: BLE001 - any garbage: not a message
        return None
    if not isinstance(doc, dict):
        return None
    k, body = doc.get("k"), doc.get("b")
    if not isinstance(k, int) or isinstance(k, bool) or k < 0 or not isinstance(body, dict):
        return None
    return k, body


# --------------------------------------------------------------------------- modes


class ModeBook(_pure.ModeBook):
    """:class:`mtd.nodes.protocol.ModeBook` with blocking queries on a session, for services that are
    not nodes yet (they wait for a mode inside their own loop with :meth:`wait_mode`)."""

    def __init__(self, keys: _pure.Keychain, receiver: _pure.Receiver, *, epoch_length: int, lead: int,
                 n_modes: int, logger: logging.Logger, sign_query: Callable[[int, bool], bytes] | None = None,
                 topics: Topics | None = None) -> None:
        super().__init__(keys, receiver, epoch_length=epoch_length, lead=lead, n_modes=n_modes,
                         topics=topics or Topics("demo"), sign_query=sign_query)
        self.logger = logger

    def query(self, session: zenoh.Session, topics: Topics, epoch: int, *, timeout: float = 0.5) -> bool:
        """Ask the scheduler's queryable for ``epoch`` once; True if the book now has it."""
        if epoch in self.modes:
            return True
        if epoch > self.current + self.max_ahead:
            return False
        # Every query is sealed with the node's query key (the scheduler answers nothing else); the
        # plant's queries for an epoch it has reached also move the scheduler's clock.
        payload = self._sign_query(epoch, epoch <= self.current) if self._sign_query is not None else None
        for reply in session.get(topics.epoch(epoch), timeout=timeout, payload=payload):
            sample = reply.ok
            if sample is not None:
                self.offer_reply(epoch, sample.payload.to_bytes())
        return epoch in self.modes

    def prime_blocking(self, session: zenoh.Session, topics: Topics, first_step: int, *,
                       timeout: float = 0.3) -> list[int]:
        """Fetch the commands of the epochs from ``first_step``'s to ``lead`` beyond it, before the loop;
        returns the epochs still missing (the scheduler is not up yet: :meth:`wait_mode` keeps asking)."""
        self.advance(first_step)
        first = first_step // self.N
        return [e for e in range(first, first + self.lead + 1) if not self.query(session, topics, e, timeout=timeout)]

    def wait_mode(self, k: int, session: zenoh.Session, topics: Topics, pump: Callable[[float], None],
                  should_stop: Callable[[], bool], *, timeout: float = 0.5) -> int | None:
        """Mode of step ``k``, pumping the inbox and querying until known; ``None`` on shutdown."""
        self.advance(k)
        e = k // self.N
        attempt = 0
        while not should_stop():
            mode = self.mode(k)
            if mode is not None:
                return mode
            pump(0.05)
            if self.mode(k) is not None:
                continue
            attempt += 1
            if self.query(session, topics, e, timeout=timeout):
                continue
            if attempt % 10 == 1:
                log_event(self.logger, "schedule.missing", level=logging.WARNING, epoch=e, attempts=attempt)
        return None


# --------------------------------------------------------------------------- lost inputs


def query_inputs(session: zenoh.Session, topics: Topics, first: int, last: int, plant_key: Mapping[str, SealKey],
                 p: int, receiver: Receiver, *, query: bytes | None = None,
                 timeout: float = 0.3) -> dict[int, np.ndarray | None]:
    """Ask the plant's input history for steps ``first..last``; ``{step: u_prev}`` for those answered.

    Each reply is the byte-identical ``plant/input`` message the plant published for that step,
    sealed with the input stream's key; it must be for a step inside the range asked. It bypasses the
    stream's replay window, as a ``sched/epoch`` reply does: it answers our own question, and an old
    message is what was asked for. Main thread only (``get`` blocks up to ``timeout``).
    """
    out: dict[int, np.ndarray | None] = {}
    if last < first:
        return out
    stream = "plant/history/input"
    # Every reply has the query's key: without consolidation NONE, Zenoh would keep only the latest.
    for reply in session.get(topics.input_history(first, last), timeout=timeout, payload=query,
                             consolidation=zenoh.ConsolidationMode.NONE):
        sample = reply.ok
        if sample is None:
            continue
        try:
            env = seal.open_sealed(sample.payload.to_bytes(), plant_key, expect_type="input", shapes={"u": (p,)})
            if env.source != "plant" or not first <= env.step <= last:
                raise wire.WireError("field", f"asked for steps {first}..{last}, got {env.step}")
            out[env.step] = parse_input(env.body)
        except (wire.WireError, KeyError) as err:
            reason = err.reason if isinstance(err, wire.WireError) else "field"
            receiver.reject(reason, stream, str(err))
    return out
