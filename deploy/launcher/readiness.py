"""Readiness checks: a marker in an instance's log since its latest start, or a Zenoh liveliness token.

Liveliness is checked through one client session to the deployment's router, opened on first use
and closed when the outermost ``Probes.scope()`` ends (one ``up``, ``restart``, supervisor loop...).
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from deploy.launcher.state import InstanceRecord

__all__ = ["LivelinessProbe", "Probes", "marker_seen"]


class LivelinessProbe:
    """Lazily opened client session used only for ``liveliness().get``; ``close()`` closes it."""

    def __init__(self, router: str) -> None:
        self.router = router
        self._session: Any = None
        self.last_error = ""

    def _open(self, deadline: float) -> Any:
        if self._session is None:
            import zenoh  # imported here: validating a deploy file needs no Zenoh

            from services.common import zenoh_config

            timeout_ms = int(min(1000.0, max(0.1, deadline - time.monotonic())) * 1000)
            config = zenoh_config(
                mode="client", connect=[self.router], lease_ms=None, extra={"connect/timeout_ms": timeout_ms}
            )
            try:
                self._session = zenoh.open(config)
            except zenoh.ZError as exc:
                self.last_error = str(exc).split(" at /")[0]
                return None
        return self._session

    def exists(self, key: str, deadline: float) -> bool | None:
        """Whether a token matching ``key`` exists; ``None`` if the router could not be reached."""
        session = self._open(deadline)
        if session is None:
            return None
        replies = session.liveliness().get(key, timeout=max(0.05, min(1.0, deadline - time.monotonic())))
        return any(reply.ok is not None for reply in replies)

    def close(self) -> None:
        if self._session is not None:
            session, self._session = self._session, None
            session.close()


class Probes:
    """The liveliness probe of one deployment, with nested scopes: opened on first use inside a
    scope, closed when the outermost scope ends (or by ``close``)."""

    def __init__(self, router: str) -> None:
        self.router = router
        self._probe: LivelinessProbe | None = None
        self._depth = 0

    @contextlib.contextmanager
    def scope(self) -> Iterator[None]:
        self._depth += 1
        try:
            yield
        finally:
            self._depth -= 1
            if self._depth == 0:
                self.close()

    @property
    def in_scope(self) -> bool:
        return self._depth > 0

    def liveliness(self, key: str, deadline: float) -> bool | None:
        if self._probe is None:
            self._probe = LivelinessProbe(self.router)
        return self._probe.exists(key, deadline)

    @property
    def last_error(self) -> str:
        return self._probe.last_error if self._probe is not None else ""

    def close(self) -> None:
        if self._probe is not None:
            self._probe.close()
            self._probe = None


def marker_seen(log_path: Path, rec: InstanceRecord, marker: str) -> bool:
    """Whether ``marker`` appears in the log after the latest start (``rec.log_offset``). Advances
    ``rec.scan_pos`` so each call reads only what is new (keeping a marker's length of overlap)."""
    data = marker.encode()
    try:
        with log_path.open("rb") as handle:
            handle.seek(rec.scan_pos)
            chunk = handle.read()
    except FileNotFoundError:
        return False
    if data in chunk:
        return True
    rec.scan_pos = max(rec.log_offset, rec.scan_pos + len(chunk) - len(data) + 1)
    return False
