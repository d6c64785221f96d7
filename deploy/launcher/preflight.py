"""Files a deployment's services read, checked before anything starts.

Inferred from each instance's command after placeholder expansion, by flag, not by service:

=============  ======================================  ==================================================
flag           must exist                              created by
=============  ======================================  ==================================================
``--model P``  file ``P``                              ``mtd model generate --paper --seed 0 --out P``
``--keys D``   directory ``D``, not empty              ``mtd keys init D`` (with ``--host NAME=IDS`` for
                                                       each sensor host whose command names both)
``--tls-dir``  directory ``D``, not empty; ``ca.pem``  ``mtd keys certs D``
               and, with ``--tls-name N``,
               ``N.pem`` and ``N-key.pem`` in it
=============  ======================================  ==================================================

Which key files a service reads inside its key directory is the service's business (and changes), so
only the directory is checked. Relative paths are resolved against the instance's working directory.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

from deploy.launcher.errors import UnknownHostError
from deploy.launcher.spec import LOCAL_HOST, DeploySpec, InstanceSpec

__all__ = ["Missing", "Requirement", "check", "check_host", "requirements"]


def check_host(spec: DeploySpec, host: str) -> None:
    """``UnknownHostError`` unless ``host`` is a host of ``spec``: a ``[hosts.<name>]`` table when the
    file declares hosts (then a launcher must say which it is), else the ``host`` label of some service
    (``local``, the default, always passes: a file may place nothing there)."""
    if spec.hosts:
        if host not in spec.hosts:
            raise UnknownHostError(spec.source, host, list(spec.hosts), declared=True)
    elif host != LOCAL_HOST and host not in spec.host_labels():
        raise UnknownHostError(spec.source, host, spec.host_labels(), declared=False)


@dataclasses.dataclass(frozen=True)
class Requirement:
    """One path an instance needs. ``kind``: "file" or "dir" (a non-empty directory)."""

    what: str  # "model file", "key directory", "certificate directory", "certificate"
    kind: str
    path: Path
    instance: str
    fix: str
    parent: Path | None = None  # a file inside a directory that is itself required: reported once


@dataclasses.dataclass(frozen=True)
class Missing:
    """A required path that is absent (or an empty directory), who needs it and how to create it."""

    what: str
    path: Path
    reason: str
    needed_by: tuple[str, ...]
    fix: str

    def __str__(self) -> str:
        return (f"  {self.what} {_show(self.path)} ({self.reason}), needed by {', '.join(self.needed_by)};"
                f" create it with: {self.fix}")


def _show(path: Path) -> str:
    """``path`` relative to the current directory when it lies below it, else absolute."""
    try:
        return str(path.relative_to(Path.cwd()))
    except ValueError:
        return str(path)


def _flag_values(argv: Sequence[str], flag: str) -> list[str]:
    """Values of ``flag`` in ``argv``, written ``--flag VALUE`` or ``--flag=VALUE``."""
    values = []
    for i, arg in enumerate(argv):
        if arg == flag and i + 1 < len(argv):
            values.append(argv[i + 1])
        elif arg.startswith(flag + "="):
            values.append(arg[len(flag) + 1:])
    return values


def _certs_fix(directory: Path, names: Iterable[str]) -> str:
    command = f"mtd keys certs {_show(directory)}"
    try:
        from mtd.certs import default_cert_names
    except ImportError:
        return command
    extra = sorted(set(names) - set(default_cert_names()))
    if extra:
        command += f" --names {','.join([*default_cert_names(), *extra])}"
    return command


def _attacked(argv: Sequence[str]) -> str | None:
    """The ``--sensors`` of a transducer attacker's command (it needs ``attacker.key`` for them)."""
    if "services.attacker" not in argv:
        return None
    sensors = _flag_values(argv, "--sensors")
    return sensors[0] if sensors else None


