"""What the verbs share: loading the deployment from the common options, ``ps`` formatting, parsing."""

from __future__ import annotations

import argparse
import signal
import tomllib
from typing import Any

from deploy.launcher.deployment import Deployment
from deploy.launcher.errors import DeployError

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
    overrides = dict(parse_set(text) for text in args.set or [])
    if args.router:
        overrides["deployment.router"] = args.router
    return Deployment.from_file(args.file, run_dir=args.run_dir, overrides=overrides or None, local_host=args.host)


def passthrough(args: argparse.Namespace, dep: Deployment) -> list[str]:
    """The common options again, for the detached supervisor's command line."""
    out = ["--run-dir", str(dep.run_dir), "--host", args.host]
    if args.router:
        out += ["--router", args.router]
    for text in args.set or []:
        out += ["--set", text]
    return out
