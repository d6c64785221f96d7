"""The deployment's message pattern with the work taken out: what one lockstep step costs in messages alone.

    python -m bench.skeleton --role plant|sensors|fusion --connect ENDPOINT --prefix PREFIX
        [--sensors 10] [--ids LO-HI] [--processes 2] [--batch] [--steps 1000] [--skip 50] [--out FILE]

Same processes, keys, payload sizes, congestion control and receive path (``services.protocol.Inbox``)
as the paper topology in lockstep, but no codec, no MAC and no mathematics: per step the *plant*
puts one input and one reading per sensor in a burst, each *sensors* process waits for the input and
its readings and then puts one estimate per hosted sensor in a burst, *fusion* waits for the input
and every estimate and puts one fused estimate, and the plant waits for that before the next step.
Each payload starts with the step number (8 bytes) and is padded to the size of the real message
(reading 120 B, input 250 B, estimate 300 B, fused 2,700 B).

The plant times the steps after ``--skip`` and writes ``{"steps", "step_ms": {"mean", "p50",
"p99"}}`` to ``--out``, then exits. The other roles run until SIGINT/SIGTERM. So the skeleton's mean
step is the floor of *this design's* messages on this machine: the real deployment's step minus it
is what the services' own work (codec, filters, defender, records) costs on the critical path.

``--batch`` (sensors and fusion) is a what-if, not the deployment: each sensors process puts its
round as *one* message (the estimates concatenated) instead of one per sensor, and fusion waits for
one per process (``--processes``). It shows what the number of messages per step costs.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import struct
import sys
import time
from pathlib import Path

import numpy as np
import zenoh

from services.common import READY_MARKER, Shutdown, zenoh_config
from services.protocol import Inbox

SIZES = {"reading": 120, "input": 250, "estimate": 300, "fused": 2700}
_STEP = struct.Struct("<q")


def payload(kind: str, k: int) -> bytes:
    return _STEP.pack(k) + bytes(SIZES[kind] - _STEP.size)


def step_of(data: bytes) -> int:
    return _STEP.unpack_from(data)[0]


def parse_ids(text: str) -> list[int]:
    lo, _, hi = text.partition("-")
    return list(range(int(lo), int(hi or lo) + 1))


def run(args: argparse.Namespace, shutdown: Shutdown) -> int:
    p = args.prefix
    block = zenoh.CongestionControl.BLOCK
    inbox = Inbox()
    with zenoh.open(zenoh_config(connect=[args.connect])) as session:
        if args.role == "plant":
            subs = [inbox.subscribe(session, f"{p}/fused", "fused")]
            pub_input = session.declare_publisher(f"{p}/input", congestion_control=block)
            pub_readings = [session.declare_publisher(f"{p}/reading/{s}", congestion_control=block)
                            for s in range(args.sensors)]
            sys.stdout.write(READY_MARKER + "\n")
            sys.stdout.flush()
            stamps = []
            for k in range(args.steps):
                stamps.append(time.perf_counter_ns())
                msgs = [payload("reading", k) for _ in pub_readings]
                pub_input.put(payload("input", k))
                for pub, msg in zip(pub_readings, msgs, strict=True):
                    pub.put(msg)
                while not shutdown.is_set():
                    item = inbox.get(0.05)
                    if item is not None and step_of(item[2]) == k:
                        break
                if shutdown.is_set():
                    return 1
            stamps.append(time.perf_counter_ns())
            steps = np.diff(np.array(stamps[args.skip:], dtype=np.int64)) / 1e6
            if args.out:
                Path(args.out).write_text(json.dumps({"steps": len(steps), "step_ms": {
                    "mean": float(steps.mean()), "p50": float(np.percentile(steps, 50)),
                    "p99": float(np.percentile(steps, 99))}}))
        elif args.role == "sensors":
            ids = parse_ids(args.ids)
            subs = [inbox.subscribe(session, f"{p}/input", "input")]
            subs += [inbox.subscribe(session, f"{p}/reading/{s}", f"r{s}") for s in ids]
            keys = [f"{p}/estimate/{ids[0]}-{ids[-1]}"] if args.batch else [f"{p}/estimate/{s}" for s in ids]
            pubs = [session.declare_publisher(key, congestion_control=block) for key in keys]
            sys.stdout.write(READY_MARKER + "\n")
            sys.stdout.flush()
            seen: dict[int, set[str]] = {}
            need = 1 + len(ids)
            while not shutdown.is_set():
                item = inbox.get(0.05)
                while item is not None:
                    got = seen.setdefault(step_of(item[2]), set())
                    got.add(item[0])
                    if len(got) == need:
                        k = step_of(item[2])
                        del seen[k]
                        msgs = ([payload("estimate", k) * len(ids)] if args.batch
                                else [payload("estimate", k) for _ in pubs])
                        for pub, msg in zip(pubs, msgs, strict=True):
                            pub.put(msg)
                    item = inbox.get_nowait()
        else:
            subs = [inbox.subscribe(session, f"{p}/input", "input"),
                    inbox.subscribe(session, f"{p}/estimate/*", "estimate")]
            pub = session.declare_publisher(f"{p}/fused", congestion_control=block)
            sys.stdout.write(READY_MARKER + "\n")
            sys.stdout.flush()
            counts: dict[int, int] = {}
            expected = 1 + (args.processes if args.batch else args.sensors)
            while not shutdown.is_set():
                item = inbox.get(0.05)
                while item is not None:
                    k = step_of(item[2])
                    counts[k] = counts.get(k, 0) + 1
                    if counts[k] == expected:
                        del counts[k]
                        pub.put(payload("fused", k))
                    item = inbox.get_nowait()
        for sub in subs:
            sub.undeclare()
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.skeleton", description=__doc__.split("\n\n")[0])
    ap.add_argument("--role", choices=("plant", "sensors", "fusion"), required=True)
    ap.add_argument("--connect", required=True, help="router endpoint, e.g. tcp/127.0.0.1:7447")
    ap.add_argument("--prefix", required=True, help="key prefix of this run, e.g. bench/skeleton")
    ap.add_argument("--sensors", type=int, default=10, help="sensors in the deployment (plant, fusion)")
    ap.add_argument("--ids", default="0-4", help="sensors hosted by a sensors process, LO-HI (default 0-4)")
    ap.add_argument("--processes", type=int, default=2, help="fusion with --batch: sensors processes (default 2)")
    ap.add_argument("--batch", action="store_true", help="what-if: one estimate message per sensors process")
    ap.add_argument("--steps", type=int, default=1000, help="plant: steps to run (default 1000)")
    ap.add_argument("--skip", type=int, default=50, help="plant: first steps not timed (default 50)")
    ap.add_argument("--out", help="plant: write the step times here (JSON)")
    args = ap.parse_args(argv)
    if args.steps <= args.skip + 1:
        ap.error("--steps must exceed --skip + 1")
    shutdown = Shutdown()
    try:
        return run(args, shutdown)
    finally:
        shutdown.restore()


if __name__ == "__main__":
    raise SystemExit(main())
