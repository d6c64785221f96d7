"""A tiny service for launcher and fault tests: behaves like a real one, misbehaves on request.

    python tests/integration/_dummy_service.py --id d1 --connect tcp/127.0.0.1:PORT [options]

Connects to the router as a client, declares ``mtd/<deployment>/alive/<role>/<id>``, prints a line
``token-declared at=<wall time just before declaring>`` and then ``MTD-READY``, and runs until SIGTERM/SIGINT, then closes
its session and exits 0. Options make it crash after a while, never become ready, become ready late,
ignore SIGTERM, leave a child process in its group, or run without Zenoh at all.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # run as a script from any directory

from services.common import (
    Shutdown,
    add_common_args,
    announce_ready,
    config_from_args,
    liveliness_key,
    log_event,
    setup_logging,
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--role", default="dummy", help="role in the liveliness key (default: dummy)")
    parser.add_argument("--id", default="dummy", help="id in the liveliness key (default: dummy)")
    parser.add_argument("--crash-after", type=float, metavar="S", help="exit with --exit-code S seconds after ready")
    parser.add_argument("--exit-code", type=int, default=3, help="exit code of --crash-after (default: 3)")
    parser.add_argument("--never-ready", action="store_true", help="open the session but never declare ready")
    parser.add_argument("--ready-delay", type=float, default=0.0, metavar="S", help="wait S seconds before ready")
    parser.add_argument("--ignore-sigterm", action="store_true", help="ignore SIGTERM (only SIGKILL stops it)")
    parser.add_argument("--spawn-child", action="store_true", help="leave a `sleep` child in the process group")
    parser.add_argument("--no-zenoh", action="store_true", help="no session, no token: only print the marker")
    parser.add_argument("--print-env", action="append", default=[], metavar="NAME", help="print NAME=value")
    add_common_args(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logger = setup_logging(args.role, args.id, args.log_level)
    if args.ignore_sigterm:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # inherited by the child: it ignores it too
        shutdown = Shutdown(signals=(signal.SIGINT,))
    else:
        shutdown = Shutdown()
    print(f"dummy pid={os.getpid()} pgid={os.getpgid(0)} argv={sys.argv[1:]}", flush=True)
    for name in args.print_env:
        print(f"env {name}={os.environ.get(name, '')}", flush=True)
    if args.spawn_child:
        child = subprocess.Popen(["sleep", "600"])  # same process group; before any session is opened
        print(f"child pid={child.pid}", flush=True)
    try:
        if args.no_zenoh:
            return _serve(args, None, shutdown, logger)
        import zenoh

        with zenoh.open(config_from_args(args)) as session:
            return _serve(args, session, shutdown, logger)
    finally:
        shutdown.restore()


def _serve(args: argparse.Namespace, session: object, shutdown: Shutdown, logger: object) -> int:
    if args.never_ready:
        print("never ready: waiting until stopped", flush=True)
        shutdown.wait()
        return 0
    if args.ready_delay and shutdown.wait(args.ready_delay):
        return 0
    token = None  # keep the reference: a dropped LivelinessToken is undeclared at once
    if session is not None:
        key = liveliness_key(args.deployment, args.role, args.id)
        declaring_at = time.time()  # taken before: nobody can see the token earlier than this
        token = session.liveliness().declare_token(key)  # type: ignore[attr-defined]
        print(f"token-declared at={declaring_at:.6f} key={key}", flush=True)
    announce_ready()
    log_event(logger, "dummy.ready", pid=os.getpid())  # type: ignore[arg-type]
    if args.crash_after is not None:
        if not shutdown.wait(args.crash_after):
            print(f"crashing with exit code {args.exit_code}", flush=True)
            return args.exit_code
        return 0
    shutdown.wait()
    print("stopping", flush=True)
    if token is not None:
        token.undeclare()
    return 0


if __name__ == "__main__":
    sys.exit(main())
