"""What sealing every body costs the deployment: sealed against plaintext, measured in the same run.

    python -m bench.sealing [--lock-steps 1000] [--rt-steps 3000] [--rounds 3] [--work runs/bench/sealing]

The 10-sensor deployment of ``bench.distributed`` (router, scheduler, fusion, two sensor processes,
plant; the observer takes the first reading and the fused estimate only), run alternately with every
body sealed (the default) and with ``MTD_INSECURE_PLAINTEXT=1`` in every service's environment (bodies
tagged but in the clear: the benchmark-only mode), ``--rounds`` times each, the order swapped every
round so that drift of the machine hits both alike:

- lockstep: mean step time (ms) after a warm-up;
- real time at 100 Hz: latency from the first reading to the fused estimate seen (p50, p99) and
  deadline misses.

Printed, not asserted (these machines are noisy): the ratio sealed / plaintext of each figure, per
round and over all rounds (the issue's goal: at most 1.15). BLAS is pinned to one thread, as in the
services. Results in ``<work>/sealing.json``.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import shutil
import statistics
from pathlib import Path
from typing import Any

import zenoh

from bench.distributed import (
    Cluster,
    free_port,
    lockstep_figures,
    make_world,
    realtime_figures,
    run_topology,
)
from services.common import zenoh_config
from services.protocol import INSECURE_PLAINTEXT_ENV

VARIANTS = ("sealed", "plaintext")


def _with_variant(variant: str) -> None:
    if variant == "plaintext":
        os.environ[INSECURE_PLAINTEXT_ENV] = "1"  # inherited by every service the cluster spawns
    else:
        os.environ.pop(INSECURE_PLAINTEXT_ENV, None)


def measure(args: argparse.Namespace) -> dict[str, Any]:
    work = Path(args.work)
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    cluster = Cluster(work)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    rounds: list[dict[str, Any]] = []
    try:
        router = cluster.spawn("router", ["-m", "services.router", "--listen", endpoint, "--deployment", "bench"])
        cluster.wait_ready([router])
        world = make_world(work, 2)
        with zenoh.open(zenoh_config(connect=[endpoint])) as session:
            for r in range(args.rounds):
                row: dict[str, Any] = {}
                order = VARIANTS if r % 2 == 0 else VARIANTS[::-1]
                for variant in order:
                    _with_variant(variant)
                    res = run_topology(cluster, session, endpoint, world, name=f"lock-{variant}-{r}", mode="lockstep",
                                       steps=args.lock_steps, per_process=5, timeout_s=600, streams="light")
                    lock = lockstep_figures(res, 10, skip=min(50, args.lock_steps // 5))
                    row[f"lock_{variant}_ms"] = lock["step_ms"]
                    print(f"  round {r} {variant}: lockstep {lock['step_ms']:.3f} ms/step", flush=True)
                for variant in order:
                    _with_variant(variant)
                    res = run_topology(cluster, session, endpoint, world, name=f"rt-{variant}-{r}", mode="realtime",
                                       steps=args.rt_steps, per_process=5, rate=100.0, deadline_ms=8.0,
                                       streams="light", timeout_s=args.rt_steps / 100 * 3 + 60)
                    fig = realtime_figures(res, 100.0, args.rt_steps, 8.0, skip=min(20, args.rt_steps // 10))
                    row[f"rt_{variant}_p50_ms"] = fig["latency_ms"]["p50"]
                    row[f"rt_{variant}_p99_ms"] = fig["latency_ms"]["p99"]
                    row[f"rt_{variant}_misses"] = fig["deadline_misses"]
                    print(f"  round {r} {variant}: 100 Hz latency p50 {fig['latency_ms']['p50']:.3f} ms, "
                          f"p99 {fig['latency_ms']['p99']:.3f} ms, misses {fig['deadline_misses']}", flush=True)
                rounds.append(row)
    finally:
        os.environ.pop(INSECURE_PLAINTEXT_ENV, None)
        cluster.stop_all()
    ratio = {}
    for figure in ("lock_{}_ms", "rt_{}_p50_ms", "rt_{}_p99_ms"):
        per_round = [row[figure.format("sealed")] / row[figure.format("plaintext")] for row in rounds]
        ratio[figure.format("x").replace("_x", "")] = {"per_round": per_round, "median": statistics.median(per_round)}
    return {"lock_steps": args.lock_steps, "rt_steps": args.rt_steps, "rounds": rounds, "ratio_sealed_over_plain": ratio}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.sealing", description=__doc__.split("\n")[0])
    p.add_argument("--lock-steps", type=int, default=1000, help="lockstep steps per run (default 1000)")
    p.add_argument("--rt-steps", type=int, default=3000, help="100 Hz steps per run (default 3000: 30 s)")
    p.add_argument("--rounds", type=int, default=3, help="runs of each variant, order swapped per round (default 3)")
    p.add_argument("--work", default="runs/bench/sealing", help="run folder (emptied first)")
    args = p.parse_args(argv)
    result = measure(args)
    out = Path(args.work) / "sealing.json"
    out.write_text(json.dumps(result, indent=2))
    print(f"\nsealed / plaintext (goal <= 1.15), {args.rounds} rounds, order alternated:")
    for name, r in result["ratio_sealed_over_plain"].items():
        rounds = ", ".join(f"{x:.3f}" for x in r["per_round"])
        print(f"  {name:<10} median {r['median']:.3f}   per round {rounds}")
    for i, row in enumerate(result["rounds"]):
        print(f"  round {i}: " + ", ".join(f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}" for k, v in row.items()))
    print(f"(written to {out})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
