"""Processes as seen through ``/proc`` (Linux): state, process group and start time of a pid.

The start time (clock ticks since boot, field 22 of ``/proc/<pid>/stat``) is recorded with every pid
the launcher writes down, so a pid reused by another process is never mistaken for ours.
"""

from __future__ import annotations

import os
from typing import NamedTuple

__all__ = ["ProcStat", "is_running", "is_stopped", "killpg", "live_groups", "own_identity", "proc_stat"]


class ProcStat(NamedTuple):
    state: str  # R, S, D, T (stopped), t (traced), Z (zombie), ...
    pgrp: int
    start_ticks: int


def proc_stat(pid: int) -> ProcStat | None:
    """State, group and start time of ``pid``; ``None`` if there is no such process."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as handle:
            raw = handle.read().decode("ascii", "replace")
    except (FileNotFoundError, ProcessLookupError, PermissionError):
        return None
    fields = raw[raw.rfind(")") + 2:].split()  # fields[0] is field 3 (state); comm may hold spaces
    try:
        return ProcStat(state=fields[0], pgrp=int(fields[2]), start_ticks=int(fields[19]))
    except (IndexError, ValueError):
        return None


def is_running(pid: int | None, start_ticks: int | None = None) -> bool:
    """True if ``pid`` exists, is not a zombie and (when given) started at ``start_ticks``."""
    if pid is None:
        return False
    stat = proc_stat(pid)
    if stat is None or stat.state == "Z":
        return False
    return start_ticks is None or stat.start_ticks == start_ticks


def is_stopped(pid: int) -> bool:
    """True if ``pid`` is stopped (SIGSTOP) or traced."""
    stat = proc_stat(pid)
    return stat is not None and stat.state in "Tt"


def live_groups() -> dict[int, list[int]]:
    """Process group id -> pids of its members that are not zombies (one scan of /proc)."""
    groups: dict[int, list[int]] = {}
    for entry in os.scandir("/proc"):
        if entry.name.isdigit():
            stat = proc_stat(int(entry.name))
            if stat is not None and stat.state != "Z":
                groups.setdefault(stat.pgrp, []).append(int(entry.name))
    return groups


def killpg(pgid: int, sig: int) -> bool:
    """Signal a process group; False if it no longer exists."""
    try:
        os.killpg(pgid, sig)
        return True
    except ProcessLookupError:
        return False


def own_identity() -> tuple[int, int | None]:
    """(pid, start ticks) of this process."""
    me = proc_stat(os.getpid())
    return os.getpid(), me.start_ticks if me else None