def _host(argv: Sequence[str]) -> str | None:
    """``NAME=IDS`` of a sensor host's command that names its host and sensors (``--host``, ``--ids``),
    for the key command's ``--host`` (hosts are fixed when the keys are made)."""
    if "services.sensor" not in argv:
        return None
    host, ids = _flag_values(argv, "--host"), _flag_values(argv, "--ids")
    return f"{host[0]}={ids[0]}" if host and ids else None


def requirements(inst: InstanceSpec, *, tls_names: Iterable[str] = (), attacked: str | None = None,
                 hosts: Iterable[str] = ()) -> list[Requirement]:
    """What ``inst``'s command reads (pure: looks only at the argv). ``tls_names``: every
    ``--tls-name`` of the deployment, for the certificate command's ``--names``; ``attacked``: the
    sensors of the deployment's transducer attacker, for the key command's ``--attacker``; ``hosts``:
    the ``NAME=IDS`` of its sensor hosts, for the key command's ``--host``."""
    out = []
    resolve = inst.cwd.joinpath
    for value in _flag_values(inst.argv, "--model"):
        path = resolve(value)
        out.append(Requirement("model file", "file", path, inst.name,
                               f"mtd model generate --paper --seed 0 --out {_show(path)}"))
    for value in _flag_values(inst.argv, "--keys"):
        path = resolve(value)
        fix = (f"mtd keys init {_show(path)}" + "".join(f" --host {h}" for h in hosts)
               + (f" --attacker {attacked}" if attacked else ""))
        out.append(Requirement("key directory", "dir", path, inst.name, fix))
        if _attacked(inst.argv) is not None:  # the compromise is written by the key command, on request
            out.append(Requirement("attacker key file", "file", path / "attacker.key", inst.name,
                                   f"mtd keys init {_show(path)} --force" + "".join(f" --host {h}" for h in hosts)
                                   + f" --attacker {attacked}", parent=path))
    names = _flag_values(inst.argv, "--tls-name")
    for value in _flag_values(inst.argv, "--tls-dir"):
        path = resolve(value)
        fix = _certs_fix(path, [*tls_names, *names])
        out.append(Requirement("certificate directory", "dir", path, inst.name, fix))
        files = ["ca.pem", *(f for n in names for f in (f"{n}.pem", f"{n}-key.pem"))]
        out.extend(Requirement("certificate", "file", path / f, inst.name, fix, parent=path) for f in files)
    return out


def _problem(req: Requirement) -> str | None:
    if req.kind == "file":
        return None if req.path.is_file() else "not found"
    if not req.path.is_dir():
        return "not found"
    try:
        empty = not any(os.scandir(req.path))
    except PermissionError:
        return "not readable"
    return "empty" if empty else None


def check(
    instances: Iterable[InstanceSpec], *, problem: Callable[[Requirement], str | None] = _problem
) -> tuple[Missing, ...]:
    """The required paths of ``instances`` that are missing, one item per path, in command order.
    ``problem`` tells why a requirement is not met (None: it is); tests inject their own."""
    instances = list(instances)
    tls_names = {n for inst in instances for n in _flag_values(inst.argv, "--tls-name")}
    attacked = next((a for inst in instances if (a := _attacked(inst.argv)) is not None), None)
    hosts = list(dict.fromkeys(h for inst in instances if (h := _host(inst.argv)) is not None))
    found: dict[Path, tuple[Requirement, str, list[str]]] = {}
    for inst in instances:
        for req in requirements(inst, tls_names=tls_names, attacked=attacked, hosts=hosts):
            if req.parent is not None and req.parent in found:
                continue  # the whole directory is missing: reported once
            if req.path in found:
                found[req.path][2].append(inst.name)
                continue
            reason = problem(req)
            if reason is not None:
                found[req.path] = (req, reason, [inst.name])
    return tuple(
        Missing(what=req.what, path=path, reason=reason, needed_by=tuple(dict.fromkeys(users)), fix=req.fix)
        for path, (req, reason, users) in found.items()
    )
