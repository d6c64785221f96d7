"""Toxiproxy (github.com/Shopify/toxiproxy/v2, v2.11.0) driven through its HTTP API with the standard library.

``tools/install_toxiproxy.sh`` builds the server into ``tools/bin/toxiproxy-server``.
:class:`ToxiproxyServer` runs it on 127.0.0.1 in its own process group; :class:`Toxiproxy` is the
client. Every request is an :class:`deploy.faults.Action` ``("http", (method, path, body))`` handed
to an executor (default: urllib on ``http://127.0.0.1:<port>``), so tests can check the requests
without a server. A proxy sits between one client and the router: the client ``--connect``\\ s to the
proxy's listen address, the proxy's upstream is the router. Toxics used by the fault suite:
``latency`` (``latency``/``jitter`` in ms) and ``timeout`` with ``timeout: 0`` (a blackhole: data is
held, nothing is closed; removing the toxic closes the connections, and the client reconnects).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
import urllib.error
import urllib.request
from collections.abc import Callable
from pathlib import Path
from typing import Any

from deploy.faults import Action

__all__ = ["Toxiproxy", "ToxiproxyServer", "ToxiproxyError", "BINARY", "INSTALL_SCRIPT", "http_executor"]

REPO = Path(__file__).resolve().parents[1]
BINARY = REPO / "tools" / "bin" / "toxiproxy-server"
INSTALL_SCRIPT = REPO / "tools" / "install_toxiproxy.sh"


class ToxiproxyError(RuntimeError):
    """The Toxiproxy API refused a request, or the server did not start."""


def http_executor(base_url: str, *, timeout: float = 5.0) -> Callable[[Action], Any]:
    """An executor that performs ``("http", (method, path, body))`` actions against ``base_url``."""

    def execute(action: Action) -> Any:
        if action.verb != "http":
            raise ValueError(f"not an HTTP action: {action.verb!r}")
        method, path, body = action.args
        data = None if body is None else json.dumps(body).encode()
        req = urllib.request.Request(base_url + path, data=data, method=method,
                                     headers={"Content-Type": "application/json"})
        try:
            with urllib.request.urlopen(req, timeout=timeout) as resp:
                raw = resp.read()
        except urllib.error.HTTPError as exc:
            raise ToxiproxyError(f"{method} {path}: HTTP {exc.code} {exc.read()[:200]!r}") from exc
        return json.loads(raw) if raw.strip() else None

    return execute


class Toxiproxy:
    """Client of one Toxiproxy server. Methods return the :class:`Action` they executed."""

    def __init__(self, executor: Callable[[Action], Any]) -> None:
        self.executor = executor
        self.last: Any = None

    def _do(self, method: str, path: str, body: Any = None) -> Action:
        action = Action("http", (method, path, body))
        self.last = self.executor(action)
        return action

    def create_proxy(self, name: str, listen: str, upstream: str) -> Action:
        """A proxy named ``name`` listening on ``host:port`` and forwarding to ``upstream`` (``host:port``)."""
        return self._do("POST", "/proxies", {"name": name, "listen": listen, "upstream": upstream, "enabled": True})

    def delete_proxy(self, name: str) -> Action:
        return self._do("DELETE", f"/proxies/{name}")

    def set_enabled(self, name: str, enabled: bool) -> Action:
        """Disabling a proxy closes all its connections (a hard link drop)."""
        return self._do("POST", f"/proxies/{name}", {"enabled": enabled})

    def add_toxic(self, proxy: str, name: str, kind: str, attributes: dict[str, Any], *,
                  stream: str = "downstream", toxicity: float = 1.0) -> Action:
        if stream not in ("downstream", "upstream"):
            raise ValueError(f"stream must be downstream or upstream, got {stream!r}")
        return self._do("POST", f"/proxies/{proxy}/toxics",
                        {"name": name, "type": kind, "stream": stream, "toxicity": toxicity, "attributes": attributes})

    def remove_toxic(self, proxy: str, name: str) -> Action:
        return self._do("DELETE", f"/proxies/{proxy}/toxics/{name}")

    def reset(self) -> Action:
        """Enable every proxy and remove every toxic."""
        return self._do("POST", "/reset")

    def version(self) -> Any:
        self._do("GET", "/version")
        return self.last


class ToxiproxyServer:
    """``toxiproxy-server -host 127.0.0.1 -port PORT`` in its own process group (context manager)."""

    def __init__(self, port: int, *, binary: Path = BINARY, log: Path | None = None) -> None:
        self.port = port
        self.binary = binary
        self.log = log
        self.proc: subprocess.Popen[bytes] | None = None
        self.client = Toxiproxy(http_executor(f"http://127.0.0.1:{port}"))

    def start(self, timeout: float = 10.0) -> Toxiproxy:
        if not self.binary.exists():
            raise ToxiproxyError(f"{self.binary} not built (run {INSTALL_SCRIPT})")
        out = open(self.log, "ab") if self.log else subprocess.DEVNULL  # noqa: SIM115 - closed below
        try:
            self.proc = subprocess.Popen([str(self.binary), "-host", "127.0.0.1", "-port", str(self.port)],
                                         stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                         start_new_session=True)
        finally:
            if self.log:
                out.close()  # type: ignore[union-attr]
        deadline = time.monotonic() + timeout
        while True:
            try:
                self.client.version()
                return self.client
            except (OSError, ToxiproxyError):
                if self.proc.poll() is not None or time.monotonic() > deadline:
                    self.stop()
                    raise ToxiproxyError(f"toxiproxy-server did not start on port {self.port}") from None
                time.sleep(0.05)

    def stop(self) -> None:
        if self.proc is None:
            return
        try:
            os.killpg(self.proc.pid, signal.SIGTERM)
            self.proc.wait(timeout=5)
        except (ProcessLookupError, PermissionError):
            pass
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(timeout=5)
        self.proc = None

    def __enter__(self) -> Toxiproxy:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
