"""What the role nodes say to each other, with no I/O: key expressions, keys, strict receiving, modes.

- :class:`Topics`: every key expression of one deployment (DESIGN section 4), under ``mtd/<deployment>/``.
- :class:`Keychain`: a node's stream keys as :class:`mtd.seal.SealKey` objects, prepared once.
- :class:`Receiver`: strict decoding, per-stream replay windows and rejection counting in one call;
  a rejected message returns ``None`` and never reaches a filter. Each rejection is handed to a sink
  (the node turns it into a :class:`mtd.nodes.actions.Log`).
- :class:`ModeBook`: the epoch -> mode table built from the scheduler's sealed switching commands; a
  missing epoch becomes a :class:`mtd.nodes.actions.Query` (``sched/epoch/<e>``), retried every
  ``QUERY_RETRY_S`` until a reply fills it. The node waits in state; nothing re-enters a loop.
- body helpers (``plant/input``, ``skipped`` ranges, arrays that may hold non-finite numbers), and
  :class:`SkipRanges`, one sensor's skipped steps as merged ranges.

Decoding, verifying and sealing live here and are called by the nodes, not by the runtime: the same
node code then runs over Zenoh and over the in-memory bus (``mtd.dst``), and a message that fails
verification in a simulated run is refused by exactly the code that refuses it in production.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from mtd import seal, wire
from mtd.keys import MissingKey, NodeKeys
from mtd.seal import SealKey

from .actions import Log, Query

__all__ = [
    "Topics", "Keychain", "Receiver", "ModeBook", "SkipRanges", "input_body", "parse_input", "finite_or_zero",
    "control_body", "parse_control", "MAX_PLAN",
    "parse_skipped", "parse_ids", "transducer_id", "key_prefix", "QUERY_RETRY_S",
]

#: A query for a missing epoch or input that got no answer is asked again after this long.
QUERY_RETRY_S = 0.5


def key_prefix(deployment: str) -> str:
    """Key prefix of one deployment: every key of the deployment lives under ``mtd/<deployment>/``."""
    if not deployment or "/" in deployment or any(c in deployment for c in "*$#?"):
        raise ValueError(f"deployment name must be one non-empty key chunk without wildcards, got {deployment!r}")
    return f"mtd/{deployment}"


def transducer_id(sensor_name: str) -> str:
    """Source id of a tampered transducer stream: ``transducer-<sensor name>``."""
    return f"transducer-{sensor_name}"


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

    def estimates_of(self, host: str) -> str:
        """Sensor host ``host``'s one estimates stream (every hosted sensor's estimate of a step)."""
        return f"{self.prefix}/sensor/{host}/estimates"

    @property
    def estimates(self) -> str:
        return f"{self.prefix}/sensor/*/estimates"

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


class Keychain:
    """A node's stream keys as :class:`mtd.seal.SealKey` objects, prepared once per stream.

    Takes one or more :class:`mtd.keys.NodeKeys` (a node holds one file; tests may merge several,
    whose shared streams then carry the same keys). ``plaintext`` (INSECURE, benchmarks only) leaves
    bodies in the clear, tagged only.
    """

    def __init__(self, *node_keys: NodeKeys, plaintext: bool = False) -> None:
        if not node_keys:
            raise ValueError("a keychain needs at least one key file")
        self.nodes = node_keys
        self._cache: dict[tuple[str, str], SealKey] = {}
        self.plaintext = plaintext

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

    def hosts(self, use: str = "read") -> dict[str, tuple[int, ...]]:
        """Sensor host -> the sensors it owns, for every ``estimates/<host>`` stream held for ``use``
        (fusion reads every host's; a host writes its own). The key file is the trusted statement of
        who owns which sensor."""
        out: dict[str, tuple[int, ...]] = {}
        for nk in self.nodes:
            for stream, g in nk.streams.items():
                kind, _, host = stream.partition("/")
                if kind == "estimates" and (g.can_read if use == "read" else g.can_write):
                    out.setdefault(host, g.sensors)
        return out

    def ring(self, stream: str, source: str, use: str = "read") -> dict[str, SealKey]:
        """``{source: key}`` for :meth:`Receiver.accept` on ``stream``."""
        return {source: self.key(stream, use)}

    def seal(self, stream: str, env: wire.Envelope) -> bytes:
        """``env`` sealed and tagged with this node's write key of ``stream``."""
        return seal.seal(env, self.key(stream, "write"))

    def sealed_query(self, node: str, seq: int, step: int, epoch: int, *, reached: bool = False) -> bytes:
        """The payload of a query by ``node`` about ``step`` (epoch ``epoch``): a ``query`` envelope
        sealed with the node's query key, which the scheduler and the plant require. ``reached``: the
        node is at that epoch (only the plant's such queries move the scheduler's clock; asking ahead
        must not, or a late joiner would never hear the current epoch)."""
        return self.seal(f"query/{node}", wire.Envelope("query", node, seq, step, epoch, {"reached": reached}))

    def query_key(self, source: str) -> SealKey | None:
        """The key ``source``'s queries are sealed with, if this node answers them (else None)."""
        stream = f"query/{source}"
        return self.key(stream) if self.holds(stream) else None

    def holds(self, stream: str, use: str = "read") -> bool:
        try:
            self.key(stream, use)
        except MissingKey:
            return False
        return True


#: What a receiver does with one rejection: (reason, stream, detail, total rejections so far).
RejectSink = Callable[[str, str, str, int], None]


class Receiver:
    """Strict decoding, replay window and rejection counting for one receiving node.

    The replay window is kept per stream (one ``ReplayGuard`` per key expression): Zenoh keeps the
    order of one key, but messages of one source on two keys may reach the node in either order. A
    sender's ``seq`` grows across all its streams, so it grows on each one. ``guard`` is the window
    of switching commands (:class:`ModeBook`). ``sink`` gets every rejection (default: none).
    """

    def __init__(self, sink: RejectSink | None = None) -> None:
        self.sink = sink
        self.guard = wire.ReplayGuard()
        self._guards: dict[str, wire.ReplayGuard] = {}
        self.rejects = wire.RejectCounter()

    def reject(self, reason: str, stream: str, detail: str = "") -> None:
        """Count one rejection and hand it to the sink."""
        self.rejects.add(reason)
        if self.sink is not None:
            self.sink(reason, stream, detail[:200], self.rejects.total)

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
        replay: bool = True,
    ) -> wire.Envelope | None:
        """Authenticate, open and replay-check ``payload``; ``None`` if rejected or a duplicate.

        ``keys`` maps each source allowed on the stream to the stream key it seals with
        (:meth:`Keychain.ring`). ``source`` (optional) is the only source id allowed on this stream: a
        validly tagged message from another source is rejected as ``"unknown_source"``.
        ``header_only`` checks the tag and header and leaves the body sealed (a ``verify`` grant).
        ``replay=False`` skips the replay window: for the reply to our own query, where an old
        message is what was asked for.
        """
        try:
            if header_only:
                env = seal.verify_header(payload, keys, expect_type=expect_type)
            else:
                env = seal.open_sealed(payload, keys, expect_type=expect_type, shapes=shapes)
            if source is not None and env.source != source:
                raise wire.WireError("unknown_source", f"{env.source!r} may not publish on {stream}")
            if replay:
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
    """``u_prev`` from an input (or control) body: the array, or ``None`` if ``has_u`` is False."""
    has_u = body.get("has_u")
    if not isinstance(has_u, bool):
        raise wire.WireError("field", "has_u must be a bool")
    if "u" not in body:
        raise wire.WireError("field", "u is missing")
    return np.array(body["u"], dtype=float) if has_u else None


