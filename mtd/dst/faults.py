"""Seeded faults for the in-memory bus: a fault schedule is data, and one seed draws one schedule.

Faults (each a frozen value with its virtual start and end, seconds):

- :class:`Loss` (p), :class:`Duplicate` (p), :class:`Delay` (extra + uniform jitter, so messages
  reorder), each on the links whose source or destination matches ``host`` ("*": all);
- :class:`Partition`: no message crosses between ``group`` and the other hosts until ``end``;
- :class:`Slow`: every message to or from ``host`` takes ``extra`` seconds longer (a slow node);
- :class:`Forge`: each message on a matching link is followed by a copy with one byte flipped (a
  network attacker or a noisy link: nothing must fuse it, and the original still arrives);
- :class:`Crash`: ``host`` dies at ``start`` and restarts at ``end``; ``wipe`` loses its disk
  (a restart without checkpoint); ``torn`` cuts the action list it is executing after that many
  actions (a crash between the checkpoint and the audit rows or the publications);
- :class:`CrashLoop`: ``host`` exits (code 1) at ``start`` and at every start before ``end`` (inf:
  for good), as a process that dies on start-up; the virtual supervisor (:mod:`mtd.dst.supervisor`)
  restarts it under the launcher's policy until that gives up and reports it.

:func:`draw` makes a schedule from a seed for a given deployment; :class:`FaultyLinks` is the
:class:`mtd.dst.bus.Links` model that applies it with its own generator (seeded from the same seed),
so a run is a pure function of (world, schedule, seed). :func:`draw_crash_loop` adds a crash loop
to one seed in ``CRASH_LOOP_EVERY`` from its own stream, so the other faults of a seed are the same
with or without it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import partial

import numpy as np

from .bus import Bus, Links

__all__ = ["Loss", "Duplicate", "Delay", "Partition", "Slow", "Forge", "Crash", "CrashLoop", "Fault", "FaultyLinks",
           "draw", "draw_crash_loop", "install", "describe", "CRASH_LOOP_EVERY"]


@dataclass(frozen=True)
class Loss:
    host: str
    start: float
    end: float
    p: float


@dataclass(frozen=True)
class Duplicate:
    host: str
    start: float
    end: float
    p: float


@dataclass(frozen=True)
class Delay:
    host: str
    start: float
    end: float
    extra: float
    jitter: float


@dataclass(frozen=True)
class Partition:
    group: tuple[str, ...]
    start: float
    end: float


@dataclass(frozen=True)
class Slow:
    host: str
    start: float
    end: float
    extra: float


@dataclass(frozen=True)
class Forge:
    host: str
    start: float
    end: float
    p: float


@dataclass(frozen=True)
class Crash:
    host: str
    start: float
    end: float
    wipe: bool = False
    torn: int | None = None


@dataclass(frozen=True)
class CrashLoop:
    host: str
    start: float
    end: float = math.inf


Fault = Loss | Duplicate | Delay | Partition | Slow | Forge | Crash | CrashLoop


def _on(host: str, src: str, dst: str) -> bool:
    return host == "*" or host in (src, dst)


@dataclass
class FaultyLinks(Links):
    """Links that apply a schedule of faults; ``forged`` counts the corrupted copies sent."""

    faults: tuple[Fault, ...] = ()
    seed: int = 0
    latency: float = 0.001
    forged: int = 0
    lost: int = 0
    rng: np.random.Generator = field(init=False)

    def __post_init__(self) -> None:
        self.rng = np.random.default_rng([self.seed, 7])
        self.forgeries: list[tuple[str, str, bytes]] = []

    def copies(self, src: str, dst: str, key: str, now: float) -> list[float]:
        delay, n = self.latency, 1
        for f in self.faults:
            if not f.start <= now < f.end:
                continue
            if isinstance(f, Partition):
                if (src in f.group) != (dst in f.group):
                    self.lost += 1
                    return []
            elif isinstance(f, Loss) and _on(f.host, src, dst) and self.rng.random() < f.p:
                self.lost += 1
                return []
            elif isinstance(f, Duplicate) and _on(f.host, src, dst) and self.rng.random() < f.p:
                n = 2
            elif isinstance(f, Delay) and _on(f.host, src, dst) or isinstance(f, Slow) and f.host in (src, dst):
                delay += f.extra
        jitters = [self._jitter(src, dst, now) for _ in range(n)]
        return [delay + j for j in jitters]

    def _jitter(self, src: str, dst: str, now: float) -> float:
        total = 0.0
        for f in self.faults:
            if isinstance(f, Delay) and f.start <= now < f.end and _on(f.host, src, dst) and f.jitter > 0:
                total += float(self.rng.uniform(0.0, f.jitter))
        return total

    def forge(self, src: str, dst: str, payload: bytes, now: float) -> bytes | None:
        """A corrupted copy of ``payload`` to send after it, or None."""
        for f in self.faults:
            if isinstance(f, Forge) and f.start <= now < f.end and _on(f.host, src, dst) and self.rng.random() < f.p:
                i = int(self.rng.integers(len(payload)))
                self.forged += 1
                return payload[:i] + bytes([payload[i] ^ (1 << int(self.rng.integers(8)))]) + payload[i + 1:]
        return None


def install(bus: Bus, faults: tuple[Fault, ...]) -> None:
    """Schedule the process faults (crashes, restarts, crash loops) of ``faults`` on ``bus``."""
    for f in faults:
        if isinstance(f, CrashLoop):
            def loop(n: str = f.host, end: float = f.end) -> None:
                host = bus.hosts[n]
                host.fails_until = end
                if host.alive:
                    bus.exit(n, 1, "crash loop")
            bus.at(f.start, loop)
        elif isinstance(f, Crash):
            name = f.host
            if f.torn is not None:
                bus.at(f.start, partial(bus.crash_torn, name, f.torn))
            else:
                bus.at(f.start, partial(bus.crash, name))

            def restart(n: str = name, wipe: bool = f.wipe) -> None:
                host = bus.hosts[n]
                if host.torn is not None:
                    # No action list came while the torn crash was armed: the process dies now.
                    host.torn = None
                    bus.crash(n)
                if host.alive:
                    return
                if wipe:
                    host.checkpoint = None
                bus.start(n)
            bus.at(f.end, restart)


def draw(seed: int, *, hosts: list[str], sensor_hosts: list[str], horizon: float, max_faults: int = 3,
         crash_fusion: bool = True, wipe_after: float | None = None) -> tuple[Fault, ...]:
    """A schedule of 1..max_faults faults from ``seed``, all healed by half the ``horizon`` (so that
    the run's second half shows the recovery, judged from ``check.RECOVERY_S`` after the heal).

    A sensor host loses its disk (``wipe``) only in a crash after ``wipe_after`` (None: never): a
    sensor restarted without checkpoint re-synchronises only once the run is past
    ``mtd.nodes.sensor.RESYNC_AFTER``; before that it skips the steps it missed from step 0, which the
    reference of :mod:`mtd.dst.check` does not model (one estimate per sensor and step)."""
    rng = np.random.default_rng([seed, 1])
    out: list[Fault] = []
    heal_by = 0.5 * horizon
    for _ in range(int(rng.integers(1, max_faults + 1))):
        start = float(rng.uniform(0.1, heal_by * 0.8))
        end = float(min(heal_by, start + rng.uniform(0.05, 0.6)))
        kind = int(rng.integers(8))
        host = str(rng.choice(["*", *hosts]))
        if kind == 0:
            out.append(Loss(host, start, end, float(rng.uniform(0.05, 0.5))))
        elif kind == 1:
            out.append(Duplicate(host, start, end, float(rng.uniform(0.1, 0.8))))
        elif kind == 2:
            out.append(Delay(host, start, end, float(rng.uniform(0.0, 0.03)), float(rng.uniform(0.0, 0.05))))
        elif kind == 3:
            group = tuple(sorted(set(rng.choice(hosts, size=int(rng.integers(1, 3))).tolist())))
            out.append(Partition(group, start, end))
        elif kind == 4:
            out.append(Slow(str(rng.choice(hosts)), start, end, float(rng.uniform(0.005, 0.06))))
        elif kind == 5:
            out.append(Forge(host, start, end, float(rng.uniform(0.1, 0.6))))
        else:
            victims = sensor_hosts + (["fusion"] if crash_fusion else [])
            victim = str(rng.choice(victims))
            torn = int(rng.integers(1, 4)) if rng.random() < 0.5 else None
            wipe = (victim != "fusion" and wipe_after is not None and start > wipe_after
                    and bool(rng.random() < 0.25))
            out.append(Crash(victim, start, end, wipe=wipe, torn=torn))
    return tuple(out)


#: One seed in this many gets a crash loop on a sensor host (:func:`draw_crash_loop`).
CRASH_LOOP_EVERY = 10


def draw_crash_loop(seed: int, *, sensor_hosts: list[str], horizon: float, backoff_s: float) -> tuple[Fault, ...]:
    """For one seed in ``CRASH_LOOP_EVERY``, a crash loop of one sensor host, drawn from the seed's own
    stream: half of them for good (from 5 % to 40 % of the ``horizon``; the supervisor gives up after
    its restarts, later than the run's last step, and the run goes on until it has), half ending
    before the first restart (from 5 % to 15 % of the horizon, for less than ``backoff_s``), so the
    host runs again after one failed start, before half the horizon as every other fault heals."""
    if seed % CRASH_LOOP_EVERY != CRASH_LOOP_EVERY // 2 or not sensor_hosts:
        return ()
    rng = np.random.default_rng([seed, 3])
    host = str(rng.choice(sensor_hosts))
    if rng.random() < 0.5:
        return (CrashLoop(host, float(rng.uniform(0.05, 0.4) * horizon)),)
    start = float(rng.uniform(0.05, 0.15) * horizon)
    return (CrashLoop(host, start, start + float(rng.uniform(0.05, 0.95) * backoff_s)),)


def describe(faults: tuple[Fault, ...]) -> str:
    """One line per fault, for a failing seed's report."""
    return "\n".join(f"  {f!r}" for f in faults) or "  (none)"
