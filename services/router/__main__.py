"""Zenoh router of one deployment, as a Python process.

    python -m services.router --listen tcp/127.0.0.1:7447 [--deployment demo] [--id router]
    python -m services.router --listen tcp/127.0.0.1:7447,tcp/10.232.0.1:7447 --peers tcp/10.232.0.2:7447,...

A session opened in ``router`` mode from Python is a full Zenoh router (routing, queries, liveliness,
TLS and access control all work; see ``ZENOH.md``), and ``zenohd`` is not on PyPI, so this is the
default router of every deployment. It declares the liveliness token ``mtd/<deployment>/alive/router/<id>``,
prints ``MTD-READY`` on stdout, runs until SIGTERM or SIGINT, then closes its session and exits 0.
Exit code 2: the session could not be opened (for example the listen port is taken).

A router mesh (docs/deploy.md, "Across hosts"): each host runs its own router, every service connects
only to its own host's router, and ``--peers`` names the routers of other hosts this one connects to
(comma-separated, repeatable, empty for none). Zenoh routers route among themselves (link state), so
with three hosts connected pairwise no router is the one everything goes through: a link that fails
is routed around through the third host once the lease has expired. A router keeps retrying its peers
(100-500 ms backoff) whether they are not up yet or went away, so the hosts can start in any order
and a restarted router is joined again by its peers. ``--listen`` also takes a comma-separated list.

Transport security (docs/security.md): ``--tls-dir DIR`` (the files of ``mtd keys certs DIR``) makes
the router listen with its certificate ``DIR/router.pem`` and require a client certificate signed
by ``DIR/ca.pem`` from every session (mTLS; listen on ``tls/127.0.0.1:PORT``). ``--acl-sensors
NAME=HOST`` (repeatable, one per sensor process certificate: its sensor host) turns on the access-control list
of :func:`deployment_acl`: default deny, every session may subscribe, query and declare liveliness
under ``mtd/<deployment>/**``, and each certificate common name may publish only its own keys (plant
``plant/**``, scheduler ``sched/switch``, fusion ``fusion/**``, a sensor process only
``sensor/<its host>/estimates``, the attacker only ``tampered/**``, the operator only
``admin/**``). Zenoh drops a denied put silently at the router. ``--acl FILE`` takes a hand-written
``access_control`` object (JSON) instead.
"""

from __future__ import annotations

import argparse
import json
import signal
from collections.abc import Mapping, Sequence
from typing import Any

import zenoh

from services.common import (
    DEFAULT_ROUTER_ENDPOINT,
    Shutdown,
    add_common_args,
    announce_ready,
    liveliness_key,
    log_event,
    key_prefix,
    run_service,
    setup_logging,
    tls_entries,
    zenoh_config,
)

#: Every Zenoh message kind an ACL rule can name (zenoh 1.x).
_NON_PUBLISHING = ["declare_subscriber", "query", "liveliness_token", "declare_liveliness_subscriber",
                   "liveliness_query"]


