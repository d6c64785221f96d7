"""Zenoh router of one deployment, as a Python process.

    python -m services.router --listen tcp/127.0.0.1:7447 [--deployment demo] [--id router]

A session opened in ``router`` mode from Python is a full Zenoh router (routing, queries, liveliness,
TLS and access control all work; see ``ZENOH.md``), and ``zenohd`` is not on PyPI, so this is the
default router of every deployment. It declares the liveliness token ``mtd/<deployment>/alive/router/<id>``,
prints ``MTD-READY`` on stdout, runs until SIGTERM or SIGINT, then closes its session and exits 0.
Exit code 2: the session could not be opened (for example the listen port is taken).
"""

from __future__ import annotations

import argparse
import signal
import sys

import zenoh

from services.common import (
    DEFAULT_ROUTER_ENDPOINT,
    Shutdown,
    add_common_args,
    announce_ready,
    liveliness_key,
    log_event,
    setup_logging,
    zenoh_config,
)


def run(
    *,
    deployment: str,
    node_id: str,
    listen: list[str],
    connect: list[str],
    lease_ms: int | None,
    shutdown: Shutdown,
    log_level: str = "INFO",
) -> int:
    """Open the router session, announce readiness, and serve until ``shutdown`` is set."""
    logger = setup_logging("router", node_id, log_level)
    token_key = liveliness_key(deployment, "router", node_id)
    try:
        config = zenoh_config(mode="router", listen=listen, connect=connect, lease_ms=lease_ms)
        session = zenoh.open(config)
    except (ValueError, zenoh.ZError) as exc:
        log_event(logger, "router.open_failed", level=40, listen=",".join(listen), error=str(exc))
        return 2
    with session:
        token = session.liveliness().declare_token(token_key)
        log_event(
            logger,
            "router.up",
            zid=str(session.info.zid()),
            listen=",".join(listen),
            connect=",".join(connect) or "-",
            token=token_key,
            lease_ms=lease_ms if lease_ms is not None else "default",
        )
        announce_ready()
        while not shutdown.wait(1.0):
            pass
        signame = signal.Signals(shutdown.signum).name if shutdown.signum else "request"
        log_event(logger, "router.stopping", signal=signame)
        token.undeclare()
    log_event(logger, "router.stopped")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m services.router",
        description=(
            "Zenoh router for one MTD deployment (a Python session in router mode). Declares the "
            "liveliness token mtd/<deployment>/alive/router/<id>, prints MTD-READY on stdout once "
            "listening, and runs until SIGTERM/SIGINT, then closes the session and exits 0."
        ),
        epilog="Example: python -m services.router --listen tcp/127.0.0.1:7447 --deployment paper",
    )
    parser.add_argument("--id", default="router", help="router id in its liveliness key (default: router)")
    add_common_args(parser, connect_default=(), listen_default=(DEFAULT_ROUTER_ENDPOINT,))
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    shutdown = Shutdown()
    try:
        return run(
            deployment=args.deployment,
            node_id=args.id,
            listen=args.listen,
            connect=args.connect,
            lease_ms=args.lease_ms,
            shutdown=shutdown,
            log_level=args.log_level,
        )
    finally:
        shutdown.restore()


if __name__ == "__main__":
    sys.exit(main())
