"""The deploy file: frozen specs, parsing and validation (pure: no processes, no network).

``load_spec`` reads a TOML file, merges command-line overrides into it and hands it to ``parse_spec``,
which checks every field, substitutes the placeholders of every replica and reports every problem
at once, each named by its field path (``services.sensor.replicas: ...``). The format is described
in ``docs/deploy.md``.

A file may declare ``[hosts.<name>]`` tables (a deployment across hosts, each with its own Zenoh
router): then every service names its host, and ``{router}`` in a service is its own host's router
(``HostSpec.router``), ``{peers}`` the other routers its host's router connects to, ``{listen}`` that
router's listen endpoints (both comma-separated, the form ``services.router`` takes).
"""

from __future__ import annotations

import dataclasses
import difflib
import re
import sys
import tomllib
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from deploy.launcher import graph
from deploy.launcher.errors import DeployFileError

__all__ = [
    "DEFAULT_BACKOFF_S",
    "DEFAULT_MAX_RESTARTS",
    "DEFAULT_READY_TIMEOUT_S",
    "DEFAULT_ROUTER",
    "LOCAL_HOST",
    "READY_MARKER",
    "DeploySpec",
    "HostSpec",
    "InstanceSpec",
    "ReadyCheck",
    "RestartPolicy",
    "ServiceSpec",
    "deep_merge",
    "load_spec",
    "parse_spec",
]

DEFAULT_ROUTER = "tcp/127.0.0.1:7447"
DEFAULT_READY_TIMEOUT_S = 20.0
DEFAULT_MAX_RESTARTS = 5
DEFAULT_BACKOFF_S = 0.5
READY_MARKER = "MTD-READY"  # same text as services.common.READY_MARKER (not imported: no zenoh needed here)
LOCAL_HOST = "local"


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
class HostSpec:
    """One host of a deployment across hosts (a ``[hosts.<name>]`` table).

    ``router``: the endpoint the host's services and its launcher connect to (the host's own router);
    ``listen``: where that router listens (default: ``router`` only); ``peers``: the routers of other
    hosts it connects to (the router mesh); ``netns``: a network namespace the host's launcher runs
    in (``None``: wherever it is started).
    """

    name: str
    router: str
    listen: tuple[str, ...]
    peers: tuple[str, ...]
    netns: str | None = None


@dataclasses.dataclass(frozen=True)
class DeploySpec:
    """A validated deploy file. ``levels``: service names grouped so that each level depends only on
    earlier ones (level 0 has no dependencies). ``hosts``: the declared hosts (empty: placement
    labels only, every service reaches ``router``)."""

    name: str
    source: str
    workdir: Path
    run_dir: Path
    router: str
    services: Mapping[str, ServiceSpec]
    levels: tuple[tuple[str, ...], ...]
    hosts: Mapping[str, HostSpec] = dataclasses.field(default_factory=dict)

    @property
    def prefix(self) -> str:
        return f"mtd/{self.name}"

    def router_of(self, host: str) -> str:
        """The endpoint the services and the launcher of ``host`` connect to."""
        return self.hosts[host].router if host in self.hosts else self.router

    def host_labels(self) -> list[str]:
        """Every host a service is placed on, in file order (declared hosts first)."""
        labels = list(self.hosts)
        for svc in self.services.values():
            if svc.host not in labels:
                labels.append(svc.host)
        return labels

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
        return graph.closure({name: svc.depends_on for name, svc in self.services.items()}, services)

    def teardown_batches(self, names: Sequence[str]) -> list[list[str]]:
        """``names`` in the order ``down`` stops them (see ``graph.teardown_batches``)."""
        instances_of = {name: [i.name for i in svc.instances] for name, svc in self.services.items()}
        return graph.teardown_batches(self.levels, instances_of, names)


# ==================================================================================================
# Validation helpers
# ==================================================================================================

_TOP_FIELDS = ("deployment", "env", "hosts", "services")
_HOST_FIELDS = ("router", "listen", "peers", "netns")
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
_PLACEHOLDERS = ("python", "replica", "deployment", "run_dir", "name", "service", "router", "workdir", "host",
                 "peers", "listen")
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


