"""What every role node shares: the action buffer, the structured log, the strict receiver."""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

from .actions import Action, Log, Message
from .protocol import Receiver

__all__ = ["Node", "SeqFn", "TIMER_ROUNDING_S"]

#: Sequence numbers of one node: strictly increasing, also across restarts (the Zenoh runtime passes
#: ``max(last + 1, time.time_ns())``, the in-memory bus a counter on its virtual clock).
SeqFn = Callable[[], int]
#: A timer in ``wait_s`` this far past still counts (as "now"): a deadline test ``now - t0 >= d`` and
#: its timer ``t0 + d - now`` can disagree in the last bit. One further past was acted on already.
TIMER_ROUNDING_S = 1e-9


class Node:
    """Base of the role nodes. Subclasses fill :meth:`_handle` and :meth:`due`.

    Actions produced while handling a message (a rejection's log line, a query) go to a buffer that
    the public methods return, so a node never calls out to anything.
    """

    role = "node"
    #: how long a runtime waits for :meth:`primed` before announcing ready anyway
    prime_timeout_s = 0.6

    def __init__(self, next_seq: SeqFn) -> None:
        self.next_seq = next_seq
        self._out: list[Action] = []
        self.receiver = Receiver(self._on_reject)
        self.finished: int | None = None    # exit code once the node is done

    # ---- buffer and log
    def _emit(self, *actions: Action) -> None:
        self._out.extend(actions)

    def _log(self, event: str, level: int = logging.INFO, **fields: Any) -> None:
        self._out.append(Log(event, level, fields))

    def _on_reject(self, reason: str, stream: str, detail: str, total: int) -> None:
        # Warning level: someone may be attacking.
        self._log("message.rejected", logging.WARNING, reason=reason, stream=stream, detail=detail, total=total)

    def _take(self) -> list[Action]:
        out, self._out = self._out, []
        return out

    # ---- the interface a runtime drives
    def subscriptions(self) -> list[tuple[str, str]]:
        """``(key expression, tag)`` of every subscription; messages come back with that tag."""
        return []

    def queryables(self) -> list[tuple[str, str]]:
        """``(key expression, name)`` of every queryable; queries come as ``query:<name>`` messages."""
        return []

    def restore(self, state: dict[str, Any]) -> list[Action]:
        """Take back the state of a checkpoint this node's kind wrote (default: keeps nothing)."""
        return self._take()

    def start(self, now: float) -> list[Action]:
        """Actions before the node announces it is ready (e.g. the first epochs' queries)."""
        return self._take()

    def primed(self, now: float) -> bool:
        """Whether what :meth:`start` asked for has come (the runtime waits a little for it)."""
        return True

    def on_message(self, msg: Message, now: float) -> list[Action]:
        self._handle(msg, now)
        return self._take()

    def _handle(self, msg: Message, now: float) -> None:
        raise NotImplementedError

    def due(self, now: float) -> list[Action]:
        """Whatever the node can do now with what it has."""
        return self._take()

    def wait_s(self, now: float) -> float:
        """How long the runtime may wait for a message before calling :meth:`due` again."""
        return 0.01

    def stop(self, now: float) -> list[Action]:
        """Final actions when the runtime stops (the last log line and record)."""
        return self._take()
