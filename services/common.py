"""I/O helpers shared by every service process: Zenoh configuration, shutdown, logging, keys, CLI.

No mathematics lives here (that is the ``mtd`` library); this module only turns command-line options
into a Zenoh session configuration, turns SIGTERM/SIGINT into a normal shutdown, and writes one
structured log line per event.

A role service's ``__main__`` is a config, a node and the runtime (``services.runtime``)::

    @dataclass(frozen=True)
    class FusionConfig: ...                      # built from argparse in one place (from_args)

    def run(cfg, zconf, shutdown) -> int:
        logger = setup_logging("fusion", cfg.node_id, cfg.log_level)
        node = build_node(cfg)                   # mtd.nodes.fusion.FusionNode: every decision
        with zenoh.open(zconf) as session:
            return Runtime(node, session, logger=logger, deployment=cfg.deployment,
                           node_id=cfg.node_id, shutdown=shutdown).run()

BLAS is pinned when the ``services`` package is imported (``services/__init__.py``), before numpy;
:func:`pin_blas` does the same for a program outside the package.

Why each piece exists (measured facts in ``ZENOH.md``): a callback subscriber still open at interpreter
exit, or an exception escaping before ``close()``, hangs the process forever, so sessions are opened
with ``with`` and signals become an ordinary loop exit; a client's default connect timeout is 0 (open
fails if the router is not up yet) and the default reconnect backoff is 1-2-4 s, so clients wait
forever for the router and retry every 100-500 ms; the default lease is 10 s, so a frozen node would
go unnoticed for 10 s; same-host payloads of 3 KB and more go through shared memory and bypass any TCP
fault injector, so shared memory is off unless asked for.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import faulthandler
import gc
import json
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from types import FrameType
from typing import Any, NoReturn, Self

import zenoh

from mtd.keys import KeyFileError
from mtd.model import ModelError

__all__ = [
    "DEFAULT_ROUTER_ENDPOINT",
    "READY_MARKER",
    "Shutdown",
    "add_common_args",
    "announce_ready",
    "config_from_args",
    "key_prefix",
    "liveliness_key",
    "log_event",
    "pin_blas",
    "run_service",
    "setup_logging",
    "tls_entries",
    "zenoh_config",
]

#: Printed (and flushed) on stdout by a service once its session is open, its subscriptions are
#: declared and its liveliness token is declared. The launcher's ``ready = { log = "MTD-READY" }``
#: waits for this line in the service's log file.
READY_MARKER = "MTD-READY"

#: Where clients look for the router unless told otherwise.
DEFAULT_ROUTER_ENDPOINT = "tcp/127.0.0.1:7447"

_BLAS_THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def pin_blas() -> None:
    """Limit BLAS/OpenMP to one thread per process, unless the environment already says otherwise.

    Call this before ``numpy`` (or ``scipy``) is imported anywhere in the process: the BLAS library
    reads these variables once, when it is loaded. Several service processes share the machine's few
    cores (two on the reference machine) and each works on many small matrices (n of a few to a few
    tens); a multithreaded BLAS then spends more time spinning up and synchronizing threads, and
    oversubscribing the cores, than computing, so one thread per process is faster. An explicit value
    already in the environment wins (``os.environ.setdefault``).
    """
    for variable in _BLAS_THREAD_VARIABLES:
        os.environ.setdefault(variable, "1")


# --------------------------------------------------------------------------------------------------
# Zenoh configuration
# --------------------------------------------------------------------------------------------------

_RETRY = {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 2}
_MODES = ("client", "peer", "router")


def zenoh_config(
    *,
    mode: str = "client",
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    lease_ms: int | None = 1000,
    shm: bool = False,
    extra: Mapping[str, Any] | None = None,
) -> zenoh.Config:
    """Build a Zenoh configuration with explicit endpoints and no scouting.

    Parameters
    ----------
    mode : {"client", "peer", "router"}
        Session mode. A ``"router"`` session opened from Python is a full router.
    connect : sequence of str
        Endpoints to connect to, e.g. ``["tcp/127.0.0.1:7447"]``.
    listen : sequence of str
        Endpoints to listen on (routers; peers that accept connections). Empty keeps Zenoh's default
        for the mode, except that a router always needs one (``ValueError`` otherwise).
    lease_ms : int or None
        ``transport/link/tx/lease``: how long this node may stay silent before its peers close the
        link and drop its liveliness tokens. The node announces its own lease, so set it on every node
        for fast failure detection. ``None`` keeps Zenoh's default (10 s).
    shm : bool
        Enable shared memory for same-host payloads (bypasses TCP, hence TCP fault injectors).
    extra : mapping of str to JSON-serializable, optional
        More ``insert_json5`` entries, applied last (``{"transport/link/tx/queue/...": ...}``).

    Returns
    -------
    zenoh.Config

    Notes
    -----
    Multicast and gossip scouting are off and ``scouting/delay`` is 0: with no scouting there is
    nothing to wait for, and the default 500 ms delay made every router open take half a second.
    Clients get ``connect/timeout_ms = -1`` (``open()`` waits for the router instead of failing at
    once) and a 100-500 ms reconnect backoff. A section that is null by default is inserted as a whole
    object at its parent (``connect/retry``); inserting one of its sub-keys fails with "unknown key".
    """
    if mode not in _MODES:
        raise ValueError(f"mode must be one of {_MODES}, got {mode!r}")
    if isinstance(connect, str) or isinstance(listen, str):
        raise TypeError("connect and listen are sequences of endpoints, not a single string")
    if mode == "router" and not listen:
        raise ValueError("a router needs at least one listen endpoint")
    if lease_ms is not None and (not isinstance(lease_ms, int) or lease_ms <= 0):
        raise ValueError(f"lease_ms must be a positive integer number of milliseconds, got {lease_ms!r}")

    entries: dict[str, Any] = {
        "mode": mode,
        "scouting/multicast/enabled": False,
        "scouting/gossip/enabled": False,
        "scouting/delay": 0,
        "connect/endpoints": list(connect),
        "connect/retry": dict(_RETRY),
        "transport/shared_memory/enabled": bool(shm),
    }
    if listen:
        entries["listen/endpoints"] = list(listen)
    if mode == "client":
        entries["connect/timeout_ms"] = -1
    if lease_ms is not None:
        entries["transport/link/tx/lease"] = lease_ms
    if extra:
        entries.update(extra)

    config = zenoh.Config()
    for key, value in entries.items():
        try:
            config.insert_json5(key, json.dumps(value))
        except zenoh.ZError as exc:
            raise ValueError(f"zenoh config {key} = {value!r} rejected: {exc}") from exc
    return config


def tls_entries(tls_dir: str | os.PathLike[str], name: str, *, mtls: bool = True,
                listening: bool = False) -> dict[str, Any]:
    """``transport/link/tls`` entries for node ``name`` with the files of ``mtd keys certs DIR``.

    ``DIR/ca.pem`` is the root of trust; ``DIR/<name>.pem`` and ``DIR/<name>-key.pem`` are the
    node's certificate and key, presented on connect (clients, with ``mtls``) and on listen
    (``listening``: routers). With ``mtls`` both ends must present a certificate signed by the CA,
    and the router's access-control list can match the session by the certificate's common name.
    Missing files raise ``FileNotFoundError`` naming the file (Zenoh would only fail to connect).
    """
    directory = os.fspath(tls_dir)
    ca = os.path.join(directory, "ca.pem")
    cert = os.path.join(directory, f"{name}.pem")
    key = os.path.join(directory, f"{name}-key.pem")
    for path in (ca, cert, key) if (mtls or listening) else (ca,):
        if not os.path.isfile(path):
            raise FileNotFoundError(f"TLS file {path} is missing (make them with: mtd keys certs {directory})")
    tls: dict[str, Any] = {"root_ca_certificate": ca, "enable_mtls": bool(mtls)}
    if mtls:
        tls.update({"connect_certificate": cert, "connect_private_key": key})
    if listening:
        tls.update({"listen_certificate": cert, "listen_private_key": key})
    return {f"transport/link/tls/{field}": value for field, value in tls.items()}


def config_from_args(args: argparse.Namespace, *, mode: str = "client", shm: bool = False) -> zenoh.Config:
    """``zenoh_config`` from the options that ``add_common_args`` declared.

    Without ``--tls-dir`` (the default) this is the plain TCP configuration. With ``--tls-dir DIR``
    the node presents ``DIR/<--tls-name>.pem`` (mTLS) and trusts ``DIR/ca.pem``; its endpoints
    should then be ``tls/127.0.0.1:PORT``.
    """
    extra = None
    if getattr(args, "tls_dir", None):
        if not getattr(args, "tls_name", None):
            raise SystemExit("--tls-dir needs --tls-name NAME (the certificate DIR/NAME.pem of this node)")
        extra = tls_entries(args.tls_dir, args.tls_name, mtls=True, listening=mode == "router")
    return zenoh_config(mode=mode, connect=args.connect, listen=args.listen, lease_ms=args.lease_ms, shm=shm,
                        extra=extra)


# --------------------------------------------------------------------------------------------------
# Keys
# --------------------------------------------------------------------------------------------------


def key_prefix(deployment: str) -> str:
    """Key prefix of one deployment: every key of the deployment lives under ``mtd/<deployment>/``."""
    if not deployment or "/" in deployment or any(c in deployment for c in "*$#?"):
        raise ValueError(f"deployment name must be one non-empty key chunk without wildcards, got {deployment!r}")
    return f"mtd/{deployment}"


def liveliness_key(deployment: str, role: str, node_id: str) -> str:
    """Liveliness token key of one node: ``mtd/<deployment>/alive/<role>/<id>``."""
    for name, value in (("role", role), ("node_id", node_id)):
        if not value or "/" in value or any(c in value for c in "*$#?"):
            raise ValueError(f"{name} must be one non-empty key chunk without wildcards, got {value!r}")
    return f"{key_prefix(deployment)}/alive/{role}/{node_id}"


# --------------------------------------------------------------------------------------------------
# Shutdown
# --------------------------------------------------------------------------------------------------


class Shutdown:
    """Turn SIGTERM and SIGINT into an event that main loops poll, so they return and close Zenoh.

    ``is_set()`` and ``wait(timeout)`` behave like ``threading.Event``; ``signum`` is the first signal
    received (``None`` if ``set()`` was called directly or nothing happened yet). Must be created in
    the main thread (a Python rule for signal handlers), before the loop that polls it.

    How it works, and why (both were seen failing on this machine):

    - The kernel may deliver a process-directed signal to any thread, for example to a Zenoh runtime
      thread (typically after SIGSTOP/SIGCONT). Python's C-level handler then only flags it, and the
      Python-level handler runs when the *main* thread next executes bytecode; a main thread blocked
      in ``Event.wait()`` without a timeout never does, and the process ignores SIGTERM. So the C-level
      handler's wakeup fd (``signal.set_wakeup_fd``) feeds a pipe that a relay thread reads, which sets
      the event whichever thread took the signal; and ``wait()`` wakes every 100 ms anyway, so Python's
      handler gets its chance even when another library owns the wakeup fd.
    - Calling ``Event.set()`` inside a Python signal handler can deadlock: the handler runs in the main
      thread between two bytecodes, possibly while that thread holds the event's internal lock. The
      handler therefore only writes one byte to the pipe.
    """

    _SLICE_S = 0.1

    def __init__(self, signals: Sequence[int] = (signal.SIGTERM, signal.SIGINT)) -> None:
        self._event = threading.Event()
        self.signum: int | None = None
        self._signals = frozenset(int(s) for s in signals)
        self._read_fd, self._write_fd = os.pipe()
        os.set_blocking(self._write_fd, False)
        self._previous: dict[int, Any] = {}
        for signum in self._signals:
            self._previous[signum] = signal.signal(signum, self._on_signal)
        self._owns_wakeup_fd = False
        previous_fd = signal.set_wakeup_fd(self._write_fd, warn_on_full_buffer=False)
        if previous_fd == -1:
            self._owns_wakeup_fd = True
        else:  # someone else (an event loop) uses it: give it back, rely on the handler + sliced waits
            signal.set_wakeup_fd(previous_fd)
        self._relay = threading.Thread(target=self._relay_loop, name="shutdown-relay", daemon=True)
        self._relay.start()

    def _on_signal(self, signum: int, frame: FrameType | None) -> None:
        try:
            os.write(self._write_fd, bytes([signum & 0xFF]))
        except OSError:
            pass  # pipe full (already signalled) or closed by restore()

    def _relay_loop(self) -> None:
        while True:
            try:
                data = os.read(self._read_fd, 64)
            except OSError:
                break
            if not data:
                break  # restore() closed the write end
            for signum in data:
                if signum in self._signals:
                    if self.signum is None:
                        self.signum = signum
                    self._event.set()
        os.close(self._read_fd)

    def is_set(self) -> bool:
        """True once a signal arrived or ``set()`` was called."""
        return self._event.is_set()

    def wait(self, timeout: float | None = None) -> bool:
        """Block until shutdown is requested or ``timeout`` seconds pass; return ``is_set()``."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self._event.is_set():
            remaining = self._SLICE_S if deadline is None else min(self._SLICE_S, deadline - time.monotonic())
            if remaining <= 0:
                break
            self._event.wait(remaining)
        return self._event.is_set()

    def set(self) -> None:
        """Request shutdown from code (not from a signal handler)."""
        self._event.set()

    def restore(self) -> None:
        """Reinstall the previous signal handlers (the event keeps its state)."""
        if self._owns_wakeup_fd:
            signal.set_wakeup_fd(-1)
            self._owns_wakeup_fd = False
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        self._previous.clear()
        if self._write_fd >= 0:
            os.close(self._write_fd)  # the relay thread reads EOF and ends
            self._write_fd = -1

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.restore()


