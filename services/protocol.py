"""What the services say to each other: key expressions, message bodies, and the shared I/O logic.

No mathematics lives here. This module holds what more than one service needs:

- :class:`Topics`: every key expression of one deployment (DESIGN section 4), under ``mtd/<deployment>/``.
- :class:`SeqSource`: per-source sequence numbers that keep increasing across restarts
  (``max(last + 1, time.time_ns())``).
- :class:`Inbox`: the only thing a Zenoh callback touches. The callback appends ``(tag, key, bytes)``
  to an unbounded ``queue.SimpleQueue``, rings a doorbell lock and returns (on the network thread
  itself, no Python thread in between); the service's main thread does all the work.
- :class:`Receiver`: strict decoding (``mtd.wire.decode``), replay protection (``ReplayGuard``) and
  rejection counting by reason (``RejectCounter``) in one call; rejected messages return ``None`` and
  never reach a filter.
- :class:`ModeBook`: the epoch -> mode table that plant, sensors and fusion build from the scheduler's
  sealed switching commands, with a query fallback (``sched/epoch/<e>``) for missed epochs.
- body helpers for the input message (``u`` plus an explicit ``has_u`` flag, since at step 0 there is
  no input yet) and for arrays that may hold non-finite numbers (the wire refuses them).
"""

from __future__ import annotations

import logging
import os
import queue
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np
import zenoh

from mtd import seal, wire
from mtd.keys import MissingKey, NodeKeys
from mtd.seal import SealKey
from services.common import key_prefix, log_event

