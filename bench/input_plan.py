"""What the plant does while fusion is cut off: planned inputs against a held input, in one run.

    python -m bench.input_plan                    # paper model, 20 Hz, cut-offs of 5..40 steps, 6 seeds each
    python -m bench.input_plan --seeds 3 --cuts 10 20

The deterministic simulator (:mod:`mtd.dst`) runs the whole deployment (scheduler, fusion with
feedback, two sensor hosts, the plant) in virtual time at 20 Hz on the paper model (spectral radii up
to 1.10: open-loop unstable), with fusion partitioned from everyone for ``cut`` steps in the middle
of the run. Each seed runs twice on the same noise and the same fault, once with ``plan_steps`` H
(fusion sends the inputs planned for the next H steps, and the plant applies them while no newer
control comes: ``mtd.control.input_plan``) and once with 0 (the plant holds its last input, the
behaviour before plans). Printed per cut-off: the median peak ||x|| before the cut, the peak from the
cut to 3 s after it heals (median and largest over the seeds) for both, their ratio, and how the
inputs of the cut were applied. Every run is also judged by the simulator's checker (the fused estimates against a
reference that uses the inputs the plant applied): a verdict that is not ok is printed and counted.

Virtual time: machine load changes no number here, so the figures are the same on every run.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from mtd.dst.deployment import FUSION, PLANT, World
from mtd.dst.faults import Partition
from mtd.dst.run import ROOT, run_world
from mtd.memo import Memo
from mtd.model import paper_model

RATE = 20.0


def world(seed: int, steps: int, plan_steps: int) -> World:
    return World(model=paper_model(0), root=ROOT, seed=seed, steps=steps, lockstep=False, rate=RATE,
                 hosts=(("sensors_c1", (0, 1, 2, 3, 4)), ("sensors_c2", (5, 6, 7, 8, 9))),
                 plan_steps=plan_steps, deadline_s=0.02)


def one(seed: int, steps: int, plan_steps: int, cut: int, start: int) -> dict[str, Any]:
    w = world(seed, steps, plan_steps)
    fault = Partition((FUSION,), start / RATE, (start + cut) / RATE)
    bus, verdict = run_world(w, (fault,), seed, memo=Memo())
    truth = sorted((r for r in bus.hosts[PLANT].records if "k" in r and "x" in r), key=lambda r: r["k"])
    window = [r for r in truth if start <= r["k"] <= start + cut + int(3 * RATE)]
    during = [r for r in truth if start <= r["k"] < start + cut]
    sources = {s: sum(1 for r in during if r.get("u_source") == s) for s in ("fused", "plan", "held", "none")}
    return {"peak": max(float(np.linalg.norm(r["x"])) for r in window),
            "before": max(float(np.linalg.norm(r["x"])) for r in truth if r["k"] < start),
            "sources": sources, "ok": verdict.ok, "violations": verdict.violations[:3]}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int, default=6, help="seeds per cut-off (default 6)")
    p.add_argument("--cuts", type=int, nargs="+", default=[5, 10, 20, 40],
                   help="steps fusion is partitioned for (default 5 10 20 40)")
    p.add_argument("--plan", type=int, default=20, help="planned steps H of the planning runs (default 20)")
    p.add_argument("--json", help="also write every figure to this file")
    a = p.parse_args(argv)
    if a.seeds < 1 or not a.cuts or min(a.cuts) < 1 or a.plan < 1:
        p.error("--seeds, --cuts and --plan must be positive")
    start = 60
    out: dict[str, Any] = {"rate_hz": RATE, "plan_steps": a.plan, "start_step": start, "cuts": {}}
    bad = 0
    print(f"paper model, {RATE:g} Hz, fusion partitioned from step {start} for the cut; peak ||x|| from the cut "
          f"to 3 s after it; {a.seeds} seeds; plan H = {a.plan}")
    print(f"{'cut':>5} {'steps':>6} {'before':>8} {'held: median / max':>22} {'planned: median / max':>24} "
          f"{'ratio med':>10}  inputs of the cut (planned runs)")
    for cut in a.cuts:
        steps = start + cut + int(4 * RATE)
        rows = {"plan": [], "hold": []}
        for seed in range(a.seeds):
            for name, H in (("plan", a.plan), ("hold", 0)):
                r = one(seed, steps, H, cut, start)
                rows[name].append(r)
                if not r["ok"]:
                    bad += 1
                    print(f"  seed {seed} {name}: checker verdict not ok: {r['violations']}", file=sys.stderr)
            sys.stderr.write(".")
            sys.stderr.flush()
        sys.stderr.write("\n")
        ph = np.array([r["peak"] for r in rows["hold"]])
        pp = np.array([r["peak"] for r in rows["plan"]])
        src = {s: sum(r["sources"][s] for r in rows["plan"]) for s in ("fused", "plan", "held", "none")}
        before = float(np.median([r["before"] for r in rows["plan"]]))
        print(f"{cut:>5} {steps:>6} {before:>8.3g} {np.median(ph):>10.3g} / {ph.max():<10.3g} {np.median(pp):>11.3g} / "
              f"{pp.max():<11.3g} {np.median(ph) / np.median(pp):>10.3g}  "
              + ", ".join(f"{k} {v}" for k, v in src.items() if v))
        out["cuts"][str(cut)] = {"held_peaks": ph.tolist(), "planned_peaks": pp.tolist(),
                                 "before_peaks": [r["before"] for r in rows["plan"]], "planned_sources": src}
    out["verdicts_not_ok"] = bad
    print(f"checker verdicts not ok: {bad} of {2 * a.seeds * len(a.cuts)} runs")
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(out, indent=1))
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
