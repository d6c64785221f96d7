"""What the verbs share: loading the deployment from the common options, ``ps`` formatting, parsing."""

from __future__ import annotations

import argparse
import os
import signal
import sys
import tomllib
from pathlib import Path
from typing import Any

from deploy.launcher.deployment import Deployment
from deploy.launcher.errors import DeployError
from deploy.launcher.spec import load_spec

_REPO_ROOT = Path(__file__).resolve().parents[3]  # deploy/launcher/cli/common.py -> the project root

__all__ = ["format_ps", "load", "parse_set", "parse_signal", "passthrough"]


def format_ps(dep: Deployment) -> str:
    rows = dep.ps()
    width = max([len("INSTANCE")] + [len(r.instance) for r in rows])
    lines = [f"{'INSTANCE':<{width}}  {'PID':>7}  {'STATUS':<14}  {'RESTARTS':>8}  {'UPTIME':>8}"]
    for r in rows:
        uptime = f"{r.uptime:.1f}s" if r.uptime is not None else "-"
        pid = str(r.pid) if r.pid is not None else "-"
        lines.append(f"{r.instance:<{width}}  {pid:>7}  {r.status:<14}  {r.restarts:>8}  {uptime:>8}")
    sup = dep.supervisor_pid
    lines.append(f"supervisor: {'pid ' + str(sup) if sup else 'none'}; state: {dep.state_path}")
    return "\n".join(lines)


def parse_signal(text: str) -> int:
    name = text.upper()
    if name.isdigit():
        return int(name)
    if not name.startswith("SIG"):
        name = "SIG" + name
    try:
        return int(signal.Signals[name])
    except KeyError:
        raise argparse.ArgumentTypeError(f"unknown signal {text!r}") from None


def parse_set(text: str) -> tuple[str, Any]:
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise DeployError(f"--set expects KEY=VALUE (e.g. services.sensor.replicas=3), got {text!r}")
    try:
        parsed = tomllib.loads(f"v = {value}")["v"]
    except tomllib.TOMLDecodeError:
        parsed = value  # a bare word is a string
    return key.strip(), parsed


def load(args: argparse.Namespace) -> Deployment:
    """The deployment of the common options. ``--router`` overrides the router of ``--host`` when the
    file declares that host, else ``deployment.router``."""
    overrides = dict(parse_set(text) for text in args.set or [])
    if args.router:
        spec = load_spec(args.file, run_dir=args.run_dir, overrides=overrides or None)
        key = f"hosts.{args.host}.router" if args.host in spec.hosts else "deployment.router"
        overrides[key] = args.router
    return Deployment.from_file(args.file, run_dir=args.run_dir, overrides=overrides or None, local_host=args.host)


def current_netns_inode() -> int:
    return os.stat("/proc/self/ns/net").st_ino


def enter_netns(dep: Deployment, argv: list[str]) -> None:
    """If the host of ``dep`` has a network namespace and this process is not in it, replace this
    process by the same command run inside it (``ip netns exec NS python -m deploy ARGV``): the
    launcher, its readiness session and everything it starts then live in the host's namespace. A
    namespace that does not exist is a ``DeployError`` naming the command that creates it."""
    ns = dep.netns
    if ns is None:
        return
    try:
        target = os.stat(f"/run/netns/{ns}").st_ino
    except FileNotFoundError:
        dep.require_netns()  # raises, naming the command that creates it
        raise
    if target == current_netns_inode():
        return
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(_REPO_ROOT), *filter(None, [env.get("PYTHONPATH")])])
    sys.stdout.flush()
    sys.stderr.flush()
    os.execvpe("ip", ["ip", "netns", "exec", ns, sys.executable, "-m", "deploy", *argv], env)


def passthrough(args: argparse.Namespace, dep: Deployment) -> list[str]:
    """The common options again, for the detached supervisor's command line."""
    out = ["--run-dir", str(dep.run_dir), "--host", args.host]
    if args.router:
        out += ["--router", args.router]
    for text in args.set or []:
        out += ["--set", text]
    return out