__all__ = [
    "Keychain",
    "SWITCH_INTERVAL_S",
    "Topics",
    "SeqSource",
    "Inbox",
    "Receiver",
    "ModeBook",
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

def transducer_id(sensor_name: str) -> str:
    """Source id of a tampered transducer stream: ``transducer-<sensor name>``."""
    return f"transducer-{sensor_name}"


#: Environment variable that turns sealing off in every service (``1``): INSECURE, benchmarks only.
INSECURE_PLAINTEXT_ENV = "MTD_INSECURE_PLAINTEXT"


class Keychain:
    """A node's stream keys as :class:`mtd.seal.SealKey` objects, prepared once per stream.

    Takes one or more :class:`mtd.keys.NodeKeys` (a sensor process holds one file per hosted sensor;
    streams they share, ``input`` and ``switch``, must carry the same keys).
    """

    def __init__(self, *node_keys: NodeKeys) -> None:
        if not node_keys:
            raise ValueError("a keychain needs at least one key file")
        self.nodes = node_keys
        self._cache: dict[tuple[str, str], SealKey] = {}
        # INSECURE and only for measuring what sealing costs (bench.sealing): bodies in the clear.
        self.plaintext = os.environ.get(INSECURE_PLAINTEXT_ENV) == "1"
        if self.plaintext:
            logging.getLogger("mtd").warning(
                "%s=1: message bodies go UNENCRYPTED (tagged only); any subscriber reads the schedule off "
                "them. For benchmarks only.", INSECURE_PLAINTEXT_ENV)

    def key(self, stream: str, use: str = "read") -> SealKey:
        """The key of ``stream`` for ``use`` (``read``, ``write`` or ``verify``).

        Raises
        ------
        MissingKey
            If none of the node's files grants that use of the stream.
        """
        got = self._cache.get((stream, use))
        if got is not None:
            return got
        errors = []
        for nk in self.nodes:
            try:
                g = nk.grant(stream, use)
            except MissingKey as err:
                errors.append(err)
                continue
            got = self._cache[(stream, use)] = SealKey(g.mac, None if use == "verify" else g.aead, self.plaintext)
            return got
        raise errors[0]

    def ring(self, stream: str, source: str, use: str = "read") -> dict[str, SealKey]:
        """``{source: key}`` for :meth:`Receiver.accept` on ``stream``."""
        return {source: self.key(stream, use)}

    def seal(self, stream: str, env: wire.Envelope) -> bytes:
        """``env`` sealed and tagged with this node's write key of ``stream``."""
        return seal.seal(env, self.key(stream, "write"))

    def sealed_query(self, node: str, seq: int, step: int, epoch: int, *, reached: bool = False) -> bytes:
        """The payload of a query by ``node`` about ``step`` (epoch ``epoch``): a ``query`` envelope
        sealed with the node's query key, which the scheduler and the plant require. ``reached``: the
        node is at that epoch (only the plant's such queries move the scheduler's clock; asking ahead,
        as ``ModeBook.prime`` does, must not, or a late joiner would never hear the current epoch)."""
        return self.seal(f"query/{node}", wire.Envelope("query", node, seq, step, epoch, {"reached": reached}))

    def query_key(self, source: str) -> SealKey | None:
        """The key ``source``'s queries are sealed with, if this node answers them (else None): a
        key lookup for :meth:`Receiver.accept` on the queries the scheduler and the plant answer."""
        stream = f"query/{source}"
        return self.key(stream) if self.holds(stream) else None

    def holds(self, stream: str, use: str = "read") -> bool:
        try:
            self.key(stream, use)
        except MissingKey:
            return False
        return True


def parse_ids(text: str) -> tuple[int, ...]:
    """``"0,1,2"`` -> ``(0, 1, 2)``; also ranges ``"5-9"``. Empty text gives ``()``."""
    out: list[int] = []
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        if "-" in part:
            lo, hi = part.split("-", 1)
            out.extend(range(int(lo), int(hi) + 1))
        else:
            out.append(int(part))
    if len(set(out)) != len(out):
        raise ValueError(f"sensor ids must be unique, got {text!r}")
    return tuple(out)


@dataclass(frozen=True)
class Topics:
    """Key expressions of one deployment (DESIGN section 4)."""

    deployment: str

    @property
    def prefix(self) -> str:
        return key_prefix(self.deployment)

    def reading(self, sensor: str) -> str:
        return f"{self.prefix}/plant/reading/{sensor}"

    def tampered(self, sensor: str) -> str:
        return f"{self.prefix}/tampered/{sensor}"

    @property
    def input(self) -> str:
        return f"{self.prefix}/plant/input"

    def estimate(self, sensor: str) -> str:
        return f"{self.prefix}/sensor/{sensor}/estimate"

    @property
    def estimates(self) -> str:
        return f"{self.prefix}/sensor/*/estimate"

    @property
    def fused(self) -> str:
        return f"{self.prefix}/fusion/estimate"

    @property
    def control(self) -> str:
        """The input fusion computed for the plant (feedback), apart from the estimate observers read."""
        return f"{self.prefix}/fusion/control"

    @property
    def event(self) -> str:
        return f"{self.prefix}/fusion/event"

    @property
    def switch(self) -> str:
        return f"{self.prefix}/sched/switch"

    def epoch(self, e: int) -> str:
        return f"{self.prefix}/sched/epoch/{e}"

    @property
    def epochs(self) -> str:
        return f"{self.prefix}/sched/epoch/*"

    def input_history(self, first: int, last: int) -> str:
        """Query key for the plant's recorded inputs of steps ``first..last``."""
        return f"{self.prefix}/plant/history/input/{first}/{last}"

    @property
    def input_histories(self) -> str:
        return f"{self.prefix}/plant/history/input/*/*"

    @property
    def admin(self) -> str:
        return f"{self.prefix}/admin/**"

    @property
    def readmit(self) -> str:
        return f"{self.prefix}/admin/readmit"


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


class Receiver:
    """Strict decoding, replay window and rejection counting for one receiving node.

    The replay window is kept per stream (one ``ReplayGuard`` per key expression): Zenoh keeps the
    order of one key, but each subscriber has its own callback thread, so messages of one source on
    two keys may reach the inbox in either order. A sender's ``seq`` grows across all its streams,
    so it grows on each one. ``guard`` is the window of switching commands (``ModeBook``).
    """

    def __init__(self, logger: logging.Logger) -> None:
        self.logger = logger
        self.guard = wire.ReplayGuard()
        self._guards: dict[str, wire.ReplayGuard] = {}
        self.rejects = wire.RejectCounter()

    def reject(self, reason: str, stream: str, detail: str = "") -> None:
        """Count one rejection and log it (warning level: someone may be attacking)."""
        self.rejects.add(reason)
        log_event(self.logger, "message.rejected", level=logging.WARNING, reason=reason, stream=stream,
                  detail=detail[:200], total=self.rejects.total)

    def accept(
        self,
        payload: bytes,
        keys: Mapping[str, SealKey] | Callable[[str], SealKey | None],
        *,
        expect_type: str,
        stream: str,
        shapes: Mapping[str, tuple[int, ...]] | None = None,
        source: str | None = None,
        header_only: bool = False,
    ) -> wire.Envelope | None:
        """Authenticate, open and replay-check ``payload``; ``None`` if rejected or a duplicate.

        ``keys`` maps each source allowed on the stream to the stream key it seals with
        (:meth:`Keychain.ring`). ``source`` (optional) is the only source id allowed on this stream
        (e.g. ``sensor-3`` on ``sensor/s3/estimate``): a validly tagged message from another source
        is rejected as ``"unknown_source"``. ``header_only`` checks the tag and header and leaves
        the body sealed (a ``verify`` grant).
        """
        try:
            if header_only:
                env = seal.verify_header(payload, keys, expect_type=expect_type)
            else:
                env = seal.open_sealed(payload, keys, expect_type=expect_type, shapes=shapes)
            if source is not None and env.source != source:
                raise wire.WireError("unknown_source", f"{env.source!r} may not publish on {stream}")
            guard = self._guards.get(stream)
            if guard is None:
                guard = self._guards[stream] = wire.ReplayGuard()
            guard.check(env, payload)
        except wire.WireError as err:
            if err.reason != "duplicate":
                self.reject(err.reason, stream, str(err))
            return None
        return env


# --------------------------------------------------------------------------- bodies


def input_body(u: np.ndarray | None, p: int) -> dict[str, Any]:
    """Body of ``plant/input``: the input applied before this step, with an explicit flag.

    ``has_u`` is False when no input was applied (step 0, or feedback off): receivers must then pass
    ``u_prev=None`` to the filters, exactly as the in-process simulation does. ``u`` is always a
    (p,) array so the receiver can check its shape; it is zeros when ``has_u`` is False.
    """
    if u is None:
        return {"has_u": False, "u": np.zeros(p)}
    return {"has_u": True, "u": np.asarray(u, dtype=float)}


def parse_input(body: Mapping[str, Any]) -> np.ndarray | None:
    """``u_prev`` from an input (or fused-estimate) body: the array, or ``None`` if ``has_u`` is False."""
    has_u = body.get("has_u")
    if not isinstance(has_u, bool):
        raise wire.WireError("field", "has_u must be a bool")
    return np.array(body["u"], dtype=float) if has_u else None


def finite_or_zero(a: np.ndarray) -> tuple[np.ndarray, bool]:
    """``(a with non-finite entries set to 0, whether a was all finite)``: the wire refuses NaN/Inf."""
    a = np.asarray(a, dtype=float)
    ok = bool(np.all(np.isfinite(a)))
    return (a if ok else np.where(np.isfinite(a), a, 0.0)), ok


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


class ModeBook:
    """Epoch -> mode table built from the scheduler's sealed switching commands.

    ``offer(payload)`` takes a ``sched/switch`` sample: strict decode with the scheduler's MAC key,
    replay/epoch window (``ReplayGuard.check_epoch``), decryption with the schedule AEAD key. Rules:

    - a byte-identical copy of an accepted command for an epoch >= current - 1 is a benign duplicate
      (standby scheduler, periodic republish) and is dropped silently;
    - a copy of a command for an older epoch is counted as ``epoch_old`` (a replay: no honest sender
      repeats it);
    - a valid command for an epoch that is not yet in the book but older than the last accepted one
      (a late joiner catching up from the periodic republish) fills the gap; below the current epoch
      it is ``epoch_old``;
    - beyond ``current + lead + 2`` it is ``epoch_future``; bad tags are ``tag``, bad ciphertexts
      ``decrypt``; an epoch length other than the model's is ``field``.

    ``mode(k)`` looks the mode up; ``query(e)`` asks the ``sched/epoch/<e>`` queryable (main thread
    only, with a timeout), with the payload ``sign_query(e)`` when given (the plant signs its queries,
    which lets them move the scheduler's idea of the current epoch; see services/scheduler). A query reply is checked with the same decode and decryption and must be
    for the epoch asked; it bypasses the monotonic epoch window, because it answers our own question
    for a specific epoch and the mode of an epoch is a fixed function of the secret.
    """

    def __init__(self, keys: Keychain, receiver: Receiver, *, epoch_length: int, lead: int, n_modes: int,
                 logger: logging.Logger, sign_query: Callable[[int, bool], bytes] | None = None) -> None:
        self._keyring = keys.ring("switch", "scheduler")
        self.receiver = receiver
        self.N = epoch_length
        self.lead = lead
        self.n_modes = n_modes
        self.logger = logger
        self.modes: dict[int, int] = {}
        self._bytes: dict[int, bytes] = {}
        self.current = 0
        self._sign_query = sign_query

    @property
    def max_ahead(self) -> int:
        return self.lead + 2

    def advance(self, k: int) -> None:
        """Tell the book the node has reached step ``k`` (moves the current epoch forward only)."""
        self.current = max(self.current, k // self.N)

    def _open(self, payload: bytes, stream: str) -> tuple[wire.Envelope, int] | None:
        try:
            env = seal.open_sealed(payload, self._keyring, expect_type="switch")
            mode, n = seal.switch_mode(env)
            if n != self.N or env.step != env.epoch * self.N or not 0 <= mode < self.n_modes:
                raise wire.WireError("field", f"switch for epoch {env.epoch} does not fit the model")
        except wire.WireError as err:
            self.receiver.reject(err.reason, stream, str(err))
            return None
        return env, mode

    def _store(self, env: wire.Envelope, mode: int, payload: bytes, how: str) -> None:
        self.modes[env.epoch] = mode
        self._bytes[env.epoch] = payload
        log_event(self.logger, "schedule.epoch", level=logging.DEBUG, epoch=env.epoch, via=how)

    def offer(self, payload: bytes) -> None:
        """Process one ``sched/switch`` sample."""
        stream = "sched/switch"
        opened = self._open(payload, stream)
        if opened is None:
            return
        env, mode = opened
        e = env.epoch
        if self._bytes.get(e) == payload:
            if e >= self.current - 1:
                return  # benign duplicate
            self.receiver.reject("epoch_old", stream, f"replayed command for past epoch {e}")
            return
        try:
            self.receiver.guard.check_epoch(env.source, e, self.current, self.max_ahead, payload=payload)
        except wire.WireError as err:
            if err.reason == "duplicate":
                return
            if err.reason == "epoch_old" and e not in self.modes and e >= self.current:
                self._store(env, mode, payload, "late_fill")
                return
            self.receiver.reject(err.reason, stream, str(err))
            return
        self._store(env, mode, payload, "switch")

    def mode(self, k: int) -> int | None:
        """Mode of step ``k`` if its epoch is known."""
        return self.modes.get(k // self.N)

    def query(self, session: zenoh.Session, topics: Topics, epoch: int, *, timeout: float = 0.5) -> bool:
        """Ask the scheduler's queryable for ``epoch`` once; True if the book now has it."""
        if epoch in self.modes:
            return True
        if epoch > self.current + self.max_ahead:
            return False
        stream = "sched/epoch"
        # Every query is sealed with the node's query key (the scheduler answers nothing else); the
        # plant's queries for an epoch it has reached also move the scheduler's clock.
        payload = self._sign_query(epoch, epoch <= self.current) if self._sign_query is not None else None
        for reply in session.get(topics.epoch(epoch), timeout=timeout, payload=payload):
            sample = reply.ok
            if sample is None:
                continue
            payload = sample.payload.to_bytes()
            opened = self._open(payload, stream)
            if opened is None:
                continue
            env, mode = opened
            if env.epoch != epoch:
                self.receiver.reject("epoch_old", stream, f"asked for epoch {epoch}, got {env.epoch}")
                continue
            self._store(env, mode, payload, "query")
        return epoch in self.modes

    def prime(self, session: zenoh.Session, topics: Topics, first_step: int, *, timeout: float = 0.3) -> list[int]:
        """Fetch the commands of the epochs from ``first_step``'s to ``lead`` beyond it, before the loop.

        A node that subscribes after the scheduler published them would otherwise learn them only
        from the next periodic republish or from a query in :meth:`wait_mode` once the first step is
        due (50 ms and more: five steps at 100 Hz, measured as deadline misses). Returns the epochs
        still missing (the scheduler is not up yet: :meth:`wait_mode` keeps asking).
        """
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


def parse_skipped(value: Any) -> list[tuple[int, int]]:
    """The ``skipped`` field of an estimate: a list of ``[first, last]`` step ranges (ints, first <= last)."""
    if not isinstance(value, list) or len(value) > 1024:
        raise wire.WireError("field", "skipped must be a list of at most 1024 ranges")
    out = []
    for r in value:
        if (not isinstance(r, list) or len(r) != 2 or not all(isinstance(x, int) and not isinstance(x, bool)
                                                             for x in r) or not 0 <= r[0] <= r[1]):
            raise wire.WireError("field", f"bad skipped range {r!r}")
        out.append((r[0], r[1]))
    return out
