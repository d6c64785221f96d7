"""Observe, plan, then execute: what ``up`` and ``down`` will do, as data.

``plan_up`` is a pure function of the spec and an ``Observation`` (what runs now, who supervises,
which files are missing), so a test can check the plan of any situation without starting a process,
and ``UpPlan.describe()`` prints it (``python -m deploy check`` shows the same lines). The
``Executor`` carries a plan out.

Step actions of ``up``, per dependency level:

- ``spawn``: start the instance, then wait until it is ready;
- ``keep``: it already runs (started earlier by this launcher): left alone, not waited for;
- ``wait-remote``: placed on another host, readiness by liveliness token, and a local instance
  depends on it: waited for via the router;
- ``skip``: placed on another host with any other readiness check, or nothing local depends on it:
  not started, not waited for (so the hosts of a file can be brought up one after the other, each
  host's launcher waiting only for what its own services need).
"""

from __future__ import annotations

import dataclasses
import shlex
from collections.abc import Mapping, Sequence

from deploy.launcher.errors import DeployError, MissingFilesError
from deploy.launcher.preflight import Missing
from deploy.launcher.spec import DeploySpec, InstanceSpec

__all__ = ["DownPlan", "Observation", "Step", "UpPlan", "plan_down", "plan_up"]


@dataclasses.dataclass(frozen=True, kw_only=True)
class Observation:
    """What is true before ``up``: instances running now (alive or stopped), those of them started by
    another launcher (name -> pid), a supervisor process other than this one, and the missing files
    of every local instance (``preflight.check``)."""

    running: frozenset[str] = frozenset()
    foreign: Mapping[str, int] = dataclasses.field(default_factory=dict)
    other_supervisor: int | None = None
    missing: tuple[Missing, ...] = ()


@dataclasses.dataclass(frozen=True)
class Step:
    action: str  # spawn, keep, wait-remote, skip
    instance: InstanceSpec

    def describe(self, local_host: str) -> str:
        inst = self.instance
        head = f"{self.action:<11} {inst.name}"
        if self.action in ("spawn", "keep"):
            checks = f"ready: {inst.ready.describe()}, restart: {inst.restart.mode}"
            return f"{head}: {shlex.join(inst.argv)}\n{'':<14}{checks}"
        return f"{head}: host {inst.host}, not {local_host}; " + (
            f"waiting for {inst.ready.key}" if self.action == "wait-remote" else "started by its launcher"
        )


@dataclasses.dataclass(frozen=True)
class UpPlan:
    """Steps per dependency level, in order; ``missing``: files the spawned instances need that are
    absent (executing such a plan raises ``MissingFilesError`` before anything starts)."""

    source: str
    local_host: str
    levels: tuple[tuple[Step, ...], ...]
    missing: tuple[Missing, ...] = ()

    def steps(self, action: str | None = None) -> list[Step]:
        return [s for level in self.levels for s in level if action is None or s.action == action]

    def to_spawn(self) -> list[str]:
        return [s.instance.name for s in self.steps("spawn")]

    def check_files(self) -> None:
        if self.missing:
            raise MissingFilesError(self.source, self.missing)

    def describe(self) -> str:
        lines = []
        for depth, level in enumerate(self.levels):
            if not level:
                continue
            lines.append(f"level {depth}:")
            lines.extend("  " + step.describe(self.local_host) for step in level)
        if self.missing:
            lines.append("missing files (nothing is started until they exist):")
            lines.extend(str(m) for m in self.missing)
        return "\n".join(lines)


def _refuse(spec: DeploySpec, observed: Observation) -> None:
    if observed.other_supervisor is not None:
        raise DeployError(
            f"deployment {spec.name!r} is already up under supervisor pid {observed.other_supervisor}; "
            f"run `python -m deploy down {spec.source}` first"
        )
    if observed.foreign:
        name, pid = next(iter(observed.foreign.items()))
        raise DeployError(
            f"instance {name!r} is already running (pid {pid}), started by another launcher; "
            f"run `python -m deploy down {spec.source}` first"
        )


def _action(inst: InstanceSpec, observed: Observation, local_host: str, needed: set[str]) -> str:
    if inst.host != local_host:
        return "wait-remote" if inst.ready.kind == "liveliness" and inst.service in needed else "skip"
    return "keep" if inst.name in observed.running else "spawn"


def _needed(missing: Sequence[Missing], spawned: set[str]) -> tuple[Missing, ...]:
    out = []
    for item in missing:
        users = tuple(n for n in item.needed_by if n in spawned)
        if users:
            out.append(dataclasses.replace(item, needed_by=users))
    return tuple(out)


def plan_up(
    spec: DeploySpec, observed: Observation, services: Sequence[str] | None = None, *, local_host: str
) -> UpPlan:
    """The plan of ``up(services)`` (default all, with their dependencies). Raises ``DeployError``
    when another supervisor runs the deployment, or an instance of another launcher still runs."""
    _refuse(spec, observed)
    wanted = spec.closure(services)
    # Remote services are waited for only when a local service of the plan depends on them.
    local = [name for name in wanted if spec.services[name].host == local_host]
    needed = spec.closure(local) if local else set()
    levels = []
    for level in spec.levels:
        batch = [inst for svc in level if svc in wanted for inst in spec.services[svc].instances]
        levels.append(tuple(Step(_action(inst, observed, local_host, needed), inst) for inst in batch))
    spawned = {s.instance.name for level in levels for s in level if s.action == "spawn"}
    return UpPlan(
        source=spec.source, local_host=local_host, levels=tuple(levels), missing=_needed(observed.missing, spawned)
    )


@dataclasses.dataclass(frozen=True)
class DownPlan:
    """Batches of instance names ``down`` stops one after the other: leftovers of an older file
    first, then dependents before their dependencies."""

    batches: tuple[tuple[str, ...], ...]

    def describe(self) -> str:
        return "\n".join(f"stop {i}: {', '.join(batch)}" for i, batch in enumerate(self.batches))


def plan_down(spec: DeploySpec, names: Sequence[str]) -> DownPlan:
    return DownPlan(tuple(tuple(batch) for batch in spec.teardown_batches(list(names))))