def deployment_acl(
    deployment: str,
    sensor_processes: Mapping[str, Sequence[str]],
    *,
    plants: Sequence[str] = ("plant",),
    schedulers: Sequence[str] = ("scheduler", "scheduler-b"),
    fusions: Sequence[str] = ("fusion",),
    attackers: Sequence[str] = ("attacker",),
    operators: Sequence[str] = ("operator",),
    consoles: Sequence[str] = ("console",),
    observers: Sequence[str] = ("noise", "eavesdropper"),
) -> dict[str, Any]:
    """The router's ``access_control`` object for one deployment, subjects by certificate common name.

    Default deny; Zenoh then only evaluates allow rules. What each common name may send into the
    router (ingress); everything may be delivered to every authenticated session (egress):

    ==============  ===========================================================================
    subject         may publish (put) / answer queries (reply)
    ==============  ===========================================================================
    plant           ``plant/input``, ``plant/reading/*``; replies under ``plant/history/**``
    scheduler(s)    ``sched/switch``; replies under ``sched/epoch/*``
    fusion          ``fusion/control``, ``fusion/estimate``, ``fusion/event``
    sensor process  ``sensor/<host>/estimates`` of its own host only (one stream per host)
    attacker        ``tampered/**`` (its role: the compromised transducer wires)
    operator        ``admin/**``
    console         ``admin/**`` (the operator's commands, sealed on the operator's behalf)
    observers       nothing (subscribe and query only)
    ==============  ===========================================================================

    Every listed subject may subscribe, query and declare liveliness tokens under the deployment.
    A session whose common name is not listed matches no subject and gets the default: deny.
    """
    prefix = key_prefix(deployment)
    everything = [f"{prefix}/**"]
    rules: list[dict[str, Any]] = [
        {"id": "listen", "permission": "allow", "flows": ["ingress", "egress"], "messages": _NON_PUBLISHING,
         "key_exprs": everything},
        {"id": "deliver", "permission": "allow", "flows": ["egress"],
         "messages": ["put", "reply", "declare_queryable"], "key_exprs": everything},
    ]
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    every_subject: list[str] = []

    def grant(subject_id: str, names: Sequence[str], puts: Sequence[str], queryables: Sequence[str] = ()) -> None:
        if not names:
            return
        subjects.append({"id": subject_id, "cert_common_names": list(names)})
        every_subject.append(subject_id)
        own: list[str] = []
        if puts:
            rules.append({"id": f"{subject_id}/put", "permission": "allow", "flows": ["ingress"],
                          "messages": ["put"], "key_exprs": [f"{prefix}/{k}" for k in puts]})
            own.append(f"{subject_id}/put")
        if queryables:
            rules.append({"id": f"{subject_id}/answer", "permission": "allow", "flows": ["ingress"],
                          "messages": ["declare_queryable", "reply"],
                          "key_exprs": [f"{prefix}/{k}" for k in queryables]})
            own.append(f"{subject_id}/answer")
        if own:
            policies.append({"id": f"{subject_id}/own", "rules": own, "subjects": [subject_id]})

    grant("plant", plants, ["plant/input", "plant/reading/*"], ["plant/history/**"])
    grant("scheduler", schedulers, ["sched/switch"], ["sched/epoch/*"])
    grant("fusion", fusions, ["fusion/control", "fusion/estimate", "fusion/event"])
    for process, hosts in sensor_processes.items():
        if not hosts:
            raise ValueError(f"sensor process {process!r} lists no sensor host")
        grant(f"sensors:{process}", [process], [f"sensor/{host}/estimates" for host in hosts])
    grant("attacker", attackers, ["tampered/**"])
    grant("operator", operators, ["admin/**"])
    grant("console", consoles, ["admin/**"])
    grant("observer", observers, [])
    policies.insert(0, {"id": "everyone", "rules": ["listen", "deliver"], "subjects": every_subject})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def parse_acl_sensors(items: Sequence[str]) -> dict[str, list[str]]:
    """``["sensors-a=c1", ...]`` -> ``{"sensors-a": ["c1"], ...}``: certificate name -> the sensor
    host(s) whose estimates stream it may publish."""
    out: dict[str, list[str]] = {}
    for item in items:
        process, sep, names = item.partition("=")
        listed = [n.strip() for n in names.split(",") if n.strip()]
        if not sep or not process or not listed:
            raise ValueError(f"--acl-sensors wants NAME=HOST (certificate name = sensor host), got {item!r}")
        out[process] = listed
    return out


