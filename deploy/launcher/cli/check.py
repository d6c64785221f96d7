"""``check``: validate the deploy file and print the launch plan of a fresh ``up`` (and missing files)."""

from __future__ import annotations

import argparse

from deploy.launcher.cli.common import load
from deploy.launcher.plan import Observation, plan_up
from deploy.launcher.spec import LOCAL_HOST, load_spec

__all__ = ["cmd_check"]


def cmd_check(args: argparse.Namespace) -> int:
    """Without ``--host``, a file with [hosts] tables is planned once per host."""
    spec = load_spec(args.file, run_dir=args.run_dir)
    hosts = list(spec.hosts) if spec.hosts and args.host == LOCAL_HOST else [args.host]
    for i, host in enumerate(hosts):
        args.host = host
        dep = load(args)
        spec = dep.spec
        if i:
            print()
        where = f"host {host} (router {dep.router}" + (f", netns {dep.netns}" if dep.netns else "") + ")"
        head = where if spec.hosts else f"router {spec.router}"
        print(f"deployment {spec.name}: {head}, run_dir {spec.run_dir}, workdir {spec.workdir}")
        if spec.hosts and spec.hosts[host].peers:
            print(f"router mesh: {host} connects to {', '.join(spec.hosts[host].peers)}")
        plan = plan_up(spec, Observation(missing=dep.missing_files()), local_host=host)
        print(plan.describe())
    return 0