# --------------------------------------------------------------------------------------------------
# Logging
# --------------------------------------------------------------------------------------------------


def _format_value(value: object) -> str:
    text = value if isinstance(value, str) else str(value)
    if text and not any(c.isspace() or c in '"=\\' for c in text):
        return text
    return json.dumps(text)


class KeyValueFormatter(logging.Formatter):
    """One line per record: ``time=... level=... role=... id=... msg=... key=value ...``.

    Values with spaces, quotes, ``=`` or newlines are JSON-quoted so every line splits unambiguously.
    Extra fields come from ``extra={"fields": {...}}`` (see ``log_event``).
    """

    def __init__(self, role: str, node_id: str) -> None:
        super().__init__()
        self.role = role
        self.node_id = node_id

    def format(self, record: logging.LogRecord) -> str:
        stamp = _dt.datetime.fromtimestamp(record.created, tz=_dt.UTC)
        parts = [
            f"time={stamp.isoformat(timespec='milliseconds').replace('+00:00', 'Z')}",
            f"level={record.levelname}",
            f"role={_format_value(self.role)}",
            f"id={_format_value(self.node_id)}",
        ]
        if record.name not in ("root", f"mtd.{self.role}"):
            parts.append(f"logger={_format_value(record.name)}")
        parts.append(f"msg={_format_value(record.getMessage())}")
        fields = getattr(record, "fields", None)
        if isinstance(fields, Mapping):
            parts.extend(f"{key}={_format_value(value)}" for key, value in fields.items())
        if record.exc_info:
            parts.append(f"exc={_format_value(self.formatException(record.exc_info))}")
        return " ".join(parts)