def deep_merge(base: dict[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    """Merge ``overrides`` into a copy of ``base``; a key with dots is a path (``services.x.replicas``)."""
    out = dict(base)
    for key, value in overrides.items():
        head, _, rest = key.partition(".")
        if rest:
            value = {rest: value}
        if isinstance(value, Mapping) and isinstance(out.get(head), Mapping):
            out[head] = deep_merge(dict(out[head]), value)
        elif isinstance(value, Mapping):
            out[head] = deep_merge({}, value)
        else:
            out[head] = value
    return out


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


# ==================================================================================================
# The [deployment] table and the dependency graph
# ==================================================================================================


@dataclasses.dataclass(frozen=True)
class _DeploymentTable:
    name: str
    router: str
    workdir: Path
    run_dir: Path


def _parse_deployment(
    data: Mapping[str, Any], source: str, base_dir: Path, run_dir: Path | str | None, problems: _Problems
) -> _DeploymentTable:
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
    resolved = Path(run_dir).resolve() if run_dir is not None else (workdir / run_dir_value).resolve()
    return _DeploymentTable(name=name, router=router, workdir=workdir, run_dir=resolved)


def _endpoint_list(value: object, where: str, problems: _Problems) -> tuple[str, ...]:
    if not isinstance(value, list) or not all(isinstance(e, str) for e in value):
        problems.add(where, f"expected a list of Zenoh endpoints like ['tcp/10.0.0.2:7447'], got {value!r}")
        return ()
    for endpoint in value:
        if not _ENDPOINT_RE.match(endpoint) or "," in endpoint:
            problems.add(where, f"expected a Zenoh endpoint like 'tcp/10.0.0.2:7447', got {endpoint!r}")
    return tuple(value)


def _parse_hosts(data: Mapping[str, Any], problems: _Problems) -> dict[str, HostSpec]:
    """The ``[hosts.<name>]`` tables: each host's router endpoint, its router's listen endpoints and
    peers, and an optional network namespace."""
    raw = data.get("hosts", {})
    if not isinstance(raw, Mapping):
        problems.add("hosts", "expected tables [hosts.<name>] with router = \"tcp/...\"")
        return {}
    hosts: dict[str, HostSpec] = {}
    for name, table in raw.items():
        where = f"hosts.{name}"
        if not _NAME_RE.match(name):
            problems.add(where, "host names start with a letter and contain letters, digits, '-' or '_'")
            continue
        if not isinstance(table, Mapping):
            problems.add(where, "expected a table with router = \"tcp/...\"")
            continue
        _unknown_fields(table, _HOST_FIELDS, where, problems)
        router = table.get("router")
        if not isinstance(router, str) or not _ENDPOINT_RE.match(router) or "," in router:
            problems.add(f"{where}.router", "expected the endpoint of this host's router, like "
                         f"'tcp/127.0.0.1:7447' (what its services connect to), got {router!r}")
            router = DEFAULT_ROUTER
        listen = _endpoint_list(table.get("listen", [router]), f"{where}.listen", problems)
        peers = _endpoint_list(table.get("peers", []), f"{where}.peers", problems)
        if set(peers) & set(listen):
            problems.add(f"{where}.peers", f"{sorted(set(peers) & set(listen))} is this host's own listen endpoint")
        netns = table.get("netns")
        if netns is not None and (not isinstance(netns, str) or not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_-]{0,31}", netns)):
            problems.add(f"{where}.netns", f"expected a network namespace name (letters, digits, '-', '_'), got {netns!r}")
            netns = None
        hosts[name] = HostSpec(name=name, router=router, listen=listen or (router,), peers=peers, netns=netns)
    namespaces = [h.netns for h in hosts.values() if h.netns]
    for ns in sorted({n for n in namespaces if namespaces.count(n) > 1}):
        problems.add("hosts", f"namespace {ns!r} is given to several hosts; each host needs its own")
    return hosts


def _parse_dependencies(services_table: Mapping[str, Any], problems: _Problems) -> dict[str, tuple[str, ...]]:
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
    return deps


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
    if not isinstance(data, Mapping):
        raise DeployFileError(source, ["expected a TOML document (table)"])
    _unknown_fields(data, _TOP_FIELDS, "", problems)
    table = _parse_deployment(data, source, base_dir, run_dir, problems)
    global_env = _env_table(data.get("env", {}), "env", problems)

    services_table = data.get("services")
    if not isinstance(services_table, Mapping) or not services_table:
        problems.add("services", "expected at least one [services.<name>] table")
        raise DeployFileError(source, problems.items)
    hosts = _parse_hosts(data, problems)
    deps = _parse_dependencies(services_table, problems)
    levels = graph.dependency_levels(deps, problems.add)

    context = _Context(table=table, python=python or sys.executable, global_env=global_env, hosts=hosts)
    services: dict[str, ServiceSpec] = {}
    for svc_name, svc_table in services_table.items():
        if isinstance(svc_table, Mapping):
            spec = _parse_service(svc_name, svc_table, deps[svc_name], problems, context)
            if spec is not None:
                services[svc_name] = spec
    if problems.items:
        raise DeployFileError(source, problems.items)
    return DeploySpec(
        name=table.name,
        source=source,
        workdir=table.workdir,
        run_dir=table.run_dir,
        router=table.router,
        services=services,
        levels=levels,
        hosts=hosts,
    )


# ==================================================================================================
# One [services.<name>] table
# ==================================================================================================


@dataclasses.dataclass(frozen=True)
class _Context:
    """What every service's placeholders and environment draw on."""

    table: _DeploymentTable
    python: str
    global_env: Mapping[str, str]
    hosts: Mapping[str, HostSpec] = dataclasses.field(default_factory=dict)


@dataclasses.dataclass(frozen=True)
class _ServiceFields:
    """The checked fields of one service table, before placeholders are substituted per replica."""

    command: list[str]
    replicas: int
    ready_kind: str
    ready_target: str
    policy: RestartPolicy
    ready_timeout_s: float
    host: str
    cwd: str
    env: Mapping[str, str]


def _parse_command(table: Mapping[str, Any], where: str, problems: _Problems) -> list[str]:
    command = table.get("command")
    if command is None:
        problems.add(f"{where}.command", 'missing: a list of strings (argv), e.g. ["{python}", "-m", "services.router"]')
        return []
    if not isinstance(command, list) or not command or not all(isinstance(a, str) and a for a in command):
        problems.add(
            f"{where}.command",
            f'expected a non-empty list of non-empty strings (argv), e.g. ["{{python}}", "-m", "services.x"], got {command!r}',
        )
        return []
    return command


def _parse_ready(table: Mapping[str, Any], where: str, deployment: str, problems: _Problems) -> tuple[str, str]:
    ready_raw = table.get("ready", {"log": READY_MARKER})
    if not isinstance(ready_raw, Mapping) or len(ready_raw) != 1 or next(iter(ready_raw)) not in _READY_KINDS:
        problems.add(
            f"{where}.ready",
            "expected exactly one of { log = \"MTD-READY\" }, { liveliness = \"alive/<role>/<id>\" }, "
            f"{{ none = true }}; got {ready_raw!r}",
        )
        return "log", READY_MARKER
    ready_kind, ready_target = next(iter(ready_raw.items()))
    if ready_kind == "none":
        if ready_target is not True:
            problems.add(f"{where}.ready.none", f"expected true, got {ready_target!r}")
        return ready_kind, ""
    if not isinstance(ready_target, str) or not ready_target.strip():
        problems.add(f"{where}.ready.{ready_kind}", f"expected a non-empty string, got {ready_target!r}")
        return ready_kind, READY_MARKER
    if ready_kind == "liveliness" and ready_target.startswith(("/", "mtd/")):
        problems.add(
            f"{where}.ready.liveliness",
            f"the key is relative to mtd/{deployment}/ (write 'alive/<role>/<id>'), got {ready_target!r}",
        )
    return ready_kind, ready_target


def _parse_policy(table: Mapping[str, Any], where: str, problems: _Problems) -> RestartPolicy:
    restart_mode = table.get("restart", "no")
    if restart_mode not in _RESTART_MODES:
        modes = ", ".join(repr(m) for m in _RESTART_MODES)
        problems.add(f"{where}.restart", f"expected one of {modes}, got {restart_mode!r}")
        restart_mode = "no"
    max_restarts = table.get("max_restarts", DEFAULT_MAX_RESTARTS)
    if not _is_int(max_restarts) or max_restarts < 0:
        problems.add(f"{where}.max_restarts", f"expected an integer >= 0, got {max_restarts!r}")
        max_restarts = DEFAULT_MAX_RESTARTS
    backoff_s = table.get("backoff_s", DEFAULT_BACKOFF_S)
    if not _is_number(backoff_s) or backoff_s < 0:
        problems.add(f"{where}.backoff_s", f"expected a number of seconds >= 0, got {backoff_s!r}")
        backoff_s = DEFAULT_BACKOFF_S
    return RestartPolicy(mode=restart_mode, max_restarts=max_restarts, backoff_s=float(backoff_s))


def _parse_fields(table: Mapping[str, Any], where: str, ctx: _Context, problems: _Problems) -> _ServiceFields:
    deployment = ctx.table.name
    _unknown_fields(table, _SERVICE_FIELDS, where, problems)
    command = _parse_command(table, where, problems)
    replicas = table.get("replicas", 1)
    if not _is_int(replicas) or replicas < 1:
        problems.add(f"{where}.replicas", f"expected an integer >= 1, got {replicas!r}")
        replicas = 1
    ready_kind, ready_target = _parse_ready(table, where, deployment, problems)
    policy = _parse_policy(table, where, problems)
    ready_timeout_s = table.get("ready_timeout_s", DEFAULT_READY_TIMEOUT_S)
    if not _is_number(ready_timeout_s) or ready_timeout_s <= 0:
        problems.add(f"{where}.ready_timeout_s", f"expected a number of seconds > 0, got {ready_timeout_s!r}")
        ready_timeout_s = DEFAULT_READY_TIMEOUT_S
    host = table.get("host", LOCAL_HOST)
    if not isinstance(host, str) or not host:
        problems.add(f"{where}.host", f"expected a host label string, got {host!r}")
        host = LOCAL_HOST
    elif ctx.hosts and host not in ctx.hosts:
        problems.add(f"{where}.host", f"unknown host {host!r} (hosts: {', '.join(ctx.hosts)}); in a file with "
                     "[hosts] tables every service names the host it runs on")
    cwd_raw = table.get("cwd", "")
    if not isinstance(cwd_raw, str):
        problems.add(f"{where}.cwd", f"expected a path string, got {cwd_raw!r}")
        cwd_raw = ""
    service_env = _env_table(table.get("env", {}), f"{where}.env", problems)
    return _ServiceFields(
        command=command, replicas=replicas, ready_kind=ready_kind, ready_target=ready_target, policy=policy,
        ready_timeout_s=float(ready_timeout_s), host=host, cwd=cwd_raw, env=service_env,
    )


def _instance(
    svc: str, replica: int, fields: _ServiceFields, depends_on: tuple[str, ...], problems: _Problems, ctx: _Context
) -> InstanceSpec:
    where = f"services.{svc}"
    deployment, run_dir, workdir = ctx.table.name, ctx.table.run_dir, ctx.table.workdir
    inst_name = svc if fields.replicas == 1 else f"{svc}.{replica}"
    host = ctx.hosts.get(fields.host)
    values: dict[str, object] = {
        "python": ctx.python,
        "replica": replica,
        "deployment": deployment,
        "run_dir": str(run_dir),
        "name": inst_name,
        "service": svc,
        "router": host.router if host else ctx.table.router,
        "workdir": str(workdir),
        "host": fields.host,
        "peers": ",".join(host.peers) if host else "",
        "listen": ",".join(host.listen) if host else ctx.table.router,
    }
    argv = tuple(_substitute(a, values, f"{where}.command[{i}]", problems) for i, a in enumerate(fields.command))
    env = {"PYTHONUNBUFFERED": "1"}
    for key, value in {**ctx.global_env, **fields.env}.items():
        env[key] = _substitute(value, values, f"{where}.env.{key}", problems)
    env.update({"MTD_DEPLOYMENT": deployment, "MTD_INSTANCE": inst_name, "MTD_RUN_DIR": str(run_dir)})
    target = _substitute(fields.ready_target, values, f"{where}.ready.{fields.ready_kind}", problems)
    key = ""
    if fields.ready_kind == "liveliness":
        key = f"mtd/{deployment}/{target.strip('/')}"
        problem = _keyexpr_problem(key)
        if problem:
            problems.add(f"{where}.ready.liveliness", f"invalid key expression {key!r}: {problem}")
    cwd = (workdir / _substitute(fields.cwd, values, f"{where}.cwd", problems)).resolve() if fields.cwd else workdir
    return InstanceSpec(
        name=inst_name,
        service=svc,
        replica=replica,
        argv=argv,
        env=env,
        ready=ReadyCheck(kind=fields.ready_kind, target=target, key=key),
        restart=fields.policy,
        ready_timeout_s=fields.ready_timeout_s,
        host=fields.host,
        cwd=cwd,
        depends_on=depends_on,
    )


def _parse_service(
    svc: str, table: Mapping[str, Any], depends_on: tuple[str, ...], problems: _Problems, ctx: _Context
) -> ServiceSpec | None:
    before = len(problems.items)
    fields = _parse_fields(table, f"services.{svc}", ctx, problems)
    if len(problems.items) > before:
        return None
    instances = []
    for replica in range(fields.replicas):
        instances.append(_instance(svc, replica, fields, depends_on, problems, ctx))
        if len(problems.items) > before:
            return None  # one report per field, not one per replica
    return ServiceSpec(
        name=svc, replicas=fields.replicas, depends_on=depends_on, host=fields.host, instances=tuple(instances)
    )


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
        data = deep_merge(data, overrides)
    return parse_spec(data, source=str(path), base_dir=path.resolve().parent, run_dir=run_dir, python=python)
