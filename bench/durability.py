"""What the sync policy costs per step: fsync'd, sealed storage against the same writes without fsync.

    python -m bench.durability [--steps 300] [--rounds 3] [--disk runs/bench/durability] [--tmpfs /dev/shm]

One step of storage, as the runtime does it (``mtd.storage.Store``), timed apart for the two
processes: fusion's checkpoint (its real state, taken from a lockstep simulation of the paper model,
10 sensors) written after one audit row (a centralized alarm, one per step under attack) was
appended, then the barrier before the step's publications; and one sensor host's checkpoint
(sensors 0-4).
Variants, alternated every round in swapped order so drift of the machine hits both alike:

- ``fsync``: the policy (``FileDisk`` tmp + fsync + rename + fsync of the directory; SQLite WAL with
  ``synchronous=FULL``, one commit per step);
- ``no-fsync``: the same bytes, tags and renames with every sync a no-op (``FileDisk(fsync=False)``,
  ``synchronous=OFF``): what checkpoints cost before, plus the tags.

Each on the folder given by ``--tmpfs`` (fsync is nearly free in RAM) and by ``--disk`` (the disk
the run folders are on). Printed: per-step mean, p50 and p99 in ms, and the ratios fsync / no-fsync
of the means and of the medians (the median is what a loaded machine disturbs least), per folder; also what sealing alone costs (HMAC of the checkpoint). Not asserted:
these machines are noisy. Results in ``<disk>/durability.json``.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import shutil
import statistics
import time
from pathlib import Path
from typing import Any

from mtd.dst.bus import Bus
from mtd.dst.deployment import FUSION, PLANT, World, build
from mtd.model import paper_model
from mtd.storage import CheckpointStore, Store, seal_checkpoint
from services.checkpoint import FileDisk
from services.recording import AuditLog

VARIANTS = ("fsync", "no-fsync")
WHO = ("fusion", "sensor host")
KEY = bytes(range(32))


def real_states(steps: int = 60) -> tuple[dict[str, Any], dict[str, Any]]:
    """Fusion's and the first sensor host's checkpoint after ``steps`` lockstep steps of the paper model."""
    world = World(model=paper_model(0), root=KEY, seed=0, steps=steps)
    bus = Bus()
    build(bus, world)
    bus.run(60.0, stop=lambda: bus.hosts[FUSION].finished is not None and bus.hosts[PLANT].finished is not None)
    fusion, sensors = bus.hosts[FUSION].checkpoint, bus.hosts["sensors_a"].checkpoint
    if fusion is None or sensors is None:
        raise RuntimeError("the simulation wrote no checkpoint")
    return fusion, sensors


def run_variant(folder: Path, variant: str, steps: int, fusion: dict[str, Any],
                sensors: dict[str, Any]) -> tuple[list[float], list[float]]:
    """Per-step seconds of fusion's and of the sensor host's storage, ``steps`` steps in a fresh ``folder``."""
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    sync = variant == "fsync"
    disk = FileDisk(folder, fsync=sync)
    audit = AuditLog(folder / "audit.sqlite", KEY, group_commit=True, fsync=sync)
    fusion_store = Store(CheckpointStore(disk, "fusion.ckpt", KEY), audit)
    sensor_store = Store(CheckpointStore(FileDisk(folder, fsync=sync), "sensors.ckpt", KEY), None)
    out: tuple[list[float], list[float]] = ([], [])
    try:
        for k in range(steps):
            t0 = time.perf_counter()
            fusion_store.audit({"step": k, "sensor": None, "action": "alarm", "reason": "central",
                                "statistic": 30.0 + k, "threshold": 15.5})
            fusion_store.checkpoint(fusion)      # encoded only
            fusion_store.barrier()               # before the step's publications: the checkpoint, then the row
            t1 = time.perf_counter()
            sensor_store.checkpoint(sensors)
            sensor_store.barrier()
            t2 = time.perf_counter()
            out[0].append(t1 - t0)
            out[1].append(t2 - t1)
    finally:
        audit.close()
    return out


def _summary(xs: list[float]) -> dict[str, float]:
    ms = sorted(x * 1000 for x in xs)
    return {"mean_ms": statistics.fmean(ms), "p50_ms": ms[len(ms) // 2], "p99_ms": ms[min(len(ms) - 1, int(0.99 * len(ms)))]}


def measure(args: argparse.Namespace) -> dict[str, Any]:
    fusion, sensors = real_states()
    sizes: dict[str, float] = {"fusion_checkpoint_bytes": len(seal_checkpoint(KEY, fusion)),
             "sensor_checkpoint_bytes": len(seal_checkpoint(KEY, sensors))}
    t0 = time.perf_counter()
    for _ in range(50):
        seal_checkpoint(KEY, fusion)
    sizes["seal_fusion_ms"] = (time.perf_counter() - t0) / 50 * 1000
    results: dict[str, Any] = {"steps": args.steps, "rounds": args.rounds, **sizes, "folders": {}}
    for label, root in (("tmpfs", Path(args.tmpfs)), ("disk", Path(args.disk))):
        times: dict[tuple[str, str], list[float]] = {(w, v): [] for w in WHO for v in VARIANTS}
        for r in range(args.rounds):
            for v in (VARIANTS if r % 2 == 0 else VARIANTS[::-1]):
                f_times, s_times = run_variant(root / f"bench-durability-{v}", v, args.steps, fusion, sensors)
                times[("fusion", v)] += f_times
                times[("sensor host", v)] += s_times
        for v in VARIANTS:
            shutil.rmtree(root / f"bench-durability-{v}", ignore_errors=True)
        summ: dict[str, Any] = {"path": str(root)}
        for w in WHO:
            summ[w] = {v: _summary(times[(w, v)]) for v in VARIANTS}
            summ[w]["ratio_mean"] = summ[w]["fsync"]["mean_ms"] / summ[w]["no-fsync"]["mean_ms"]
            summ[w]["ratio_p50"] = summ[w]["fsync"]["p50_ms"] / summ[w]["no-fsync"]["p50_ms"]
        results["folders"][label] = summ
    return results


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.durability", description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=300, help="steps per variant and round (default 300)")
    p.add_argument("--rounds", type=int, default=3, help="rounds, order swapped each round (default 3)")
    p.add_argument("--disk", default="runs/bench/durability", help="a folder on the run folders' disk")
    p.add_argument("--tmpfs", default="/dev/shm", help="a folder in RAM (default /dev/shm)")
    a = p.parse_args(argv)
    if a.steps < 1 or a.rounds < 1:
        p.error("--steps and --rounds must be >= 1")
    res = measure(a)
    print(f"checkpoint sizes: fusion {res['fusion_checkpoint_bytes']} B, sensor host {res['sensor_checkpoint_bytes']} B;"
          f" sealing fusion's: {res['seal_fusion_ms']:.3f} ms")
    for label, summ in res["folders"].items():
        for w in WHO:
            f, n = summ[w]["fsync"], summ[w]["no-fsync"]
            print(f"{label} ({summ['path']}), {w}: per step fsync {f['mean_ms']:.3f} ms (p50 {f['p50_ms']:.3f}, "
                  f"p99 {f['p99_ms']:.3f}), no-fsync {n['mean_ms']:.3f} ms (p50 {n['p50_ms']:.3f}, "
                  f"p99 {n['p99_ms']:.3f}); ratio of the means {summ[w]['ratio_mean']:.2f}, of the medians "
                  f"{summ[w]['ratio_p50']:.2f}")
    out = Path(a.disk)
    out.mkdir(parents=True, exist_ok=True)
    (out / "durability.json").write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
