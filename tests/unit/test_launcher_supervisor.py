"""The supervisor's socket protocol: one JSON-lines request per connection, ack then answer."""

from __future__ import annotations

import json
import socket
import stat
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from deploy.launcher import DeployError
from deploy.launcher.supervisor import SupervisorClient, SupervisorServer, socket_path


@pytest.fixture
def serve(tmp_path: Path) -> Iterator[Callable[..., SupervisorServer]]:
    """``serve(handler, run_dir=tmp_path)``: a server answered from a thread (as the supervisor loop
    does between two steps) until the test ends."""
    stops: list[tuple[threading.Event, threading.Thread, SupervisorServer]] = []

    def start(handler: Callable[[dict[str, Any]], dict[str, Any]], run_dir: Path = tmp_path) -> SupervisorServer:
        server = SupervisorServer(socket_path(run_dir))
        stop = threading.Event()

        def loop() -> None:
            while not stop.is_set():
                server.serve_pending(handler)
                stop.wait(0.01)

        thread = threading.Thread(target=loop, daemon=True)
        thread.start()
        stops.append((stop, thread, server))
        return server

    yield start
    for stop, thread, server in stops:
        stop.set()
        thread.join(timeout=2.0)
        server.close()


def handler(request: dict[str, Any]) -> dict[str, Any]:
    if request["op"] == "start":
        if request["instance"] == "bad":
            raise DeployError("instance 'bad' is already running (pid 7)")
        return {"pid": 4242}
    return {"echo": request}


def test_request_gets_the_handlers_answer(serve, tmp_path: Path) -> None:
    """A start request is acknowledged and answered with the handler's fields plus ok: true."""
    serve(handler)
    reply = SupervisorClient(socket_path(tmp_path)).request("start", wait_s=5.0, instance="w", timeout=None)
    assert reply == {"ok": True, "pid": 4242}
    echo = SupervisorClient(socket_path(tmp_path)).request("ping", wait_s=5.0, stop_timeout=3.0)["echo"]
    assert echo == {"op": "ping", "stop_timeout": 3.0}


def test_handler_error_becomes_a_deploy_error_for_the_caller(serve, tmp_path: Path) -> None:
    """A DeployError in the supervisor is raised, with its message, in the calling process."""
    serve(handler)
    with pytest.raises(DeployError, match=r"instance 'bad' is already running \(pid 7\)"):
        SupervisorClient(socket_path(tmp_path)).request("start", wait_s=5.0, instance="bad")


def test_unknown_op_and_malformed_lines_are_refused(serve, tmp_path: Path) -> None:
    """An unknown op, bad JSON or a non-object get ok: false; the handler never sees them."""
    seen: list[dict[str, Any]] = []
    serve(lambda request: seen.append(request) or {})
    with pytest.raises(DeployError, match="unknown request"):
        SupervisorClient(socket_path(tmp_path)).request("explode", wait_s=5.0)
    for line in (b"not json\n", b"[1, 2]\n"):
        with socket.socket(socket.AF_UNIX) as conn:
            conn.connect(str(socket_path(tmp_path)))
            conn.sendall(line)
            conn.settimeout(5.0)
            replies = [json.loads(x) for x in conn.makefile("rb").read().splitlines()]
        assert replies[-1]["ok"] is False and replies[-1]["error"]
    assert seen == []


def test_no_ack_from_a_busy_supervisor_is_an_error_within_the_ack_timeout(tmp_path: Path) -> None:
    """The socket exists but nobody serves it (supervisor busy coming up): 'did not take', quickly."""
    with SupervisorServer(socket_path(tmp_path)):
        started = time.monotonic()
        client = SupervisorClient(socket_path(tmp_path), deployment="t")
        with pytest.raises(DeployError, match=r"supervisor of 't' did not take the 'down' request \(busy or gone\)"):
            client.request("down", wait_s=30.0, ack_timeout=0.3)
        assert time.monotonic() - started < 2.0


def test_no_socket_means_gone(tmp_path: Path) -> None:
    """Without a listening supervisor the request fails at once."""
    with pytest.raises(DeployError, match="did not take the 'start' request \\(gone"):
        SupervisorClient(socket_path(tmp_path)).request("start", wait_s=1.0)


def test_waiting_for_the_answer_stops_when_the_supervisor_dies(serve, tmp_path: Path) -> None:
    """After the ack, the client polls alive(); a dead supervisor ends the wait with 'did not answer'."""
    release = threading.Event()
    serve(lambda request: release.wait(5.0) and {})
    alive = [True]
    client = SupervisorClient(socket_path(tmp_path), lambda: alive[0])
    timer = threading.Timer(0.3, lambda: alive.__setitem__(0, False))
    timer.start()
    started = time.monotonic()
    with pytest.raises(DeployError, match="did not answer the 'restart' request"):
        client.request("restart", wait_s=30.0, instance="w")
    assert time.monotonic() - started < 2.0
    release.set()


def test_socket_is_private_and_removed_on_close(tmp_path: Path) -> None:
    """The socket file is mode 0600 in the run folder and gone after close()."""
    server = SupervisorServer(socket_path(tmp_path))
    mode = (tmp_path / "supervisor.sock").stat().st_mode
    assert stat.S_ISSOCK(mode) and stat.S_IMODE(mode) == 0o600
    server.close()
    assert not (tmp_path / "supervisor.sock").exists()


def test_run_folder_deeper_than_sun_path_allows(serve, tmp_path: Path) -> None:
    """A run folder whose socket path exceeds 108 bytes still works (reached through /proc/self/fd)."""
    deep = tmp_path / ("d" * 60) / ("e" * 60)
    deep.mkdir(parents=True)
    serve(handler, run_dir=deep)
    assert SupervisorClient(socket_path(deep)).request("start", wait_s=5.0, instance="w")["pid"] == 4242


def test_deployment_supervisor_answers_ping_refuses_bad_fields_and_ends_on_down(tmp_path: Path) -> None:
    """A Deployment that became supervisor serves its socket from supervise(): ping, checked request
    fields, and a down request that ends the loop and removes the socket (no instance started)."""
    from deploy.launcher import Deployment

    path = tmp_path / "d.toml"
    path.write_text(f'[deployment]\nname = "t"\nrun_dir = "{tmp_path / "run"}"\n'
                    '[services.a]\ncommand = ["{python}", "-c", "pass"]\n')
    dep = Deployment.from_file(path)
    dep.become_supervisor("tok")
    stop = threading.Event()
    result: list[str] = []
    thread = threading.Thread(target=lambda: result.append(dep.supervise(stop, exit_when_idle=False)), daemon=True)
    thread.start()
    try:
        client = SupervisorClient(socket_path(dep.run_dir), deployment="t")
        assert client.request("ping", wait_s=5.0)["phase"] == "up"
        with pytest.raises(DeployError, match="request field 'timeout': expected a number or null, got 'soon'"):
            client.request("start", wait_s=5.0, instance="a", timeout="soon")
        with pytest.raises(DeployError, match="unknown instance or service 'zzz'"):
            client.request("start", wait_s=5.0, instance="zzz", timeout=None)
        assert client.request("down", wait_s=10.0, stop_timeout=1.0) == {"ok": True}
        thread.join(timeout=5.0)
        assert result == ["down"] and dep.phase == "down"
        assert not socket_path(dep.run_dir).exists()
        assert dep.events == []
    finally:
        stop.set()
        thread.join(timeout=5.0)
