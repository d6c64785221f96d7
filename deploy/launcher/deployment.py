"""``Deployment``: the Python API of the launcher, one deploy file on this host.

It puts the parts together: the validated ``spec``, the observed ``RunState`` (records and
``state.json``), the ``Executor`` (processes), the liveliness ``Probes`` and, in the process that
supervises the deployment, the ``SupervisorServer``. ``up`` observes, plans (``plan_up``), then
executes; ``start``, ``restart`` and ``down`` called from a process that is not the supervisor are
sent to the supervisor over its socket (``supervisor`` module).
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple, Protocol, Self

from deploy.launcher import preflight, procfs
from deploy.launcher.errors import DeployError, MissingFilesError
from deploy.launcher.executor import POLL_S, Executor, LaunchEvent
from deploy.launcher.plan import UpPlan, plan_up
from deploy.launcher.preflight import Missing
from deploy.launcher.readiness import Probes
from deploy.launcher.spec import DEFAULT_READY_TIMEOUT_S, LOCAL_HOST, DeploySpec, InstanceSpec, load_spec
from deploy.launcher.state import RunState
from deploy.launcher.supervisor import SupervisorClient, SupervisorServer, socket_path

__all__ = ["Deployment", "PsRow"]

logger = logging.getLogger("deploy")


class PsRow(NamedTuple):
    """One line of ``ps``. ``status``: alive, stopped, exited(<rc>) (negative rc: killed by that
    signal; ``?``: not our child), down (never started or taken down), remote(<host>)."""

    instance: str
    pid: int | None
    status: str
    restarts: int
    uptime: float | None


class _Stop(Protocol):
    def is_set(self) -> bool: ...

    def wait(self, timeout: float | None = None) -> bool: ...


def _number_or_none(request: Mapping[str, Any], key: str, default: float | None) -> float | None:
    value = request.get(key, default)
    if value is None or (isinstance(value, (int, float)) and not isinstance(value, bool)):
        return value
    raise DeployError(f"request field {key!r}: expected a number or null, got {value!r}")


class Deployment:
    """Start, watch and stop the instances of one deploy file on this host.

    Only instances whose ``host`` equals ``local_host`` are launched; the others are left to the
    launchers of their hosts (a dependency on one with a liveliness check is still waited for, through
    the router). Public methods take an instance name (``"sensor.3"``, or ``"router"`` for a service
    with one replica).

    The object is the parent of what it starts, so it alone sees their exit codes; everything else
    is also written to ``<run_dir>/state.json`` after each change, which lets another process work on
    the same deployment. If a supervisor (``up -d``, or a foreground ``up``) runs the deployment,
    ``start``, ``restart`` and ``down`` called from another process are handed to it over its socket,
    since it must stay the parent of the processes it supervises.
    """

    def __init__(self, spec: DeploySpec, *, local_host: str = LOCAL_HOST) -> None:
        preflight.check_host(spec, local_host)  # UnknownHostError before anything is touched
        self.spec = spec
        self.local_host = local_host
        self.run_dir = spec.run_dir
        # The launchers of a file with [hosts] may share one run folder (namespaces on one machine):
        # each keeps its own state file and socket there.
        self.host_key: str | None = local_host if local_host in spec.hosts else None
        self.state_path = self.run_dir / ("state.json" if self.host_key is None else f"state.{local_host}.json")
        self.router = spec.router_of(local_host)
        self.events: list[LaunchEvent] = []
        header = {"deployment": spec.name, "source": spec.source, "router": self.router}
        if self.host_key is not None:
            header["host"] = local_host
        self._state = RunState(self.state_path, header)
        self._probes = Probes(self.router)
        self._executor = Executor(spec, self._state, self._probes, local_host=local_host, events=self.events)
        self._server: SupervisorServer | None = None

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

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.down()

    # ---- names and paths ---------------------------------------------------------------------

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def phase(self) -> str:
        """down, starting, up, failed or exited (as written to ``state.json``)."""
        return self._state.phase

    def instance_names(self) -> list[str]:
        """Instances of the file in start order, then leftovers of a previous run found in the state."""
        names = [inst.name for inst in self.spec.instances()]
        return names + [name for name in self._state.records if name not in names]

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
        return self._executor.log_path(instance)

    @property
    def socket_path(self) -> Path:
        """The supervisor's socket (one per host when the file declares hosts)."""
        return socket_path(self.run_dir, self.host_key)

    @property
    def supervisor_log(self) -> Path:
        """Where ``up -d`` writes the detached supervisor's output."""
        return self.run_dir / ("supervisor.log" if self.host_key is None else f"supervisor.{self.host_key}.log")

    @property
    def netns(self) -> str | None:
        """The network namespace this host's launcher must run in (``[hosts.<name>] netns``)."""
        host = self.spec.hosts.get(self.local_host)
        return host.netns if host is not None else None

    def require_netns(self) -> None:
        """``DeployError`` if this host has a namespace and this process is not in it: what it starts
        would run in the wrong network (and its readiness probe would ask another router)."""
        ns = self.netns
        if ns is None:
            return
        try:
            inside = os.stat(f"/run/netns/{ns}").st_ino == os.stat("/proc/self/ns/net").st_ino
        except FileNotFoundError:
            raise DeployError(f"host {self.local_host!r} runs in network namespace {ns!r}, which does not exist; "
                              f"create it with: python -m deploy.netns up {self.spec.source}") from None
        if not inside:
            raise DeployError(f"host {self.local_host!r} runs in network namespace {ns!r} and this process is not "
                              f"in it: use the command line (python -m deploy up {self.spec.source} --host "
                              f"{self.local_host}), which enters it, or run under ip netns exec {ns}")

    def pid_path(self, instance: str) -> Path:
        return self._executor.pid_path(instance)

    def pid(self, instance: str) -> int | None:
        """Pid (= process group id) of the instance's current or last process."""
        rec = self._state.records.get(self._one(instance))
        return rec.pid if rec else None

    # ---- state and supervision -------------------------------------------------------------

    def reload_state(self) -> None:
        """Re-read ``state.json`` (for a process that does not own the deployment)."""
        self._state.reload()

    def become_supervisor(self, token: str = "") -> None:
        """Record this process as the deployment's supervisor (``up`` in the foreground, or
        ``supervise``) and open its socket."""
        sup = self._state.supervisor
        if sup is not None and sup[0] != os.getpid():
            raise DeployError(
                f"deployment {self.name!r} is already supervised by pid {sup[0]}; "
                f"run `python -m deploy down {self.spec.source}` first"
            )
        if self._server is None:
            try:
                self._server = SupervisorServer(self.socket_path)
            except OSError as exc:
                raise DeployError(f"cannot listen on {self.socket_path}: {exc}") from exc
        self._state.claim_supervisor(token)

    def mark_failed(self, error: str) -> None:
        """Record that coming up failed: phase ``failed`` with ``error`` in the state file, and this
        process no longer the supervisor (its socket closed)."""
        self._state.phase, self._state.error = "failed", error
        self._state.supervisor = None
        self._close_server()
        self._state.save()

    def set_cancel(self, cancelled: Callable[[], bool]) -> None:
        """``cancelled()`` is polled while waiting for readiness; when true, the wait raises
        ``DeployError`` (a foreground ``up`` passes its Ctrl-C flag)."""
        self._executor.cancel = cancelled

    @property
    def supervisor_pid(self) -> int | None:
        """Pid of a supervisor process (``up -d``/foreground ``up``) that is running, if any."""
        return self._state.live_supervisor()

    def _remote_supervisor(self) -> int | None:
        pid = self.supervisor_pid
        return pid if pid is not None and pid != os.getpid() else None

    def _close_server(self) -> None:
        if self._server is not None:
            self._server.close()
            self._server = None

    # ---- plan and up -------------------------------------------------------------------------

    def plan_up(self, services: Sequence[str] | None = None) -> UpPlan:
        """Observe what runs and which files are missing, and plan ``up(services)``; starts nothing.
        ``DeployError`` if another supervisor or launcher already runs the deployment."""
        return plan_up(self.spec, self._executor.observe(), services, local_host=self.local_host)

    def missing_files(self, services: Sequence[str] | None = None) -> tuple[Missing, ...]:
        """Files the local instances of ``services`` (default all, with their dependencies) read that
        are missing (``preflight``); looks at no process."""
        wanted = self.spec.closure(services)
        return preflight.check(i for i in self.spec.instances() if i.service in wanted and i.host == self.local_host)

    def check_files(self, services: Sequence[str] | None = None) -> None:
        """``MissingFilesError`` naming each missing file and the command that creates it, if any."""
        missing = self.missing_files(services)
        if missing:
            raise MissingFilesError(self.spec.source, missing)

    def up(self, services: Sequence[str] | None = None, *, timeout: float | None = None) -> list[str]:
        """Start the named services (default all) and their dependencies, in dependency order.

        Each dependency level is spawned, then waited for until ready, before the next level is
        spawned. Instances that are already running are kept. Returns the instances started.
        ``timeout`` caps the whole call; each instance also has its ``ready_timeout_s``.
        Files the commands need (``--model``, ``--keys``, ``--tls-dir``) are checked first:
        ``MissingFilesError`` names what is missing and how to create it, and nothing is started.
        On any failure, what this call started is taken down and ``DeployError`` (``NotReadyError``
        with the instance's last log lines) is raised.
        """
        plan = self.plan_up(services)
        plan.check_files()
        if plan.to_spawn():
            self.require_netns()
        overall = time.monotonic() + timeout if timeout is not None else None
        started: list[str] = []
        self.run_dir.mkdir(parents=True, exist_ok=True)
        if self._state.phase in ("down", "failed", "exited"):
            self._state.phase = "starting"
        self._state.save(force=True)
        try:
            with self._probes.scope():
                self._executor.execute_up(plan, overall, started)
            self._state.phase = "up"
            self._state.save()
        except BaseException:
            with contextlib.suppress(DeployError):
                self._executor.take_down(started, timeout=5.0)
            raise
        return started

    def wait_ready(self, instance: str, timeout: float | None = None) -> float:
        """Wait until the instance passes its readiness check; return the wall time it was seen ready."""
        name = self._one(instance)
        inst = self._spec_of(name)
        if inst is None:
            raise DeployError(f"instance {name!r} is not in the deploy file any more")
        deadline = time.monotonic() + (timeout if timeout is not None else inst.ready_timeout_s)
        with self._probes.scope():
            return self._executor.await_ready(inst, deadline)

    # ---- verbs on one instance ---------------------------------------------------------------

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
        self.require_netns()
        records = self._state.records
        if self._executor.running(name):
            raise DeployError(f"instance {name!r} is already running (pid {records[name].pid})")
        with self._probes.scope():
            if records.get(name) and records[name].pid is not None:
                self._executor.settle_stale_token(inst)
            pid = self._executor.spawn(inst)
            if wait:
                budget = timeout if timeout is not None else inst.ready_timeout_s
                self._executor.await_ready(inst, time.monotonic() + budget)
        return pid

    def restart(self, instance: str, *, timeout: float | None = None, stop_timeout: float = 10.0) -> int:
        """Stop the instance (SIGTERM, SIGKILL after ``stop_timeout``) if running, start it again and
        wait until it is ready; return the new pid."""
        name = self._one(instance)
        if self._remote_supervisor() is not None:
            return int(self._request("restart", name, timeout, stop_timeout=stop_timeout)["pid"])
        rec = self._state.records.get(name)
        if rec is not None:
            rec.supervised = False
            self._executor.stop_groups([name], stop_timeout)
        return self.start(name, wait=True, timeout=timeout)

    def kill(self, instance: str, sig: int = signal.SIGKILL, *, wait: bool = False) -> int:
        """Send ``sig`` to the instance's process group (a fault: the restart policy then applies as
        to a crash); with ``wait``, return only once the process has exited. Returns the pid."""
        return self._executor.signal(self._one(instance), sig, wait=wait)

    def stop(self, instance: str) -> int:
        """Freeze the instance's process group with SIGSTOP (a hang); returns once it is stopped."""
        return self._executor.freeze(self._one(instance), signal.SIGSTOP, stopped=True)

    def cont(self, instance: str) -> int:
        """Resume a stopped instance with SIGCONT; returns once it runs again."""
        return self._executor.freeze(self._one(instance), signal.SIGCONT, stopped=False)

    def supervise_once(self) -> list[LaunchEvent]:
        """One monitoring step: record exits, restart exited instances whose policy says so (after
        their backoff), and note instances that became ready. Returns the restart events. Does not
        block on readiness: a restarted instance is marked ready by a later step or ``wait_ready``."""
        return self._executor.supervise_once()

    # ---- down --------------------------------------------------------------------------------

    def down(self, timeout: float = 10.0) -> None:
        """Stop everything, dependents first: per dependency level, SIGTERM (and SIGCONT) each
        instance's process group, wait up to ``timeout`` seconds, then SIGKILL what is left.
        Returns when no process of any of these groups is left (``DeployError`` if one survives
        SIGKILL). Restart policies stop applying. If a supervisor process runs the deployment, it
        is asked to do this, and killed if it does not answer."""
        sup = self._remote_supervisor()
        if sup is not None:
            self._down_via_supervisor(sup, timeout)
        self._executor.take_down(self.instance_names(), timeout)
        if self._state.is_supervisor or self._state.live_supervisor() is None:
            self._state.supervisor = None
        self._state.phase = "down"
        self._state.save(force=True)  # whoever took it down now holds the truth
        if self._state.is_supervisor:
            self._close_server()
        if not self._probes.in_scope:
            self._probes.close()

    def _down_via_supervisor(self, sup: int, timeout: float) -> None:
        budget = timeout * (len(self.spec.levels) + 1) + 10
        try:
            self._request("down", "", timeout=None, stop_timeout=timeout, wait_s=budget)
        except DeployError as exc:
            # Busy in up(): SIGTERM cancels it, and it takes down what it started on its way out.
            logger.warning("supervisor pid %d: %s; sending it SIGTERM", sup, exc)
            with contextlib.suppress(ProcessLookupError):
                os.kill(sup, signal.SIGTERM)  # the process only: a foreground `up` shares its shell's group
        deadline = time.monotonic() + budget
        while procfs.is_running(sup) and time.monotonic() < deadline:
            time.sleep(POLL_S)
        if procfs.is_running(sup):
            logger.warning("supervisor pid %d still running; SIGKILL", sup)
            with contextlib.suppress(ProcessLookupError):
                os.kill(sup, signal.SIGKILL)
        self._state.supervisor = None
        self._state.reload()
        self._state.supervisor = None

    def close(self) -> None:
        """Close the probe session, if open. Leaves processes running (see ``down``)."""
        self._probes.close()

    # ---- ps and logs -------------------------------------------------------------------------

    def _row(self, name: str, now: float) -> PsRow:
        inst = self._spec_of(name)
        rec = self._state.records.get(name)
        restarts = rec.restarts if rec else 0
        if inst is not None and inst.host != self.local_host:
            return PsRow(name, None, f"remote({inst.host})", 0, None)
        if rec is None or rec.pid is None:
            return PsRow(name, None, "down", restarts, None)
        if self._executor.running(name):
            status = "stopped" if procfs.is_stopped(rec.pid) else "alive"
            uptime = now - rec.started_at if rec.started_at is not None else None
            return PsRow(name, rec.pid, status, restarts, uptime)
        code = "?" if rec.returncode is None else str(rec.returncode)
        return PsRow(name, rec.pid, f"exited({code})", restarts, None)

    def ps(self) -> list[PsRow]:
        """Status of every instance, in start order."""
        now = time.time()
        return [self._row(name, now) for name in self.instance_names()]

    def logs(self, instance: str | None = None, *, tail: int | None = None) -> str:
        """Log text of one instance, or of several (a service, or all if ``None``) with each line
        prefixed by ``<instance> | ``. ``tail``: only the last lines of each."""
        names = self.instance_names() if instance is None else self.resolve(instance)
        parts = []
        for name in names:
            try:
                text = self.log_path(name).read_text(errors="replace")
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

    # ---- the supervisor loop and its requests ------------------------------------------------

    def supervise(self, stop: _Stop, *, interval: float = 0.1, exit_when_idle: bool = True) -> str:
        """Loop ``supervise_once`` and answer requests on the supervisor socket until
        ``stop.is_set()``, a ``down`` request was served, or (``exit_when_idle``) no instance runs
        or will restart. Returns why it ended: "stop", "down" or "idle"."""
        self._state.phase = "up"
        self._state.save()
        with self._probes.scope():
            while True:
                if self._serve_requests():
                    return "down"
                self.supervise_once()
                if stop.is_set():
                    return "stop"
                if exit_when_idle and self._idle():
                    self._state.phase = "exited"
                    self._state.save()
                    return "idle"
                stop.wait(interval)

    def _idle(self) -> bool:
        records = self._state.records
        return not any(
            self._executor.running(n) or (records[n].supervised and records[n].popen is not None) for n in records
        )

    def _serve_requests(self) -> bool:
        """Answer pending requests; True if one was ``down`` (then the deployment is down)."""
        if self._server is None:
            return False
        served = self._server.serve_pending(self._handle_request)
        return any(request.get("op") == "down" for request in served)

    def _handle_request(self, request: Mapping[str, Any]) -> dict[str, Any]:
        op, instance = request.get("op"), request.get("instance", "")
        if not isinstance(instance, str):
            raise DeployError(f"request field 'instance': expected a string, got {instance!r}")
        timeout = _number_or_none(request, "timeout", None)
        stop_timeout = _number_or_none(request, "stop_timeout", 10.0)
        stop_timeout = 10.0 if stop_timeout is None else float(stop_timeout)
        if op == "down":
            self.down(timeout=stop_timeout)
            return {}
        if op == "start":
            return {"pid": self.start(instance, timeout=timeout)}
        if op == "restart":
            return {"pid": self.restart(instance, timeout=timeout, stop_timeout=stop_timeout)}
        if op == "ping":
            return {"pid": os.getpid(), "phase": self.phase}
        raise DeployError(f"unknown request {op!r}")

    def _request(
        self, op: str, instance: str, timeout: float | None, *, stop_timeout: float = 10.0, wait_s: float | None = None
    ) -> dict[str, Any]:
        """Ask the supervisor process to run ``op`` and wait for its answer."""
        if wait_s is None:
            inst = self._spec_of(instance)
            wait_s = (timeout or (inst.ready_timeout_s if inst else DEFAULT_READY_TIMEOUT_S)) + stop_timeout + 10
        sup = self._state.supervisor

        def alive() -> bool:
            return sup is not None and procfs.is_running(*sup)

        client = SupervisorClient(self.socket_path, alive, deployment=self.name)
        return client.request(op, wait_s=wait_s, instance=instance, timeout=timeout, stop_timeout=stop_timeout)