def run(
    *,
    deployment: str,
    node_id: str,
    listen: list[str],
    connect: list[str],
    lease_ms: int | None,
    shutdown: Shutdown,
    log_level: str = "INFO",
    tls_dir: str | None = None,
    tls_name: str = "router",
    acl: Mapping[str, Any] | None = None,
) -> int:
    """Open the router session, announce readiness, and serve until ``shutdown`` is set.

    ``tls_dir``: listen (and connect) with mTLS as ``tls_name``; ``acl``: the ``access_control``
    object (see :func:`deployment_acl`). Both default to off: plain TCP, everything allowed.
    """
    logger = setup_logging("router", node_id, log_level)
    token_key = liveliness_key(deployment, "router", node_id)
    try:
        extra: dict[str, Any] = {}
        if tls_dir:
            extra.update(tls_entries(tls_dir, tls_name, mtls=True, listening=True))
        if acl is not None:
            extra["access_control"] = dict(acl)
        config = zenoh_config(mode="router", listen=listen, connect=connect, lease_ms=lease_ms, extra=extra)
        session = zenoh.open(config)
    except (ValueError, OSError, zenoh.ZError) as exc:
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
            mtls=bool(tls_dir),
            acl=(f"{len(acl.get('subjects', []))}_subjects" if acl is not None else "off"),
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
        epilog=(
            "Examples:\n"
            "  python -m services.router --listen tcp/127.0.0.1:7447 --deployment paper\n"
            "  one host of a router mesh (its services connect to 127.0.0.1:7447; it connects to two peers):\n"
            "  python -m services.router --id plant --listen tcp/127.0.0.1:7447,tcp/10.232.0.1:7447 \\\n"
            "      --peers tcp/10.232.0.2:7447,tcp/10.232.1.2:7447 --deployment mesh"
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--id", default="router", help="router id in its liveliness key (default: router)")
    add_common_args(parser, connect_default=(), listen_default=(DEFAULT_ROUTER_ENDPOINT,))
    mesh = parser.add_argument_group("router mesh")
    mesh.add_argument("--peers", action="append", default=[], metavar="E1,E2,...",
                      help="routers of other hosts to connect to, comma-separated (repeatable; an empty value "
                           "adds none); the same as --connect for each, and what a deploy file's {peers} gives")
    sec = parser.add_argument_group("access control")
    sec.add_argument("--acl-sensors", action="append", default=[], metavar="NAME=HOST",
                     help="enable the deployment ACL (services.router.deployment_acl); one per sensor process: "
                          "its certificate name and the sensor host whose sensor/HOST/estimates it may publish")
    sec.add_argument("--acl", metavar="FILE", help="an access_control object (JSON) instead of the generated one")
    return parser


def split_endpoints(items: Sequence[str]) -> list[str]:
    """``["a,b", "", "c"]`` -> ``["a", "b", "c"]`` (order kept, duplicates dropped)."""
    out: list[str] = []
    for item in items:
        for endpoint in item.split(","):
            endpoint = endpoint.strip()
            if endpoint and endpoint not in out:
                out.append(endpoint)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    listen = split_endpoints(args.listen)
    connect = split_endpoints([*args.connect, *args.peers])
    if not listen:
        parser.error("--listen: at least one endpoint")
    if set(listen) & set(connect):
        parser.error(f"--peers/--connect {sorted(set(listen) & set(connect))} is also a --listen endpoint of this router")
    acl: dict[str, Any] | None = None
    if args.acl:
        with open(args.acl, encoding="utf-8") as handle:
            acl = json.load(handle)
    elif args.acl_sensors:
        try:
            acl = deployment_acl(args.deployment, parse_acl_sensors(args.acl_sensors))
        except ValueError as exc:
            raise SystemExit(str(exc)) from exc
    shutdown = Shutdown()
    try:
        return run(
            deployment=args.deployment,
            node_id=args.id,
            listen=listen,
            connect=connect,
            lease_ms=args.lease_ms,
            shutdown=shutdown,
            log_level=args.log_level,
            tls_dir=args.tls_dir,
            tls_name=args.tls_name or "router",
            acl=acl,
        )
    finally:
        shutdown.restore()


if __name__ == "__main__":
    run_service(main)
