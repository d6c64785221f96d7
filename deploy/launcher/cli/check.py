"""``check``: validate the deploy file and print the launch plan of a fresh ``up`` (and missing files)."""

from __future__ import annotations

import argparse

from deploy.launcher.cli.common import load
from deploy.launcher.plan import Observation, plan_up

__all__ = ["cmd_check"]


def cmd_check(args: argparse.Namespace) -> int:
    dep = load(args)
    spec = dep.spec
    print(f"deployment {spec.name}: router {spec.router}, run_dir {spec.run_dir}, workdir {spec.workdir}")
    plan = plan_up(spec, Observation(missing=dep.missing_files()), local_host=args.host)
    print(plan.describe())
    return 0
