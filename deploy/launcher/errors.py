"""The launcher's exceptions.

Exceptions::

    DeployError (RuntimeError)            anything the launcher could not do
    ├── DeployFileError (+ ValueError)    the deploy file is invalid; names the service and field
    ├── MissingFilesError                 files the services need (model, keys, certificates) are
    │                                     missing; names each and the command that creates it
    ├── UnknownHostError (+ ValueError)   ``--host`` names no host of the file (or a file with
    │                                     [hosts] tables was given none); lists the hosts
    └── NotReadyError (+ TimeoutError)    an instance exited or timed out before it was ready;
                                          carries the last log lines
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

__all__ = ["TAIL_LINES", "DeployError", "DeployFileError", "MissingFilesError", "NotReadyError", "UnknownHostError"]

TAIL_LINES = 20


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


class MissingFilesError(DeployError):
    """Files the services of a deploy file read are missing; ``missing`` holds the ``preflight.Missing``
    items (what, which instances, the command that creates it)."""

    def __init__(self, source: str, missing: Sequence[object]) -> None:
        self.source = source
        self.missing = list(missing)
        lines = [str(item) for item in self.missing]
        super().__init__(f"{source}: nothing started, files the services need are missing:\n" + "\n".join(lines))


class UnknownHostError(DeployError, ValueError):
    """The launcher was told to be a host the deploy file does not know (``--host``)."""

    def __init__(self, source: str, host: str, hosts: Sequence[str], declared: bool) -> None:
        self.source, self.host, self.hosts = source, host, list(hosts)
        listing = ", ".join(self.hosts) or "none"
        if declared and host == "local":
            message = (f"{source} places its services on hosts {listing}: say which one this launcher is, "
                       f"with --host NAME (e.g. --host {self.hosts[0]})")
        elif declared:
            message = f"{source}: unknown host {host!r}; its hosts are {listing} ([hosts.<name>] tables)"
        else:
            message = f"{source}: no service is placed on host {host!r}; the services' host labels are {listing}"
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
