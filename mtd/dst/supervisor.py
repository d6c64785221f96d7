"""The launcher's restart policy on the virtual clock: a process that exits is restarted after its
backoff, at most ``max_restarts`` times, then reported and left down (docs/faults.md "Crash loops").

Faithful to ``deploy/launcher`` (which mtd must not import; ``tests/dst`` checks these equal it):

- ``RestartPolicy.should_restart(returncode, restarts)`` (deploy/launcher/spec.py): mode "no" never
  restarts, "on-failure" restarts a non-zero exit, "always" any exit, and none once ``restarts``
  automatic restarts reach ``max_restarts`` (the count is over the process's whole life: the launcher
  has no time window that forgets old restarts);
- ``Executor.supervise_once`` (deploy/launcher/executor.py), called every ``POLL_S`` by
  ``Deployment.supervise``: at the first poll that sees the process gone, a process the policy does
  not restart is no longer supervised and, unless its mode is "no", reported once as a ``skip`` event
  "not restarted: <max_restarts> restarts used"; otherwise it is restarted at the first poll at least
  ``backoff_s`` after its exit, and its count grows by one. A process found running again at that
  poll (restarted by hand, i.e. a :class:`mtd.dst.faults.Crash`'s restart) is left alone.

Only exits the process makes itself reach the supervisor (a node that raised, a start that fails in a
:class:`mtd.dst.faults.CrashLoop`); a :class:`mtd.dst.faults.Crash` is a kill followed by the fault's
own restart at its end, as ``mtd deploy kill`` then ``mtd deploy restart`` (a restart by hand, which
the launcher does not count).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Protocol

from .bus import Bus, Host

__all__ = [
    "BACKOFF_S",
    "MAX_RESTARTS",
    "POLL_S",
    "Policy",
    "RestartPolicy",
    "SupervisorEvent",
    "VirtualSupervisor",
    "poll_after",
]

#: deploy.launcher.spec.DEFAULT_MAX_RESTARTS
MAX_RESTARTS = 5
#: deploy.launcher.spec.DEFAULT_BACKOFF_S
BACKOFF_S = 0.5
#: deploy.launcher.deployment.Deployment.supervise's default ``interval``
POLL_S = 0.1


class Policy(Protocol):
    """What the supervisor reads of a restart policy (``deploy.launcher.spec.RestartPolicy`` has it)."""

    @property
    def mode(self) -> str: ...

    @property
    def max_restarts(self) -> int | None: ...

    @property
    def backoff_s(self) -> float: ...

    def should_restart(self, returncode: int | None, restarts: int) -> bool: ...


@dataclass(frozen=True)
class RestartPolicy:
    """The launcher's policy, as deploy/launcher/spec.py has it (the default of DST's processes:
    ``restart = "on-failure"`` with the launcher's default count and backoff, as the deploy files
    users run give their sensor hosts)."""

    mode: str = "on-failure"
    max_restarts: int | None = MAX_RESTARTS
    backoff_s: float = BACKOFF_S

    def __post_init__(self) -> None:
        if self.mode not in ("no", "on-failure", "always"):
            raise ValueError(f"restart mode must be 'no', 'on-failure' or 'always', got {self.mode!r}")
        if self.max_restarts is not None and self.max_restarts < 0:
            raise ValueError(f"max_restarts must be >= 0 or None, got {self.max_restarts}")
        if not self.backoff_s >= 0.0:
            raise ValueError(f"backoff_s must be >= 0, got {self.backoff_s}")

    def should_restart(self, returncode: int | None, restarts: int) -> bool:
        if self.mode == "no":
            return False
        if self.max_restarts is not None and restarts >= self.max_restarts:
            return False
        return self.mode == "always" or returncode != 0


@dataclass(frozen=True)
class SupervisorEvent:
    """One thing the supervisor did: ``restart`` (automatic, ``count`` after it) or ``skip`` (gave up
    and reported ``detail``), at virtual time ``t``."""

    t: float
    host: str
    kind: str
    count: int
    detail: str = ""


def poll_after(t: float, poll_s: float = POLL_S) -> float:
    """The first poll of a supervisor polling every ``poll_s`` from time 0 at or after ``t``.

    A relative 1e-9 slack keeps a ``t`` that is a multiple of ``poll_s`` up to rounding (0.1 + 0.5)
    on its own poll."""
    return math.ceil(t / poll_s - 1e-9) * poll_s


class VirtualSupervisor:
    """Watches the exits of the hosts it is given a policy for and applies the policy on ``bus``'s
    clock; ``events`` is its history, ``restarts[host]`` the automatic restarts so far."""

    def __init__(self, bus: Bus, policies: Mapping[str, Policy], *, poll_s: float = POLL_S) -> None:
        if poll_s <= 0:
            raise ValueError(f"poll_s must be > 0, got {poll_s}")
        self.bus, self.policies, self.poll_s = bus, dict(policies), poll_s
        self.restarts = {name: 0 for name in self.policies}
        self.supervised = set(self.policies)
        self.events: list[SupervisorEvent] = []
        self._pending = 0            # decisions scheduled and not yet taken
        bus.on_exit = self._exited

    def settled(self) -> bool:
        """No decision is waiting (every exited process is restarted or given up on)."""
        return self._pending == 0

    def reported(self, host: str) -> list[SupervisorEvent]:
        return [e for e in self.events if e.host == host and e.kind == "skip"]

    def _exited(self, host: Host, code: int) -> None:
        policy = self.policies.get(host.name)
        if policy is None or host.name not in self.supervised:
            return
        now = self.bus.now
        if not policy.should_restart(code, self.restarts[host.name]):
            self._pending += 1
            self.bus.at(poll_after(now, self.poll_s), lambda: self._give_up(host, policy))
        else:
            self._pending += 1
            incarnation = host.incarnation
            self.bus.at(poll_after(now + policy.backoff_s, self.poll_s), lambda: self._restart(host, incarnation))

    def _give_up(self, host: Host, policy: Policy) -> None:
        self._pending -= 1
        self.supervised.discard(host.name)
        if policy.mode != "no":
            self.events.append(SupervisorEvent(self.bus.now, host.name, "skip", self.restarts[host.name],
                                               f"not restarted: {policy.max_restarts} restarts used"))

    def _restart(self, host: Host, incarnation: int) -> None:
        self._pending -= 1
        if host.alive or host.incarnation != incarnation or host.name not in self.supervised:
            return     # started again by hand meanwhile: the launcher sees it running
        self.restarts[host.name] += 1
        self.events.append(SupervisorEvent(self.bus.now, host.name, "restart", self.restarts[host.name]))
        self.bus.start(host.name)
