"""The in-memory twin of the Zenoh runtime: a bus with a virtual clock that runs the same role nodes.

One event queue ordered by (virtual time, insertion order) holds deliveries, timer ticks and fault
injections; nothing else decides an order, so a run is a pure function of its inputs and seeds.
Each node lives in a :class:`Host` (its node, its "disk" of checkpoint, audit rows and records, its
log). The bus executes a node's actions as ``services.runtime`` does over Zenoh:

- ``Publish``: every live host with a matching subscription gets a delivery per copy the
  :class:`Links` model returns (none: lost; two: duplicated; each with its own delay, so copies and
  messages reorder);
- ``Query``: delivered to the live hosts with a matching queryable as ``query:<name>``; their
  ``Reply`` goes back to the asker as ``reply:<tag>`` unless it arrives after the query's timeout;
- ``Checkpoint``, ``Audit`` (exactly once by (step, sensor, action, reason), as the SQLite index),
  ``Record``, ``Log``: kept by the host; ``Stop``: the node is done. A host given a ``storage``
  (:mod:`mtd.dst.disk`: the runtime's :class:`mtd.storage.Store` on a virtual disk) keeps its
  checkpoint and audit rows there instead, under the services' sync policy (a barrier before each
  ``Publish`` and ``Reply``), so a host crash can drop what was never synced.

A node that raises is recorded in ``Host.crashes`` and treated as a process that exited with code 1:
the checker reports it, and ``Bus.on_exit`` (the virtual supervisor of :mod:`mtd.dst.supervisor`,
when one watches) decides whether it restarts. Every start and every such exit is kept
(``Host.starts``, ``Host.exits``) for the checker.
"""

from __future__ import annotations

import copy
import functools
import heapq
import itertools
import math
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from mtd.nodes.actions import Action, Audit, Checkpoint, Done, Log, Message, Publish, Query, Record, Reply, Stop
from mtd.nodes.base import Node

__all__ = ["Bus", "Host", "Links", "key_matches"]


@functools.lru_cache(maxsize=4096)
def key_matches(pattern: str, key: str) -> bool:
    """Zenoh key-expression matching for what the nodes use: ``*`` is one chunk, ``**`` any number."""
    return _match(pattern.split("/"), key.split("/"))


def _match(p: list[str], k: list[str]) -> bool:
    if not p:
        return not k
    if p[0] == "**":
        return any(_match(p[1:], k[i:]) for i in range(len(k) + 1))
    if not k:
        return False
    return (p[0] == "*" or p[0] == k[0]) and _match(p[1:], k[1:])


class Links:
    """The perfect network: every message arrives once after ``latency`` seconds."""

    def __init__(self, latency: float = 0.001) -> None:
        self.latency = latency

    def copies(self, src: str, dst: str, key: str, now: float) -> list[float]:
        """Delays of the copies of one message from ``src`` to ``dst`` (empty: lost)."""
        return [self.latency]


@dataclass
class Host:
    """One process of the simulated deployment, with what survives its crashes (``disk``)."""

    name: str
    factory: Callable[[Callable[[], int]], Node]
    node: Node | None = None
    alive: bool = False
    incarnation: int = 0
    finished: int | None = None
    checkpoint: dict[str, Any] | None = None          # the disk: last checkpoint written
    audit: dict[tuple[Any, ...], dict[str, Any]] = field(default_factory=dict)
    audit_attempts: list[dict[str, Any]] = field(default_factory=list)
    records: list[dict[str, Any]] = field(default_factory=list)
    logs: list[tuple[float, Log]] = field(default_factory=list)
    crashes: list[str] = field(default_factory=list)
    subs: list[tuple[str, str]] = field(default_factory=list)
    queryables: list[tuple[str, str]] = field(default_factory=list)
    tick_at: float | None = None
    last_seq: int = 0
    torn: int | None = None          # crash after this many actions of the next action list
    fails_until: float = -math.inf   # every start before this virtual time exits at once (a crash loop)
    starts: list[float] = field(default_factory=list)               # virtual times of every start
    exits: list[tuple[float, int, str]] = field(default_factory=list)  # (time, code, why) of its own exits
    #: the runtime's storage on a virtual disk (mtd.dst.disk.HostStorage), or None: the dicts above
    storage: Any = None

    def events(self, name: str) -> list[tuple[float, Log]]:
        return [(t, log) for t, log in self.logs if log.event == name]


@dataclass
class _Query:
    asker: str
    incarnation: int
    tag: str
    deadline: float


