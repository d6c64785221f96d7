"""The simulator's disks: what a host crash keeps, the host-crash fault, and its checker.

:class:`VirtualDisk` is the in-memory twin of ``services.checkpoint.FileDisk`` (the
:class:`mtd.storage.Disk` seam). Each file is an inode with its current bytes and its *durable*
bytes (as of its last ``fsync``); the directory has its current names and its durable names (as of
the last ``fsync_dir``). :meth:`VirtualDisk.power_loss` is a host crash: the names go back to the
durable ones (a rename or a new file whose directory was not synced is undone), every file back to
its durable bytes, except that a file whose unsynced change was an append keeps a random prefix of
it (the kernel may have written some of those pages: a torn last row). ``honour_fsync=False`` is the
mutant that never syncs (what the services did before this module), for tests that the checker
catches it.

:class:`HostStorage` is what the bus gives a host (``Host.storage``): the runtime's
:class:`mtd.storage.Store` over a checkpoint file and an :class:`mtd.storage.AuditFile` on the
host's virtual disk, reopened (torn rows cut, tags checked) at every start.

:class:`HostCrash` kills every process of one machine at once; before they restart, each one's
disk loses what was not synced, and ``tamper`` flips one bit at rest in one file. :func:`run_durable`
runs a world under such faults (and the usual ones) with every crashed process on a virtual disk,
and judges it with :func:`mtd.dst.check.check` plus :func:`check_durability`:

- ``acknowledged_audit``: every event fusion published is in the audit log on disk, verified;
- ``acknowledged_state``: no process publishes an estimate (sensor) or fused estimate for a step it
  had published before a host crash (it would have restarted from a checkpoint older than what it
  acknowledged);
- ``audit_intact``: the audit log verifies except for rows the schedule tampered, and no
  ``audit.behind_checkpoint`` (rows the last checkpoint had seen are all there);
- ``tamper_refused``: a tampered checkpoint is refused (``checkpoint.refused``, the node starts with
  nothing), a tampered audit row is reported (``audit.refused``) and not kept.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from mtd.keys import default_nodes, node_keys, storage_key
from mtd.nodes.actions import Log
from mtd.nodes.protocol import Keychain
from mtd.seal import open_sealed
from mtd.wire.estimates import HostLayout, parse_estimates
from mtd.storage import AuditFile, AuditScan, CheckpointStore, Store, audit_key

from .bus import Bus
from .check import Verdict, check
from .deployment import FUSION, PLANT, SCHEDULER, World, build, host_name
from .faults import Crash, CrashLoop, Fault, FaultyLinks, install
from .run import _reduced   # the run module's cache of reduced models
from .supervisor import RestartPolicy, VirtualSupervisor

__all__ = ["VirtualDisk", "HostStorage", "HostCrash", "attach", "run_durable", "check_durability", "machines", "main",
           "draw_host_crash", "CHECKPOINT", "AUDIT"]

CHECKPOINT, AUDIT = "checkpoint", "audit"


@dataclass
class _Inode:
    data: bytes = b""
    durable: bytes = b""


class VirtualDisk:
    """A directory in memory that knows what was synced (module docstring). ``ops`` counts calls."""

    def __init__(self, *, honour_fsync: bool = True) -> None:
        self.honour_fsync = honour_fsync
        self.names: dict[str, _Inode] = {}
        self.durable_names: dict[str, _Inode] = {}
        self.ops = 0
        #: raise PowerCut at the start of this op (counting from 1), for tests of write orders
        self.cut_at: int | None = None

    def _op(self) -> None:
        self.ops += 1
        if self.cut_at is not None and self.ops >= self.cut_at:
            raise PowerCut(self.ops)

    def read(self, name: str) -> bytes | None:
        inode = self.names.get(name)
        return None if inode is None else inode.data

    def write(self, name: str, data: bytes) -> None:
        self._op()
        inode = self.names.get(name)
        if inode is None:
            inode = self.names[name] = _Inode()
        inode.data = bytes(data)

    def append(self, name: str, data: bytes) -> None:
        self._op()
        inode = self.names.get(name)
        if inode is None:
            inode = self.names[name] = _Inode()
        inode.data += data

    def fsync(self, name: str) -> None:
        self._op()
        if self.honour_fsync:
            self.names[name].durable = self.names[name].data

    def rename(self, src: str, dst: str) -> None:
        self._op()
        self.names[dst] = self.names.pop(src)

    def fsync_dir(self) -> None:
        self._op()
        if self.honour_fsync:
            self.durable_names = dict(self.names)

    def power_loss(self, rng: np.random.Generator) -> dict[str, int]:
        """A host crash: keep what was synced (module docstring). Returns, per file that lost bytes,
        how many of its unsynced bytes were lost."""
        lost: dict[str, int] = {}
        self.names = dict(self.durable_names)
        for name, inode in self.names.items():
            if inode.data == inode.durable:
                continue
            if inode.data.startswith(inode.durable):          # an unsynced append: a prefix may remain
                extra = inode.data[len(inode.durable):]
                keep = int(rng.integers(0, len(extra) + 1))
                inode.data = inode.durable + extra[:keep]
                lost[name] = len(extra) - keep
            else:
                lost[name] = len(inode.data)
                inode.data = inode.durable
        self.cut_at = None
        return lost

    def tamper(self, name: str, offset: int, bit: int = 0) -> None:
        """Flip one bit of ``name`` at rest (durable and current bytes alike)."""
        inode = self.names[name]
        for attr in ("data", "durable"):
            raw = bytearray(getattr(inode, attr))
            if offset < len(raw):
                raw[offset] ^= 1 << bit
                setattr(inode, attr, bytes(raw))


class PowerCut(RuntimeError):
    """The power went at a disk operation (``VirtualDisk.cut_at``)."""


class HostStorage:
    """A host's checkpoint and audit log on its :class:`VirtualDisk`, behind :class:`mtd.storage.Store`."""

    def __init__(self, disk: VirtualDisk, key: bytes, clock: Callable[[], float], *, checkpoints: bool,
                 audit: bool) -> None:
        self.disk, self.key, self.clock = disk, key, clock
        self.has_checkpoints, self.has_audit = checkpoints, audit
        self.resumes: list[bool] = []           # per start: was the node given a checkpoint
        self.tampered: list[tuple[str, int]] = []   # (file, byte offset) flipped at rest by the schedule
        self.store = self._open()

    def _open(self) -> Store:
        self.audit_file = AuditFile(self.disk, AUDIT, self.key, self.clock) if self.has_audit else None
        ckpt = CheckpointStore(self.disk, CHECKPOINT, self.key) if self.has_checkpoints else None
        return Store(ckpt, self.audit_file)

    def resume(self) -> tuple[dict[str, Any] | None, list[Log]]:
        """Reopen what is on the disk now (as a restarted process does) and say what was found."""
        self.store = self._open()
        state, logs = self.store.resume(self.audit_file.opened if self.audit_file is not None else None)
        self.resumes.append(state is not None)
        return state, logs

    def checkpoint(self, state: Mapping[str, Any]) -> None:
        self.store.checkpoint(state)

    def audit(self, row: Mapping[str, Any]) -> None:
        self.store.audit(row)

    def barrier(self) -> None:
        self.store.barrier()

    def scan(self) -> AuditScan:
        return self.audit_file.scan() if self.audit_file is not None else AuditScan()

    def audit_view(self) -> dict[tuple[Any, ...], dict[str, Any]]:
        """The verified rows on disk, by event, as ``Host.audit`` holds them."""
        return {audit_key(r): r for r in self.scan().rows}


