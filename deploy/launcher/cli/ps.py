"""``ps``: instance, pid, status, restarts, uptime (``--json`` for machines), and the supervisor."""

from __future__ import annotations

import argparse
import json

from deploy.launcher.cli.common import format_ps, load

__all__ = ["cmd_ps"]


def cmd_ps(args: argparse.Namespace) -> int:
    dep = load(args)
    if args.json:
        print(json.dumps([row._asdict() for row in dep.ps()], indent=1))
    else:
        print(format_ps(dep))
    return 0
