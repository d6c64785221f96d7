"""``kill``, ``stop``, ``cont``, ``start``, ``restart`` on one instance or every instance of a service."""

from __future__ import annotations

import argparse
import signal

from deploy.launcher.cli.common import load

__all__ = ["cmd_instances"]


def cmd_instances(args: argparse.Namespace) -> int:
    dep = load(args)
    for name in dep.resolve(args.service):
        if args.command == "kill":
            pid = dep.kill(name, args.signal)
            print(f"{name}: sent {signal.Signals(args.signal).name} to group {pid}")
        elif args.command == "stop":
            print(f"{name}: stopped group {dep.stop(name)}")
        elif args.command == "cont":
            print(f"{name}: continued group {dep.cont(name)}")
        elif args.command == "start":
            print(f"{name}: started pid {dep.start(name, timeout=args.timeout)}")
        elif args.command == "restart":
            print(f"{name}: restarted pid {dep.restart(name, timeout=args.timeout)}")
    return 0
