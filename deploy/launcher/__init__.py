"""Compose-like local launcher for MTD deployments: real processes, visible PIDs and timing.

A deploy file (TOML, format in ``docs/deploy.md``) lists services with a command, replicas,
dependencies, a readiness check, a restart policy and an environment. ``Deployment`` starts each
instance as a child process in its own session, in dependency order, waiting for each to be ready
before its dependents start; it offers the fault-injection verbs tests need (``kill``,
``stop``/``cont``, ``restart``) and records what it did, with wall-clock times and pids, in
``Deployment.events`` and ``<run_dir>/state.json``. Linux only (``/proc``). A file with
``[hosts.<name>]`` tables spreads a deployment over hosts, each with its own router (a router mesh);
one launcher per host (``--host NAME``) starts that host's services only.

The package has the shape of docker compose::

    spec        the deploy file: frozen specs, parsing and validation (pure)
    graph       dependency levels, closures, the order of taking down (pure)
    preflight   files the commands need (--model, --keys, --tls-dir) and how to create them
    procfs      processes seen through /proc: state, group, start time
    state       per-instance records and state.json (the observed state other shells read)
    readiness   log markers and Zenoh liveliness tokens
    plan        observe, plan, then execute: UpPlan/DownPlan as data, printable (pure)
    executor    carries plans out: spawn, wait for readiness, signal, stop groups, restart policy
    supervisor  the supervisor's Unix socket: server, client, JSON-lines protocol
    deployment  Deployment, the Python API that puts the parts together
    logfollow   following log files with prefixed, colored names
    cli/        the command line, one module per verb

Exceptions::

    DeployError (RuntimeError)            anything the launcher could not do
    ├── DeployFileError (+ ValueError)    the deploy file is invalid; names the service and field
    ├── MissingFilesError                 files the services read are missing; names the command
    │                                     that creates each
    ├── UnknownHostError (+ ValueError)   --host names no host of the file; lists the hosts
    └── NotReadyError (+ TimeoutError)    an instance exited or timed out before it was ready;
                                          carries the last log lines
"""

from __future__ import annotations

from deploy.launcher.cli import main
from deploy.launcher.deployment import Deployment, PsRow
from deploy.launcher.errors import DeployError, DeployFileError, MissingFilesError, NotReadyError, UnknownHostError
from deploy.launcher.executor import LaunchEvent
from deploy.launcher.plan import DownPlan, Observation, Step, UpPlan, plan_down, plan_up
from deploy.launcher.preflight import Missing
from deploy.launcher.spec import (
    DEFAULT_READY_TIMEOUT_S,
    DeploySpec,
    HostSpec,
    InstanceSpec,
    ReadyCheck,
    RestartPolicy,
    ServiceSpec,
    load_spec,
    parse_spec,
)

__all__ = [
    "DEFAULT_READY_TIMEOUT_S",
    "DeployError",
    "DeployFileError",
    "DeploySpec",
    "Deployment",
    "DownPlan",
    "HostSpec",
    "InstanceSpec",
    "LaunchEvent",
    "Missing",
    "MissingFilesError",
    "NotReadyError",
    "Observation",
    "PsRow",
    "ReadyCheck",
    "RestartPolicy",
    "ServiceSpec",
    "Step",
    "UnknownHostError",
    "UpPlan",
    "load_spec",
    "main",
    "parse_spec",
    "plan_down",
    "plan_up",
]
