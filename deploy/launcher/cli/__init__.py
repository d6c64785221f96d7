"""The command line of the launcher: ``python -m deploy VERB FILE ...`` (and ``mtd deploy ...``).

One module per verb (``up``, ``supervise``, ``down``, ``ps``, ``logs``, ``instances`` for
kill/stop/cont/start/restart, ``check``); this module builds the parser and maps errors to exit codes
(0 ok, 1 something failed or did not come up, 2 invalid deploy file or usage).
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
from typing import Any

from deploy.launcher.cli.check import cmd_check
from deploy.launcher.cli.common import enter_netns, load, parse_signal
from deploy.launcher.cli.down import cmd_down
from deploy.launcher.cli.instances import cmd_instances
from deploy.launcher.cli.logs import cmd_logs
from deploy.launcher.cli.ps import cmd_ps
from deploy.launcher.cli.supervise import cmd_supervise
from deploy.launcher.cli.up import cmd_up
from deploy.launcher.errors import DeployError, DeployFileError, UnknownHostError
from deploy.launcher.spec import LOCAL_HOST

_Subparsers = Any  # argparse's subparsers action (its class is private to argparse)

__all__ = ["build_parser", "main"]

_DESCRIPTION = (
    "Compose-like launcher for MTD deployments: starts services as real processes in "
    "dependency order, waits for readiness (log marker or Zenoh liveliness token), applies restart "
    "policies, and gives fault-injection verbs (kill, stop/cont, restart) on single instances. "
    "State lives in <run_dir>/state.json, so each command can run from a separate shell."
)
_EPILOG = (
    "Examples:\n"
    "  python -m deploy up deploy/paper.toml -d        start in the background, print ps\n"
    "  python -m deploy kill deploy/paper.toml sensor.3  crash one instance (SIGKILL)\n"
    "  python -m deploy logs deploy/paper.toml -f fusion\n"
    "  python -m deploy down deploy/paper.toml\n"
    "Across hosts (a file with [hosts.<name>] tables, each host with its own router), one launcher per host:\n"
    "  python -m deploy.netns up deploy/mesh.toml      create the file's network namespaces (root)\n"
    "  python -m deploy up deploy/mesh.toml --host fusion -d\n"
    "  python -m deploy up deploy/mesh.toml --host sensors -d ...  (each enters its host's namespace)\n"
    "SERVICE is a service name (all its replicas) or an instance name such as sensor.3.\n"
    "Exit codes: 0 ok, 1 something did not come up or failed, 2 invalid deploy file or usage."
)
_ZENOH_VERBS = ("up", "supervise", "start", "restart")  # open a session: run inside the host's namespace
_INSTANCE_VERBS = (
    ("kill", "send a signal (default SIGKILL) to an instance's process group"),
    ("stop", "freeze an instance's process group (SIGSTOP)"),
    ("cont", "resume a stopped instance (SIGCONT)"),
    ("start", "start an instance that is not running, wait until ready"),
    ("restart", "stop an instance (SIGTERM, then SIGKILL) and start it again, wait until ready"),
)


def _common() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("file", metavar="FILE", help="deploy file (TOML)")
    common.add_argument("--run-dir", help="override deployment.run_dir (logs, pids, state.json)")
    common.add_argument("--host", default=LOCAL_HOST, help="which host this launcher is: only services with this "
                        "`host` are launched here. A file with [hosts.<name>] tables needs it (one of those "
                        "names; up/start/restart then run inside the host's `netns`, if it has one, and use "
                        "its router); without [hosts], a placement label (default: local)")
    common.add_argument("--router", help="override the router this launcher (liveliness readiness) and its host's "
                        "services connect to: hosts.<host>.router, or deployment.router")
    common.add_argument("--set", action="append", metavar="KEY=VALUE",
                        help="override a field, TOML value: --set services.sensor.replicas=3 (repeatable)")
    return common


def _add_up(sub: _Subparsers, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser("up", parents=[common], help="start the deployment (foreground, or -d detached)")
    p.add_argument("services", nargs="*", metavar="SERVICE", help="only these services and their dependencies")
    p.add_argument("-d", "--detach", action="store_true",
                   help="start, print ps and return, leaving a supervisor process (own session) that "
                   "applies restart policies until `down`")
    p.add_argument("--timeout", type=float, help="overall limit for coming up, seconds")
    p.add_argument("--down-timeout", type=float, default=10.0, help="SIGTERM-to-SIGKILL delay on the way down")
    p.set_defaults(func=cmd_up)

    p = sub.add_parser("supervise", parents=[common], help="internal: the detached supervisor started by up -d")
    p.add_argument("services", nargs="*", metavar="SERVICE")
    p.add_argument("--token", default="", help="handshake token written to the state file")
    p.add_argument("--timeout", type=float)
    p.add_argument("--down-timeout", type=float, default=10.0)
    p.set_defaults(func=cmd_supervise)


def _add_others(sub: _Subparsers, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser("down", parents=[common], help="stop everything (SIGTERM, then SIGKILL after --timeout)")
    p.add_argument("--timeout", type=float, default=10.0, help="seconds between SIGTERM and SIGKILL, per level")
    p.set_defaults(func=cmd_down)

    p = sub.add_parser("ps", parents=[common], help="list instances: pid, status, restarts, uptime")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=cmd_ps)

    p = sub.add_parser("logs", parents=[common], help="print logs (all instances, prefixed, or one SERVICE)")
    p.add_argument("service", nargs="?", metavar="SERVICE")
    p.add_argument("-f", "--follow", action="store_true", help="keep printing new lines until Ctrl-C")
    p.add_argument("-n", "--tail", type=int, help="only the last N lines of each instance")
    p.set_defaults(func=cmd_logs)

    for name, text in _INSTANCE_VERBS:
        p = sub.add_parser(name, parents=[common], help=text)
        p.add_argument("service", metavar="SERVICE")
        if name == "kill":
            p.add_argument("-s", "--signal", type=parse_signal, default=signal.SIGKILL,
                           help="signal name or number (default: KILL)")
        if name in ("start", "restart"):
            p.add_argument("--timeout", type=float, help="readiness limit, seconds (default: ready_timeout_s)")
        p.set_defaults(func=cmd_instances)

    p = sub.add_parser("check", parents=[common], help="validate the deploy file and print the launch plan")
    p.set_defaults(func=cmd_check)


def build_parser() -> tuple[argparse.ArgumentParser, dict[str, argparse.ArgumentParser]]:
    parser = argparse.ArgumentParser(
        prog="python -m deploy", description=_DESCRIPTION, epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    common = _common()
    _add_up(sub, common)
    _add_others(sub, common)
    return parser, dict(sub.choices)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``python -m deploy`` (and ``mtd deploy``); returns the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser, commands = build_parser()
    if argv and argv[0] in commands:
        # Intermixed: `logs FILE -f SERVICE` and `up FILE -d SERVICE...` put positionals after
        # options, which plain parse_args rejects once it has matched FILE.
        args = commands[argv[0]].parse_intermixed_args(argv[1:])
        args.command = argv[0]
    else:
        args = parser.parse_args(argv)
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.WARNING, format="deploy: %(message)s")
    try:
        if args.command in _ZENOH_VERBS:
            enter_netns(load(args), argv)  # returns only when already in the host's namespace (or none)
        return int(args.func(args))
    except (DeployFileError, UnknownHostError) as exc:
        print(exc, file=sys.stderr)
        return 2
    except DeployError as exc:
        print(f"deploy: {exc}", file=sys.stderr)
        return 1
