"""Benchmark of the wire codec: microseconds per call of ``mtd.wire`` against its first implementation.

Printed, not asserted (these machines are noisy): for the three messages that dominate the traffic,

* a plant ``reading`` (body ``{"y": float}``),
* a sensor ``estimate`` (``zeta`` float64 (5,), ``z``, ``y``, ``updated``, ``skipped``),
  decoded as fusion decodes it (``expect_type`` and ``shapes``),
* a ``fused`` message as fusion publishes it (n = 15, m = 10: ``x``, ``P`` (15, 15), ``x_kf``,
  ``stats``, ``thresholds`` and a few lists and bools, about 2.5 KB),

the cost of ``encode`` and ``decode``, and of ``ReplayGuard.check`` with a full duplicate window,
for ``mtd.wire`` and for the frozen copy of the first implementation that the property tests check it
against; then what the services actually call, ``mtd.seal.seal`` and ``mtd.seal.open_sealed`` (the
same envelope with its body sealed: padding, synthetic nonce, ChaCha20-Poly1305), beside ``encode``
and ``decode`` of the same message ( ``REFERENCE`` in ``tests/property/test_wire_props.py``; importing it needs the test extra,
hypothesis), measured in the same run, calls of the two alternating, best of several repeats. The bench
also checks that both encoders give the same bytes.

BLAS is pinned to one thread through the environment before numpy is imported (as in the services;
the codec itself does no linear algebra). Run from the repository root: ``python -m bench.wire``.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from mtd import seal, wire
from tests.property.test_wire_props import REFERENCE

KEY = bytes(range(32))
#: what a key holder passes (the services hold SealKeys, whose MacKey is prepared once)
MAC = wire.MacKey(KEY)


def messages() -> list[tuple[str, str, dict[str, Any], dict[str, Any]]]:
    """(name, source, body, decode options) of the benchmarked messages."""
    rng = np.random.default_rng(0)
    n, m, r = 15, 10, 5
    estimate = {
        "zeta": rng.standard_normal(r),
        "z": float(rng.standard_normal()),
        "y": float(rng.standard_normal()),
        "updated": True,
        "skipped": [],
    }
    P = rng.standard_normal((n, n))
    fused = {
        "x": rng.standard_normal(n),
        "P": P @ P.T,
        "P_finite": True,
        "x_kf": rng.standard_normal(n),
        "used": [0, 1, 2, 3, 5, 6, 7, 8, 9],
        "quarantined": [4],
        "degraded": False,
        "stats": rng.standard_normal(m),
        "thresholds": rng.standard_normal(m),
        "central_alarm": False,
    }
    return [
        ("reading", "plant", {"y": float(rng.standard_normal())}, {"expect_type": "reading"}),
        ("estimate", "sensor-3", estimate,
         {"expect_type": "estimate", "shapes": {"zeta": (r,)}}),
        ("fused", "fusion", fused, {"expect_type": "fused", "shapes": {"x": (n,), "P": (n, n)}}),
    ]


def best_per_call(fns: dict[str, Callable[[], object]], calls: int, repeats: int) -> dict[str, float]:
    """Best time per call, in microseconds, of each function; the functions take turns per repeat so
    that drift of the machine affects all of them alike."""
    best = dict.fromkeys(fns, float("inf"))
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            for _ in range(calls):
                fn()
            best[name] = min(best[name], (time.perf_counter() - t0) / calls * 1e6)
    return best


def replay_check(impl: Any, payloads: list[tuple[wire.Envelope, bytes]], calls: int, repeats: int) -> float:
    """Best time per ReplayGuard.check of a new message, the duplicate window already full."""
    window = wire.DUPLICATE_WINDOW
    best = float("inf")
    for _ in range(repeats):
        guard = impl.ReplayGuard()
        for env, payload in payloads[:window]:
            guard.check(env, payload)
        t0 = time.perf_counter()
        for env, payload in payloads[window : window + calls]:
            guard.check(env, payload)
        best = min(best, (time.perf_counter() - t0) / calls * 1e6)
    return best


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.wire", description=__doc__.split("\n")[0])
    parser.add_argument("--calls", type=int, default=5000, help="calls per timed batch (default 5000)")
    parser.add_argument("--repeats", type=int, default=7, help="timed batches, best kept (default 7)")
    args = parser.parse_args(argv)

    rows: list[tuple[str, int, str, float, float]] = []
    for name, source, body, options in messages():
        env = wire.Envelope(name, source, 1_700_000_000_000_000_000, 1000, 100, body)
        payload = wire.encode(env, KEY)
        if REFERENCE.encode(env, KEY) != payload:
            raise SystemExit(f"{name}: mtd.wire.encode and the reference give different bytes")
        keyring, prepared = {source: KEY}, {source: MAC}
        times = best_per_call(
            {
                "encode old": lambda env=env: REFERENCE.encode(env, KEY),
                "encode new": lambda env=env: wire.encode(env, MAC),
                "decode old": lambda p=payload, k=keyring, o=options: REFERENCE.decode(p, k, **o),
                "decode new": lambda p=payload, k=prepared, o=options: wire.decode(p, k, **o),
            },
            args.calls,
            args.repeats,
        )
        for op in ("encode", "decode"):
            rows.append((name, len(payload), op, times[f"{op} old"], times[f"{op} new"]))

    first = 1_700_000_000_000_000_000
    stream = [
        wire.Envelope("reading", "plant", seq, 1000, 100, {"y": 0.5})
        for seq in range(first, first + wire.DUPLICATE_WINDOW + args.calls)
    ]
    payloads = [(env, wire.encode(env, KEY)) for env in stream]
    old = replay_check(REFERENCE, payloads, args.calls, args.repeats)
    new = replay_check(wire, payloads, args.calls, args.repeats)
    rows.append(("reading", len(payloads[0][1]), "replay check", old, new))

    sealed_rows: list[tuple[str, int, str, float, float]] = []
    skey = seal.SealKey(KEY, bytes(range(32, 64)))
    for name, source, body, options in messages():
        env = wire.Envelope(name, source, 1_700_000_000_000_000_000, 1000, 100, body)
        payload, sealed = wire.encode(env, KEY), seal.seal(env, skey)
        times = best_per_call(
            {
                "encode": lambda env=env: wire.encode(env, MAC),
                "seal": lambda env=env: seal.seal(env, skey),
                "decode": lambda p=payload, o=options, s=source: wire.decode(p, {s: MAC}, **o),
                "open": lambda p=sealed, o=options, s=source: seal.open_sealed(p, {s: skey}, **o),
            },
            args.calls,
            args.repeats,
        )
        sealed_rows.append((name, len(sealed), "seal", times["encode"], times["seal"]))
        sealed_rows.append((name, len(sealed), "open", times["decode"], times["open"]))

    print(f"mtd.wire, microseconds per call (best of {args.repeats} x {args.calls} calls, BLAS 1 thread)")
    print(f"{'message':<10}{'bytes':>6}  {'operation':<13}{'reference':>10}{'now':>8}{'speed-up':>10}")
    for name, size, op, t_old, t_new in rows:
        print(f"{name:<10}{size:>6}  {op:<13}{t_old:>10.1f}{t_new:>8.1f}{t_old / t_new:>9.1f}x")
    print()
    print("mtd.seal (what the services call), microseconds per call, against the plain codec of the same message")
    print(f"{'message':<10}{'bytes':>6}  {'operation':<13}{'plain':>10}{'sealed':>8}{'extra':>8}{'ratio':>8}")
    for name, size, op, t_plain, t_sealed in sealed_rows:
        print(f"{name:<10}{size:>6}  {op:<13}{t_plain:>10.1f}{t_sealed:>8.1f}{t_sealed - t_plain:>8.1f}"
              f"{t_sealed / t_plain:>7.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
