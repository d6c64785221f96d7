"""Stall probe: how long this machine leaves a sleeping process without CPU, while a benchmark runs.

    python -m bench.stall_probe --out FILE [--period-ms 1] [--threshold-ms 2]

Sleeps ``period`` in a loop and records every wake-up that comes more than ``threshold`` after the
previous one, as ``[start_ns, gap_ns]`` on the ``time.perf_counter_ns`` clock (CLOCK_MONOTONIC, the
clock every process of the host shares, so the intervals line up with the benchmark observer's
arrival stamps). It does nothing else, so a gap is time the machine (hypervisor, kernel, other
processes) did not run it. On SIGINT or SIGTERM it writes ``{"period_ms", "threshold_ms", "wakeups",
"duration_s", "gaps", "steal_ticks"}`` to ``--out`` and exits 0; ``steal_ticks`` is the growth of the
``steal`` column of ``/proc/stat`` over the run (USER_HZ ticks, 10 ms each here; -1 if unreadable).

Measured with an earlier version of this loop on the idle 2-core machine, 60 s each: a 6.4 ms gap
at normal priority and a 6.5 ms one under ``chrt -f 20`` (SCHED_FIFO), 4-8 gaps over 3 ms a minute;
so a 5 ms real-time deadline on this machine meets stalls that no priority setting removes.
"""

from __future__ import annotations

import argparse
import json
import signal
import time
from pathlib import Path


def steal_ticks() -> int:
    try:
        with open("/proc/stat") as handle:
            fields = handle.readline().split()
        return int(fields[8])
    except (OSError, IndexError, ValueError):
        return -1


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.stall_probe", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, help="JSON file written at SIGINT/SIGTERM")
    p.add_argument("--period-ms", type=float, default=1.0, help="sleep per loop (default 1 ms)")
    p.add_argument("--threshold-ms", type=float, default=2.0, help="record wake-ups later than this (default 2 ms)")
    args = p.parse_args(argv)
    if args.period_ms <= 0 or args.threshold_ms <= args.period_ms:
        p.error("need 0 < --period-ms < --threshold-ms")
    stop = [False]

    def on_signal(signum: int, frame: object) -> None:
        stop[0] = True

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    period, threshold = args.period_ms / 1e3, int(args.threshold_ms * 1e6)
    gaps: list[list[int]] = []
    steal0 = steal_ticks()
    start = last = time.perf_counter_ns()
    wakeups = 0
    print("probe ready", flush=True)
    while not stop[0]:
        time.sleep(period)
        now = time.perf_counter_ns()
        if now - last > threshold:
            gaps.append([last, now - last])
        last = now
        wakeups += 1
    steal1 = steal_ticks()
    result = {"period_ms": args.period_ms, "threshold_ms": args.threshold_ms, "wakeups": wakeups,
              "duration_s": (last - start) / 1e9, "gaps": gaps,
              "steal_ticks": steal1 - steal0 if steal0 >= 0 and steal1 >= 0 else -1}
    Path(args.out).write_text(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