def setup_logging(role: str, node_id: str, level: str = "INFO") -> logging.Logger:
    """Send ``logging`` to stderr as key=value lines tagged with role and id; return ``mtd.<role>``.

    Replaces handlers installed by an earlier call (idempotent). ``level`` is a level name.
    """
    numeric = logging.getLevelName(level.upper()) if isinstance(level, str) else None
    if not isinstance(numeric, int):
        raise ValueError(  # noqa: TRY004 - a bad --log-level value, as argparse reports it
            f"log level must be one of DEBUG, INFO, WARNING, ERROR, CRITICAL; got {level!r}")
    root = logging.getLogger()
    for handler in list(root.handlers):
        if getattr(handler, "_mtd_handler", False):
            root.removeHandler(handler)
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(KeyValueFormatter(role, node_id))
    handler._mtd_handler = True  # type: ignore[attr-defined]
    root.addHandler(handler)
    root.setLevel(numeric)
    return logging.getLogger(f"mtd.{role}")


def log_event(logger: logging.Logger, event: str, *, level: int = logging.INFO, **fields: object) -> None:
    """Log one named event with structured fields: ``log_event(log, "quarantine", sensor="s3", t=1.2)``."""
    logger.log(level, event, extra={"fields": fields})


# --------------------------------------------------------------------------------------------------
# Command line and readiness
# --------------------------------------------------------------------------------------------------


