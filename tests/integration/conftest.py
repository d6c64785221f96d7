"""Fixtures for integration tests with real processes on 127.0.0.1: free ports, cleanup, time limits.

- ``free_port()`` / ``free_ports(n)``: TCP ports on 127.0.0.1 that were free a moment ago (bound with
  port 0 and released; a port can in principle be taken again before use, which is rare on loopback).
- ``reaper``: register pids (each the leader of its own process group, as ``start_new_session=True``
  makes it) or ``Popen`` objects; at teardown, whatever is left of those groups is SIGKILLed and
  reaped, even when the test failed. ``reaper.spawn(argv, ...)`` starts and registers in one step.
- ``wait_for(predicate, timeout)``: condition-based wait with a deadline (never a bare sleep).
- ``pid_running(pid)``: exists and is not a zombie (this machine's PID 1 does not reap orphans,
  so dead orphans linger as zombies; they hold no resources and count as gone).
- A time limit on every test in this directory (default 60 s; ``@pytest.mark.time_limit(s)``):
  SIGALRM raises ``TimeoutError`` in the test so fixtures still clean up; if the main thread is stuck
  in native code and cannot take the signal, a watchdog thread kills the registered process groups
  15 s later, dumps every thread's traceback and exits the test process.

Fixtures apply to tests in this directory. Helpers are imported by full name, which works because
``python -m pytest`` from the repository root puts the root on ``sys.path`` (a bare ``conftest``
import would be ambiguous once other test directories have their own)::

    from tests.integration.conftest import PYTHON, REPO_ROOT, free_port, pid_running, wait_for

Another directory can reuse the fixtures by importing them into its own ``conftest.py``:
``from tests.integration.conftest import _time_limit, free_ports, reaper, router_endpoint``.
"""

from __future__ import annotations

import faulthandler
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, TypeVar

import pytest

REPO_ROOT = Path(__file__).resolve().parents[2]
PYTHON = sys.executable
DEFAULT_TIME_LIMIT_S = 60.0
_HARD_GRACE_S = 15.0

T = TypeVar("T")


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "time_limit(seconds): fail the test after this many seconds (SIGALRM)")


# ---- ports ---------------------------------------------------------------------------------------


def free_port() -> int:
    """A TCP port on 127.0.0.1 that the kernel just handed out and that was released again."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@pytest.fixture
def free_ports() -> Callable[[int], list[int]]:
    """``free_ports(n)``: n distinct free loopback ports (all bound at once, then released)."""

    def take(n: int) -> list[int]:
        sockets = []
        try:
            for _ in range(n):
                sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                sock.bind(("127.0.0.1", 0))
                sockets.append(sock)
            return [int(s.getsockname()[1]) for s in sockets]
        finally:
            for sock in sockets:
                sock.close()

    return take


@pytest.fixture
def router_endpoint() -> str:
    """``tcp/127.0.0.1:<free port>`` for a router of this test."""
    return f"tcp/127.0.0.1:{free_port()}"


# ---- processes -----------------------------------------------------------------------------------


def pid_running(pid: int) -> bool:
    """True if ``pid`` exists and is not a zombie."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as handle:
            raw = handle.read().decode("ascii", "replace")
    except (FileNotFoundError, ProcessLookupError):
        return False
    return raw[raw.rfind(")") + 2:].split()[0] != "Z"


def signal_state(pid: int) -> str:
    """The kernel's view of ``pid``'s signals and threads, for a service that ignored a signal.

    One line for the process (pending, shared pending, blocked, ignored, caught masks in hex) and one
    per thread (name, state, its own pending and blocked masks, the kernel function it sleeps in), so a
    hang report shows whether SIGINT (bit 1, mask 0x2) is pending, blocked or never arrived.
    """
    def fields(path: str) -> dict[str, str]:
        try:
            with open(path) as handle:
                return dict(line.split(":\t", 1) for line in handle.read().splitlines() if ":\t" in line)
        except OSError:
            return {}

    wanted = ("State", "SigQ", "SigPnd", "ShdPnd", "SigBlk", "SigIgn", "SigCgt")
    top = fields(f"/proc/{pid}/status")
    lines = [f"pid {pid}: " + " ".join(f"{k}={top.get(k, '?').strip()}" for k in wanted)]
    try:
        tids = sorted(os.listdir(f"/proc/{pid}/task"), key=int)
    except OSError:
        tids = []
    for tid in tids:
        st = fields(f"/proc/{pid}/task/{tid}/status")
        try:
            with open(f"/proc/{pid}/task/{tid}/wchan") as handle:
                wchan = handle.read().strip()
        except OSError:
            wchan = "?"
        lines.append(f"  tid {tid} {st.get('Name', '?').strip()} State={st.get('State', '?').strip()} "
                     f"SigPnd={st.get('SigPnd', '?').strip()} SigBlk={st.get('SigBlk', '?').strip()} wchan={wchan}")
    return "\n".join(lines)


