"""The one Zenoh runtime: drives any role node (``mtd.nodes``) and makes no decision of its own.

Receive -> node -> execute. Zenoh callbacks only append to the :class:`services.protocol.Inbox`;
the main thread turns each item into a :class:`mtd.nodes.actions.Message`, hands it to
``node.on_message``, then calls ``node.due`` and executes the returned actions in order:

- ``Publish``: ``put`` on a publisher declared once per (key, congestion control);
- ``Query``: ``session.get`` whose replies come back through the inbox as ``reply:<tag>`` messages
  (consolidation NONE: the plant's history answers many samples on one key);
- ``Reply`` / ``Done``: answer or finish a query taken from one of the node's queryables;
- ``Record``: the JSONL recorder; ``Audit``, ``Checkpoint``: through :class:`mtd.storage.Store` to
  the SQLite audit log and the sealed checkpoint file (``services.checkpoint.FileDisk``). A node
  that stores something has its ``Publish``, ``Query``, ``Reply`` and ``Done`` held in an outbox
  until the next barrier (:meth:`Runtime.flush`: each time before the runtime waits for messages,
  so after a burst of them and the node's ``due``, and at the end), which first writes the newest
  checkpoint and commits the audit rows: nothing leaves before what was stored ahead of it is on disk, and a burst
  (a restarted node catching up) costs one checkpoint (docs/faults.md "Durability");
- ``Log``: one ``key=value`` line; ``Stop``: leave the loop with that exit code.

Before announcing ready (``MTD-READY``) it executes ``node.start`` and waits for
what that asked (the first epochs' commands; ``node.prime_timeout_s``), declares the liveliness token, and at the end
executes ``node.stop`` and closes everything it declared.
"""

from __future__ import annotations

import itertools
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from mtd.nodes.actions import Action, Audit, Checkpoint, Done, Log, Message, Publish, Query, Record, Reply, Stop
from mtd.nodes.base import Node
from mtd.storage import CheckpointStore, Store
from services.checkpoint import FileDisk
from services.common import Shutdown, announce_ready, liveliness_key, log_event
from services.protocol import Inbox
from services.recording import AuditLog, JsonlRecorder

__all__ = ["Runtime", "Sinks"]

#: Depth of the Rust-side ring of a "ring:" subscription, and how often it is drained.
RING = 256
RING_POLL_S = 0.01
#: The longest wait for a message before the node is asked again (and shutdown checked).
MAX_WAIT_S = 0.05


@dataclass
class Sinks:
    """Where a node's records, audit rows and checkpoints go (each optional); ``key``: the storage
    key (``mtd.keys.storage_key``) that seals the checkpoint and tags the audit rows, needed with
    either of them."""

    record: Path | None = None
    audit: Path | None = None
    checkpoint: Path | None = None
    key: bytes | None = None