class _AppendReplacingDefault(argparse.Action):
    """Like ``action="append"``, but the first use replaces the default instead of extending it."""

    def __call__(
        self,
        parser: argparse.ArgumentParser,
        namespace: argparse.Namespace,
        values: Any,
        option_string: str | None = None,
    ) -> None:
        current = getattr(namespace, self.dest, None)
        if current is None or current is self.default:
            current = []
        setattr(namespace, self.dest, [*current, values])


def add_common_args(
    parser: argparse.ArgumentParser,
    *,
    connect_default: Sequence[str] = (DEFAULT_ROUTER_ENDPOINT,),
    listen_default: Sequence[str] = (),
) -> argparse.ArgumentParser:
    """Add the options every service shares; return ``parser``.

    ``--deployment`` (key prefix ``mtd/<deployment>``), ``--connect`` and ``--listen`` (repeatable
    Zenoh endpoints; giving one replaces the default), ``--lease-ms`` and ``--log-level``.
    """
    group = parser.add_argument_group("zenoh and logging")
    group.add_argument("--deployment", default="demo", help="deployment name, key prefix mtd/<name> (default: demo)")
    group.add_argument(
        "--connect",
        metavar="ENDPOINT",
        action=_AppendReplacingDefault,
        default=list(connect_default),
        help="endpoint to connect to, repeatable (default: %s)" % (", ".join(connect_default) or "none"),
    )
    group.add_argument(
        "--listen",
        metavar="ENDPOINT",
        action=_AppendReplacingDefault,
        default=list(listen_default),
        help="endpoint to listen on, repeatable (default: %s)" % (", ".join(listen_default) or "none"),
    )
    group.add_argument(
        "--lease-ms",
        type=int,
        default=1000,
        help="transport lease in ms: peers notice this node frozen after about this long (default: 1000)",
    )
    group.add_argument(
        "--log-level",
        default="INFO",
        choices=("DEBUG", "INFO", "WARNING", "ERROR"),
        type=str.upper,
        help="log level (default: INFO)",
    )
    group.add_argument(
        "--tls-dir",
        metavar="DIR",
        help="mutual TLS with the certificates of `mtd keys certs DIR` (use tls/HOST:PORT endpoints)",
    )
    group.add_argument(
        "--tls-name",
        metavar="NAME",
        help="with --tls-dir: this node's certificate DIR/NAME.pem and key DIR/NAME-key.pem; its common "
             "name is what the router's access-control list sees",
    )
    return parser