#: planned steps one ``fusion/control`` may carry (a receiver refuses more)
MAX_PLAN = 256


def control_body(u: np.ndarray | None, p: int, plan: np.ndarray | None = None, horizon: int = 0) -> dict[str, Any]:
    """Body of ``fusion/control`` for step k: the input u_k (as :func:`input_body`) and, with
    ``horizon`` H > 0, the planned inputs u_{k+1|k}, ..., u_{k+H|k} (:func:`mtd.control.input_plan`)
    that the plant applies while no newer control reaches it.

    ``plan`` always has H rows, so every control message of a run has the same size (the size of a
    sealed message is visible on the wire); ``plan_n`` says how many rows are planned: fewer when the
    schedule is not known that far ahead, 0 when nothing is (no input, or the safe policy acts)."""
    body = input_body(u, p)
    if horizon > 0:
        if horizon > MAX_PLAN:
            raise ValueError(f"an input plan holds at most {MAX_PLAN} steps, not {horizon}")
        rows = np.zeros((horizon, p))
        n = 0 if plan is None or u is None else min(len(plan), horizon)
        if n and plan is not None:
            rows[:n] = plan[:n]
        body["plan"], body["plan_n"] = rows, n
    return body


def parse_control(body: Mapping[str, Any], p: int) -> tuple[np.ndarray | None, np.ndarray | None]:
    """``(u_k, plan)`` of a ``fusion/control`` body: the input as :func:`parse_input`, and the
    planned rows (None when there are none, or the sender plans nothing)."""
    u = parse_input(body)
    if "plan" not in body:
        return u, None
    n = body.get("plan_n")
    if not isinstance(n, int) or isinstance(n, bool):
        raise wire.WireError("field", "plan_n must be an int")
    plan = np.asarray(body["plan"], dtype=float)
    if plan.ndim != 2 or plan.shape[1] != p or plan.shape[0] > MAX_PLAN or not 0 <= n <= plan.shape[0]:
        raise wire.WireError("field", f"plan must be (H <= {MAX_PLAN}, {p}) with 0 <= plan_n <= H, "
                                      f"got {plan.shape} and {n}")
    if u is None or n == 0:
        return u, None
    return u, plan[:n]


