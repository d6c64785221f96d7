"""The dependency graph of a deploy file: levels, closures and the order of taking down.

Pure functions of service names and their ``depends_on`` lists; no processes, no files.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence

from deploy.launcher.errors import DeployError

__all__ = ["closure", "dependency_levels", "teardown_batches"]


def dependency_levels(
    deps: Mapping[str, Sequence[str]], report: Callable[[str, str], None]
) -> tuple[tuple[str, ...], ...]:
    """Group services by dependency depth (level 0 depends on nothing; file order within a level).

    A cycle is reported once, as ``report("services.a.depends_on", "dependency cycle a -> b -> a")``.
    A dependency on a name that is not a key of ``deps`` is ignored (the caller reports it).
    """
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
                report(f"services.{cycle[0]}.depends_on", "dependency cycle " + " -> ".join(cycle))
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


def closure(deps: Mapping[str, Sequence[str]], services: Iterable[str] | None) -> set[str]:
    """The named services and, transitively, everything they depend on (all if ``None``)."""
    if services is None:
        return set(deps)
    wanted: set[str] = set()
    stack = list(services)
    while stack:
        svc = stack.pop()
        if svc not in deps:
            raise DeployError(f"unknown service {svc!r} (services: {', '.join(deps)})")
        if svc not in wanted:
            wanted.add(svc)
            stack.extend(deps[svc])
    return wanted


def teardown_batches(
    levels: Sequence[Sequence[str]], instances_of: Mapping[str, Sequence[str]], names: Sequence[str]
) -> list[list[str]]:
    """The order ``down`` stops ``names`` in: leftovers that are in no service first, then dependents
    before their dependencies (levels reversed). Empty batches are dropped."""
    known = {inst for level in levels for svc in level for inst in instances_of[svc]}
    batches = [[n for n in names if n not in known]]
    for level in reversed(levels):
        batches.append([i for svc in level for i in instances_of[svc] if i in names])
    return [batch for batch in batches if batch]