@dataclass(frozen=True)
class HostCrash:
    """Every process of one machine dies at ``start`` and restarts at ``end`` from what its disk
    kept. ``torn``: the first one dies after that many actions of its next action list (or at
    ``end``); ``tamper``: ``"checkpoint"`` or ``"audit"``, one bit flipped at rest in that file of the
    first process that has it (in the audit log, inside one row's tag or body)."""

    hosts: tuple[str, ...]
    start: float
    end: float
    torn: int | None = None
    tamper: str | None = None


def machines(world: World) -> list[tuple[str, ...]]:
    """How the default world's processes share machines: fusion with the scheduler, each sensor host
    alone (the plant and the attacker are the physical world and are not crashed)."""
    return [(FUSION, SCHEDULER), *((name,) for name, _ in world.sensor_hosts())]


def draw_host_crash(seed: int, world: World) -> HostCrash:
    """One host crash from ``seed`` inside the first half of the run (as :func:`mtd.dst.faults.draw`)."""
    rng = np.random.default_rng([seed, 11])
    heal_by = 0.5 * world.steps / world.rate
    start = float(rng.uniform(0.1, heal_by * 0.8))
    end = float(min(heal_by, start + rng.uniform(0.05, 0.6)))
    group = machines(world)[int(rng.integers(len(machines(world))))]
    torn = int(rng.integers(1, 4)) if rng.random() < 0.5 else None
    return HostCrash(group, start, end, torn=torn)


