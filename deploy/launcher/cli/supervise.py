"""``supervise``: the detached supervisor ``up -d`` starts (``python -m deploy supervise FILE``)."""

from __future__ import annotations

import argparse
import logging

from deploy.launcher.cli.common import load
from deploy.launcher.errors import DeployError

__all__ = ["cmd_supervise"]

logger = logging.getLogger("deploy")


def cmd_supervise(args: argparse.Namespace) -> int:
    from services.common import Shutdown

    logging.basicConfig(level=logging.INFO, format="%(asctime)s deploy-supervisor: %(message)s", force=True)
    dep = load(args)
    dep.become_supervisor(args.token)
    shutdown = Shutdown()
    try:
        dep.set_cancel(shutdown.is_set)
        try:
            dep.up(args.services or None, timeout=args.timeout)
        except DeployError as exc:
            dep.mark_failed(str(exc))
            logger.error("up failed: %s", exc)
            return 1
        why = dep.supervise(shutdown)
        logger.info("supervisor ends (%s)", why)
        return 0
    finally:
        if dep.phase != "failed":
            dep.down(timeout=args.down_timeout)
        shutdown.restore()
