"""The console's HTTP side: a loopback-only server for one page, its assets, a push stream and one command.

Stdlib only (``http.server.ThreadingHTTPServer``, Server-Sent Events): the page needs one stream of
frames and one POST, which a few hundred lines cover without a framework.

Who may ask (checked on every request, in this order; a refusal is answered 403 and counted by reason
in :attr:`ConsoleServer.refused`):

1. ``address``: the client's address must be ``127.0.0.1`` (the server also binds 127.0.0.1 only, so
   no other host reaches it; another loopback address such as 127.0.0.2 still could, and is refused);
2. ``host``: the ``Host`` header must be ``127.0.0.1:PORT`` or ``localhost:PORT`` (a page of another
   site that rebinds its DNS name to 127.0.0.1 sends its own name);
3. ``token``: the random token printed at start: in the query string of the page (``/?token=...``,
   which also sets an HttpOnly, SameSite=Strict cookie), then in the ``X-Console-Token`` header or
   that cookie for everything else; the POST needs the header (a cross-site form cannot set it);
   ``origin``: a POST whose ``Origin`` header is not this server's is refused too.

Routes::

    GET  /                 the page (index.html)
    GET  /static/<file>    its script and style sheet (the files shipped in static/, nothing else)
    GET  /api/info         {"mode": "live"|"replay", ...} from the backend
    GET  /api/frame[?k=K]  one frame (replay: at step K; live: the newest)
    GET  /api/stream       live only: Server-Sent Events, one ``frame`` event per push of the Hub
    POST /api/readmit      live only: {"sensor": i, "operator": "name"} -> the backend seals the command

Nothing the page sends reaches Zenoh except through ``Backend.readmit``, which validates it.
The page holds no key material: the console service seals on the operator's behalf.
"""

from __future__ import annotations

import hmac
import json
import logging
import secrets
import threading
import time
from collections import Counter
from collections.abc import Callable, Mapping
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any, Protocol
from urllib.parse import parse_qs, urlsplit

from services.console.state import frame_since

__all__ = ["Backend", "Hub", "ConsoleServer", "STATIC_DIR", "new_token", "COOKIE"]

STATIC_DIR = Path(__file__).with_name("static")
COOKIE = "mtd_console"
TOKEN_HEADER = "X-Console-Token"
MAX_BODY = 4096
MAX_STREAMS = 8
KEEPALIVE_S = 10.0
SEND_TIMEOUT_S = 5.0
_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
          ".css": "text/css; charset=utf-8"}
_CSP = ("default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data:; connect-src 'self'; "
        "base-uri 'none'; form-action 'none'; frame-ancestors 'none'")

log = logging.getLogger("mtd.console")


def new_token() -> str:
    """A fresh random access token (32 bytes from the OS CSPRNG, URL-safe)."""
    return secrets.token_urlsafe(32)


class Backend(Protocol):
    """What the server serves: the live service or a recorded run."""

    mode: str
    hub: Hub | None

    def info(self) -> dict[str, Any]: ...

    def frame(self, k: int | None) -> dict[str, Any]: ...

    def readmit(self, sensor: Any, operator: Any) -> tuple[int, dict[str, Any]]: ...


