"""Run seeds: one seed -> one world and one fault schedule -> one verdict; soak, reproduce, shrink.

    python -m mtd.dst --seeds 1000            # the default run of the tests
    python -m mtd.dst --seeds 20000 --first 1000   # a longer soak
    python -m mtd.dst --seed 123 --shrink     # reproduce one seed bit for bit and shrink its faults

Seeds are independent, so :func:`soak` spreads them over ``jobs`` worker processes (default: the
CPUs this process may use); a seed's outcome does not depend on where or beside what it ran.

A seed fixes everything: the plant's noise (``World.seed``), the fault schedule (:func:`faults.draw`)
and the links' own draws (loss, duplication, jitter, forgery). :func:`shrink` removes faults one at a
time while the run still fails (and halves the horizon while it still fails), so a failure ends as a
short fault schedule that fails on its own.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import itertools
import multiprocessing
import os
import sys
import time
from collections.abc import Callable, Iterator, Mapping
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

import numpy as np

from mtd.filters import ReducedModel, reduce_all
from mtd.memo import Memo
from mtd.model import Model
from mtd.sim import AttackSpec

from .bus import Bus
from .check import Verdict, check
from .deployment import ATTACKER, FUSION, PLANT, SCHEDULER, World, build
from .faults import Crash, CrashLoop, Fault, FaultyLinks, describe, draw, draw_crash_loop, install
from .supervisor import BACKOFF_S, Policy, RestartPolicy, VirtualSupervisor

__all__ = ["Outcome", "small_model", "base_world", "faults_of", "run_world", "run_seed", "shrink", "outcomes", "soak",
           "default_jobs", "chunks", "shared_memo", "main"]

ROOT = bytes(range(32))


@functools.lru_cache(maxsize=4)
def small_model(seed: int = 42) -> Model:
    """4 states in two 2-blocks, 3 sensors (sensor 1 misses block 1), 2 modes, N = 8: the
    simulator's default deployment, small so a seed runs in tens of milliseconds."""
    rng = np.random.default_rng(seed)
    n, m, l = 4, 3, 2
    A = np.zeros((l, n, n))
    C = np.zeros((l, m, n))
    for j in range(l):
        A[j, :2, :2] = rng.uniform(-1, 1, (2, 2)) * 0.6 + np.eye(2) * 0.5
        A[j, :2, 2:] = rng.uniform(0.2, 1, (2, 2))
        A[j, 2:, 2:] = rng.uniform(-1, 1, (2, 2)) * 0.6 + np.eye(2) * 0.5
        C[j, 0, :2] = rng.uniform(0.5, 1, 2)
        C[j, 1, 2:] = rng.uniform(0.5, 1, 2)
        C[j, 2, :] = rng.uniform(0.5, 1, 4)
    U = rng.uniform(0, 1, (n, n))
    V = rng.uniform(0, 1, (m, m))
    return Model(A=A, C=C, Q=U @ U.T + 0.1 * np.eye(n), R=V @ V.T + 0.1 * np.eye(m), x0=rng.standard_normal(n),
                 P0=np.eye(n), epoch_length=8, B=np.eye(n), sensor_names=("s0", "s1", "s2"))


@functools.lru_cache(maxsize=4)
def _reduced(model: Model) -> list[ReducedModel]:
    return reduce_all(model)


#: One seed in ATTACK_EVERY runs with sensor 2 attacked (a constant bias of ATTACK_KAPPA innovation
#: standard deviations from a step between 5 and 19, inside the faults' window): quarantine
#: decisions, their audit rows and the attacker node then go through the faults too.
ATTACK_EVERY, ATTACK_KAPPA = 4, 40.0