def attach(bus: Bus, world: World, names: set[str], *, honour_fsync: bool = True) -> dict[str, HostStorage]:
    """Give each host of ``names`` a virtual disk and the runtime's storage on it (keyed as the
    service would: ``storage_key`` of its key files). Call right after :func:`build`."""
    attacked = tuple(world.attack.sensors) if world.attack is not None else ()
    hosts = world.key_hosts()
    nodes = default_nodes(world.model.m, attacker=bool(attacked), hosts=hosts)
    sensor_hosts = dict(world.sensor_hosts())
    out = {}
    for name in names:
        holders = ["fusion"] if name == FUSION else [f"sensor-{host_name(name)}"] if name in sensor_hosts else []
        if not holders:
            continue     # the scheduler, plant and attacker store nothing
        key = storage_key(*(node_keys(world.root, n, nodes, attacked=attacked, hosts=hosts) for n in holders))
        out[name] = bus.hosts[name].storage = HostStorage(
            VirtualDisk(honour_fsync=honour_fsync), key, lambda: bus.now, checkpoints=True, audit=name == FUSION)
    return out


def _install_host_crashes(bus: Bus, faults: tuple[Fault | HostCrash, ...], seed: int) -> None:
    rng = np.random.default_rng([seed, 13])
    for f in faults:
        if not isinstance(f, HostCrash):
            continue

        def down(f: HostCrash = f) -> None:
            for i, name in enumerate(f.hosts):
                if i == 0 and f.torn is not None:
                    bus.crash_torn(name, f.torn)
                else:
                    bus.crash(name)

        def up(f: HostCrash = f) -> None:
            tampered = False
            for name in f.hosts:
                host = bus.hosts[name]
                if host.torn is not None:       # no action list came while armed: it dies now
                    host.torn = None
                    bus.crash(name)
                storage = host.storage
                if storage is not None:
                    storage.disk.power_loss(rng)
                    if f.tamper is not None and not tampered:
                        tampered = _tamper(storage, f.tamper, rng)
            for name in f.hosts:
                if not bus.hosts[name].alive:
                    bus.start(name)
        bus.at(f.start, down)
        bus.at(f.end, up)


def _tamper(storage: HostStorage, what: str, rng: np.random.Generator) -> bool:
    raw = storage.disk.read(what)
    if not raw:
        return False
    if what == AUDIT:
        # Frame starts (b"AR" + length + mac + body): flip a bit past the 6-byte header of one frame.
        starts, pos = [], 0
        while pos + 6 <= len(raw):
            starts.append(pos)
            pos += 6 + 32 + int.from_bytes(raw[pos + 2:pos + 6], "little")
        a = starts[int(rng.integers(len(starts)))]
        b = (starts + [len(raw)])[starts.index(a) + 1]
        offset = int(rng.integers(a + 6, b))
    else:
        offset = int(rng.integers(len(raw)))
    storage.disk.tamper(what, offset, int(rng.integers(8)))
    storage.tampered.append((what, offset))
    return True


def _as_process_faults(faults: tuple[Fault | HostCrash, ...]) -> tuple[Fault, ...]:
    """The schedule as :func:`mtd.dst.check.check` knows faults: a host crash is a crash of each of
    its processes (the first one torn as the host crash says)."""
    out: list[Fault] = []
    for f in faults:
        if isinstance(f, HostCrash):
            out += [Crash(name, f.start, f.end, torn=f.torn if i == 0 else None) for i, name in enumerate(f.hosts)]
        else:
            out.append(f)
    return tuple(out)


