"""Compose-like local launcher for MTD deployments: real processes, visible PIDs and timing.

A deploy file (TOML, format in ``docs/deploy.md``) lists services with a command, replicas,
dependencies, a readiness check, a restart policy and an environment. ``Deployment`` starts each
instance as a child process in its own session (``start_new_session=True``, so its whole process
group can be signalled), with stdout and stderr in ``<run_dir>/<instance>.log`` and its pid in
``<run_dir>/<instance>.pid``, in dependency order, waiting for each to be ready before its
dependents start. It offers the fault-injection verbs tests need (``kill``, ``stop``/``cont``,
``restart``) and records what it did, with wall-clock times and pids, in ``Deployment.events`` and
``<run_dir>/state.json``; another process (the CLI) reads that file to run ``ps``, ``down``, ``kill``,
``stop`` or ``logs`` on a deployment started with ``up -d``.

Nothing here forks a process that holds a Zenoh session: children are started with ``subprocess``
(fork + exec in C, no Python code in between), which is safe even after this process opened the
liveliness probe session. Linux only (process identity and group membership come from ``/proc``).

Exceptions::

    DeployError (RuntimeError)            anything the launcher could not do
    ├── DeployFileError (+ ValueError)    the deploy file is invalid; names the service and field
    └── NotReadyError (+ TimeoutError)    an instance exited or timed out before it was ready;
                                          carries the last log lines
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import difflib
import json
import logging
import os
import re
import shlex
import signal
import subprocess
import sys
import threading
import time
import tomllib
import uuid
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import IO, Any, NamedTuple

__all__ = [
    "DEFAULT_READY_TIMEOUT_S",
    "DeployError",
    "DeployFileError",
    "DeploySpec",
    "Deployment",
    "InstanceSpec",
    "LaunchEvent",
    "NotReadyError",
    "PsRow",
    "ReadyCheck",
    "RestartPolicy",
    "ServiceSpec",
    "load_spec",
    "main",
    "parse_spec",
]

logger = logging.getLogger("deploy")

STATE_FORMAT = "mtd-deploy-state/1"
DEFAULT_ROUTER = "tcp/127.0.0.1:7447"
DEFAULT_READY_TIMEOUT_S = 20.0
DEFAULT_MAX_RESTARTS = 5
DEFAULT_BACKOFF_S = 0.5
READY_MARKER = "MTD-READY"  # same text as services.common.READY_MARKER (not imported: no zenoh needed here)
LOCAL_HOST = "local"
TAIL_LINES = 20
_POLL_S = 0.02  # poll period of condition waits (process state, log file, liveliness)


# ==================================================================================================
# Errors
# ==================================================================================================


class DeployError(RuntimeError):
    """The launcher could not do what was asked."""


class DeployFileError(DeployError, ValueError):
    """The deploy file is invalid. ``problems`` lists ``"<field path>: <what is wrong>"`` strings."""

    def __init__(self, source: str, problems: Sequence[str]) -> None:
        self.source = source
        self.problems = list(problems)
        if len(self.problems) == 1:
            message = f"deploy file {source}: {self.problems[0]}"
        else:
            message = f"deploy file {source} has {len(self.problems)} problems:\n" + "\n".join(
                f"  {p}" for p in self.problems
            )
        super().__init__(message)


class NotReadyError(DeployError, TimeoutError):
    """An instance exited, or did not pass its readiness check in time."""

    def __init__(self, instance: str, reason: str, log_tail: str = "", log_path: Path | None = None) -> None:
        self.instance = instance
        self.reason = reason
        self.log_tail = log_tail
        self.log_path = log_path
        message = f"instance {instance!r} {reason}"
        if log_path is not None:
            message += f"\nlast {TAIL_LINES} lines of {log_path}:\n{log_tail or '(empty log)'}"
        super().__init__(message)


# ==================================================================================================
# Deploy file: frozen specs, parsing and validation (pure: no processes, no network)
# ==================================================================================================


@dataclasses.dataclass(frozen=True)
class ReadyCheck:
    """When an instance counts as ready.

    ``kind`` is ``"log"`` (``target`` appears in its log after this start), ``"liveliness"`` (a
    liveliness token matching ``mtd/<deployment>/<target>`` exists; ``key`` is the full key) or
    ``"none"`` (as soon as it is started).
    """

    kind: str
    target: str = ""
    key: str = ""

    def describe(self) -> str:
        if self.kind == "log":
            return f"log marker {self.target!r}"
        if self.kind == "liveliness":
            return f"liveliness token {self.key}"
        return "no check"


@dataclasses.dataclass(frozen=True)
class RestartPolicy:
    """``mode`` "no" | "on-failure" (non-zero exit or killed by a signal) | "always"; at most
    ``max_restarts`` automatic restarts (``None``: unlimited), each ``backoff_s`` after the exit."""

    mode: str = "no"
    max_restarts: int | None = DEFAULT_MAX_RESTARTS
    backoff_s: float = DEFAULT_BACKOFF_S

    def should_restart(self, returncode: int | None, restarts: int) -> bool:
        """Whether an instance that exited with ``returncode`` (None: unknown) after ``restarts``
        automatic restarts is restarted again."""
        if self.mode == "no":
            return False
        if self.max_restarts is not None and restarts >= self.max_restarts:
            return False
        return self.mode == "always" or returncode != 0


@dataclasses.dataclass(frozen=True)
class InstanceSpec:
    """One process to run: a replica of a service, with every placeholder substituted."""

    name: str
    service: str
    replica: int
    argv: tuple[str, ...]
    env: Mapping[str, str]
    ready: ReadyCheck
    restart: RestartPolicy
    ready_timeout_s: float
    host: str
    cwd: Path
    depends_on: tuple[str, ...]


@dataclasses.dataclass(frozen=True)
class ServiceSpec:
    name: str
    replicas: int
    depends_on: tuple[str, ...]
    host: str
    instances: tuple[InstanceSpec, ...]


@dataclasses.dataclass(frozen=True)
class DeploySpec:
    """A validated deploy file. ``levels``: service names grouped so that each level depends only on
    earlier ones (level 0 has no dependencies)."""

    name: str
    source: str
    workdir: Path
    run_dir: Path
    router: str
    services: Mapping[str, ServiceSpec]
    levels: tuple[tuple[str, ...], ...]

    @property
    def prefix(self) -> str:
        return f"mtd/{self.name}"

    def instances(self) -> list[InstanceSpec]:
        """All instances in start order (level by level, file order within a level)."""
        return [inst for level in self.levels for svc in level for inst in self.services[svc].instances]

    def instance(self, name: str) -> InstanceSpec:
        for inst in self.instances():
            if inst.name == name:
                return inst
        raise KeyError(name)

    def closure(self, services: Iterable[str] | None) -> set[str]:
        """The named services and, transitively, everything they depend on (all if ``None``)."""
        if services is None:
            return set(self.services)
        wanted: set[str] = set()
        stack = list(services)
        while stack:
            svc = stack.pop()
            if svc not in self.services:
                raise DeployError(f"unknown service {svc!r} (services: {', '.join(self.services)})")
            if svc not in wanted:
                wanted.add(svc)
                stack.extend(self.services[svc].depends_on)
        return wanted


_TOP_FIELDS = ("deployment", "env", "services")
_DEPLOYMENT_FIELDS = ("name", "run_dir", "router", "workdir")
_SERVICE_FIELDS = (
    "command",
    "replicas",
    "depends_on",
    "ready",
    "restart",
    "max_restarts",
    "backoff_s",
    "env",
    "ready_timeout_s",
    "host",
    "cwd",
)
_READY_KINDS = ("log", "liveliness", "none")
_RESTART_MODES = ("no", "on-failure", "always")
_PLACEHOLDERS = ("python", "replica", "deployment", "run_dir", "name", "service", "router", "workdir")
_NAME_RE = re.compile(r"^[A-Za-z][A-Za-z0-9_-]*$")
_CHUNK_RE = re.compile(r"^[^/*$#?\s]+$")
_ENDPOINT_RE = re.compile(r"^[a-z][a-z0-9+-]*/\S+$")


class _Problems:
    def __init__(self) -> None:
        self.items: list[str] = []

    def add(self, where: str, what: str) -> None:
        self.items.append(f"{where}: {what}")


def _unknown_fields(table: Mapping[str, Any], known: Sequence[str], where: str, problems: _Problems) -> None:
    for key in table:
        if key not in known:
            close = difflib.get_close_matches(key, known, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else f" (known: {', '.join(known)})"
            problems.add(f"{where}.{key}" if where else key, f"unknown field{hint}")


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _substitute(template: str, values: Mapping[str, object], where: str, problems: _Problems) -> str:
    try:
        return template.format_map(values)
    except KeyError as exc:
        problems.add(
            where,
            f"unknown placeholder {{{exc.args[0]}}} (known: {', '.join('{' + p + '}' for p in _PLACEHOLDERS)};"
            " write {{ and }} for literal braces)",
        )
    except (ValueError, IndexError, AttributeError) as exc:
        problems.add(where, f"bad placeholder in {template!r}: {exc}")
    return template


def _env_table(value: object, where: str, problems: _Problems) -> dict[str, str]:
    if not isinstance(value, Mapping):
        problems.add(where, f"expected a table of NAME = \"value\", got {type(value).__name__}")
        return {}
    out: dict[str, str] = {}
    for key, item in value.items():
        if isinstance(item, str):
            out[key] = item
        elif _is_number(item):
            out[key] = str(item)
        else:
            problems.add(f"{where}.{key}", f"environment values are strings, got {item!r}")
    return out


def _find_workdir(base_dir: Path) -> Path:
    """Default working directory: the nearest ancestor holding ``pyproject.toml``, else ``base_dir``."""
    for candidate in (base_dir, *base_dir.parents):
        if (candidate / "pyproject.toml").is_file():
            return candidate
    return base_dir


def _deep_merge(base: dict[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    """Merge ``overrides`` into a copy of ``base``; a key with dots is a path (``services.x.replicas``)."""
    out = dict(base)
    for key, value in overrides.items():
        head, _, rest = key.partition(".")
        if rest:
            value = {rest: value}
        if isinstance(value, Mapping) and isinstance(out.get(head), Mapping):
            out[head] = _deep_merge(dict(out[head]), value)
        elif isinstance(value, Mapping):
            out[head] = _deep_merge({}, value)
        else:
            out[head] = value
    return out


def _dependency_levels(deps: Mapping[str, Sequence[str]], problems: _Problems) -> tuple[tuple[str, ...], ...]:
    """Group services by dependency depth; report cycles as ``a -> b -> a``."""
    state: dict[str, int] = {}  # 1 = visiting, 2 = done
    depth: dict[str, int] = {}
    reported: set[frozenset[str]] = set()

    def visit(name: str, path: list[str]) -> int:
        if state.get(name) == 2:
            return depth[name]
        if state.get(name) == 1:
            cycle = path[path.index(name):] + [name]
            if frozenset(cycle) not in reported:
                reported.add(frozenset(cycle))
                problems.add(f"services.{cycle[0]}.depends_on", "dependency cycle " + " -> ".join(cycle))
            return 0
        state[name] = 1
        level = 0
        for dep in deps[name]:
            if dep in deps:
                level = max(level, visit(dep, [*path, name]) + 1)
        state[name] = 2
        depth[name] = level
        return level

    for name in deps:
        visit(name, [])
    if not depth:
        return ()
    return tuple(
        tuple(name for name in deps if depth.get(name) == level) for level in range(max(depth.values()) + 1)
    )


def parse_spec(
    data: Mapping[str, Any],
    *,
    source: str = "<deploy file>",
    base_dir: Path | None = None,
    run_dir: Path | str | None = None,
    python: str | None = None,
) -> DeploySpec:
    """Validate a parsed deploy file and substitute placeholders; raise ``DeployFileError`` listing
    every problem, each named by its field path (``services.sensor.replicas: ...``).

    ``base_dir``: directory relative ``workdir`` is resolved against (the deploy file's directory).
    ``run_dir``: overrides ``deployment.run_dir`` (resolved against the current directory).
    ``python``: what ``{python}`` becomes (default ``sys.executable``).
    """
    problems = _Problems()
    base_dir = Path(base_dir or Path.cwd()).resolve()
    python = python or sys.executable
    if not isinstance(data, Mapping):
        raise DeployFileError(source, ["expected a TOML document (table)"])
    _unknown_fields(data, _TOP_FIELDS, "", problems)

    dep_table = data.get("deployment", {})
    if not isinstance(dep_table, Mapping):
        problems.add("deployment", "expected a table")
        dep_table = {}
    _unknown_fields(dep_table, _DEPLOYMENT_FIELDS, "deployment", problems)

    name = dep_table.get("name", Path(source).stem if source != "<deploy file>" else "demo")
    if not isinstance(name, str) or not _CHUNK_RE.match(name):
        problems.add("deployment.name", f"expected one key chunk without '/', wildcards or spaces, got {name!r}")
        name = "invalid"
    router = dep_table.get("router", DEFAULT_ROUTER)
    if not isinstance(router, str) or not _ENDPOINT_RE.match(router):
        problems.add("deployment.router", f"expected a Zenoh endpoint like 'tcp/127.0.0.1:7447', got {router!r}")
        router = DEFAULT_ROUTER
    workdir_value = dep_table.get("workdir")
    if workdir_value is not None and not isinstance(workdir_value, str):
        problems.add("deployment.workdir", f"expected a path string, got {workdir_value!r}")
        workdir_value = None
    workdir = (base_dir / workdir_value).resolve() if workdir_value else _find_workdir(base_dir)
    run_dir_value = dep_table.get("run_dir", f"runs/{name}")
    if not isinstance(run_dir_value, str):
        problems.add("deployment.run_dir", f"expected a path string, got {run_dir_value!r}")
        run_dir_value = f"runs/{name}"
    resolved_run_dir = Path(run_dir).resolve() if run_dir is not None else (workdir / run_dir_value).resolve()

    global_env = _env_table(data.get("env", {}), "env", problems)

    services_table = data.get("services")
    if not isinstance(services_table, Mapping) or not services_table:
        problems.add("services", "expected at least one [services.<name>] table")
        raise DeployFileError(source, problems.items)

    deps: dict[str, tuple[str, ...]] = {}
    for svc_name, table in services_table.items():
        where = f"services.{svc_name}"
        if not _NAME_RE.match(svc_name):
            problems.add(where, "service names start with a letter and contain letters, digits, '-' or '_'")
        if not isinstance(table, Mapping):
            problems.add(where, "expected a table")
            deps[svc_name] = ()
            continue
        raw = table.get("depends_on", [])
        if not isinstance(raw, list) or not all(isinstance(d, str) for d in raw):
            problems.add(f"{where}.depends_on", f"expected a list of service names, got {raw!r}")
            raw = []
        for dep in raw:
            if dep not in services_table:
                problems.add(f"{where}.depends_on", f"unknown service {dep!r} (services: {', '.join(services_table)})")
        deps[svc_name] = tuple(raw)
    levels = _dependency_levels(deps, problems)

    services: dict[str, ServiceSpec] = {}
    for svc_name, table in services_table.items():
        if isinstance(table, Mapping):
            spec = _parse_service(
                svc_name, table, deps[svc_name], problems,
                deployment=name, router=router, workdir=workdir, run_dir=resolved_run_dir,
                python=python, global_env=global_env,
            )
            if spec is not None:
                services[svc_name] = spec

    if problems.items:
        raise DeployFileError(source, problems.items)
    return DeploySpec(
        name=name,
        source=source,
        workdir=workdir,
        run_dir=resolved_run_dir,
        router=router,
        services=services,
        levels=levels,
    )


def _parse_service(
    svc: str,
    table: Mapping[str, Any],
    depends_on: tuple[str, ...],
    problems: _Problems,
    *,
    deployment: str,
    router: str,
    workdir: Path,
    run_dir: Path,
    python: str,
    global_env: Mapping[str, str],
) -> ServiceSpec | None:
    where = f"services.{svc}"
    before = len(problems.items)
    _unknown_fields(table, _SERVICE_FIELDS, where, problems)

    command = table.get("command")
    if command is None:
        problems.add(f"{where}.command", 'missing: a list of strings (argv), e.g. ["{python}", "-m", "services.router"]')
        command = []
    elif not isinstance(command, list) or not command or not all(isinstance(a, str) and a for a in command):
        problems.add(
            f"{where}.command",
            f'expected a non-empty list of non-empty strings (argv), e.g. ["{{python}}", "-m", "services.x"], got {command!r}',
        )
        command = []

    replicas = table.get("replicas", 1)
    if not _is_int(replicas) or replicas < 1:
        problems.add(f"{where}.replicas", f"expected an integer >= 1, got {replicas!r}")
        replicas = 1

    ready_raw = table.get("ready", {"log": READY_MARKER})
    ready_kind, ready_target = "log", READY_MARKER
    if not isinstance(ready_raw, Mapping) or len(ready_raw) != 1 or next(iter(ready_raw)) not in _READY_KINDS:
        problems.add(
            f"{where}.ready",
            "expected exactly one of { log = \"MTD-READY\" }, { liveliness = \"alive/<role>/<id>\" }, "
            f"{{ none = true }}; got {ready_raw!r}",
        )
    else:
        ready_kind, ready_target = next(iter(ready_raw.items()))
        if ready_kind == "none":
            if ready_target is not True:
                problems.add(f"{where}.ready.none", f"expected true, got {ready_target!r}")
            ready_target = ""
        elif not isinstance(ready_target, str) or not ready_target.strip():
            problems.add(f"{where}.ready.{ready_kind}", f"expected a non-empty string, got {ready_target!r}")
            ready_target = READY_MARKER
        elif ready_kind == "liveliness" and (ready_target.startswith("/") or ready_target.startswith("mtd/")):
            problems.add(
                f"{where}.ready.liveliness",
                f"the key is relative to mtd/{deployment}/ (write 'alive/<role>/<id>'), got {ready_target!r}",
            )

    restart_mode = table.get("restart", "no")
    if restart_mode not in _RESTART_MODES:
        problems.add(f"{where}.restart", f"expected one of {', '.join(repr(m) for m in _RESTART_MODES)}, got {restart_mode!r}")
        restart_mode = "no"
    max_restarts = table.get("max_restarts", DEFAULT_MAX_RESTARTS)
    if not _is_int(max_restarts) or max_restarts < 0:
        problems.add(f"{where}.max_restarts", f"expected an integer >= 0, got {max_restarts!r}")
        max_restarts = DEFAULT_MAX_RESTARTS
    backoff_s = table.get("backoff_s", DEFAULT_BACKOFF_S)
    if not _is_number(backoff_s) or backoff_s < 0:
        problems.add(f"{where}.backoff_s", f"expected a number of seconds >= 0, got {backoff_s!r}")
        backoff_s = DEFAULT_BACKOFF_S
    policy = RestartPolicy(mode=restart_mode, max_restarts=max_restarts, backoff_s=float(backoff_s))

    ready_timeout_s = table.get("ready_timeout_s", DEFAULT_READY_TIMEOUT_S)
    if not _is_number(ready_timeout_s) or ready_timeout_s <= 0:
        problems.add(f"{where}.ready_timeout_s", f"expected a number of seconds > 0, got {ready_timeout_s!r}")
        ready_timeout_s = DEFAULT_READY_TIMEOUT_S

    host = table.get("host", LOCAL_HOST)
    if not isinstance(host, str) or not host:
        problems.add(f"{where}.host", f"expected a host label string, got {host!r}")
        host = LOCAL_HOST

    cwd_raw = table.get("cwd", "")
    if not isinstance(cwd_raw, str):
        problems.add(f"{where}.cwd", f"expected a path string, got {cwd_raw!r}")
        cwd_raw = ""
    service_env = _env_table(table.get("env", {}), f"{where}.env", problems)

    if len(problems.items) > before:
        return None

    instances = []
    for replica in range(replicas):
        inst_name = svc if replicas == 1 else f"{svc}.{replica}"
        values: dict[str, object] = {
            "python": python,
            "replica": replica,
            "deployment": deployment,
            "run_dir": str(run_dir),
            "name": inst_name,
            "service": svc,
            "router": router,
            "workdir": str(workdir),
        }
        argv = tuple(_substitute(a, values, f"{where}.command[{i}]", problems) for i, a in enumerate(command))
        env = {"PYTHONUNBUFFERED": "1"}
        for key, value in {**global_env, **service_env}.items():
            env[key] = _substitute(value, values, f"{where}.env.{key}", problems)
        env.update({"MTD_DEPLOYMENT": deployment, "MTD_INSTANCE": inst_name, "MTD_RUN_DIR": str(run_dir)})
        target = _substitute(ready_target, values, f"{where}.ready.{ready_kind}", problems)
        key = ""
        if ready_kind == "liveliness":
            key = f"mtd/{deployment}/{target.strip('/')}"
            problem = _keyexpr_problem(key)
            if problem:
                problems.add(f"{where}.ready.liveliness", f"invalid key expression {key!r}: {problem}")
        cwd = (workdir / _substitute(cwd_raw, values, f"{where}.cwd", problems)).resolve() if cwd_raw else workdir
        instances.append(
            InstanceSpec(
                name=inst_name,
                service=svc,
                replica=replica,
                argv=argv,
                env=env,
                ready=ReadyCheck(kind=ready_kind, target=target, key=key),
                restart=policy,
                ready_timeout_s=float(ready_timeout_s),
                host=host,
                cwd=cwd,
                depends_on=depends_on,
            )
        )
        if len(problems.items) > before:
            return None  # one report per field, not one per replica
    return ServiceSpec(name=svc, replicas=replicas, depends_on=depends_on, host=host, instances=tuple(instances))


def _keyexpr_problem(key: str) -> str | None:
    chunks = key.split("/")
    if any(chunk == "" for chunk in chunks):
        return "empty chunks (//, or a leading or trailing /) are not allowed"
    for chunk in chunks:
        if any(c in chunk for c in "#? \t\n"):
            return f"chunk {chunk!r} has a forbidden character (#, ? or whitespace)"
        if "*" in chunk and chunk not in ("*", "**") and not re.fullmatch(r"(?:[^*$]|\$\*)*", chunk):
            return f"chunk {chunk!r}: '*' must be a whole chunk ('*' or '**') or '$*' inside a chunk"
    return None


def load_spec(
    path: str | Path,
    *,
    run_dir: str | Path | None = None,
    overrides: Mapping[str, Any] | None = None,
    python: str | None = None,
) -> DeploySpec:
    """Read, merge ``overrides`` into, and validate a deploy file (see ``parse_spec``)."""
    path = Path(path)
    try:
        with path.open("rb") as handle:
            data = tomllib.load(handle)
    except FileNotFoundError:
        raise DeployFileError(str(path), ["file not found"]) from None
    except tomllib.TOMLDecodeError as exc:
        raise DeployFileError(str(path), [f"not valid TOML: {exc}"]) from None
    if overrides:
        data = _deep_merge(data, overrides)
    return parse_spec(data, source=str(path), base_dir=path.resolve().parent, run_dir=run_dir, python=python)


# ==================================================================================================
# Processes, seen through /proc
# ==================================================================================================


class _Stat(NamedTuple):
    state: str
    pgrp: int
    start_ticks: int


def _stat(pid: int) -> _Stat | None:
    try:
        with open(f"/proc/{pid}/stat", "rb") as handle:
            raw = handle.read().decode("ascii", "replace")
    except (FileNotFoundError, ProcessLookupError, PermissionError):
        return None
    fields = raw[raw.rfind(")") + 2:].split()  # fields[0] is field 3 (state); comm may hold spaces
    try:
        return _Stat(state=fields[0], pgrp=int(fields[2]), start_ticks=int(fields[19]))
    except (IndexError, ValueError):
        return None


def _is_running(pid: int | None, start_ticks: int | None = None) -> bool:
    """True if ``pid`` exists, is not a zombie and (when given) started at ``start_ticks``."""
    if pid is None:
        return False
    stat = _stat(pid)
    if stat is None or stat.state == "Z":
        return False
    return start_ticks is None or stat.start_ticks == start_ticks


def _live_groups() -> dict[int, list[int]]:
    """Process group id -> pids of its members that are not zombies (one scan of /proc)."""
    groups: dict[int, list[int]] = {}
    for entry in os.scandir("/proc"):
        if entry.name.isdigit():
            stat = _stat(int(entry.name))
            if stat is not None and stat.state != "Z":
                groups.setdefault(stat.pgrp, []).append(int(entry.name))
    return groups


def _killpg(pgid: int, sig: int) -> bool:
    try:
        os.killpg(pgid, sig)
        return True
    except ProcessLookupError:
        return False


# ==================================================================================================
# Readiness probe: one Zenoh client session to the deployment's router
# ==================================================================================================


class _LivelinessProbe:
    """Lazily opened client session used only for ``liveliness().get``; ``close()`` closes it."""

    def __init__(self, router: str) -> None:
        self.router = router
        self._session: Any = None
        self.last_error = ""

    def _open(self, deadline: float) -> Any:
        if self._session is None:
            import zenoh  # imported here: validating a deploy file needs no Zenoh

            from services.common import zenoh_config

            timeout_ms = int(min(1000.0, max(0.1, deadline - time.monotonic())) * 1000)
            config = zenoh_config(
                mode="client", connect=[self.router], lease_ms=None, extra={"connect/timeout_ms": timeout_ms}
            )
            try:
                self._session = zenoh.open(config)
            except zenoh.ZError as exc:
                self.last_error = str(exc).split(" at /")[0]
                return None
        return self._session

    def exists(self, key: str, deadline: float) -> bool | None:
        """Whether a token matching ``key`` exists; ``None`` if the router could not be reached."""
        session = self._open(deadline)
        if session is None:
            return None
        replies = session.liveliness().get(key, timeout=max(0.05, min(1.0, deadline - time.monotonic())))
        return any(reply.ok is not None for reply in replies)

    def close(self) -> None:
        if self._session is not None:
            session, self._session = self._session, None
            session.close()


# ==================================================================================================
# Runtime state
# ==================================================================================================


class LaunchEvent(NamedTuple):
    """Something the launcher did or saw: ``time`` is wall-clock (``time.time()``) seconds.

    ``kind``: spawn, ready, exit, signal, restart, remote, skip.
    """

    time: float
    instance: str
    kind: str
    pid: int | None
    detail: str = ""


class PsRow(NamedTuple):
    """One line of ``ps``. ``status``: alive, stopped, exited(<rc>) (negative rc: killed by that
    signal; ``?``: not our child), down (never started or taken down), remote(<host>)."""

    instance: str
    pid: int | None
    status: str
    restarts: int
    uptime: float | None


@dataclasses.dataclass
class _Record:
    pid: int | None = None
    start_ticks: int | None = None
    started_at: float | None = None
    ready_at: float | None = None
    exited_at: float | None = None
    returncode: int | None = None
    restarts: int = 0
    auto_restarts: int = 0
    supervised: bool = False  # restart policy applies (False after down, or for a foreign record)
    log_offset: int = 0
    scan_pos: int = 0
    popen: subprocess.Popen[bytes] | None = dataclasses.field(default=None, repr=False)

    _SAVED = ("pid", "start_ticks", "started_at", "ready_at", "exited_at", "returncode", "restarts",
              "auto_restarts", "log_offset")

    def to_json(self) -> dict[str, Any]:
        return {key: getattr(self, key) for key in self._SAVED}

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> _Record:
        return cls(**{key: data[key] for key in cls._SAVED if key in data})


def _atomic_write_json(path: Path, data: Any) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(data, indent=1, sort_keys=True))
    os.replace(tmp, path)


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def _tail(path: Path, lines: int = TAIL_LINES) -> str:
    try:
        with path.open("rb") as handle:
            handle.seek(0, os.SEEK_END)
            size = handle.tell()
            handle.seek(max(0, size - 64 * 1024))
            data = handle.read()
    except FileNotFoundError:
        return ""
    return "\n".join(data.decode("utf-8", "replace").splitlines()[-lines:])


def _now_iso() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime()) + f".{int(time.time() * 1000) % 1000:03d}Z"


# ==================================================================================================
# Deployment
# ==================================================================================================


class Deployment:
    """Start, watch and stop the instances of one deploy file on this host.

    Only instances whose ``host`` equals ``local_host`` are launched; the others are left to the
    launchers of their hosts (a dependency on one with a liveliness check is still waited for, through
    the router). Public methods take an instance name (``"sensor.3"``, or ``"router"`` for a service
    with one replica).

    The object is the parent of what it starts, so it alone sees their exit codes; everything else
    is also written to ``<run_dir>/state.json`` after each change, which lets another process work on
    the same deployment. If a detached supervisor (``up -d``) runs the deployment, ``start``,
    ``restart`` and ``down`` called from another process are handed to it, since it must stay the
    parent of the processes it supervises.
    """

    def __init__(self, spec: DeploySpec, *, local_host: str = LOCAL_HOST) -> None:
        self.spec = spec
        self.local_host = local_host
        self.run_dir = spec.run_dir
        self.state_path = self.run_dir / "state.json"
        self.events: list[LaunchEvent] = []
        self._records: dict[str, _Record] = {}
        self._probe: _LivelinessProbe | None = None
        self._probe_depth = 0
        self._supervisor: tuple[int, int | None] | None = None  # (pid, start ticks) of the supervisor
        self._is_supervisor = False
        self._phase = "down"
        self._token = ""
        self._error = ""
        self._cancel: Callable[[], bool] = lambda: False
        self._load_state()

    # ---- construction ------------------------------------------------------------------------

    @classmethod
    def from_file(
        cls,
        path: str | Path,
        *,
        run_dir: str | Path | None = None,
        overrides: Mapping[str, Any] | None = None,
        local_host: str = LOCAL_HOST,
    ) -> Deployment:
        """Load and validate a deploy file (``DeployFileError`` if invalid). ``overrides`` is merged
        into the file first: ``{"deployment": {"router": "tcp/127.0.0.1:7500"}}`` or
        ``{"services.sensor.replicas": 3}``."""
        return cls(load_spec(path, run_dir=run_dir, overrides=overrides), local_host=local_host)

    def __enter__(self) -> Deployment:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.down()

    # ---- names -------------------------------------------------------------------------------

    @property
    def name(self) -> str:
        return self.spec.name

    def instance_names(self) -> list[str]:
        """Instances of the file in start order, then leftovers of a previous run found in the state."""
        names = [inst.name for inst in self.spec.instances()]
        return names + [name for name in self._records if name not in names]

    def resolve(self, name: str) -> list[str]:
        """Instance names for an instance or a service name."""
        names = self.instance_names()
        if name in names:
            return [name]
        if name in self.spec.services:
            return [inst.name for inst in self.spec.services[name].instances]
        raise DeployError(f"unknown instance or service {name!r} (instances: {', '.join(names)})")

    def _one(self, name: str) -> str:
        names = self.resolve(name)
        if len(names) != 1:
            raise DeployError(f"service {name!r} has {len(names)} instances ({', '.join(names)}); name one")
        return names[0]

    def _spec_of(self, name: str) -> InstanceSpec | None:
        try:
            return self.spec.instance(name)
        except KeyError:
            return None

    def log_path(self, instance: str) -> Path:
        return self.run_dir / f"{instance}.log"

    def pid_path(self, instance: str) -> Path:
        return self.run_dir / f"{instance}.pid"

    def pid(self, instance: str) -> int | None:
        """Pid (= process group id) of the instance's current or last process."""
        rec = self._records.get(self._one(instance))
        return rec.pid if rec else None

    # ---- state file --------------------------------------------------------------------------

    def _load_state(self) -> None:
        data = _read_json(self.state_path)
        if not isinstance(data, dict) or data.get("format") != STATE_FORMAT:
            return
        for name, item in data.get("instances", {}).items():
            if isinstance(item, dict):
                self._records[name] = _Record.from_json(item)
        sup = data.get("supervisor")
        if isinstance(sup, dict) and _is_running(sup.get("pid"), sup.get("start_ticks")):
            self._supervisor = (sup["pid"], sup.get("start_ticks"))
        self._phase = data.get("phase", "down")
        self._token = data.get("token", "")
        self._error = data.get("error", "")

    def reload_state(self) -> None:
        """Re-read ``state.json`` (for a process that does not own the deployment)."""
        if not self._is_supervisor:
            self._records = {n: r for n, r in self._records.items() if r.popen is not None}
            self._supervisor = None
            owned = dict(self._records)
            self._load_state()
            self._records.update(owned)

    def _owns_state(self) -> bool:
        """This object writes ``state.json`` only while it is the supervisor or the parent of some
        instance: a read-only ``ps`` from another shell must not overwrite the owner's newer state."""
        return self._is_supervisor or any(rec.popen is not None for rec in self._records.values())

    def _write_state(self, *, force: bool = False) -> None:
        if not force and not self._owns_state():
            return
        self.run_dir.mkdir(parents=True, exist_ok=True)
        sup = None
        if self._supervisor is not None:
            sup = {"pid": self._supervisor[0], "start_ticks": self._supervisor[1]}
        me = _stat(os.getpid())
        _atomic_write_json(
            self.state_path,
            {
                "format": STATE_FORMAT,
                "deployment": self.spec.name,
                "source": self.spec.source,
                "router": self.spec.router,
                "phase": self._phase,
                "token": self._token,
                "error": self._error,
                "updated_at": time.time(),
                "launcher": {"pid": os.getpid(), "start_ticks": me.start_ticks if me else None},
                "supervisor": sup,
                "instances": {name: rec.to_json() for name, rec in self._records.items()},
            },
        )

    def become_supervisor(self, token: str = "") -> None:
        """Record this process as the deployment's supervisor (``up`` in the foreground, or ``supervise``)."""
        if self._supervisor is not None and self._supervisor[0] != os.getpid():
            raise DeployError(
                f"deployment {self.name!r} is already supervised by pid {self._supervisor[0]}; "
                f"run `python -m deploy down {self.spec.source}` first"
            )
        me = _stat(os.getpid())
        self._supervisor = (os.getpid(), me.start_ticks if me else None)
        self._is_supervisor = True
        self._token = token
        self._phase = "starting"
        self._write_state()

    @property
    def supervisor_pid(self) -> int | None:
        """Pid of a supervisor process (``up -d``/foreground ``up``) that is running, if any."""
        if self._supervisor is not None and _is_running(*self._supervisor):
            return self._supervisor[0]
        return None

    def _remote_supervisor(self) -> int | None:
        pid = self.supervisor_pid
        return pid if pid is not None and pid != os.getpid() else None

    def _event(self, instance: str, kind: str, pid: int | None, detail: str = "") -> LaunchEvent:
        event = LaunchEvent(time.time(), instance, kind, pid, detail)
        self.events.append(event)
        logger.info("%s %s pid=%s %s", instance, kind, pid if pid is not None else "-", detail)
        return event

    def _note_in_log(self, instance: str, text: str) -> None:
        with self.log_path(instance).open("ab") as handle:
            handle.write(f"=== mtd-deploy {_now_iso()} {instance}: {text}\n".encode())

    # ---- liveliness probe --------------------------------------------------------------------

    @contextlib.contextmanager
    def _probing(self) -> Iterator[None]:
        """Scope of a probe session: opened on first use, closed when the outermost scope ends."""
        self._probe_depth += 1
        try:
            yield
        finally:
            self._probe_depth -= 1
            if self._probe_depth == 0 and self._probe is not None:
                self._probe.close()
                self._probe = None

    def _liveliness(self, key: str, deadline: float) -> bool | None:
        if self._probe is None:
            self._probe = _LivelinessProbe(self.spec.router)
        return self._probe.exists(key, deadline)

    # ---- process primitives ------------------------------------------------------------------

    def _running(self, name: str) -> bool:
        """The instance's process is running (alive or stopped); records its exit otherwise."""
        rec = self._records.get(name)
        if rec is None or rec.pid is None or rec.exited_at is not None:
            return False
        if rec.popen is not None:
            returncode = rec.popen.poll()
            if returncode is None:
                return True
            self._record_exit(name, returncode)
            return False
        if _is_running(rec.pid, rec.start_ticks):
            return True
        self._record_exit(name, rec.returncode)  # not our child: the code is unknown unless recorded
        return False

    def _record_exit(self, name: str, returncode: int | None) -> None:
        rec = self._records[name]
        rec.exited_at = time.time()
        rec.returncode = returncode
        detail = f"code {returncode}" if returncode is not None else "code unknown (not our child)"
        if returncode is not None and returncode < 0:
            with contextlib.suppress(ValueError):
                detail += f" ({signal.Signals(-returncode).name})"
        self._event(name, "exit", rec.pid, detail)
        with contextlib.suppress(OSError):
            self._note_in_log(name, f"pid {rec.pid} exited with {detail}")
        with contextlib.suppress(FileNotFoundError):
            self.pid_path(name).unlink()
        self._write_state()

    def _spawn(self, inst: InstanceSpec) -> int:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        rec = self._records.get(inst.name)
        if rec is None or rec.popen is None:  # first start by this launcher: forget older runs
            rec = self._records[inst.name] = _Record()
        is_restart = rec.pid is not None
        env = {**os.environ, **inst.env}
        log_path = self.log_path(inst.name)
        with log_path.open("ab") as log:
            attempt = f" (restart {rec.restarts + 1})" if is_restart else ""
            log.write(f"=== mtd-deploy {_now_iso()} {inst.name}: start{attempt}: {shlex.join(inst.argv)}\n".encode())
            log.flush()
            offset = log.tell()
            try:
                popen = subprocess.Popen(
                    inst.argv,
                    stdin=subprocess.DEVNULL,
                    stdout=log,
                    stderr=subprocess.STDOUT,
                    cwd=inst.cwd,
                    env=env,
                    start_new_session=True,
                    close_fds=True,
                )
            except OSError as exc:
                log.write(f"=== mtd-deploy: cannot start: {exc}\n".encode())
                raise DeployError(f"instance {inst.name!r}: cannot start {inst.argv[0]!r}: {exc}") from exc
        stat = _stat(popen.pid)
        if is_restart:
            rec.restarts += 1
        rec.pid = popen.pid
        rec.popen = popen
        rec.start_ticks = stat.start_ticks if stat else None
        rec.started_at = time.time()
        rec.ready_at = rec.exited_at = rec.returncode = None
        rec.log_offset = rec.scan_pos = offset
        rec.supervised = True
        self.pid_path(inst.name).write_text(f"{popen.pid}\n")
        self._event(inst.name, "restart" if is_restart else "spawn", popen.pid, shlex.join(inst.argv))
        self._write_state()
        return popen.pid

    def _ready_now(self, inst: InstanceSpec, deadline: float) -> bool:
        """One readiness check, no waiting beyond a liveliness round trip."""
        if inst.ready.kind == "none":
            return True
        if inst.ready.kind == "liveliness":
            return bool(self._liveliness(inst.ready.key, deadline))
        rec = self._records[inst.name]
        marker = inst.ready.target.encode()
        try:
            with self.log_path(inst.name).open("rb") as handle:
                handle.seek(rec.scan_pos)
                chunk = handle.read()
        except FileNotFoundError:
            return False
        if marker in chunk:
            return True
        rec.scan_pos = max(rec.log_offset, rec.scan_pos + len(chunk) - len(marker) + 1)
        return False

    def _mark_ready(self, name: str, pid: int | None) -> float:
        rec = self._records.setdefault(name, _Record())
        rec.ready_at = time.time()
        self._event(name, "ready", pid)
        self._write_state()
        return rec.ready_at

    def _not_ready(self, name: str, reason: str) -> NotReadyError:
        path = self.log_path(name)
        return NotReadyError(name, reason, _tail(path), path if path.exists() else None)

    def _await_ready(self, inst: InstanceSpec, deadline: float) -> float:
        """Wait until ``inst`` passes its check; ``NotReadyError`` if it exits or ``deadline`` passes."""
        name = inst.name
        remote = inst.host != self.local_host
        while True:
            if self._cancel():
                raise DeployError(f"cancelled while waiting for {name!r} to be ready")
            running = remote or self._running(name)  # sampled before the check: a marker printed
            if self._ready_now(inst, deadline):      # just before a quick exit still counts
                return self._mark_ready(name, None if remote else self._records[name].pid)
            if not running:
                rec = self._records[name]
                code = rec.returncode if rec.returncode is not None else "unknown"
                raise self._not_ready(name, f"exited with code {code} before it was ready ({inst.ready.describe()})")
            if time.monotonic() >= deadline:
                reason = f"was not ready within {inst.ready_timeout_s:g} s ({inst.ready.describe()})"
                if inst.ready.kind == "liveliness" and self._probe is not None and self._probe.last_error:
                    reason += f"; router {self.spec.router} unreachable: {self._probe.last_error}"
                if remote:
                    raise NotReadyError(name, reason + f"; it runs on host {inst.host!r}, started by its launcher")
                raise self._not_ready(name, reason)
            time.sleep(_POLL_S)

    def _settle_stale_token(self, inst: InstanceSpec) -> None:
        """Before restarting: wait (up to 3 s) until the previous process's token is gone, so the
        new one is not declared ready on a stale token. Only for literal keys (no wildcards)."""
        if inst.ready.kind != "liveliness" or "*" in inst.ready.key:
            return
        deadline = time.monotonic() + 3.0
        while self._liveliness(inst.ready.key, min(deadline, time.monotonic() + 0.3)):
            if time.monotonic() >= deadline:
                logger.warning("%s: token %s still present before restart", inst.name, inst.ready.key)
                return
            time.sleep(_POLL_S)

    def _stop_group(self, names: Sequence[str], timeout: float) -> None:
        """SIGTERM (+SIGCONT, for stopped ones) each group, wait up to ``timeout``, SIGKILL the rest;
        return when no member of any of these groups is left."""
        groups = _live_groups()
        targets: list[str] = []
        for name in names:
            rec = self._records.get(name)
            if rec is None or rec.pid is None:
                continue
            leader = _stat(rec.pid)
            if leader is not None and leader.state != "Z" and rec.start_ticks not in (None, leader.start_ticks):
                logger.warning("%s: pid %d was reused by another process; not signalling it", name, rec.pid)
                continue
            if rec.pid in groups or self._running(name):
                targets.append(name)
        for name in targets:
            pid = self._records[name].pid
            assert pid is not None
            _killpg(pid, signal.SIGTERM)
            _killpg(pid, signal.SIGCONT)  # a stopped process handles SIGTERM only once continued
            self._event(name, "signal", pid, "SIGTERM (down)")
        deadline = time.monotonic() + timeout
        killed = False
        while targets:
            for name in targets:
                self._running(name)  # reaps our children
            groups = _live_groups()
            targets = [n for n in targets if self._records[n].pid in groups or self._running(n)]
            if not targets:
                break
            if time.monotonic() >= deadline:
                if killed:
                    raise DeployError(
                        "processes survived SIGKILL: "
                        + ", ".join(f"{n} (group {self._records[n].pid})" for n in targets)
                    )
                for name in targets:
                    pid = self._records[name].pid
                    assert pid is not None
                    _killpg(pid, signal.SIGKILL)
                    self._event(name, "signal", pid, f"SIGKILL (still running {timeout:g} s after SIGTERM)")
                killed = True
                deadline = time.monotonic() + 5.0
            time.sleep(_POLL_S)

    # ---- public API --------------------------------------------------------------------------

    def up(self, services: Sequence[str] | None = None, *, timeout: float | None = None) -> list[str]:
        """Start the named services (default all) and their dependencies, in dependency order.

        Each dependency level is spawned, then waited for until ready, before the next level is
        spawned. Instances that are already running are kept. Returns the instances started.
        ``timeout`` caps the whole call; each instance also has its ``ready_timeout_s``.
        On any failure, what this call started is taken down and ``DeployError`` (``NotReadyError``
        with the instance's last log lines) is raised.
        """
        if self._remote_supervisor() is not None:
            raise DeployError(
                f"deployment {self.name!r} is already up under supervisor pid {self._remote_supervisor()}; "
                f"run `python -m deploy down {self.spec.source}` first"
            )
        for name, rec in self._records.items():
            if rec.popen is None and rec.pid is not None and self._running(name):
                raise DeployError(
                    f"instance {name!r} is already running (pid {rec.pid}), started by another launcher; "
                    f"run `python -m deploy down {self.spec.source}` first"
                )
        wanted = self.spec.closure(services)
        overall = time.monotonic() + timeout if timeout is not None else None
        started: list[str] = []
        self.run_dir.mkdir(parents=True, exist_ok=True)
        if self._phase in ("down", "failed", "exited"):
            self._phase = "starting"
        self._write_state(force=True)
        try:
            with self._probing():
                for level in self.spec.levels:
                    batch = [i for svc in level if svc in wanted for i in self.spec.services[svc].instances]
                    waits: list[tuple[InstanceSpec, float]] = []
                    for inst in batch:
                        budget = time.monotonic() + inst.ready_timeout_s
                        deadline = min(budget, overall) if overall is not None else budget
                        if inst.host != self.local_host:
                            if inst.ready.kind == "liveliness":
                                self._event(inst.name, "remote", None, f"host {inst.host}: waiting for {inst.ready.key}")
                                waits.append((inst, deadline))
                            else:
                                self._event(inst.name, "skip", None, f"host {inst.host}: started by its launcher")
                            continue
                        if self._running(inst.name):
                            continue
                        self._spawn(inst)
                        started.append(inst.name)
                        waits.append((inst, deadline))
                    for inst, deadline in waits:
                        self._await_ready(inst, deadline)
            self._phase = "up"
            self._write_state()
        except BaseException:
            with contextlib.suppress(DeployError):
                self._take_down(started, timeout=5.0)
            raise
        return started

    def wait_ready(self, instance: str, timeout: float | None = None) -> float:
        """Wait until the instance passes its readiness check; return the wall time it was seen ready."""
        name = self._one(instance)
        inst = self._spec_of(name)
        if inst is None:
            raise DeployError(f"instance {name!r} is not in the deploy file any more")
        deadline = time.monotonic() + (timeout if timeout is not None else inst.ready_timeout_s)
        with self._probing():
            return self._await_ready(inst, deadline)

    def start(self, instance: str, *, wait: bool = True, timeout: float | None = None) -> int:
        """Start an instance that is not running (its dependencies are not checked); return its pid.
        With ``wait``, wait for readiness (``NotReadyError`` if it does not come up)."""
        name = self._one(instance)
        if self._remote_supervisor() is not None:
            return int(self._request("start", name, timeout)["pid"])
        inst = self._spec_of(name)
        if inst is None:
            raise DeployError(f"instance {name!r} is not in the deploy file any more")
        if inst.host != self.local_host:
            raise DeployError(f"instance {name!r} runs on host {inst.host!r}; start it with that host's launcher")
        if self._running(name):
            raise DeployError(f"instance {name!r} is already running (pid {self._records[name].pid})")
        with self._probing():
            if self._records.get(name) and self._records[name].pid is not None:
                self._settle_stale_token(inst)
            pid = self._spawn(inst)
            if wait:
                budget = timeout if timeout is not None else inst.ready_timeout_s
                self._await_ready(inst, time.monotonic() + budget)
        return pid

    def restart(self, instance: str, *, timeout: float | None = None, stop_timeout: float = 10.0) -> int:
        """Stop the instance (SIGTERM, SIGKILL after ``stop_timeout``) if running, start it again and
        wait until it is ready; return the new pid."""
        name = self._one(instance)
        if self._remote_supervisor() is not None:
            return int(self._request("restart", name, timeout, stop_timeout=stop_timeout)["pid"])
        rec = self._records.get(name)
        if rec is not None:
            rec.supervised = False
            self._stop_group([name], stop_timeout)
        return self.start(name, wait=True, timeout=timeout)

    def kill(self, instance: str, sig: int = signal.SIGKILL, *, wait: bool = False) -> int:
        """Send ``sig`` to the instance's process group (a fault: the restart policy then applies as
        to a crash); with ``wait``, return only once the process has exited. Returns the pid."""
        name = self._one(instance)
        pid = self._require_running(name)
        _killpg(pid, sig)
        self._event(name, "signal", pid, signal.Signals(sig).name)
        if wait:
            deadline = time.monotonic() + 10.0
            while self._running(name):
                if time.monotonic() >= deadline:
                    raise DeployError(f"instance {name!r} (pid {pid}) still running 10 s after {signal.Signals(sig).name}")
                time.sleep(_POLL_S)
        return pid

    def stop(self, instance: str) -> int:
        """Freeze the instance's process group with SIGSTOP (a hang); returns once it is stopped."""
        return self._freeze(instance, signal.SIGSTOP, stopped=True)

    def cont(self, instance: str) -> int:
        """Resume a stopped instance with SIGCONT; returns once it runs again."""
        return self._freeze(instance, signal.SIGCONT, stopped=False)

    def _freeze(self, instance: str, sig: int, *, stopped: bool) -> int:
        name = self._one(instance)
        pid = self._require_running(name)
        _killpg(pid, sig)
        self._event(name, "signal", pid, signal.Signals(sig).name)
        deadline = time.monotonic() + 5.0
        while True:
            stat = _stat(pid)
            if stat is None or stat.state == "Z" or (stat.state in "Tt") == stopped:
                return pid
            if time.monotonic() >= deadline:
                raise DeployError(f"instance {name!r} (pid {pid}) did not {'stop' if stopped else 'continue'}")
            time.sleep(0.005)

    def _require_running(self, name: str) -> int:
        if not self._running(name):
            rec = self._records.get(name)
            state = "never started" if rec is None or rec.pid is None else f"exited with code {rec.returncode}"
            raise DeployError(f"instance {name!r} is not running ({state})")
        pid = self._records[name].pid
        assert pid is not None
        return pid

    def supervise_once(self) -> list[LaunchEvent]:
        """One monitoring step: record exits, restart exited instances whose policy says so (after
        their backoff), and note instances that became ready. Returns the restart events. Does not
        block on readiness: a restarted instance is marked ready by a later step or ``wait_ready``."""
        actions: list[LaunchEvent] = []
        with self._probing():
            for inst in self.spec.instances():
                rec = self._records.get(inst.name)
                if rec is None or rec.pid is None or not rec.supervised or inst.host != self.local_host:
                    continue
                if self._running(inst.name):
                    if rec.ready_at is None and self._ready_now(inst, time.monotonic() + 0.2):
                        self._mark_ready(inst.name, rec.pid)
                    continue
                if rec.popen is None:
                    continue  # not our child: whoever started it supervises it
                if not inst.restart.should_restart(rec.returncode, rec.auto_restarts):
                    rec.supervised = False
                    if inst.restart.mode != "no":
                        self._event(inst.name, "skip", rec.pid, f"not restarted: {inst.restart.max_restarts} restarts used")
                    continue
                if rec.exited_at is not None and time.time() - rec.exited_at < inst.restart.backoff_s:
                    continue
                self._settle_stale_token(inst)
                rec.auto_restarts += 1
                self._spawn(inst)
                actions.append(self.events[-1])
        return actions

    def down(self, timeout: float = 10.0) -> None:
        """Stop everything, dependents first: per dependency level, SIGTERM (and SIGCONT) each
        instance's process group, wait up to ``timeout`` seconds, then SIGKILL what is left.
        Returns when no process of any of these groups is left (``DeployError`` if one survives
        SIGKILL). Restart policies stop applying. If a detached supervisor runs the deployment, it
        is asked to do this, and killed if it does not answer."""
        sup = self._remote_supervisor()
        if sup is not None:
            budget = timeout * (len(self.spec.levels) + 1) + 10
            try:
                self._request("down", "", timeout=None, stop_timeout=timeout, wait_s=budget)
            except DeployError as exc:
                # Busy in up(): SIGTERM cancels it, and it takes down what it started on its way out.
                logger.warning("supervisor pid %d: %s; sending it SIGTERM", sup, exc)
                with contextlib.suppress(ProcessLookupError):
                    os.kill(sup, signal.SIGTERM)  # the process only: a foreground `up` shares its shell's group
            deadline = time.monotonic() + budget
            while _is_running(sup) and time.monotonic() < deadline:
                time.sleep(_POLL_S)
            if _is_running(sup):
                logger.warning("supervisor pid %d still running; SIGKILL", sup)
                with contextlib.suppress(ProcessLookupError):
                    os.kill(sup, signal.SIGKILL)
            self._supervisor = None
            self.reload_state()
            self._supervisor = None
        self._take_down(self.instance_names(), timeout)
        if self._is_supervisor or self._supervisor is None or not _is_running(*self._supervisor):
            self._supervisor = None
        self._phase = "down"
        self._write_state(force=True)  # whoever took it down now holds the truth
        if self._probe is not None and self._probe_depth == 0:
            self._probe.close()
            self._probe = None

    def _take_down(self, names: Sequence[str], timeout: float) -> None:
        names = list(names)
        for name in names:
            if name in self._records:
                self._records[name].supervised = False
        ordered: list[list[str]] = [[n for n in names if self._spec_of(n) is None]]  # leftovers first
        for level in reversed(self.spec.levels):
            ordered.append([i.name for svc in level for i in self.spec.services[svc].instances if i.name in names])
        for batch in ordered:
            if batch:
                self._stop_group(batch, timeout)
        for name in names:
            self._running(name)
            with contextlib.suppress(FileNotFoundError):
                self.pid_path(name).unlink()
        self._write_state()

    def close(self) -> None:
        """Close the probe session, if open. Leaves processes running (see ``down``)."""
        if self._probe is not None:
            self._probe.close()
            self._probe = None

    def ps(self) -> list[PsRow]:
        """Status of every instance, in start order."""
        rows = []
        now = time.time()
        for name in self.instance_names():
            inst = self._spec_of(name)
            rec = self._records.get(name)
            restarts = rec.restarts if rec else 0
            if inst is not None and inst.host != self.local_host:
                rows.append(PsRow(name, None, f"remote({inst.host})", 0, None))
                continue
            if rec is None or rec.pid is None:
                rows.append(PsRow(name, None, "down", restarts, None))
                continue
            if self._running(name):
                stat = _stat(rec.pid)
                status = "stopped" if stat is not None and stat.state in "Tt" else "alive"
                uptime = now - rec.started_at if rec.started_at is not None else None
                rows.append(PsRow(name, rec.pid, status, restarts, uptime))
            else:
                code = "?" if rec.returncode is None else str(rec.returncode)
                rows.append(PsRow(name, rec.pid, f"exited({code})", restarts, None))
        return rows

    def logs(self, instance: str | None = None, *, tail: int | None = None) -> str:
        """Log text of one instance, or of several (a service, or all if ``None``) with each line
        prefixed by ``<instance> | ``. ``tail``: only the last lines of each."""
        names = self.instance_names() if instance is None else self.resolve(instance)
        parts = []
        for name in names:
            path = self.log_path(name)
            try:
                text = path.read_text(errors="replace")
            except FileNotFoundError:
                continue
            lines = text.splitlines()
            if tail is not None:
                lines = lines[-tail:]
            if len(names) == 1:
                parts.append("\n".join(lines))
            else:
                width = max(len(n) for n in names)
                parts.append("\n".join(f"{name:<{width}} | {line}" for line in lines))
        return "\n".join(p for p in parts if p) + ("\n" if any(parts) else "")

    # ---- supervisor loop and requests from other processes -----------------------------------

    def supervise(self, stop: Any, *, interval: float = 0.1, exit_when_idle: bool = True) -> str:
        """Loop ``supervise_once`` and serve requests from other processes until ``stop.is_set()``,
        a ``down`` request was served, or (``exit_when_idle``) no instance runs or will restart.
        Returns why it ended: "stop", "down" or "idle"."""
        self._phase = "up"
        self._write_state()
        with self._probing():
            while True:
                if self._serve_requests():
                    return "down"
                self.supervise_once()
                if stop.is_set():
                    return "stop"
                if exit_when_idle and not any(
                    self._running(n) or (self._records[n].supervised and self._records[n].popen is not None)
                    for n in self._records
                ):
                    self._phase = "exited"
                    self._write_state()
                    return "idle"
                stop.wait(interval)

    @property
    def _requests_dir(self) -> Path:
        return self.run_dir / "requests"

    def _request(
        self, op: str, instance: str, timeout: float | None, *, stop_timeout: float = 10.0, wait_s: float | None = None
    ) -> dict[str, Any]:
        """Ask the supervisor process to run ``op`` and wait for its answer."""
        self._requests_dir.mkdir(parents=True, exist_ok=True)
        request_id = uuid.uuid4().hex
        _atomic_write_json(
            self._requests_dir / f"{request_id}.json",
            {"op": op, "instance": instance, "timeout": timeout, "stop_timeout": stop_timeout},
        )
        reply_path = self._requests_dir / f"{request_id}.reply"
        ack_path = self._requests_dir / f"{request_id}.ack"
        if wait_s is None:
            inst = self._spec_of(instance)
            wait_s = (timeout or (inst.ready_timeout_s if inst else DEFAULT_READY_TIMEOUT_S)) + stop_timeout + 10
        sup = self._supervisor
        ack_deadline = time.monotonic() + 2.0  # the loop polls every 0.1 s; busy in up() otherwise
        while not ack_path.exists() and not reply_path.exists():
            if time.monotonic() >= ack_deadline or sup is None or not _is_running(*sup):
                (self._requests_dir / f"{request_id}.json").unlink(missing_ok=True)
                raise DeployError(f"supervisor of {self.name!r} did not take the {op!r} request (busy or gone)")
            time.sleep(0.02)
        ack_path.unlink(missing_ok=True)
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline:
            reply = _read_json(reply_path)
            if reply is not None:
                reply_path.unlink(missing_ok=True)
                if not reply.get("ok"):
                    raise DeployError(reply.get("error", "supervisor failed"))
                return dict(reply)
            if sup is None or not _is_running(*sup):
                break
            time.sleep(0.05)
        (self._requests_dir / f"{request_id}.json").unlink(missing_ok=True)
        raise DeployError(f"supervisor of {self.name!r} did not answer the {op!r} request")

    def _serve_requests(self) -> bool:
        """Serve pending requests; True if one was ``down`` (then the deployment is down)."""
        if not self._requests_dir.is_dir():
            return False
        for path in sorted(self._requests_dir.glob("*.json"), key=lambda p: p.stat().st_mtime):
            request = _read_json(path)
            path.unlink(missing_ok=True)
            if not isinstance(request, dict):
                continue
            _atomic_write_json(path.with_suffix(".ack"), {})
            reply: dict[str, Any] = {"ok": True}
            try:
                op, instance = request.get("op"), request.get("instance", "")
                if op == "down":
                    self.down(timeout=float(request.get("stop_timeout", 10.0)))
                elif op == "start":
                    reply["pid"] = self.start(instance, timeout=request.get("timeout"))
                elif op == "restart":
                    reply["pid"] = self.restart(
                        instance, timeout=request.get("timeout"), stop_timeout=float(request.get("stop_timeout", 10.0))
                    )
                else:
                    raise DeployError(f"unknown request {op!r}")
            except DeployError as exc:
                reply = {"ok": False, "error": str(exc)}
            _atomic_write_json(path.with_suffix(".reply"), reply)
            if request.get("op") == "down":
                return True
        return False


# ==================================================================================================
# Log following (foreground `up`, `logs -f`)
# ==================================================================================================

_COLORS = ("36", "33", "32", "35", "34", "31", "96", "93", "92", "95", "94", "91")


class _LogFollower:
    """Print new lines of the instances' log files, prefixed with a padded (colored) name."""

    def __init__(self, dep: Deployment, names: Sequence[str], out: IO[str], *, color: bool, from_start: bool) -> None:
        self.dep = dep
        self.names = list(names)
        self.out = out
        self.color = color
        self.width = max((len(n) for n in self.names), default=0)
        self.positions: dict[str, int] = {}
        self.partial: dict[str, bytes] = {}
        for name in self.names:
            path = dep.log_path(name)
            self.positions[name] = 0 if from_start or not path.exists() else path.stat().st_size
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _prefix(self, name: str) -> str:
        label = f"{name:<{self.width}} |"
        if not self.color:
            return label
        code = _COLORS[self.names.index(name) % len(_COLORS)]
        return f"\x1b[{code}m{label}\x1b[0m"

    def poll(self) -> None:
        for name in self.names:
            path = self.dep.log_path(name)
            try:
                size = path.stat().st_size
                if size < self.positions[name]:
                    self.positions[name] = 0  # truncated
                if size == self.positions[name]:
                    continue
                with path.open("rb") as handle:
                    handle.seek(self.positions[name])
                    data = handle.read()
            except FileNotFoundError:
                continue
            self.positions[name] += len(data)
            data = self.partial.pop(name, b"") + data
            *lines, rest = data.split(b"\n")
            if rest:
                self.partial[name] = rest
            for line in lines:
                self.out.write(f"{self._prefix(name)} {line.decode('utf-8', 'replace')}\n")
        self.out.flush()

    def start(self) -> None:
        def loop() -> None:
            while not self._stop.wait(0.1):
                self.poll()

        self._thread = threading.Thread(target=loop, name="log-follower", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self.poll()


# ==================================================================================================
# Command line
# ==================================================================================================


def _format_ps(dep: Deployment) -> str:
    rows = dep.ps()
    width = max([len("INSTANCE")] + [len(r.instance) for r in rows])
    lines = [f"{'INSTANCE':<{width}}  {'PID':>7}  {'STATUS':<14}  {'RESTARTS':>8}  {'UPTIME':>8}"]
    for r in rows:
        uptime = f"{r.uptime:.1f}s" if r.uptime is not None else "-"
        pid = str(r.pid) if r.pid is not None else "-"
        lines.append(f"{r.instance:<{width}}  {pid:>7}  {r.status:<14}  {r.restarts:>8}  {uptime:>8}")
    sup = dep.supervisor_pid
    lines.append(f"supervisor: {'pid ' + str(sup) if sup else 'none'}; state: {dep.state_path}")
    return "\n".join(lines)


def _parse_signal(text: str) -> int:
    name = text.upper()
    if name.isdigit():
        return int(name)
    if not name.startswith("SIG"):
        name = "SIG" + name
    try:
        return int(signal.Signals[name])
    except KeyError:
        raise argparse.ArgumentTypeError(f"unknown signal {text!r}") from None


def _parse_set(text: str) -> tuple[str, Any]:
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise DeployError(f"--set expects KEY=VALUE (e.g. services.sensor.replicas=3), got {text!r}")
    try:
        parsed = tomllib.loads(f"v = {value}")["v"]
    except tomllib.TOMLDecodeError:
        parsed = value  # a bare word is a string
    return key.strip(), parsed


def _load(args: argparse.Namespace) -> Deployment:
    overrides = dict(_parse_set(text) for text in args.set or [])
    if args.router:
        overrides["deployment.router"] = args.router
    return Deployment.from_file(args.file, run_dir=args.run_dir, overrides=overrides or None, local_host=args.host)


def _passthrough(args: argparse.Namespace, dep: Deployment) -> list[str]:
    out = ["--run-dir", str(dep.run_dir), "--host", args.host]
    if args.router:
        out += ["--router", args.router]
    for text in args.set or []:
        out += ["--set", text]
    return out


def _cmd_up(args: argparse.Namespace) -> int:
    dep = _load(args)
    if args.detach:
        return _up_detached(args, dep)
    from services.common import Shutdown

    dep.become_supervisor()  # refuses if another supervisor runs this deployment
    shutdown = Shutdown()
    color = sys.stdout.isatty() and not os.environ.get("NO_COLOR")
    follower = _LogFollower(dep, dep.instance_names(), sys.stdout, color=color, from_start=False)
    try:
        dep._cancel = shutdown.is_set
        follower.start()
        try:
            dep.up(args.services or None, timeout=args.timeout)
        except DeployError as exc:
            follower.stop()
            print(f"deploy: {exc}", file=sys.stderr)
            return 1
        print(f"deploy: {dep.name} is up ({len(dep.ps())} instances); Ctrl-C stops it", file=sys.stderr)
        why = dep.supervise(shutdown)
        print(f"deploy: stopping ({why})", file=sys.stderr)
        failed = [r for r in dep.ps() if r.status.startswith("exited(") and r.status != "exited(0)"]
        return 1 if why == "idle" and failed else 0
    finally:
        dep.down(timeout=args.down_timeout)
        follower.stop()
        shutdown.restore()


def _up_detached(args: argparse.Namespace, dep: Deployment) -> int:
    if dep.supervisor_pid is not None:
        print(f"deploy: {dep.name} is already up (supervisor pid {dep.supervisor_pid}); run down first", file=sys.stderr)
        return 1
    dep.run_dir.mkdir(parents=True, exist_ok=True)
    token = uuid.uuid4().hex
    cmd = [sys.executable, "-m", "deploy", "supervise", str(Path(args.file).resolve()), "--token", token,
           *_passthrough(args, dep), "--down-timeout", str(args.down_timeout)]
    if args.timeout is not None:
        cmd += ["--timeout", str(args.timeout)]
    cmd += list(args.services)
    env = dict(os.environ)
    package_root = str(Path(__file__).resolve().parents[1])
    env["PYTHONPATH"] = os.pathsep.join([package_root, *filter(None, [env.get("PYTHONPATH")])])
    with (dep.run_dir / "supervisor.log").open("ab") as log:
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                                start_new_session=True, env=env)
    budget = args.timeout if args.timeout is not None else sum(i.ready_timeout_s for i in dep.spec.instances())
    deadline = time.monotonic() + budget + 30.0
    state: Any = None
    while time.monotonic() < deadline:
        state = _read_json(dep.state_path)
        if isinstance(state, dict) and state.get("token") == token and state.get("phase") in ("up", "failed", "down"):
            break
        if proc.poll() is not None:
            state = _read_json(dep.state_path)
            break
        time.sleep(0.05)
    else:
        _killpg(proc.pid, signal.SIGTERM)
    ok = isinstance(state, dict) and state.get("token") == token and state.get("phase") == "up"
    if ok:
        dep.reload_state()
        print(_format_ps(dep))
        return 0
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(timeout=30.0)
    if proc.poll() is None:
        _killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    error = state.get("error") if isinstance(state, dict) and state.get("token") == token else ""
    print(f"deploy: up failed: {error or 'supervisor exited'}", file=sys.stderr)
    if not error:
        print(_tail(dep.run_dir / "supervisor.log"), file=sys.stderr)
    return 1


def _cmd_supervise(args: argparse.Namespace) -> int:
    from services.common import Shutdown

    logging.basicConfig(level=logging.INFO, format="%(asctime)s deploy-supervisor: %(message)s", force=True)
    dep = _load(args)
    dep.become_supervisor(args.token)
    shutdown = Shutdown()
    try:
        dep._cancel = shutdown.is_set
        try:
            dep.up(args.services or None, timeout=args.timeout)
        except DeployError as exc:
            dep._phase, dep._error = "failed", str(exc)
            dep._supervisor = None
            dep._write_state()
            logger.error("up failed: %s", exc)
            return 1
        why = dep.supervise(shutdown)
        logger.info("supervisor ends (%s)", why)
        return 0
    finally:
        if dep._phase != "failed":
            dep.down(timeout=args.down_timeout)
        shutdown.restore()


def _cmd_down(args: argparse.Namespace) -> int:
    dep = _load(args)
    dep.down(timeout=args.timeout)
    print(_format_ps(dep))
    return 0


def _cmd_ps(args: argparse.Namespace) -> int:
    dep = _load(args)
    if args.json:
        print(json.dumps([row._asdict() for row in dep.ps()], indent=1))
    else:
        print(_format_ps(dep))
    return 0


def _cmd_logs(args: argparse.Namespace) -> int:
    dep = _load(args)
    names = dep.resolve(args.service) if args.service else dep.instance_names()
    if not args.follow:
        text = dep.logs(args.service, tail=args.tail)
        sys.stdout.write(text)
        return 0
    from services.common import Shutdown

    shutdown = Shutdown()
    follower = _LogFollower(dep, names, sys.stdout, color=sys.stdout.isatty(), from_start=True)
    try:
        while not shutdown.wait(0.1):
            follower.poll()
    finally:
        shutdown.restore()
    return 0


def _cmd_instances(args: argparse.Namespace) -> int:
    dep = _load(args)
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


def _cmd_check(args: argparse.Namespace) -> int:
    dep = _load(args)
    spec = dep.spec
    print(f"deployment {spec.name}: router {spec.router}, run_dir {spec.run_dir}, workdir {spec.workdir}")
    for depth, level in enumerate(spec.levels):
        for svc in level:
            for inst in spec.services[svc].instances:
                where = "" if inst.host == args.host else f" [host {inst.host}: not launched here]"
                print(f"  level {depth}  {inst.name}: {shlex.join(inst.argv)}")
                print(f"           ready: {inst.ready.describe()}, restart: {inst.restart.mode}{where}")
    return 0


def _build_parser() -> tuple[argparse.ArgumentParser, dict[str, argparse.ArgumentParser]]:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("file", metavar="FILE", help="deploy file (TOML)")
    common.add_argument("--run-dir", help="override deployment.run_dir (logs, pids, state.json)")
    common.add_argument("--host", default=LOCAL_HOST, help="placement label of this host: only services with "
                        "this `host` are launched here (default: local)")
    common.add_argument("--router", help="override deployment.router (endpoint used for liveliness readiness)")
    common.add_argument("--set", action="append", metavar="KEY=VALUE",
                        help="override a field, TOML value: --set services.sensor.replicas=3 (repeatable)")

    parser = argparse.ArgumentParser(
        prog="python -m deploy",
        description="Compose-like launcher for MTD deployments: starts services as real processes in "
        "dependency order, waits for readiness (log marker or Zenoh liveliness token), applies restart "
        "policies, and gives fault-injection verbs (kill, stop/cont, restart) on single instances. "
        "State lives in <run_dir>/state.json, so each command can run from a separate shell.",
        epilog="Examples:\n"
        "  python -m deploy up deploy/paper.toml -d        start in the background, print ps\n"
        "  python -m deploy kill deploy/paper.toml sensor.3  crash one instance (SIGKILL)\n"
        "  python -m deploy logs deploy/paper.toml -f fusion\n"
        "  python -m deploy down deploy/paper.toml\n"
        "SERVICE is a service name (all its replicas) or an instance name such as sensor.3.\n"
        "Exit codes: 0 ok, 1 something did not come up or failed, 2 invalid deploy file or usage.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("up", parents=[common], help="start the deployment (foreground, or -d detached)")
    p.add_argument("services", nargs="*", metavar="SERVICE", help="only these services and their dependencies")
    p.add_argument("-d", "--detach", action="store_true",
                   help="start, print ps and return, leaving a supervisor process (own session) that "
                   "applies restart policies until `down`")
    p.add_argument("--timeout", type=float, help="overall limit for coming up, seconds")
    p.add_argument("--down-timeout", type=float, default=10.0, help="SIGTERM-to-SIGKILL delay on the way down")
    p.set_defaults(func=_cmd_up)

    p = sub.add_parser("supervise", parents=[common], help="internal: the detached supervisor started by up -d")
    p.add_argument("services", nargs="*", metavar="SERVICE")
    p.add_argument("--token", default="", help="handshake token written to the state file")
    p.add_argument("--timeout", type=float)
    p.add_argument("--down-timeout", type=float, default=10.0)
    p.set_defaults(func=_cmd_supervise)

    p = sub.add_parser("down", parents=[common], help="stop everything (SIGTERM, then SIGKILL after --timeout)")
    p.add_argument("--timeout", type=float, default=10.0, help="seconds between SIGTERM and SIGKILL, per level")
    p.set_defaults(func=_cmd_down)

    p = sub.add_parser("ps", parents=[common], help="list instances: pid, status, restarts, uptime")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=_cmd_ps)

    p = sub.add_parser("logs", parents=[common], help="print logs (all instances, prefixed, or one SERVICE)")
    p.add_argument("service", nargs="?", metavar="SERVICE")
    p.add_argument("-f", "--follow", action="store_true", help="keep printing new lines until Ctrl-C")
    p.add_argument("-n", "--tail", type=int, help="only the last N lines of each instance")
    p.set_defaults(func=_cmd_logs)

    for name, text in (
        ("kill", "send a signal (default SIGKILL) to an instance's process group"),
        ("stop", "freeze an instance's process group (SIGSTOP)"),
        ("cont", "resume a stopped instance (SIGCONT)"),
        ("start", "start an instance that is not running, wait until ready"),
        ("restart", "stop an instance (SIGTERM, then SIGKILL) and start it again, wait until ready"),
    ):
        p = sub.add_parser(name, parents=[common], help=text)
        p.add_argument("service", metavar="SERVICE")
        if name == "kill":
            p.add_argument("-s", "--signal", type=_parse_signal, default=signal.SIGKILL,
                           help="signal name or number (default: KILL)")
        if name in ("start", "restart"):
            p.add_argument("--timeout", type=float, help="readiness limit, seconds (default: ready_timeout_s)")
        p.set_defaults(func=_cmd_instances)

    p = sub.add_parser("check", parents=[common], help="validate the deploy file and print the launch plan")
    p.set_defaults(func=_cmd_check)
    return parser, dict(sub.choices)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``python -m deploy`` (and ``mtd deploy``); returns the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser, commands = _build_parser()
    if argv and argv[0] in commands:
        # Intermixed: `logs FILE -f SERVICE` and `up FILE -d SERVICE...` put positionals after
        # options, which plain parse_args rejects once it has matched FILE.
        args = commands[argv[0]].parse_intermixed_args(argv[1:])
        args.command = argv[0]
    else:
        args = parser.parse_args(argv)
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.WARNING, format="deploy: %(message)s")
    try:
        return int(args.func(args))
    except DeployFileError as exc:
        print(exc, file=sys.stderr)
        return 2
    except DeployError as exc:
        print(f"deploy: {exc}", file=sys.stderr)
        return 1
