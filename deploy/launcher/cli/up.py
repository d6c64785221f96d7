"""``up``: foreground (logs multiplexed, Ctrl-C takes it down) or detached (``-d``: a supervisor process)."""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path
from typing import Any

from deploy.launcher import procfs
from deploy.launcher.cli.common import format_ps, load, passthrough
from deploy.launcher.deployment import Deployment
from deploy.launcher.errors import DeployError
from deploy.launcher.logfollow import LogFollower
from deploy.launcher.state import read_json, tail

__all__ = ["cmd_up"]

_REPO_ROOT = Path(__file__).resolve().parents[3]  # deploy/launcher/cli/up.py -> the project root


def cmd_up(args: argparse.Namespace) -> int:
    dep = load(args)
    dep.check_files(args.services or None)  # before anything starts, in either mode
    if args.detach:
        return _up_detached(args, dep)
    from services.common import Shutdown

    dep.become_supervisor()  # refuses if another supervisor runs this deployment
    shutdown = Shutdown()
    color = sys.stdout.isatty() and not os.environ.get("NO_COLOR")
    follower = LogFollower(dep.log_path, dep.instance_names(), sys.stdout, color=color, from_start=False)
    try:
        dep.set_cancel(shutdown.is_set)
        follower.start()
        try:
            dep.up(args.services or None, timeout=args.timeout)
        except DeployError as exc:
            follower.stop()
            print(f"deploy: {exc}", file=sys.stderr)
            return 1
        print(f"deploy: {dep.name} is up ({len(dep.ps())} instances); Ctrl-C stops it", file=sys.stderr)
        why = dep.supervise(shutdown)
        print(f"deploy: stopping ({why})", file=sys.stderr)
        failed = [r for r in dep.ps() if r.status.startswith("exited(") and r.status != "exited(0)"]
        return 1 if why == "idle" and failed else 0
    finally:
        dep.down(timeout=args.down_timeout)
        follower.stop()
        shutdown.restore()


def _spawn_supervisor(args: argparse.Namespace, dep: Deployment, token: str) -> subprocess.Popen[bytes]:
    cmd = [sys.executable, "-m", "deploy", "supervise", str(Path(args.file).resolve()), "--token", token,
           *passthrough(args, dep), "--down-timeout", str(args.down_timeout)]
    if args.timeout is not None:
        cmd += ["--timeout", str(args.timeout)]
    cmd += list(args.services)
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(_REPO_ROOT), *filter(None, [env.get("PYTHONPATH")])])
    with dep.supervisor_log.open("ab") as log:
        return subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                                start_new_session=True, env=env)


def _await_handshake(dep: Deployment, proc: subprocess.Popen[bytes], token: str, budget: float) -> Any:
    """The state file once the supervisor wrote ``token`` with a final phase (up, failed, down), or
    what it holds when the supervisor exited or ``budget`` passed (then it gets SIGTERM)."""
    deadline = time.monotonic() + budget
    while time.monotonic() < deadline:
        state = read_json(dep.state_path)
        if isinstance(state, dict) and state.get("token") == token and state.get("phase") in ("up", "failed", "down"):
            return state
        if proc.poll() is not None:
            return read_json(dep.state_path)
        time.sleep(0.05)
    procfs.killpg(proc.pid, signal.SIGTERM)
    return read_json(dep.state_path)


def _up_detached(args: argparse.Namespace, dep: Deployment) -> int:
    if dep.supervisor_pid is not None:
        print(f"deploy: {dep.name} is already up (supervisor pid {dep.supervisor_pid}); run down first",
              file=sys.stderr)
        return 1
    dep.run_dir.mkdir(parents=True, exist_ok=True)
    token = uuid.uuid4().hex
    proc = _spawn_supervisor(args, dep, token)
    budget = args.timeout if args.timeout is not None else sum(i.ready_timeout_s for i in dep.spec.instances())
    state = _await_handshake(dep, proc, token, budget + 30.0)
    ok = isinstance(state, dict) and state.get("token") == token and state.get("phase") == "up"
    if ok:
        dep.reload_state()
        print(format_ps(dep))
        return 0
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(timeout=30.0)
    if proc.poll() is None:
        procfs.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    error = state.get("error") if isinstance(state, dict) and state.get("token") == token else ""
    print(f"deploy: up failed: {error or 'supervisor exited'}", file=sys.stderr)
    if not error:
        print(tail(dep.supervisor_log), file=sys.stderr)
    return 1
