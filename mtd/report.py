"""Summary and figures of a recorded distributed run (``mtd report RUN_DIR``).

A run folder holds ``plant.jsonl`` (ground truth: k, mode, x, u — recorded locally by the plant, never
published), ``fusion.jsonl`` (per step: x_fused, x_kf, used, quarantined, degraded, stats, thresholds,
central_alarm, deadline_miss, events, rejected counts) and ``run.json`` (what was attacked). The
summary is computed after the run from those histories only.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from .plots import finish


def read_jsonl(path: str | Path) -> list[dict[str, Any]]:
    """All records of a JSON-lines recording (a torn last line of a killed process is skipped)."""
    out = []
    with open(path, encoding="utf-8") as fh:
        for line in fh:
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                continue  # a torn last line of a killed process
    return out


def load_run(run_dir: Path) -> dict[str, Any]:
    run_dir = Path(run_dir)
    for name in ("plant.jsonl", "fusion.jsonl"):
        if not (run_dir / name).exists():
            raise FileNotFoundError(f"{run_dir / name} is missing: not a recorded run folder")
    # Records without a step (headers, shutdown notes) carry no estimate.
    truth = {r["k"]: r for r in read_jsonl(run_dir / "plant.jsonl") if "k" in r}
    fused = {r["k"]: r for r in read_jsonl(run_dir / "fusion.jsonl") if "k" in r}
    meta = json.loads((run_dir / "run.json").read_text()) if (run_dir / "run.json").exists() else {}
    return {"truth": truth, "fused": fused, "meta": meta}


def summarize(run: dict[str, Any]) -> dict[str, Any]:
    truth, fused, meta = run["truth"], run["fused"], run["meta"]
    steps = sorted(set(truth) & set(fused))
    attacked = [int(s) for s in meta.get("attacked", [])]
    m = len(next(iter(fused.values()))["stats"]) if fused else 0
    honest = [s for s in range(m) if s not in attacked]
    err_f = np.array([np.linalg.norm(np.subtract(truth[k]["x"], fused[k]["x_fused"])) for k in steps])
    err_k = np.array([np.linalg.norm(np.subtract(truth[k]["x"], fused[k]["x_kf"])) for k in steps])
    first_q: dict[int, int] = {}
    detect = None
    for k in steps:
        rec = fused[k]
        for s in rec["quarantined"]:
            first_q.setdefault(int(s), k)
        alarm = bool(rec.get("central_alarm")) or any(
            st > th for st, th in zip(rec["stats"], rec["thresholds"], strict=True) if st is not None and th is not None)
        if detect is None and alarm:
            detect = k
    # The published estimate: the resilient one where fusion recorded it, else the MVUB fusion.
    def pub(rec: dict[str, Any]) -> Any:
        return rec.get("x_resilient") if rec.get("x_resilient") is not None else rec["x_fused"]
    err_p = np.array([np.linalg.norm(np.subtract(truth[k]["x"], pub(fused[k]))) for k in steps])
    identified_by: dict[str, str] = {}
    for k in steps:
        for ev in fused[k].get("events", []):
            if len(ev) >= 4 and ev[2] == "quarantine":
                identified_by.setdefault(str(ev[1]), str(ev[3]))
    identified = sorted(first_q)
    identify_step = max(first_q[s] for s in attacked) if attacked and all(s in first_q for s in attacked) else None
    last = fused[max(fused)] if fused else {}
    return {
        "steps": len(steps),
        "attacked": attacked,
        "identified": identified,
        "honest_quarantined": [s for s in identified if s in honest],
        "detect_step": detect,
        "identify_step": identify_step,
        "quarantine_steps": {str(s): k for s, k in sorted(first_q.items())},
        "mse_fusion": float(np.mean(err_f ** 2)) if steps else None,
        "mse_kf": float(np.mean(err_k ** 2)) if steps else None,
        "mse_fusion_after_identification": (float(np.mean(err_f[steps.index(identify_step) + 1:] ** 2))
                                            if identify_step is not None and identify_step + 1 < len(steps) else None),
        "peak_fused_error": float(err_p.max()) if steps else None,
        "peak_state_norm": float(max(np.linalg.norm(truth[k]["x"]) for k in truth)) if truth else None,
        "median_fused_error_after_identification": (float(np.median(err_p[steps.index(identify_step) + 1:]))
                                                    if identify_step is not None and identify_step + 1 < len(steps)
                                                    else None),
        "identified_by": identified_by,
        "deadline_misses": int(sum(1 for k in fused if fused[k].get("deadline_miss"))),
        "steps_without_fused_estimate": len(set(truth) - set(fused)),
        "degraded_steps": int(sum(1 for k in fused if fused[k].get("degraded"))),
        "rejected_messages": last.get("rejected", {}),
        "meta": meta,
    }


def report_run(run_dir: Path) -> list[Path]:
    """Write ``summary.json`` and the figures of a run folder; returns the paths written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run_dir = Path(run_dir)
    run = load_run(run_dir)
    summary = summarize(run)
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    truth, fused = run["truth"], run["fused"]
    steps = sorted(set(truth) & set(fused))
    k = np.array(steps)
    attacked = summary["attacked"]
    paths = [run_dir / "summary.json"]

    fig, ax = plt.subplots(figsize=(8, 4))
    ef = [np.linalg.norm(np.subtract(truth[s]["x"], fused[s]["x_fused"])) for s in steps]
    ek = [np.linalg.norm(np.subtract(truth[s]["x"], fused[s]["x_kf"])) for s in steps]
    ax.semilogy(k, ef, color="C1", label="MVUB fusion")
    ax.semilogy(k, ek, color="C0", lw=0.8, label="centralized KF")
    for s, q in summary["quarantine_steps"].items():
        ax.axvline(q, color="C3" if int(s) in attacked else "k", ls="--", lw=0.8)
        ax.text(q, float(max(ef)) if ef else 1.0, f" s{s}", fontsize=7, rotation=90, va="top")
    paths.append(finish(fig, ax, run_dir / "error.png",
                        xlabel="step k (dashed: quarantine; red = attacked sensor)",
                        ylabel="||x - x_hat||",
                        title="Fused and centralized estimation error"))

    stats = np.array([[np.nan if v is None else v for v in fused[s]["stats"]] for s in steps], float)
    thr = np.array([[np.nan if v is None else v for v in fused[s]["thresholds"]] for s in steps], float)
    fig, ax = plt.subplots(figsize=(8, 4))
    for s in range(stats.shape[1] if stats.size else 0):
        ax.semilogy(k, np.maximum(stats[:, s], 1e-3), lw=0.7, color="C3" if s in attacked else "C7",
                    label=("attacked" if s == (attacked[0] if attacked else -1) else
                           ("honest" if s == next((h for h in range(stats.shape[1]) if h not in attacked), -1)
                            else None)))
    if thr.size:
        ax.semilogy(k, np.nanmax(thr, axis=1), "k--", lw=1, label="threshold gamma")
    paths.append(finish(fig, ax, run_dir / "chi2.png",
                        xlabel="step k",
                        ylabel="windowed chi-square statistic",
                        title="Per-sensor chi-square statistics against the threshold"))

    fig, ax = plt.subplots(figsize=(8, 3))
    kk = sorted(truth)
    ax.plot(kk, [np.linalg.norm(truth[s]["x"]) for s in kk], color="C2")
    paths.append(finish(fig, ax, run_dir / "state.png",
                        xlabel="step k",
                        ylabel="||x||",
                        title="Plant state norm (feedback on the fused estimate)", legend=False))
    return paths