def finite_or_zero(a: np.ndarray) -> tuple[np.ndarray, bool]:
    """``(a with non-finite entries set to 0, whether a was all finite)``: the wire refuses NaN/Inf."""
    a = np.asarray(a, dtype=float)
    ok = bool(np.all(np.isfinite(a)))
    return (a if ok else np.where(np.isfinite(a), a, 0.0)), ok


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


class SkipRanges:
    """Merged, sorted ``[first, last]`` ranges of skipped steps of one sensor."""

    def __init__(self, ranges: list[list[int]] | None = None) -> None:
        self.ranges: list[list[int]] = [[int(a), int(b)] for a, b in (ranges or [])]

    def add(self, k: int) -> None:
        """Record that step ``k`` was skipped (steps are added in increasing order)."""
        if self.ranges and self.ranges[-1][1] + 1 >= k >= self.ranges[-1][0]:
            self.ranges[-1][1] = max(self.ranges[-1][1], k)
        else:
            self.ranges.append([k, k])

    def report(self, k: int, horizon: int) -> list[list[int]]:
        """Ranges that end at or after ``k - horizon`` (their start is not clipped: a receiver must see
        that a range reaches back beyond what it can still correct)."""
        self.ranges = [r for r in self.ranges if r[1] >= k - 4 * horizon]
        return [list(r) for r in self.ranges if r[1] >= k - horizon]

    def __contains__(self, k: int) -> bool:
        return any(a <= k <= b for a, b in self.ranges)

    def total(self) -> int:
        return sum(b - a + 1 for a, b in self.ranges)


# --------------------------------------------------------------------------- modes