class Hub:
    """The newest snapshot for the push streams: the main thread publishes, each stream thread waits.

    ``publish`` only swaps a reference and notifies under a lock: a page that is slow, stalled or gone
    never holds the publisher up (each stream thread encodes and sends on its own, with a send
    timeout, and misses the snapshots it was too slow for).
    """

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._snapshot: Mapping[str, Any] | None = None
        self.version = 0
        self.closed = False

    def publish(self, snapshot: Mapping[str, Any]) -> None:
        with self._cond:
            self._snapshot = snapshot
            self.version += 1
            self._cond.notify_all()

    def latest(self) -> tuple[int, Mapping[str, Any] | None]:
        with self._cond:
            return self.version, self._snapshot

    def wait(self, version: int, timeout: float) -> tuple[int, Mapping[str, Any] | None]:
        """The newest snapshot once it is newer than ``version`` (or the same after ``timeout``)."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while self.version == version and not self.closed:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                self._cond.wait(remaining)
            return self.version, self._snapshot

    def close(self) -> None:
        with self._cond:
            self.closed = True
            self._cond.notify_all()


class _Server(ThreadingHTTPServer):
    daemon_threads = True
    allow_reuse_address = True
    console: ConsoleServer


class ConsoleServer:
    """The HTTP server of one console (live or replay), on ``host:port`` (port 0: any free one).

    ``start()`` serves in a background thread (not a Zenoh thread: it never touches Zenoh);
    ``close()`` stops it and ends the open streams. ``refused`` counts refused requests by reason.
    """

    def __init__(self, backend: Backend, *, port: int = 0, token: str | None = None, host: str = "127.0.0.1",
                 static_dir: Path = STATIC_DIR) -> None:
        if host != "127.0.0.1":
            raise ValueError(f"the console binds 127.0.0.1 only, not {host!r}")
        self.backend = backend
        self.token = token or new_token()
        self.static = {p.name: p for p in sorted(static_dir.iterdir()) if p.suffix in _TYPES and p.is_file()}
        if "index.html" not in self.static:
            raise FileNotFoundError(f"{static_dir}/index.html is missing: the console package is incomplete")
        self.refused: Counter[str] = Counter()
        self.served: Counter[str] = Counter()
        self._lock = threading.Lock()
        self.streams = 0
        self._httpd = _Server((host, port), _Handler)
        self._httpd.console = self
        self.port = int(self._httpd.server_address[1])
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        """The page's address with the token: what the service prints."""
        return f"http://127.0.0.1:{self.port}/?token={self.token}"

    def start(self) -> ConsoleServer:
        self._thread = threading.Thread(target=self._httpd.serve_forever, kwargs={"poll_interval": 0.2},
                                        name="console-http", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        if self.backend.hub is not None:
            self.backend.hub.close()
        if self._thread is not None:
            self._httpd.shutdown()
            self._thread.join(timeout=5)
        self._httpd.server_close()

    def counters(self) -> dict[str, Any]:
        with self._lock:
            return {"refused": dict(self.refused), "served": dict(self.served), "streams": self.streams}

    def refuse(self, reason: str, client: str, path: str) -> None:
        with self._lock:
            self.refused[reason] += 1
            n = self.refused[reason]
        if n <= 10 or n % 100 == 0:  # logged, but an address that hammers the port cannot flood the log
            log.warning("console.refused", extra={"fields": {"reason": reason, "client": client,
                                                            "path": path[:80], "count": n}})

    def count(self, what: str) -> None:
        with self._lock:
            self.served[what] += 1

    def token_ok(self, candidate: str | None) -> bool:
        return bool(candidate) and hmac.compare_digest(candidate.encode(), self.token.encode())

    def stream_slot(self, delta: int) -> bool:
        with self._lock:
            if delta > 0 and self.streams >= MAX_STREAMS:
                return False
            self.streams += delta
            return True


def _cookie_token(header: str | None) -> str | None:
    if not header:
        return None
    for part in header.split(";"):
        name, _, value = part.strip().partition("=")
        if name == COOKIE:
            return value
    return None


class _Handler(BaseHTTPRequestHandler):
    """One request: the checks of the module docstring, then the route."""

    server: _Server
    server_version = "mtd-console"
    sys_version = ""

    def log_message(self, format: str, *args: Any) -> None:
        log.debug("console.http " + format % args)

    # ---- checks --------------------------------------------------------------------------------

    def _admit(self, *, page: bool = False, post: bool = False) -> bool:
        c = self.server.console
        client = str(self.client_address[0])
        if client != "127.0.0.1":
            return self._refuse("address", client)
        host = self.headers.get("Host", "")
        if host not in (f"127.0.0.1:{c.port}", f"localhost:{c.port}"):
            return self._refuse("host", client)
        if post:
            origin = self.headers.get("Origin")
            if origin is not None and origin not in (f"http://127.0.0.1:{c.port}", f"http://localhost:{c.port}"):
                return self._refuse("origin", client)
        if not self._token_ok(c, page=page, post=post):
            return self._refuse("token", client)
        return True

    def _token_ok(self, c: ConsoleServer, *, page: bool, post: bool) -> bool:
        """The POST needs the header; the page may carry it in its query; the rest in header or cookie."""
        header = self.headers.get(TOKEN_HEADER)
        if post:
            return c.token_ok(header)
        cookie = _cookie_token(self.headers.get("Cookie"))
        if page:
            query = parse_qs(urlsplit(self.path).query)
            return c.token_ok((query.get("token") or [None])[0]) or c.token_ok(cookie)
        return c.token_ok(header) or c.token_ok(cookie)

    def _refuse(self, reason: str, client: str) -> bool:
        self.server.console.refuse(reason, client, self.path)
        self._send(HTTPStatus.FORBIDDEN, b"forbidden\n", "text/plain; charset=utf-8")
        return False

    # ---- responses -----------------------------------------------------------------------------

    def _headers(self, status: int, ctype: str, length: int | None, extra: Mapping[str, str] | None = None) -> None:
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        if length is not None:
            self.send_header("Content-Length", str(length))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        self.send_header("Referrer-Policy", "no-referrer")
        self.send_header("Content-Security-Policy", _CSP)
        for k, v in (extra or {}).items():
            self.send_header(k, v)
        self.end_headers()

    def _send(self, status: int, body: bytes, ctype: str, extra: Mapping[str, str] | None = None) -> None:
        self._headers(status, ctype, len(body), extra)
        if self.command != "HEAD":
            self.wfile.write(body)

    def _json(self, status: int, obj: Any) -> None:
        self._send(status, json.dumps(obj, separators=(",", ":"), allow_nan=False).encode(), "application/json")

    # ---- verbs ---------------------------------------------------------------------------------

    def do_GET(self) -> None:
        c = self.server.console
        route = urlsplit(self.path).path
        if route in ("/", "/index.html"):
            if self._admit(page=True):
                self._page(c)
            return
        if not self._admit():
            return
        if route.startswith("/static/"):
            self._static(c, route[len("/static/"):])
        elif route == "/api/info":
            self._json(HTTPStatus.OK, c.backend.info())
        elif route == "/api/frame":
            self._frame(c)
        elif route == "/api/stream" and c.backend.hub is not None:
            self._stream(c, c.backend.hub)
        else:
            self._json(HTTPStatus.NOT_FOUND, {"error": "no such route"})

    def do_HEAD(self) -> None:
        self.do_GET()

    def do_POST(self) -> None:
        c = self.server.console
        if not self._admit(post=True):
            return
        if urlsplit(self.path).path != "/api/readmit":
            self._json(HTTPStatus.NOT_FOUND, {"error": "no such route"})
            return
        req = self._json_body()
        if req is None:
            return
        c.count("readmit")
        status, body = c.backend.readmit(req.get("sensor"), req.get("operator"))
        self._json(status, body)

    # ---- routes --------------------------------------------------------------------------------

    def _page(self, c: ConsoleServer) -> None:
        c.count("page")
        cookie = f"{COOKIE}={c.token}; HttpOnly; SameSite=Strict; Path=/"
        self._send(HTTPStatus.OK, c.static["index.html"].read_bytes(), _TYPES[".html"], {"Set-Cookie": cookie})

    def _static(self, c: ConsoleServer, name: str) -> None:
        path = c.static.get(name)
        if path is None:
            self._json(HTTPStatus.NOT_FOUND, {"error": "no such file"})
            return
        c.count("static")
        self._send(HTTPStatus.OK, path.read_bytes(), _TYPES[path.suffix])

    def _frame(self, c: ConsoleServer) -> None:
        k = (parse_qs(urlsplit(self.path).query).get("k") or [None])[0]
        try:
            step = None if k is None else int(k)
        except ValueError:
            self._json(HTTPStatus.BAD_REQUEST, {"error": "k must be an integer"})
            return
        c.count("frame")
        self._json(HTTPStatus.OK, c.backend.frame(step))

    def _json_body(self) -> dict[str, Any] | None:
        """The POST's JSON object, or None after answering 400 for why not."""
        try:
            length = int(self.headers.get("Content-Length", "0"))
        except ValueError:
            length = -1
        if not 0 < length <= MAX_BODY:
            self._json(HTTPStatus.BAD_REQUEST, {"error": f"a JSON body of 1..{MAX_BODY} bytes is expected"})
            return None
        try:
            req = json.loads(self.rfile.read(length))
        except (json.JSONDecodeError, UnicodeDecodeError):
            self._json(HTTPStatus.BAD_REQUEST, {"error": "the body is not JSON"})
            return None
        if not isinstance(req, dict):
            self._json(HTTPStatus.BAD_REQUEST, {"error": "the body must be a JSON object"})
            return None
        return req

    def _stream(self, c: ConsoleServer, hub: Hub) -> None:
        if not c.stream_slot(+1):
            self._json(HTTPStatus.SERVICE_UNAVAILABLE, {"error": "too many open streams"})
            return
        try:
            self.connection.settimeout(SEND_TIMEOUT_S)  # a page that stops reading is dropped
            self._headers(HTTPStatus.OK, "text/event-stream", None, {"Connection": "close"})
            self.close_connection = True
            self._push_frames(hub)
        except (TimeoutError, BrokenPipeError, ConnectionResetError, OSError):
            pass  # the page went away or stopped reading
        finally:
            c.stream_slot(-1)

    def _push_frames(self, hub: Hub) -> None:
        """Each newer snapshot as one ``frame`` event (only what the page lacks), a keep-alive otherwise."""
        since: dict[str, int | None] | None = None
        version, snap = hub.latest()
        while not hub.closed:
            if snap is not None:
                data = json.dumps(frame_since(snap, since), separators=(",", ":"), allow_nan=False)
                self.wfile.write(f"event: frame\ndata: {data}\n\n".encode())
                self.wfile.flush()
                since = {name: (pts[-1][0] if pts else (since or {}).get(name))
                         for name, pts in snap["series"].items()}
                since["audit"] = snap.get("audit_version")
            new_version, new_snap = hub.wait(version, KEEPALIVE_S)
            if new_version == version:
                self.wfile.write(b": keep-alive\n\n")
                self.wfile.flush()
                snap = None
            else:
                version, snap = new_version, new_snap


def make_readmit_validator(m: int) -> Callable[[Any, Any], tuple[int, str] | None]:
    """A check of a readmit request: None if fine, else (HTTP status, why)."""

    def check(sensor: Any, operator: Any) -> tuple[int, str] | None:
        if not isinstance(sensor, int) or isinstance(sensor, bool) or not 0 <= sensor < m:
            return HTTPStatus.BAD_REQUEST, f"sensor must be an integer in 0..{m - 1}"
        if not isinstance(operator, str) or not 1 <= len(operator) <= 64:
            return HTTPStatus.BAD_REQUEST, "operator must be a name of 1..64 characters"
        if not all(ch.isalnum() or ch in " ._@-" for ch in operator):
            return HTTPStatus.BAD_REQUEST, "operator may hold letters, digits, space and . _ @ - only"
        return None

    return check
