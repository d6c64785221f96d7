"""The services' side of the protocol: the Zenoh-facing pieces, and the pure ones re-exported.

The pure protocol (key expressions, keychain, strict receiver, mode book, bodies) lives in
:mod:`mtd.nodes.protocol`, where the role nodes use it; this module re-exports it for the services
and adds what touches Zenoh, a clock or the environment:

- :class:`SeqSource`: per-source sequence numbers that keep increasing across restarts
  (``max(last + 1, time.time_ns())``).
- :class:`Inbox`: the only thing a Zenoh callback touches. The callback appends ``(tag, key, bytes)``
  to an unbounded ``queue.SimpleQueue``, rings a doorbell lock and returns (on the network thread
  itself, no Python thread in between); the service's main thread does all the work.
- :class:`Keychain` (reads ``MTD_INSECURE_PLAINTEXT``), :class:`Receiver` (logs rejections), and
  :func:`raw_header` (the step and body of an envelope without verifying it, for keyless observers).

The mode book and the input-history query are the nodes' (``mtd.nodes.protocol.ModeBook``: a
missing epoch is a ``Query`` action the runtime executes; nothing here blocks on a query).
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
import zenoh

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
from services.common import log_event

__all__ = [
    "Keychain",
    "SWITCH_INTERVAL_S",
    "Topics",
    "SeqSource",
    "Inbox",
    "Receiver",
    "SkipRanges",
    "input_body",
    "parse_input",
    "finite_or_zero",
    "raw_header",
    "transducer_id",
    "parse_ids",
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