def freeze_startup_heap() -> None:
    """Collect once, then exclude everything allocated so far from the cyclic garbage collector.

    After start-up a service holds ~64,000 tracked objects (numpy, scipy, zenoh, the model); a full
    collection walks them all and took 16 ms here, in the middle of whichever step triggered it. The
    start-up objects live until exit anyway, so ``gc.freeze()`` moves them to a generation the
    collector never scans: a full collection then costs microseconds (measured 0.001 ms). The
    per-step garbage is freed by reference counting and the young generations as before.
    """
    gc.collect()
    gc.freeze()


class GcPauseLog:
    """A ``gc.callbacks`` entry that logs each collection longer than ``threshold_s`` (``msg=gc.slow``).

    A collection runs inside whichever step allocated the object that crossed the threshold, so a
    long one is a stall of that step; this makes such stalls visible in the service's log (with the
    generation, the pause and how many objects it found) instead of leaving them to guesswork. Cost:
    two ``perf_counter`` calls per collection.
    """

    def __init__(self, logger: logging.Logger, threshold_s: float = 0.001) -> None:
        self.logger, self.threshold_s = logger, threshold_s
        self.slow = 0
        self._t0 = 0.0

    def __call__(self, phase: str, info: dict[str, int]) -> None:
        if phase == "start":
            self._t0 = time.perf_counter()
            return
        pause = time.perf_counter() - self._t0
        if pause > self.threshold_s:
            self.slow += 1
            log_event(self.logger, "gc.slow", level=logging.WARNING, generation=info.get("generation"),
                      ms=round(pause * 1e3, 3), collected=info.get("collected"), slow=self.slow)

    def install(self) -> GcPauseLog:
        if self not in gc.callbacks:
            gc.callbacks.append(self)
        return self


def announce_ready() -> None:
    """Print ``READY_MARKER`` on stdout and flush: call once subscriptions and token are declared.

    Also :func:`freeze_startup_heap` (everything a service needs for its loop exists by now) and a
    :class:`GcPauseLog` on the ``mtd`` logger: from here on a collection over 1 ms is logged.
    """
    freeze_startup_heap()
    GcPauseLog(logging.getLogger("mtd")).install()
    sys.stdout.write(READY_MARKER + "\n")
    sys.stdout.flush()


def run_service(main: Callable[[], int | None]) -> NoReturn:
    """Run ``main()`` and exit with its return code; log an escaping exception, exit 1.

    ``main`` opens its session with ``with`` so it is closed before the exception reaches here.

    SIGUSR1 dumps the Python stack of every thread to stderr (the service's log) and the service
    goes on: the integration tests send it before SIGKILL to a service that did not stop in time, so
    a hang leaves its stack behind (``faulthandler``; async-signal-safe, works while another thread
    holds the GIL). By hand: ``kill -USR1 <pid>``.
    """
    faulthandler.register(signal.SIGUSR1, all_threads=True)
    try:
        code = main()
    except KeyboardInterrupt:
        code = 130
    except (ModelError, KeyFileError) as exc:
        # A missing or bad input file (the launcher's restart verbs skip its preflight): one line that
        # names it, exit 2 as for bad usage, no traceback.
        logging.getLogger("mtd").error("cannot start: %s", exc)
        code = 2
    except Exception:
        logging.getLogger("mtd").exception("service crashed")
        code = 1
    sys.stdout.flush()
    sys.exit(0 if code is None else code)
