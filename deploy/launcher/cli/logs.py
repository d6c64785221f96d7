"""``logs``: print the logs (prefixed when several instances); ``-f`` follows them until Ctrl-C."""

from __future__ import annotations

import argparse
import sys

from deploy.launcher.cli.common import load
from deploy.launcher.logfollow import LogFollower

__all__ = ["cmd_logs"]


def cmd_logs(args: argparse.Namespace) -> int:
    dep = load(args)
    names = dep.resolve(args.service) if args.service else dep.instance_names()
    if not args.follow:
        sys.stdout.write(dep.logs(args.service, tail=args.tail))
        return 0
    from services.common import Shutdown

    shutdown = Shutdown()
    follower = LogFollower(dep.log_path, names, sys.stdout, color=sys.stdout.isatty(), from_start=True)
    try:
        while not shutdown.wait(0.1):
            follower.poll()
    finally:
        shutdown.restore()
    return 0
