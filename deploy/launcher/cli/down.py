"""``down``: stop everything (through the supervisor when one runs), then print ``ps``."""

from __future__ import annotations

import argparse

from deploy.launcher.cli.common import format_ps, load

__all__ = ["cmd_down"]


def cmd_down(args: argparse.Namespace) -> int:
    dep = load(args)
    dep.down(timeout=args.timeout)
    print(format_ps(dep))
    return 0
