"""What a role node asks its runtime to do, and what the runtime hands it: plain frozen values.

A node (``mtd.nodes.fusion``, ``mtd.nodes.sensor``, ...) makes every decision and does no I/O. The
runtime (``services.runtime`` over Zenoh, ``mtd.dst.bus`` in memory) feeds it :class:`Message` values
and executes the actions it returns, in order. The order matters and is the node's to choose: fusion
returns ``Checkpoint`` before the ``Audit`` rows and the ``Publish`` of the same step, so a crash
between them re-audits on resume and never loses a decision.

Action tree::

    Action
    +-- Publish     put sealed bytes on a key (block: congestion control BLOCK, else DROP)
    +-- Query       ask a queryable; replies come back as Message(tag="reply:" + tag)
    +-- Reply       answer a query the node was given (Message.query_id), then Done ends it
    +-- Done        no more replies to that query
    +-- Record      one JSONL record (the runtime adds the wall time "t" of ``at``)
    +-- Audit       one row of the append-only audit log (exactly once by its unique index)
    +-- Checkpoint  the node's whole restorable state, written atomically before what follows
    +-- Log         one structured log line (event name, level, fields)
    +-- Stop        the node is finished; exit with this code
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

__all__ = ["Message", "Publish", "Query", "Reply", "Done", "Record", "Audit", "Checkpoint", "Log", "Stop",
           "Action"]


@dataclass(frozen=True)
class Message:
    """One delivery to a node: ``tag`` says which subscription (or ``reply:<tag>`` for a query's
    reply, ``query:<name>`` for a query the node answers), ``key`` the key expression, ``payload``
    the bytes as received. ``query_id`` identifies a query to answer (``Reply``/``Done``)."""

    tag: str
    key: str
    payload: bytes
    query_id: int | None = None


@dataclass(frozen=True)
class Publish:
    key: str
    payload: bytes
    block: bool = True


@dataclass(frozen=True)
class Query:
    key: str
    payload: bytes | None
    tag: str
    timeout: float = 0.5


@dataclass(frozen=True)
class Reply:
    query_id: int
    key: str
    payload: bytes


@dataclass(frozen=True)
class Done:
    query_id: int


@dataclass(frozen=True)
class Record:
    """``at``: the node's ``now`` the record is about; the runtime writes it as the wall time ``t``
    (Zenoh: ``at`` plus the offset of the wall clock to the monotonic one; in memory: virtual time)."""

    fields: Mapping[str, Any]
    at: float | None = None


@dataclass(frozen=True)
class Audit:
    row: Mapping[str, Any]


@dataclass(frozen=True)
class Checkpoint:
    state: Mapping[str, Any]


@dataclass(frozen=True)
class Log:
    event: str
    level: int = 20
    fields: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Stop:
    code: int = 0


Action = Publish | Query | Reply | Done | Record | Audit | Checkpoint | Log | Stop