def run_durable(world: World, faults: tuple[Fault | HostCrash, ...], seed: int, *,
                honour_fsync: bool = True) -> tuple[Bus, Verdict, dict[str, HostStorage]]:
    """One run of ``world`` under ``faults`` (host crashes included), every crashed process on a
    virtual disk, judged by :func:`mtd.dst.check.check` and :func:`check_durability`."""
    reduced = _reduced(world.model)
    plain = _as_process_faults(faults)
    crashed = {f.host for f in plain if isinstance(f, (Crash, CrashLoop))}
    world = dataclasses.replace(world, checkpoint_fusion=world.checkpoint_fusion and FUSION in crashed,
                                checkpoint_sensors=world.checkpoint_sensors and bool(crashed - {FUSION}))
    bus = Bus(FaultyLinks(faults=tuple(f for f in faults if not isinstance(f, HostCrash)), seed=seed))
    build(bus, world, reduced)
    storages = attach(bus, world, crashed, honour_fsync=honour_fsync)
    # The launcher's restart policy on every host, as in mtd.dst.run.run_world (a crash loop is
    # restarted, then reported); a host crash's restart is the machine's, not the supervisor's.
    supervisor = VirtualSupervisor(bus, {name: RestartPolicy() for name in bus.hosts})
    install(bus, tuple(f for f in faults if not isinstance(f, HostCrash)))
    _install_host_crashes(bus, faults, seed)
    limit = world.steps / world.rate + 5.0
    bus.run(limit, stop=lambda: bus.hosts[FUSION].finished is not None and bus.hosts[PLANT].finished is not None
            and supervisor.settled())
    for name, storage in storages.items():
        if storage.has_audit:
            bus.hosts[name].audit = storage.audit_view()
    verdict = check(bus, world, plain, reduced, supervisor)
    for what in check_durability(bus, world, faults, storages):
        verdict.fail(what)
    return bus, verdict, storages


def _published_steps(bus: Bus, world: World) -> list[tuple[float, str, str, int, Mapping[str, Any]]]:
    """(time, host, stream, step, body) of every estimate, fused estimate and event, opened with
    the keys their receivers hold (a forged copy does not open and is not counted)."""
    attacked = tuple(world.attack.sensors) if world.attack is not None else ()
    hosts = world.key_hosts()
    nodes = default_nodes(world.model.m, attacker=bool(attacked), hosts=hosts)
    fusion = Keychain(node_keys(world.root, "fusion", nodes, attacked=attacked, hosts=hosts))
    observer = Keychain(node_keys(world.root, "observer", nodes, attacked=attacked, hosts=hosts))
    reduced = _reduced(world.model)
    names = {f"dst/sensor/{h}/estimates": h for h in hosts}
    layouts = {h: HostLayout(ids, tuple(reduced[i].dim for i in ids)) for h, ids in hosts.items()}
    out: list[tuple[float, str, str, int, Mapping[str, Any]]] = []
    for t, src, full, payload in bus.trace:
        key = full.split("/", 1)[1] if full.startswith("mtd/") else full
        if key in names:  # one message per sensor host: every entry is that sensor's estimate of the step
            h = names[key]
            env = open_sealed(payload, fusion.ring(f"estimates/{h}", f"sensor-{h}"), expect_type="estimate")
            entries, _ = parse_estimates(env.body, env.step, layouts[h])
            out.extend((t, src, f"estimate/{e.sensor}", env.step, {"zeta": e.zeta, "updated": e.updated})
                       for e in entries)
        elif key == "dst/fusion/estimate":
            env = open_sealed(payload, observer.ring("fused", "fusion"), expect_type="fused")
            out.append((t, src, "fused", env.step, env.body))
        elif key == "dst/fusion/event":
            env = open_sealed(payload, observer.ring("event", "fusion"), expect_type="event")
            out.append((t, src, "event", env.step, env.body))
    return out


def _logs(bus: Bus, name: str, event: str, after: float) -> list[Log]:
    return [log for t, log in bus.hosts[name].logs if log.event == event and t >= after]


def check_durability(bus: Bus, world: World, faults: tuple[Fault | HostCrash, ...],
                     storages: dict[str, HostStorage]) -> list[str]:
    """The durability invariants of the module docstring; the violations found."""
    bad: list[str] = []
    published = _published_steps(bus, world)
    fusion = storages.get(FUSION)
    if fusion is not None:
        bad += _check_fusion_audit(bus, faults, fusion, published)
    for f in faults:
        if isinstance(f, HostCrash):
            bad += _check_host_crash(bus, f, storages, published)
    return bad


