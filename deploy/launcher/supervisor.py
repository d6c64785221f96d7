"""The supervisor's local socket: how ``start``, ``restart`` and ``down`` from another shell reach the
process that supervises a deployment (``up -d``, or a foreground ``up``).

Only the parent of a process learns its exit code, so the supervisor must stay the parent of what it
supervises: those verbs are handed to it instead of being done by the caller.

Transport: a Unix domain socket ``<run_dir>/supervisor.sock`` (mode 0600: whoever may read the run
folder's state may drive it; nothing listens on the network). Paths longer than ``sun_path`` allows
are reached through ``/proc/self/fd/<fd of run_dir>/supervisor.sock``.

Protocol: one request per connection, JSON lines (UTF-8, one object per ``\\n``-terminated line)::

    client -> {"op": "start" | "restart" | "down" | "ping", "instance": "sensor.3",
               "timeout": 20.0 | null, "stop_timeout": 10.0}
    server -> {"ack": true}                     as soon as the supervisor loop takes the request
    server -> {"ok": true, "pid": 4242}         when it is done (``pid``: start and restart)
           |  {"ok": false, "error": "..."}     a DeployError, an unknown op or a malformed request

The server is served from the supervisor's own loop (``serve_pending``), between two supervision
steps, so requests never run concurrently with a restart. A client that gets no ``ack`` within
``ack_timeout`` (the supervisor is busy coming up, frozen, or gone) gets a ``DeployError`` and may
fall back (``down`` then signals the supervisor).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import socket
import time
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any, Self

from deploy.launcher.errors import DeployError

__all__ = ["OPS", "SOCKET_NAME", "SupervisorClient", "SupervisorServer", "socket_path"]

logger = logging.getLogger("deploy")

SOCKET_NAME = "supervisor.sock"
OPS = ("start", "restart", "down", "ping")
_MAX_REQUEST = 64 * 1024
_SUN_PATH_MAX = 100  # sun_path holds 108 bytes on Linux, with the terminating NUL


def socket_path(run_dir: Path, host: str | None = None) -> Path:
    """``<run_dir>/supervisor.sock``; ``supervisor.<host>.sock`` for one host of a file with [hosts]
    (the hosts of a test share one run folder)."""
    return run_dir / (SOCKET_NAME if host is None else f"supervisor.{host}.sock")


@contextlib.contextmanager
def _address(path: Path) -> Iterator[str]:
    """A ``sun_path`` for ``path``: itself if short enough, else via an O_PATH descriptor of its folder."""
    if len(os.fsencode(path)) <= _SUN_PATH_MAX:
        yield str(path)
        return
    fd = os.open(path.parent, os.O_PATH | os.O_DIRECTORY)
    try:
        yield f"/proc/self/fd/{fd}/{path.name}"
    finally:
        os.close(fd)


def _send(conn: socket.socket, message: Mapping[str, Any]) -> None:
    conn.sendall(json.dumps(message).encode() + b"\n")


def _read_line(conn: socket.socket, buffer: bytearray) -> bytes | None:
    """One line from ``conn`` (blocking up to its timeout); ``None`` at end of stream."""
    while b"\n" not in buffer:
        data = conn.recv(4096)
        if not data:
            return None
        buffer.extend(data)
        if len(buffer) > _MAX_REQUEST:
            raise ValueError("request too long")
    line, _, rest = bytes(buffer).partition(b"\n")
    buffer[:] = rest
    return line


class SupervisorServer:
    """Listening socket of a supervisor. ``serve_pending(handler)`` answers what has arrived."""

    def __init__(self, path: Path) -> None:
        self.path = path
        path.parent.mkdir(parents=True, exist_ok=True)
        with contextlib.suppress(FileNotFoundError):
            path.unlink()  # a dead supervisor's socket (the caller checked that no live one runs)
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        with _address(path) as address:
            self._sock.bind(address)
        os.chmod(path, 0o600)
        self._sock.listen(16)
        self._sock.setblocking(False)

    def serve_pending(self, handler: Callable[[dict[str, Any]], dict[str, Any]]) -> list[dict[str, Any]]:
        """Accept and answer every connection waiting now, one after the other; return the requests
        served. ``handler(request)`` returns the reply fields (``ok`` is added) or raises
        ``DeployError`` (the reply is then ``ok: false`` with its message)."""
        served: list[dict[str, Any]] = []
        while self._sock.fileno() != -1:  # closed by a "down" it served
            try:
                conn, _ = self._sock.accept()
            except (BlockingIOError, InterruptedError):
                return served
            with conn:
                request = self._serve(conn, handler)
            if request is not None:
                served.append(request)
        return served

    def _serve(self, conn: socket.socket, handler: Callable[[dict[str, Any]], dict[str, Any]]) -> dict[str, Any] | None:
        conn.setblocking(True)
        conn.settimeout(2.0)
        try:
            line = _read_line(conn, bytearray())
            if line is None:
                return None  # the client gave up before we got to it
            request = json.loads(line)
            if not isinstance(request, dict) or request.get("op") not in OPS:
                _send(conn, {"ack": True})
                _send(conn, {"ok": False, "error": f"unknown request {request!r} (ops: {', '.join(OPS)})"})
                return None
            _send(conn, {"ack": True})
        except (OSError, ValueError) as exc:  # ValueError: bad JSON or too long
            logger.warning("supervisor socket: bad request: %s", exc)
            with contextlib.suppress(OSError):
                _send(conn, {"ok": False, "error": f"bad request: {exc}"})
            return None
        try:
            reply = {"ok": True, **handler(request)}
        except DeployError as exc:
            reply = {"ok": False, "error": str(exc)}
        with contextlib.suppress(OSError):  # the client may have given up waiting
            _send(conn, reply)
        return request

    def close(self) -> None:
        self._sock.close()
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


class SupervisorClient:
    """Sends one request to the supervisor at ``path``; ``alive()`` says whether that process still
    runs (the client stops waiting when it is gone)."""

    def __init__(self, path: Path, alive: Callable[[], bool] = lambda: True, *, deployment: str = "") -> None:
        self.path = path
        self.alive = alive
        self.label = f"supervisor of {deployment!r}" if deployment else "supervisor"

    def request(self, op: str, *, wait_s: float, ack_timeout: float = 2.0, **fields: Any) -> dict[str, Any]:
        """Send ``{"op": op, **fields}``, wait up to ``ack_timeout`` for the ack and ``wait_s`` for the
        answer; return the answer, or raise ``DeployError`` (refused, not taken, not answered)."""
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as conn:
            try:
                with _address(self.path) as address:
                    conn.connect(address)
                _send(conn, {"op": op, **fields})
            except OSError as exc:
                raise DeployError(f"{self.label} did not take the {op!r} request (gone: {exc.strerror})") from None
            buffer = bytearray()
            ack = self._receive(conn, buffer, time.monotonic() + ack_timeout)
            if ack is None or not (ack.get("ack") or "ok" in ack):
                raise DeployError(f"{self.label} did not take the {op!r} request (busy or gone)")
            reply = ack if "ok" in ack else self._receive(conn, buffer, time.monotonic() + wait_s)
        if reply is None:
            raise DeployError(f"{self.label} did not answer the {op!r} request")
        if not reply.get("ok"):
            raise DeployError(str(reply.get("error", "supervisor failed")))
        return reply

    def _receive(self, conn: socket.socket, buffer: bytearray, deadline: float) -> dict[str, Any] | None:
        """The next message, polling ``alive()`` every 0.1 s; ``None`` at a deadline, end of stream
        or when the supervisor is gone."""
        while time.monotonic() < deadline:
            conn.settimeout(max(0.01, min(0.1, deadline - time.monotonic())))
            try:
                line = _read_line(conn, buffer)
            except TimeoutError:
                if not self.alive():
                    return None
                continue
            except (OSError, ValueError):
                return None
            if line is None:
                return None
            try:
                message = json.loads(line)
            except ValueError:
                return None
            return message if isinstance(message, dict) else None
        return None
