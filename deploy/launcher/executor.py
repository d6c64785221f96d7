"""Carry out plans with real processes: spawn, wait for readiness, signal, stop groups, restart.

Every instance is started with ``subprocess`` in its own session (``start_new_session=True``), so its
whole process group can be signalled, with stdout and stderr appended to ``<run_dir>/<instance>.log``
and its pid in ``<run_dir>/<instance>.pid``. Nothing here forks a process that holds a Zenoh session:
``subprocess`` is fork + exec in C with no Python code in between, safe even after this process
opened the liveliness probe session. What the executor does or sees is appended to ``events`` and
written to the state file after each change.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shlex
import signal
import subprocess
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import NamedTuple

from deploy.launcher import procfs
from deploy.launcher.errors import DeployError, NotReadyError
from deploy.launcher.plan import Observation, UpPlan, plan_down
from deploy.launcher.preflight import check as preflight_check
from deploy.launcher.readiness import Probes, marker_seen
from deploy.launcher.spec import DeploySpec, InstanceSpec
from deploy.launcher.state import InstanceRecord, RunState, now_iso, tail

__all__ = ["POLL_S", "Executor", "LaunchEvent"]

logger = logging.getLogger("deploy")

POLL_S = 0.02  # poll period of condition waits (process state, log file, liveliness)


class LaunchEvent(NamedTuple):
    """Something the launcher did or saw: ``time`` is wall-clock (``time.time()``) seconds.

    ``kind``: spawn, ready, exit, signal, restart, remote, skip.
    """

    time: float
    instance: str
    kind: str
    pid: int | None
    detail: str = ""


class Executor:
    """The process side of one deployment on this host: the parent of what it starts.

    ``records`` and the phase live in ``state`` (shared with the ``Deployment`` that owns both);
    ``cancel`` is polled while waiting for readiness (a foreground ``up`` sets it to its Ctrl-C flag).
    """

    def __init__(
        self, spec: DeploySpec, state: RunState, probes: Probes, *, local_host: str, events: list[LaunchEvent]
    ) -> None:
        self.spec = spec
        self.state = state
        self.probes = probes
        self.local_host = local_host
        self.events = events
        self.cancel: Callable[[], bool] = lambda: False

    @property
    def records(self) -> dict[str, InstanceRecord]:
        return self.state.records

    def log_path(self, instance: str) -> Path:
        return self.spec.run_dir / f"{instance}.log"

    def pid_path(self, instance: str) -> Path:
        return self.spec.run_dir / f"{instance}.pid"

    def event(self, instance: str, kind: str, pid: int | None, detail: str = "") -> LaunchEvent:
        event = LaunchEvent(time.time(), instance, kind, pid, detail)
        self.events.append(event)
        logger.info("%s %s pid=%s %s", instance, kind, pid if pid is not None else "-", detail)
        return event

    def note_in_log(self, instance: str, text: str) -> None:
        with self.log_path(instance).open("ab") as handle:
            handle.write(f"=== mtd-deploy {now_iso()} {instance}: {text}\n".encode())

    # ---- observing ---------------------------------------------------------------------------

    def running(self, name: str) -> bool:
        """The instance's process is running (alive or stopped); records its exit otherwise."""
        rec = self.records.get(name)
        if rec is None or rec.pid is None or rec.exited_at is not None:
            return False
        if rec.popen is not None:
            returncode = rec.popen.poll()
            if returncode is None:
                return True
            self.record_exit(name, returncode)
            return False
        if procfs.is_running(rec.pid, rec.start_ticks):
            return True
        self.record_exit(name, rec.returncode)  # not our child: the code is unknown unless recorded
        return False

    def record_exit(self, name: str, returncode: int | None) -> None:
        rec = self.records[name]
        rec.exited_at = time.time()
        rec.returncode = returncode
        detail = f"code {returncode}" if returncode is not None else "code unknown (not our child)"
        if returncode is not None and returncode < 0:
            with contextlib.suppress(ValueError):
                detail += f" ({signal.Signals(-returncode).name})"
        self.event(name, "exit", rec.pid, detail)
        with contextlib.suppress(OSError):
            self.note_in_log(name, f"pid {rec.pid} exited with {detail}")
        with contextlib.suppress(FileNotFoundError):
            self.pid_path(name).unlink()
        self.state.save()

    def observe(self) -> Observation:
        """What runs now (recording exits on the way), what another launcher started, and which
        files the local instances need are missing."""
        running = frozenset(name for name in [*self.records, *(i.name for i in self.spec.instances())]
                            if self.running(name))
        foreign = {name: rec.pid for name, rec in self.records.items()
                   if rec.popen is None and rec.pid is not None and name in running}
        sup = self.state.live_supervisor()
        local = [inst for inst in self.spec.instances() if inst.host == self.local_host]
        return Observation(
            running=running,
            foreign=foreign,
            other_supervisor=sup if sup != os.getpid() else None,
            missing=preflight_check(local),
        )

    # ---- starting ----------------------------------------------------------------------------

    def spawn(self, inst: InstanceSpec) -> int:
        self.spec.run_dir.mkdir(parents=True, exist_ok=True)
        rec = self.records.get(inst.name)
        if rec is None or rec.popen is None:  # first start by this launcher: forget older runs
            rec = self.records[inst.name] = InstanceRecord()
        is_restart = rec.pid is not None
        with self.log_path(inst.name).open("ab") as log:
            attempt = f" (restart {rec.restarts + 1})" if is_restart else ""
            log.write(f"=== mtd-deploy {now_iso()} {inst.name}: start{attempt}: {shlex.join(inst.argv)}\n".encode())
            log.flush()
            offset = log.tell()
            try:
                popen = subprocess.Popen(
                    inst.argv, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT, cwd=inst.cwd,
                    env={**os.environ, **inst.env}, start_new_session=True, close_fds=True,
                )
            except OSError as exc:
                log.write(f"=== mtd-deploy: cannot start: {exc}\n".encode())
                raise DeployError(f"instance {inst.name!r}: cannot start {inst.argv[0]!r}: {exc}") from exc
        stat = procfs.proc_stat(popen.pid)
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
        self.event(inst.name, "restart" if is_restart else "spawn", popen.pid, shlex.join(inst.argv))
        self.state.save()
        return popen.pid

    def execute_up(self, plan: UpPlan, overall: float | None, started: list[str]) -> None:
        """Carry out ``plan`` level by level: spawn (or note remote instances), then wait for each
        to be ready before the next level. Appends what it spawned to ``started``."""
        plan.check_files()
        for level in plan.levels:
            waits: list[tuple[InstanceSpec, float]] = []
            for step in level:
                inst = step.instance
                budget = time.monotonic() + inst.ready_timeout_s
                deadline = min(budget, overall) if overall is not None else budget
                if step.action == "wait-remote":
                    self.event(inst.name, "remote", None, f"host {inst.host}: waiting for {inst.ready.key}")
                    waits.append((inst, deadline))
                elif step.action == "skip":
                    self.event(inst.name, "skip", None, f"host {inst.host}: started by its launcher")
                elif step.action == "spawn":
                    self.spawn(inst)
                    started.append(inst.name)
                    waits.append((inst, deadline))
            for inst, deadline in waits:
                self.await_ready(inst, deadline)

    # ---- readiness ---------------------------------------------------------------------------

    def ready_now(self, inst: InstanceSpec, deadline: float) -> bool:
        """One readiness check, no waiting beyond a liveliness round trip."""
        if inst.ready.kind == "none":
            return True
        if inst.ready.kind == "liveliness":
            return bool(self.probes.liveliness(inst.ready.key, deadline))
        return marker_seen(self.log_path(inst.name), self.records[inst.name], inst.ready.target)

    def mark_ready(self, name: str, pid: int | None) -> float:
        rec = self.records.setdefault(name, InstanceRecord())
        rec.ready_at = time.time()
        self.event(name, "ready", pid)
        self.state.save()
        return rec.ready_at

    def not_ready(self, name: str, reason: str) -> NotReadyError:
        path = self.log_path(name)
        return NotReadyError(name, reason, tail(path), path if path.exists() else None)

    def await_ready(self, inst: InstanceSpec, deadline: float) -> float:
        """Wait until ``inst`` passes its check; ``NotReadyError`` if it exits or ``deadline`` passes."""
        name = inst.name
        remote = inst.host != self.local_host
        while True:
            if self.cancel():
                raise DeployError(f"cancelled while waiting for {name!r} to be ready")
            running = remote or self.running(name)  # sampled before the check: a marker printed
            if self.ready_now(inst, deadline):      # just before a quick exit still counts
                return self.mark_ready(name, None if remote else self.records[name].pid)
            if not running:
                rec = self.records[name]
                code = rec.returncode if rec.returncode is not None else "unknown"
                raise self.not_ready(name, f"exited with code {code} before it was ready ({inst.ready.describe()})")
            if time.monotonic() >= deadline:
                raise self._timed_out(inst, remote)
            time.sleep(POLL_S)

    def _timed_out(self, inst: InstanceSpec, remote: bool) -> NotReadyError:
        reason = f"was not ready within {inst.ready_timeout_s:g} s ({inst.ready.describe()})"
        if inst.ready.kind == "liveliness" and self.probes.last_error:
            reason += f"; router {self.probes.router} unreachable: {self.probes.last_error}"
        if remote:
            return NotReadyError(inst.name, reason + f"; it runs on host {inst.host!r}, started by its launcher")
        return self.not_ready(inst.name, reason)

    def settle_stale_token(self, inst: InstanceSpec) -> None:
        """Before restarting: wait (up to 3 s) until the previous process's token is gone, so the
        new one is not declared ready on a stale token. Only for literal keys (no wildcards)."""
        if inst.ready.kind != "liveliness" or "*" in inst.ready.key:
            return
        deadline = time.monotonic() + 3.0
        while self.probes.liveliness(inst.ready.key, min(deadline, time.monotonic() + 0.3)):
            if time.monotonic() >= deadline:
                logger.warning("%s: token %s still present before restart", inst.name, inst.ready.key)
                return
            time.sleep(POLL_S)

    # ---- signals -----------------------------------------------------------------------------

    def require_running(self, name: str) -> int:
        if not self.running(name):
            rec = self.records.get(name)
            state = "never started" if rec is None or rec.pid is None else f"exited with code {rec.returncode}"
            raise DeployError(f"instance {name!r} is not running ({state})")
        pid = self.records[name].pid
        assert pid is not None
        return pid

    def signal(self, name: str, sig: int, *, wait: bool) -> int:
        pid = self.require_running(name)
        procfs.killpg(pid, sig)
        self.event(name, "signal", pid, signal.Signals(sig).name)
        if wait:
            deadline = time.monotonic() + 10.0
            while self.running(name):
                if time.monotonic() >= deadline:
                    raise DeployError(
                        f"instance {name!r} (pid {pid}) still running 10 s after {signal.Signals(sig).name}"
                    )
                time.sleep(POLL_S)
        return pid

    def freeze(self, name: str, sig: int, *, stopped: bool) -> int:
        pid = self.require_running(name)
        procfs.killpg(pid, sig)
        self.event(name, "signal", pid, signal.Signals(sig).name)
        deadline = time.monotonic() + 5.0
        while True:
            stat = procfs.proc_stat(pid)
            if stat is None or stat.state == "Z" or (stat.state in "Tt") == stopped:
                return pid
            if time.monotonic() >= deadline:
                raise DeployError(f"instance {name!r} (pid {pid}) did not {'stop' if stopped else 'continue'}")
            time.sleep(0.005)

    # ---- stopping ----------------------------------------------------------------------------

    def _stop_targets(self, names: Sequence[str]) -> list[str]:
        """The instances among ``names`` whose group still has members, skipping reused pids."""
        groups = procfs.live_groups()
        targets: list[str] = []
        for name in names:
            rec = self.records.get(name)
            if rec is None or rec.pid is None:
                continue
            leader = procfs.proc_stat(rec.pid)
            if leader is not None and leader.state != "Z" and rec.start_ticks not in (None, leader.start_ticks):
                logger.warning("%s: pid %d was reused by another process; not signalling it", name, rec.pid)
                continue
            if rec.pid in groups or self.running(name):
                targets.append(name)
        return targets

    def _group(self, name: str) -> int:
        pid = self.records[name].pid
        assert pid is not None
        return pid

    def stop_groups(self, names: Sequence[str], timeout: float) -> None:
        """SIGTERM (+SIGCONT, for stopped ones) each group, wait up to ``timeout``, SIGKILL the rest;
        return when no member of any of these groups is left."""
        targets = self._stop_targets(names)
        for name in targets:
            procfs.killpg(self._group(name), signal.SIGTERM)
            # a stopped process handles SIGTERM only once continued
            procfs.killpg(self._group(name), signal.SIGCONT)
            self.event(name, "signal", self._group(name), "SIGTERM (down)")
        deadline = time.monotonic() + timeout
        killed = False
        while targets:
            for name in targets:
                self.running(name)  # reaps our children
            groups = procfs.live_groups()
            targets = [n for n in targets if self._group(n) in groups or self.running(n)]
            if not targets:
                break
            if time.monotonic() >= deadline:
                if killed:
                    raise DeployError(
                        "processes survived SIGKILL: " + ", ".join(f"{n} (group {self._group(n)})" for n in targets)
                    )
                for name in targets:
                    procfs.killpg(self._group(name), signal.SIGKILL)
                    self.event(name, "signal", self._group(name), f"SIGKILL (still running {timeout:g} s after SIGTERM)")
                killed = True
                deadline = time.monotonic() + 5.0
            time.sleep(POLL_S)

    def take_down(self, names: Sequence[str], timeout: float) -> None:
        """Stop ``names`` in the order of ``plan_down`` and remove their pid files."""
        names = list(names)
        for name in names:
            if name in self.records:
                self.records[name].supervised = False
        for batch in plan_down(self.spec, names).batches:
            self.stop_groups(batch, timeout)
        for name in names:
            self.running(name)
            with contextlib.suppress(FileNotFoundError):
                self.pid_path(name).unlink()
        self.state.save()

    # ---- restart policy ----------------------------------------------------------------------

    def supervise_once(self) -> list[LaunchEvent]:
        """One monitoring step (see ``Deployment.supervise_once``)."""
        actions: list[LaunchEvent] = []
        with self.probes.scope():
            for inst in self.spec.instances():
                rec = self.records.get(inst.name)
                if rec is None or rec.pid is None or not rec.supervised or inst.host != self.local_host:
                    continue
                if self.running(inst.name):
                    if rec.ready_at is None and self.ready_now(inst, time.monotonic() + 0.2):
                        self.mark_ready(inst.name, rec.pid)
                    continue
                if rec.popen is None:
                    continue  # not our child: whoever started it supervises it
                if not inst.restart.should_restart(rec.returncode, rec.auto_restarts):
                    rec.supervised = False
                    if inst.restart.mode != "no":
                        used = f"not restarted: {inst.restart.max_restarts} restarts used"
                        self.event(inst.name, "skip", rec.pid, used)
                    continue
                if rec.exited_at is not None and time.time() - rec.exited_at < inst.restart.backoff_s:
                    continue
                self.settle_stale_token(inst)
                rec.auto_restarts += 1
                self.spawn(inst)
                actions.append(self.events[-1])
        return actions