def _check_fusion_audit(bus: Bus, faults: tuple[Fault | HostCrash, ...], fusion: HostStorage,
                        published: list[Any]) -> list[str]:
    """acknowledged_audit and audit_intact on fusion's audit log."""
    bad: list[str] = []
    on_disk = fusion.audit_view()
    for _, _, stream, _, body in published:
        if stream == "event" and audit_key(body) not in on_disk:
            bad.append(f"acknowledged_audit: published event {audit_key(body)} is not in the audit log on disk")
            break
    tampered = [p for p in fusion.scan().problems if p.kind != "torn"]
    if tampered and not any(isinstance(f, HostCrash) and f.tamper == AUDIT for f in faults):
        bad.append(f"audit_intact: rows {[p.index for p in tampered]} fail their tags with nothing tampered")
    if _logs(bus, FUSION, "audit.behind_checkpoint", 0.0):
        bad.append("audit_intact: the audit log lost rows the checkpoint had seen")
    return bad


def _check_host_crash(bus: Bus, f: HostCrash, storages: dict[str, HostStorage], published: list[Any]) -> list[str]:
    """acknowledged_state and tamper_refused for one host crash."""
    bad: list[str] = []
    for name in f.hosts:
        before = {(stream, k) for t, src, stream, k, _ in published if src == name and t < f.start}
        again = sorted({(stream, k) for t, src, stream, k, _ in published
                        if src == name and t >= f.end and (stream, k) in before and stream != "event"})
        if again and f.tamper != CHECKPOINT:
            bad.append(f"acknowledged_state: {name} published {again[0]} again after the host crash at "
                       f"{f.start:.3f} s (restarted from less than it had acknowledged)")
    if f.tamper is None:
        return bad
    hit = [s for n in f.hosts if (s := storages.get(n)) is not None and s.tampered]
    if not hit:
        return bad
    name = next(n for n in f.hosts if storages.get(n) is hit[0])
    if f.tamper == CHECKPOINT and (not _logs(bus, name, "checkpoint.refused", f.end) or hit[0].resumes[-1]):
        bad.append(f"tamper_refused: {name} restored a checkpoint changed at rest")
    if f.tamper == AUDIT:
        if not _logs(bus, name, "audit.refused", f.end):
            bad.append(f"tamper_refused: {name} did not report the audit row changed at rest")
        if not hit[0].scan().problems:
            bad.append(f"tamper_refused: the audit row changed at rest of {name} verifies")
    return bad


def main(argv: list[str] | None = None) -> int:
    """``python -m mtd.dst.disk --seeds 200``: the default fault mix plus one host crash per seed."""
    import argparse
    import time

    from .run import base_world, faults_of

    p = argparse.ArgumentParser(prog="python -m mtd.dst.disk",
                                description="Deterministic simulation with one host crash per seed (every process of "
                                            "one machine dies at once and loses its unsynced writes) on top of the "
                                            "default fault mix; judged by mtd.dst.check and check_durability.")
    p.add_argument("--seeds", type=int, default=100, help="how many seeds (default 100)")
    p.add_argument("--first", type=int, default=0, help="first seed (default 0)")
    p.add_argument("--no-fsync", action="store_true", help="the mutant disk that ignores fsync (should fail)")
    a = p.parse_args(argv)
    if a.seeds < 1:
        p.error("--seeds must be >= 1")
    t0 = time.perf_counter()
    failed = []
    for seed in range(a.first, a.first + a.seeds):
        world = base_world(seed)
        faults = faults_of(seed, world) + (draw_host_crash(seed, world),)
        _, verdict, _ = run_durable(world, faults, seed, honour_fsync=not a.no_fsync)
        if not verdict.ok:
            failed.append((seed, verdict, faults))
    dt = time.perf_counter() - t0
    print(f"{a.seeds} seeds from {a.first} with a host crash each: {a.seeds - len(failed)} passed, {len(failed)} "
          f"failed in {dt:.1f} s ({dt / a.seeds * 1000:.0f} ms a seed)")
    for seed, verdict, faults in failed[:10]:
        print(f"  seed {seed}: {verdict.violations[0]}\n" + "\n".join(f"  {f!r}" for f in faults))
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