def base_world(seed: int, *, steps: int = 40) -> World:
    """The default simulated deployment: the small model, realtime at 20 Hz, two sensor hosts; every
    ``ATTACK_EVERY``-th seed with sensor 2 attacked."""
    attack = (AttackSpec("bias", (2,), ATTACK_KAPPA, 5 + (seed // ATTACK_EVERY) % 15)
              if seed % ATTACK_EVERY == ATTACK_EVERY - 1 else None)
    return World(model=small_model(), root=ROOT, seed=seed, steps=steps, lockstep=False, rate=20.0,
                 hosts=(("sensors_a", (0, 1)), ("sensors_b", (2,))), attack=attack)


def faults_of(seed: int, world: World) -> tuple[Fault, ...]:
    hosts = [SCHEDULER, FUSION, PLANT, *(name for name, _ in world.sensor_hosts())]
    if world.attack is not None:
        hosts.append(ATTACKER)
    sensor_hosts = [name for name, _ in world.sensor_hosts()]
    horizon = world.steps / world.rate
    return (draw(seed, hosts=hosts, sensor_hosts=sensor_hosts, horizon=horizon)
            + draw_crash_loop(seed, sensor_hosts=sensor_hosts, horizon=horizon, backoff_s=BACKOFF_S))


@dataclass
class Outcome:
    seed: int
    verdict: Verdict
    faults: tuple[Fault, ...]
    wall_s: float
    virtual_s: float


@functools.lru_cache(maxsize=1)
def shared_memo() -> Memo:
    """This process's :class:`mtd.memo.Memo`: every seed runs one model on one mode schedule, so
    fusion, the sensors and the checker's reference of every seed share their ledger steps and gains
    until a seed's faults change a mask; and a message several receivers (and the checker) open with
    the same key is opened once."""
    return Memo()


def run_world(world: World, faults: tuple[Fault, ...], seed: int,
              policies: Mapping[str, Policy] | None = None, memo: Memo | None = None) -> tuple[Bus, Verdict]:
    """One run of ``world`` under ``faults`` (links drawing from ``seed``), and its verdict.

    ``policies``: each supervised host's restart policy (default: every host "on-failure" with the
    launcher's defaults); the run goes on until fusion and the plant are done and the supervisor has
    decided on every exit. Of the processes the world checkpoints, only those the schedule crashes
    write checkpoints (the others never read one back, and copying the defender's state every step
    is most of a short run's cost). ``memo``: the :class:`mtd.memo.Memo` the run computes in
    (default :func:`shared_memo`); it changes no number and no byte, only how often one is computed."""
    with memo if memo is not None else shared_memo():
        return _run_world(world, faults, seed, policies)


def _run_world(world: World, faults: tuple[Fault, ...], seed: int,
               policies: Mapping[str, Policy] | None) -> tuple[Bus, Verdict]:
    reduced = _reduced(world.model)
    crashed = {f.host for f in faults if isinstance(f, (Crash, CrashLoop))}
    world = dataclasses.replace(world, checkpoint_fusion=world.checkpoint_fusion and FUSION in crashed,
                                checkpoint_sensors=world.checkpoint_sensors and bool(crashed - {FUSION}))
    bus = Bus(FaultyLinks(faults=faults, seed=seed))
    build(bus, world, reduced)
    supervisor = VirtualSupervisor(bus, policies if policies is not None
                                   else {name: RestartPolicy() for name in bus.hosts})
    install(bus, faults)
    limit = world.steps / world.rate + 5.0
    bus.run(limit, stop=lambda: bus.hosts[FUSION].finished is not None and bus.hosts[PLANT].finished is not None
            and supervisor.settled())
    return bus, check(bus, world, faults, reduced, supervisor)


def run_seed(seed: int, *, steps: int = 40) -> Outcome:
    t0 = time.perf_counter()
    world = base_world(seed, steps=steps)
    faults = faults_of(seed, world)
    bus, verdict = run_world(world, faults, seed)
    return Outcome(seed, verdict, faults, time.perf_counter() - t0, bus.now)


def shrink(world: World, faults: tuple[Fault, ...], seed: int,
           fails: Callable[[World, tuple[Fault, ...]], bool] | None = None) -> tuple[World, tuple[Fault, ...]]:
    """A smaller (world, faults) that still fails: drop faults one at a time, then halve the steps."""
    if fails is None:
        def fails(w: World, f: tuple[Fault, ...]) -> bool:
            return not run_world(w, f, seed)[1].ok
    changed = True
    while changed:
        changed = False
        for i in range(len(faults)):
            fewer = faults[:i] + faults[i + 1:]
            if fails(world, fewer):
                faults, changed = fewer, True
                break
    while world.steps > 8:
        shorter = dataclasses.replace(world, steps=world.steps // 2)
        if not fails(shorter, faults):
            break
        world = shorter
    return world, faults


#: Most seeds per task sent to a worker (amortises the round trip); see :func:`chunks`.
CHUNK = 20


def default_jobs() -> int:
    """The CPUs this process may run on (``MTD_DST_JOBS`` overrides)."""
    env = os.environ.get("MTD_DST_JOBS")
    if env is not None:
        if not env.strip().isdigit() or int(env) < 1:
            raise ValueError(f"MTD_DST_JOBS must be an integer >= 1, got {env!r}")
        return int(env)
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def chunks(seeds: range, jobs: int) -> list[list[int]]:
    """``seeds`` in consecutive tasks for ``jobs`` workers, guided: each task is a quarter of the
    seeds left per worker, at most ``CHUNK`` and at least one, so the tasks shrink towards the end
    and no worker idles for a whole chunk while the other finishes the last one."""
    out, i = [], 0
    while i < len(seeds):
        size = max(1, min(CHUNK, -(-(len(seeds) - i) // (4 * jobs))))
        out.append(list(seeds[i:i + size]))
        i += size
    return out


def _run_chunk(seeds: list[int], steps: int) -> list[Outcome]:
    return [run_seed(seed, steps=steps) for seed in seeds]


def outcomes(seeds: range, *, steps: int = 40, jobs: int = 1) -> Iterator[Outcome]:
    """Every seed's outcome, in seed order; with ``jobs`` > 1 computed by that many spawned worker
    processes (spawned, not forked: the caller may hold threads, e.g. a test's Zenoh session).
    BLAS is pinned to one thread in the workers unless the environment says otherwise."""
    if jobs < 1:
        raise ValueError(f"jobs must be >= 1, got {jobs}")
    if jobs == 1 or len(seeds) <= CHUNK:
        for seed in seeds:
            yield run_seed(seed, steps=steps)
        return
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")      # read by the workers' numpy when they import it
    with ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
        for chunk in pool.map(_run_chunk, chunks(seeds, jobs), itertools.repeat(steps)):
            yield from chunk


def soak(seeds: range, *, steps: int = 40, progress: Callable[[Outcome], None] | None = None,
         jobs: int = 1) -> list[Outcome]:
    """Run every seed (over ``jobs`` processes); the failing ones are returned (all, when
    ``progress`` wants to see each)."""
    failed = []
    for out in outcomes(seeds, steps=steps, jobs=jobs):
        if progress is not None:
            progress(out)
        if not out.verdict.ok:
            failed.append(out)
    return failed


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m mtd.dst",
                                description="Deterministic simulation of a deployment under seeded network and "
                                            "process faults; each seed's history is judged by mtd.dst.check.")
    p.add_argument("--seeds", type=int, default=1000, help="how many seeds to run (default 1000)")
    p.add_argument("--first", type=int, default=0, help="first seed (default 0)")
    p.add_argument("--steps", type=int, default=40, help="steps per run (default 40, 2 s at 20 Hz)")
    p.add_argument("--seed", type=int, default=None, help="run this one seed, print its faults and verdict")
    p.add_argument("--shrink", action="store_true", help="with --seed: shrink a failure to a short fault schedule")
    p.add_argument("--jobs", type=int, default=None,
                   help="worker processes for the seeds (default: the usable CPUs, or MTD_DST_JOBS); "
                        "results do not depend on it")
    a = p.parse_args(argv)
    try:
        jobs = a.jobs if a.jobs is not None else default_jobs()
    except ValueError as err:
        p.error(str(err))
    if jobs < 1 or a.seeds < 0 or a.steps < 1:
        p.error("--jobs and --steps must be >= 1 and --seeds >= 0")
    if a.seed is not None:
        out = run_seed(a.seed, steps=a.steps)
        print(f"seed {a.seed}: {'ok' if out.verdict.ok else 'FAILED'} ({out.wall_s:.2f} s wall, "
              f"{out.virtual_s:.2f} s virtual, {out.verdict.compared_steps} steps compared, "
              f"max error {out.verdict.max_error:.3g})\nfaults:\n{describe(out.faults)}")
        for v in out.verdict.violations:
            print("  " + v)
        if a.shrink and not out.verdict.ok:
            world, faults = shrink(base_world(a.seed, steps=a.steps), out.faults, a.seed)
            print(f"shrunk to {world.steps} steps and:\n{describe(faults)}")
        return 0 if out.verdict.ok else 1
    t0 = time.perf_counter()
    seen: list[Outcome] = []
    failed = soak(range(a.first, a.first + a.seeds), steps=a.steps, progress=seen.append, jobs=jobs)
    dt = time.perf_counter() - t0
    compared = sum(o.verdict.compared_steps for o in seen)
    judged = sum(o.verdict.recovery_checked for o in seen)
    skipped = sum(o.verdict.reference != "compared" for o in seen)
    attacked = sum(base_world(o.seed).attack is not None for o in seen)
    recovery = max((o.verdict.recovery_s or 0.0 for o in seen), default=0.0)
    kinds: dict[str, int] = {}
    for o in seen:
        for f in o.faults:
            kinds[type(f).__name__] = kinds.get(type(f).__name__, 0) + 1
    cpu = sum(o.wall_s for o in seen)
    print(f"{a.seeds} seeds from {a.first}: {a.seeds - len(failed)} passed, {len(failed)} failed in {dt:.1f} s "
          f"on {jobs} worker(s) ({dt / max(a.seeds, 1) * 1000:.0f} ms a seed; {cpu / max(a.seeds, 1) * 1000:.0f} ms "
          f"a seed in one worker; {attacked} under attack); {compared} fused steps "
          f"compared with the reference ({skipped} seeds not compared); "
          f"{judged} steps judged after the recovery bound, longest recovery after the last fault "
          f"{recovery:.2f} s; faults drawn: "
          + ", ".join(f"{k} {n}" for k, n in sorted(kinds.items())))
    for out in failed[:20]:
        print(f"  seed {out.seed}: {out.verdict.violations[0]}  (python -m mtd.dst --seed {out.seed} --shrink)")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