class Runtime:
    """Runs ``node`` on an open Zenoh ``session`` until ``shutdown`` or a ``Stop`` action."""

    def __init__(self, node: Node, session: zenoh.Session, *, logger: logging.Logger, deployment: str,
                 node_id: str, shutdown: Shutdown, sinks: Sinks | None = None) -> None:
        self.node, self.session, self.logger, self.shutdown = node, session, logger, shutdown
        self.deployment, self.node_id = deployment, node_id
        self.sinks = sinks or Sinks()
        self.inbox = Inbox()
        self.recorder = JsonlRecorder(self.sinks.record)
        if (self.sinks.audit or self.sinks.checkpoint) and not self.sinks.key:
            raise ValueError("Sinks: an audit log or a checkpoint needs the storage key (mtd.keys.storage_key)")
        self.audit = AuditLog(self.sinks.audit, self.sinks.key, group_commit=True)
        ckpt = self.sinks.checkpoint
        self.store = Store(None if ckpt is None or self.sinks.key is None
                           else CheckpointStore(FileDisk(ckpt.parent), ckpt.name, self.sinks.key, label=str(ckpt)),
                           self.audit if self.sinks.audit else None)
        # With storage, what leaves the process waits in the outbox for the next barrier (flush).
        self._defer = self.sinks.audit is not None or ckpt is not None
        self._outbox: list[Action] = []
        self._pubs: dict[tuple[str, bool], Any] = {}
        self._queryables: list[tuple[str, Any]] = []
        self._rings: list[tuple[str, Any]] = []
        self._queries: dict[int, Any] = {}
        self._ids = itertools.count(1)
        self.code: int | None = None
        self._wall_offset = time.time() - time.monotonic()   # the nodes' `now` is monotonic

    # ---- lifecycle
    def resume(self) -> None:
        """Give the node its checkpoint, if there is one and it verifies (before :meth:`run`); log what
        was refused (a checkpoint or audit rows changed at rest: ``checkpoint.refused``,
        ``audit.refused``, ``audit.behind_checkpoint``)."""
        state, notices = self.store.resume()
        self.execute(list(notices))
        if state is not None:
            self.execute(self.node.restore(state))

    def run(self, *, ready: bool = True, before_ready: Callable[[Runtime], None] | None = None) -> int:
        """Start the node, announce ready (after ``before_ready(self)``, if given), loop, stop."""
        subs = [self.inbox.subscribe(self.session, key, tag) for key, tag in self.node.subscriptions()
                if not tag.startswith("ring:")]
        # "ring:" subscriptions are read in batches from a Rust-side ring at every poll (the oldest
        # dropped when full), not through the inbox: a wake-up per message costs more than it is worth.
        self._rings = [(tag, self.session.declare_subscriber(key, zenoh.handlers.RingChannel(RING)))
                       for key, tag in self.node.subscriptions() if tag.startswith("ring:")]
        subs += [sub for _, sub in self._rings]
        self._queryables = [(name, self.session.declare_queryable(key, zenoh.handlers.FifoChannel(256)))
                            for key, name in self.node.queryables()]
        token = self.session.liveliness().declare_token(liveliness_key(self.deployment, self.node.role, self.node_id))
        try:
            self.execute(self.node.start(time.monotonic()))
            waited = time.monotonic()
            while (not self.node.primed(time.monotonic()) and time.monotonic() - waited < self.node.prime_timeout_s
                   and not self.shutdown.is_set()):
                self.pump(0.02)
            if before_ready is not None:
                before_ready(self)
            self.execute(self.node.due(time.monotonic()))   # e.g. the scheduler's first commands
            if ready:
                announce_ready()
            while self.code is None and not self.shutdown.is_set():
                self.pump(self._wait_s())
                self.execute(self.node.due(time.monotonic()))
            self.execute(self.node.stop(time.monotonic()))
            self.flush()
        finally:
            self.recorder.close()
            self.store.close()
            self.audit.close()
            for query in self._queries.values():
                query.drop()
            token.undeclare()
            for _, queryable in self._queryables:
                queryable.undeclare()
            for sub in subs:
                sub.undeclare()
        return self.code or 0

    def _wait_s(self) -> float:
        """The node's next timer, at most 50 ms (shutdown is checked between waits) and at most
        ``RING_POLL_S`` when a ring subscription must be drained."""
        wait = min(self.node.wait_s(time.monotonic()), MAX_WAIT_S)
        return min(wait, RING_POLL_S) if self._rings else wait

    def pump(self, timeout: float) -> None:
        """Send what waits (:meth:`flush`), wait up to ``timeout`` for a message, then hand the node
        every message there is (what that produces is sent by the next flush, after the caller's
        ``due``)."""
        self.flush()
        item = self.inbox.get(timeout)
        while item is not None:
            msg = item if isinstance(item, Message) else Message(*item)
            self.execute(self.node.on_message(msg, time.monotonic()))
            item = self.inbox.get_nowait()
        for tag, ring in self._rings:
            while (sample := ring.try_recv()) is not None:
                msg = Message(tag, str(sample.key_expr), sample.payload.to_bytes())
                self.execute(self.node.on_message(msg, time.monotonic()))
        self._take_queries()

    def _take_queries(self) -> None:
        for name, queryable in self._queryables:
            while (query := queryable.try_recv()) is not None:
                qid = next(self._ids)
                self._queries[qid] = query
                payload = query.payload.to_bytes() if query.payload is not None else b""
                msg = Message(f"query:{name}", str(query.key_expr), payload, qid)
                self.execute(self.node.on_message(msg, time.monotonic()))

    # ---- actions
    def execute(self, actions: list[Action]) -> None:
        for action in actions:
            self._do(action)

    def flush(self) -> None:
        """The barrier, then what the node sent since the last one, in order (module docstring)."""
        self.store.barrier()
        out, self._outbox = self._outbox, []
        for a in out:
            self._send(a)

    def _send(self, a: Action) -> None:
        if isinstance(a, Publish):
            self._publisher(a.key, a.block).put(a.payload)
        elif isinstance(a, Query):
            self._query(a)
        elif isinstance(a, Reply):
            query = self._queries.get(a.query_id)
            if query is not None:
                query.reply(a.key, a.payload)
        elif isinstance(a, Done):
            query = self._queries.pop(a.query_id, None)
            if query is not None:
                query.drop()

    def _do(self, a: Action) -> None:
        if isinstance(a, (Publish, Query, Reply, Done)):
            if self._defer:
                self._outbox.append(a)
            else:
                self._send(a)
        elif isinstance(a, Log):
            log_event(self.logger, a.event, level=a.level, **a.fields)
        elif isinstance(a, Record):
            rec = dict(a.fields)
            if a.at is not None:
                rec["t"] = a.at + self._wall_offset
            self.recorder.write(rec)
        elif isinstance(a, Audit):
            self.store.audit(a.row)
        elif isinstance(a, Checkpoint):
            self.store.checkpoint(a.state)
        elif isinstance(a, Stop):
            self.code = a.code
        else:
            raise TypeError(f"not an action: {a!r}")

    def _publisher(self, key: str, block: bool) -> Any:
        pub = self._pubs.get((key, block))
        if pub is None:
            cc = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
            pub = self._pubs[(key, block)] = self.session.declare_publisher(key, congestion_control=cc)
        return pub

    def _query(self, q: Query) -> None:
        put, tag = self.inbox.put, "reply:" + q.tag

        def on_reply(reply: zenoh.Reply) -> None:
            sample = reply.ok
            if sample is not None:
                put((tag, str(sample.key_expr), sample.payload.to_bytes()))

        self.session.get(q.key, zenoh.handlers.Callback(on_reply, indirect=False), payload=q.payload,
                         timeout=q.timeout, consolidation=zenoh.ConsolidationMode.NONE)

    def wait_matched(self, keys: list[str], *, block: bool, timeout: float) -> list[str]:
        """Declare publishers on ``keys`` and wait (pumping, at most ``timeout``) until each has a
        subscriber; the keys still unmatched. A put from a fresh session is dropped until the router
        has told it of the subscribers, so a clock that starts at once may lose its first step."""
        pubs = {key: self._publisher(key, block) for key in keys}
        waited = time.monotonic()
        while (not self.shutdown.is_set() and time.monotonic() - waited < timeout
               and not all(pub.matching_status.matching for pub in pubs.values())):
            self.pump(0.02)
        return [key for key, pub in pubs.items() if not pub.matching_status.matching]