class ModeBook:
    """Epoch -> mode table built from the scheduler's sealed switching commands.

    ``offer(payload)`` takes a ``sched/switch`` sample: strict decode with the scheduler's MAC key,
    replay/epoch window (``ReplayGuard.check_epoch``), decryption with the schedule AEAD key. Rules:

    - a byte-identical copy of an accepted command for an epoch >= current - 1 is a benign duplicate
      (standby scheduler, periodic republish) and is dropped silently;
    - a copy of a command for an older epoch is counted as ``epoch_old`` (a replay);
    - a valid command for an epoch that is not yet in the book but older than the last accepted one
      (a late joiner catching up from the periodic republish) fills the gap; below the current epoch
      it is ``epoch_old``;
    - beyond ``current + lead + 2`` it is ``epoch_future``; bad tags are ``tag``, bad ciphertexts
      ``decrypt``; an epoch length other than the model's is ``field``.

    ``ask(e, now)`` returns the :class:`Query` for a missing epoch (sealed by ``sign_query(e,
    reached)``), at most once per ``QUERY_RETRY_S``; ``offer_reply(e, payload)`` takes its replies,
    which must be for the epoch asked and bypass the monotonic epoch window (they answer our own
    question, and the mode of an epoch is a fixed function of the secret).
    """

    def __init__(self, keys: Keychain, receiver: Receiver, *, epoch_length: int, lead: int, n_modes: int,
                 topics: Topics, sign_query: Callable[[int, bool], bytes] | None = None) -> None:
        self._keyring = keys.ring("switch", "scheduler")
        self.receiver = receiver
        self.N = epoch_length
        self.lead = lead
        self.n_modes = n_modes
        self.topics = topics
        self.modes: dict[int, int] = {}
        self._bytes: dict[int, bytes] = {}
        self.current = 0
        self._sign_query = sign_query
        self._asked: dict[int, tuple[float, int]] = {}   # epoch -> (last asked, attempts)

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

    def _store(self, env: wire.Envelope, mode: int, payload: bytes) -> None:
        self.modes[env.epoch] = mode
        self._bytes[env.epoch] = payload
        self._asked.pop(env.epoch, None)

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
                self._store(env, mode, payload)
                return
            self.receiver.reject(err.reason, stream, str(err))
            return
        self._store(env, mode, payload)

    def offer_reply(self, epoch: int, payload: bytes) -> None:
        """One reply to our query for ``epoch``."""
        stream = "sched/epoch"
        opened = self._open(payload, stream)
        if opened is None:
            return
        env, mode = opened
        if env.epoch != epoch:
            self.receiver.reject("epoch_old", stream, f"asked for epoch {epoch}, got {env.epoch}")
            return
        if epoch not in self.modes:
            self._store(env, mode, payload)

    def mode(self, k: int) -> int | None:
        """Mode of step ``k`` if its epoch is known."""
        return self.modes.get(k // self.N)

    def ask(self, epoch: int, now: float, *, timeout: float = QUERY_RETRY_S) -> list[Query | Log]:
        """The query for a missing ``epoch`` if none is pending (empty when known, too far ahead, or
        asked less than ``timeout`` ago); every tenth unanswered attempt also logs ``schedule.missing``."""
        if epoch in self.modes or epoch > self.current + self.max_ahead:
            return []
        last, attempts = self._asked.get(epoch, (-float("inf"), 0))
        if now - last < timeout:
            return []
        self._asked[epoch] = (now, attempts + 1)
        payload = self._sign_query(epoch, epoch <= self.current) if self._sign_query is not None else None
        out: list[Query | Log] = [Query(self.topics.epoch(epoch), payload, f"epoch:{epoch}", timeout)]
        if attempts % 10 == 1:
            out.append(Log("schedule.missing", logging.WARNING, {"epoch": epoch, "attempts": attempts}))
        return out

    def need(self, k: int, now: float) -> list[Query | Log]:
        """Queries for the epochs of steps ``k`` and ``k - 1`` that are missing (see :meth:`ask`)."""
        self.advance(k)
        epochs = {k // self.N} | ({(k - 1) // self.N} if k else set())
        return [a for e in sorted(epochs) for a in self.ask(e, now)]

    def prime(self, first_step: int, now: float) -> list[Query | Log]:
        """Queries for the epochs from ``first_step``'s to ``lead`` beyond it, before the clock runs
        (the scheduler published them before this node subscribed)."""
        self.advance(first_step)
        first = first_step // self.N
        return [a for e in range(first, first + self.lead + 1) for a in self.ask(e, now)]

    def missing(self, first_step: int) -> list[int]:
        """Epochs from ``first_step``'s to ``lead`` beyond it that are still unknown."""
        first = first_step // self.N
        return [e for e in range(first, first + self.lead + 1) if e not in self.modes]

    def on_reply_tag(self, tag: str, payload: bytes) -> bool:
        """Route a reply tagged ``epoch:<e>`` here; False if the tag is not an epoch query's."""
        if not tag.startswith("epoch:"):
            return False
        self.offer_reply(int(tag.split(":", 1)[1]), payload)
        return True


def ordinal(value: Any, *, low: int = 0) -> int | None:
    """``value`` if it is an int (not a bool) >= ``low``, else None."""
    if isinstance(value, int) and not isinstance(value, bool) and value >= low:
        return value
    return None