def group_members(pgid: int) -> list[int]:
    """Pids of the non-zombie processes in process group ``pgid``."""
    members = []
    for entry in os.scandir("/proc"):
        if not entry.name.isdigit():
            continue
        try:
            with open(f"/proc/{entry.name}/stat", "rb") as handle:
                raw = handle.read().decode("ascii", "replace")
        except (FileNotFoundError, ProcessLookupError):
            continue
        fields = raw[raw.rfind(")") + 2:].split()
        if fields[0] != "Z" and int(fields[2]) == pgid:
            members.append(int(entry.name))
    return members


def wait_for(predicate: Callable[[], T], timeout: float, *, interval: float = 0.02, what: str = "") -> T:
    """Poll ``predicate`` until it returns something truthy (returned) or ``timeout`` s pass (fail)."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() >= deadline:
            pytest.fail(f"timed out after {timeout:g} s waiting for {what or predicate}")
        time.sleep(interval)


class ProcessReaper:
    """Kills what tests leave behind: registered process groups, by pgid, with SIGKILL."""

    def __init__(self) -> None:
        self.groups: set[int] = set()
        self.popens: list[subprocess.Popen[Any]] = []
        self.callbacks: list[Callable[[], None]] = []

    def add(self, proc: int | subprocess.Popen[Any]) -> None:
        """Register a process group leader (its pid is its group id) or a ``Popen`` started with
        ``start_new_session=True``."""
        if isinstance(proc, subprocess.Popen):
            self.popens.append(proc)
            self.groups.add(proc.pid)
        else:
            self.groups.add(int(proc))

    def add_many(self, pids: Sequence[int]) -> None:
        for pid in pids:
            self.add(pid)

    def on_cleanup(self, callback: Callable[[], None]) -> None:
        """Run ``callback`` first at teardown (e.g. a graceful ``down``); errors are reported, then
        the SIGKILL sweep runs anyway."""
        self.callbacks.append(callback)

    def spawn(self, argv: Sequence[str], **kwargs: Any) -> subprocess.Popen[Any]:
        """``subprocess.Popen`` in a new session (so the whole group can be killed), registered."""
        kwargs.setdefault("start_new_session", True)
        kwargs.setdefault("stdin", subprocess.DEVNULL)
        proc = subprocess.Popen(list(argv), **kwargs)
        self.add(proc)
        return proc

    def kill_all(self) -> list[int]:
        """SIGKILL every registered group that still has members; return the pids that were alive."""
        survivors = [pid for pgid in sorted(self.groups) for pid in group_members(pgid)]
        for pgid in self.groups:
            try:
                os.killpg(pgid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
        for proc in self.popens:
            try:
                proc.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                pass
        return survivors

    def cleanup(self) -> list[int]:
        errors = []
        for callback in reversed(self.callbacks):
            try:
                callback()
            except Exception as exc:  # noqa: BLE001 - teardown must go on
                errors.append(exc)
        survivors = self.kill_all()
        if errors:
            raise errors[0]
        return survivors


_ACTIVE_REAPERS: list[ProcessReaper] = []


@pytest.fixture
def reaper() -> Iterator[ProcessReaper]:
    """A ``ProcessReaper`` whose groups are SIGKILLed at teardown, pass or fail."""
    r = ProcessReaper()
    _ACTIVE_REAPERS.append(r)
    try:
        yield r
    finally:
        _ACTIVE_REAPERS.remove(r)
        r.cleanup()


# ---- time limit ----------------------------------------------------------------------------------


def _hard_abort(nodeid: str, limit: float) -> None:
    sys.stderr.write(f"\n*** {nodeid}: still running {_HARD_GRACE_S:g} s past its {limit:g} s limit; aborting\n")
    faulthandler.dump_traceback(file=sys.stderr, all_threads=True)
    for r in _ACTIVE_REAPERS:
        r.kill_all()
    sys.stderr.flush()
    os._exit(70)


@pytest.fixture(autouse=True)
def _time_limit(request: pytest.FixtureRequest) -> Iterator[None]:
    marker = request.node.get_closest_marker("time_limit")
    limit = float(marker.args[0]) if marker and marker.args else DEFAULT_TIME_LIMIT_S
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def on_alarm(signum: int, frame: object) -> None:
        raise TimeoutError(f"test exceeded its time limit of {limit:g} s")

    previous = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, limit)
    watchdog = threading.Timer(limit + _HARD_GRACE_S, _hard_abort, args=(request.node.nodeid, limit))
    watchdog.daemon = True
    watchdog.start()
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)
        watchdog.cancel()