class Bus:
    """Hosts, the event queue and the virtual clock ``now`` (seconds)."""

    def __init__(self, links: Links | None = None) -> None:
        self.links = links or Links()
        self.hosts: dict[str, Host] = {}
        self.now = 0.0
        self._queue: list[tuple[float, int, str, str, Any]] = []
        self._order = itertools.count()
        self._queries: dict[int, _Query] = {}
        self._qids = itertools.count(1)
        self.delivered = 0
        # key -> [(live subscriber, tag)] and [(live queryable host, name)], in host order; cleared
        # whenever a host starts or dies (the only times subscriptions or liveness change)
        self._routes: dict[str, list[tuple[Host, str]]] = {}
        self._answerers: dict[str, list[tuple[Host, str]]] = {}
        #: every publication: (virtual time, source host, key, payload), for the checker
        self.trace: list[tuple[float, str, str, bytes]] = []
        #: called with (host, exit code) when a process exits by itself (see :meth:`exit`)
        self.on_exit: Callable[[Host, int], None] | None = None

    # ---- hosts
    def add(self, name: str, factory: Callable[[Callable[[], int]], Node], *, start: bool = True) -> Host:
        """A host whose node ``factory(next_seq)`` builds (again at each restart)."""
        host = self.hosts[name] = Host(name, factory)
        if start:
            self.start(name)
        return host

    def _seq(self, host: Host) -> Callable[[], int]:
        def next_seq() -> int:
            # As services.protocol.SeqSource on the virtual clock: grows across restarts.
            host.last_seq = max(host.last_seq + 1, int(self.now * 1e9))
            return host.last_seq
        return next_seq

    def start(self, name: str) -> None:
        """Start (or restart) a host's process: a fresh node, restored from its disk if it has one."""
        host = self.hosts[name]
        host.incarnation += 1
        host.finished = None
        host.tick_at = None
        host.starts.append(self.now)
        if self.now < host.fails_until:
            self.exit(name, 1, "exits on start (crash loop)")
            return
        node = host.node = host.factory(self._seq(host))
        host.alive = True
        host.subs, host.queryables = node.subscriptions(), node.queryables()
        self._routes.clear()
        self._answerers.clear()
        if host.storage is not None:
            state, notices = host.storage.resume()
            host.logs.extend((self.now, log) for log in notices)
            if state is not None:
                self._run(host, lambda: node.restore(state))
        else:
            saved = host.checkpoint
            if saved is not None:
                self._run(host, lambda: node.restore(copy.deepcopy(saved)))
        if host.alive:
            self._run(host, lambda: node.start(self.now))
        if host.alive:
            self._tick(host, self.now)

    def crash_torn(self, name: str, after: int) -> None:
        """Kill a host in the middle of its next action list, after ``after`` of its actions (at least
        one action of that list is not executed): a crash between a checkpoint and what follows it."""
        host = self.hosts[name]
        if host.alive:
            host.torn = after

    def exit(self, name: str, code: int, why: str) -> None:
        """The process of ``name`` exits by itself with ``code``: as :meth:`crash`, then ``on_exit``."""
        host = self.hosts[name]
        host.exits.append((self.now, code, why))
        host.torn = None          # a torn crash armed for this process has nothing left to cut
        self.crash(name)
        if self.on_exit is not None:
            self.on_exit(host, code)

    def crash(self, name: str) -> None:
        """Kill a host's process: its node and everything in flight to it are gone; its disk stays."""
        host = self.hosts[name]
        host.alive = False
        host.node = None
        self._routes.clear()
        self._answerers.clear()

    # ---- the clock
    def at(self, t: float, what: Callable[[], None]) -> None:
        """Run ``what`` at virtual time ``t`` (fault injections)."""
        heapq.heappush(self._queue, (t, next(self._order), "call", "", what))

    def run(self, until: float, *, stop: Callable[[], bool] | None = None) -> None:
        """Process events up to virtual time ``until`` or until ``stop()`` holds."""
        while self._queue and self._queue[0][0] <= until:
            t, _, kind, name, item = heapq.heappop(self._queue)
            self.now = max(self.now, t)
            if kind == "call":
                item()
            else:
                self._event(kind, name, item)
            if stop is not None and stop():
                return
        self.now = max(self.now, until)

    def _event(self, kind: str, name: str, item: Any) -> None:
        host = self.hosts[name]
        incarnation, payload = item
        if not host.alive or host.incarnation != incarnation or host.node is None:
            return
        node = host.node
        if kind == "tick":
            if host.tick_at != self.now:
                return  # superseded by an earlier tick
            host.tick_at = None
        else:
            self.delivered += 1
            self._run(host, lambda: node.on_message(payload, self.now))
        if host.alive and host.finished is None:
            self._run(host, lambda: node.due(self.now))
        if host.alive and host.finished is None and host.node is node:
            self._tick(host, self.now + max(node.wait_s(self.now), 1e-4))

    def _tick(self, host: Host, t: float) -> None:
        if host.tick_at is not None and host.tick_at <= t:
            return
        host.tick_at = t
        heapq.heappush(self._queue, (t, next(self._order), "tick", host.name, (host.incarnation, None)))

    def _deliver(self, dst: Host, msg: Message, delay: float) -> None:
        heapq.heappush(self._queue, (self.now + delay, next(self._order), "msg", dst.name, (dst.incarnation, msg)))

    # ---- actions
    def _run(self, host: Host, call: Callable[[], list[Action]]) -> None:
        try:
            actions = call()
        except Exception:  # noqa: BLE001 - a node that raises is a process that died: record it
            host.crashes.append(f"t={self.now:.6f}\n{traceback.format_exc()}")
            self.exit(host.name, 1, "raised")
            return
        if host.torn is not None and actions:
            cut = min(host.torn, len(actions) - 1)
            host.torn = None
            for action in actions[:cut]:
                self._do(host, action)
            self.crash(host.name)
            return
        for action in actions:
            self._do(host, action)

    def _do(self, host: Host, a: Action) -> None:
        if isinstance(a, Publish):
            if host.storage is not None:
                host.storage.barrier()
            self.trace.append((self.now, host.name, a.key, a.payload))
            forge = getattr(self.links, "forge", None)
            for dst, tag in self._subscribers(a.key):
                for delay in self.links.copies(host.name, dst.name, a.key, self.now):
                    self._deliver(dst, Message(tag, a.key, a.payload), delay)
                    bad = forge(host.name, dst.name, a.payload, self.now) if forge is not None else None
                    if bad is not None:
                        self._deliver(dst, Message(tag, a.key, bad), delay)
        elif isinstance(a, Query):
            self._query(host, a)
        elif isinstance(a, Reply):
            if host.storage is not None:
                host.storage.barrier()
            self._reply(host, a)
        elif isinstance(a, (Checkpoint, Audit)):
            self._store(host, a)
        elif isinstance(a, Record):
            rec = dict(a.fields)
            if a.at is not None:
                rec["t"] = a.at
            host.records.append(rec)
        elif isinstance(a, Log):
            host.logs.append((self.now, a))
        elif isinstance(a, Stop):
            host.finished = a.code
        elif not isinstance(a, Done):
            raise TypeError(f"not an action: {a!r}")

    @staticmethod
    def _store(host: Host, a: Checkpoint | Audit) -> None:
        """A checkpoint or audit row: to the host's virtual disk if it has one, else kept whole."""
        if isinstance(a, Checkpoint):
            if host.storage is not None:
                host.storage.checkpoint(a.state)
            else:
                host.checkpoint = copy.deepcopy(dict(a.state))
            return
        row = dict(a.row)
        host.audit_attempts.append(row)
        if host.storage is not None:
            host.storage.audit(row)
        else:
            host.audit.setdefault((row["step"], row.get("sensor"), row["action"], row["reason"]), row)

    def _subscribers(self, key: str) -> list[tuple[Host, str]]:
        """Live hosts subscribed to ``key``, each with the tag of its first matching subscription."""
        got = self._routes.get(key)
        if got is None:
            got = self._routes[key] = [
                (dst, tag) for dst in self.hosts.values() if dst.alive
                for tag in [next((tag for pat, tag in dst.subs if key_matches(pat, key)), None)] if tag is not None]
        return got

    def _answering(self, key: str) -> list[tuple[Host, str]]:
        """Live hosts with a queryable matching ``key``, each with its first matching queryable's name."""
        got = self._answerers.get(key)
        if got is None:
            got = self._answerers[key] = [
                (dst, names[0]) for dst in self.hosts.values() if dst.alive
                for names in [[name for pat, name in dst.queryables if key_matches(pat, key)]] if names]
        return got

    def _query(self, host: Host, q: Query) -> None:
        for dst, name in self._answering(q.key):
            qid = next(self._qids)
            self._queries[qid] = _Query(host.name, host.incarnation, q.tag, self.now + q.timeout)
            for delay in self.links.copies(host.name, dst.name, q.key, self.now)[:1]:
                self._deliver(dst, Message(f"query:{name}", q.key, q.payload or b"", qid), delay)

    def _reply(self, host: Host, r: Reply) -> None:
        q = self._queries.get(r.query_id)
        if q is None:
            return
        asker = self.hosts[q.asker]
        if asker.incarnation != q.incarnation:
            return
        for delay in self.links.copies(host.name, asker.name, r.key, self.now):
            if self.now + delay <= q.deadline:
                self._deliver(asker, Message(f"reply:{q.tag}", r.key, r.payload), delay)
