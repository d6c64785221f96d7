"""The paper's Monte Carlo experiment ("Numerical Example"): normal operation, oracle and guessing attacks.

Every run r draws its own secret schedule (IID uniform, N = 2n), plant noise and attacker randomness
from ``SeedSequence(seed).spawn``; all three scenarios of run r share the schedule and the plant noise,
so differences between scenarios are due to the attack alone. Runs are spread over worker processes
(spawn start method, BLAS pinned to one thread per worker).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from .control import lqr_gains
from .defender import DefenderConfig
from .design import design_report
from .filters import reduce_all
from .model import Model
from .schedule import Schedule
from .sim import AttackSpec, Recording, simulate
from .sim_batch import simulate_batch


@dataclass(frozen=True)
class PaperSettings:
    runs: int = 200
    horizon: int = 240
    kappas: tuple[float, ...] = (2.0,)
    seed: int = 0
    attacked: tuple[int, ...] = (5, 6, 7, 8, 9)
    start: int = 0
    workers: int = 2


def run_secret(seed: int, run: int) -> bytes:
    """The schedule secret of run ``run`` (stands in for the deployment's root of trust)."""
    ss = np.random.SeedSequence([seed, run, 0x5EC7E7])
    return ss.generate_state(8, dtype=np.uint32).tobytes()


def _one_run(args: tuple[Any, ...]) -> dict[str, Any]:
    """One scenario of one run on its own (the reference path, ``reference=True``)."""
    model, scenario, run, seed, horizon, kappa, attacked, start, config, keep = args
    modes, plant_seed = run_modes(model, seed, run, horizon)
    attack = None
    if scenario != "normal":
        attack = AttackSpec(scenario, attacked, kappa, start)
    rec = simulate(model, modes, seed=plant_seed, attack=attack, config=config)
    return _scenario_result(model, scenario, run, kappa, attacked, rec, keep, modes)


def _one_batch(args: tuple[Any, ...]) -> list[dict[str, Any]]:
    """Every scenario of one run in lockstep (:func:`mtd.sim_batch.simulate_batch`: the same numbers as
    :func:`_one_run` per scenario, the data-independent recursions computed once)."""
    model, run, seed, horizon, kappas, attacked, start, config, keep, reduced, gains = args
    modes, plant_seed = run_modes(model, seed, run, horizon)
    plan = _scenarios(kappas)
    attacks = [None if sc == "normal" else AttackSpec(sc, attacked, kappa, start) for sc, kappa in plan]
    recs = simulate_batch(model, modes, seed=plant_seed, attacks=attacks, config=config, reduced=reduced,
                          feedback_gains=gains)
    return [_scenario_result(model, sc, run, kappa, attacked, rec, keep, modes)
            for (sc, kappa), rec in zip(plan, recs, strict=True)]


def _scenarios(kappas: tuple[float, ...]) -> list[tuple[str, float]]:
    """(scenario, kappa) of one run: normal, the oracle at the first kappa, the guess at each."""
    return [("normal", 0.0), ("oracle", kappas[0]), *(("guess", kappa) for kappa in kappas)]


def run_modes(model: Model, seed: int, run: int, horizon: int) -> tuple[np.ndarray, int]:
    """Run ``run``'s mode sequence (its own schedule secret) and plant seed: the same for every
    scenario and variant of an experiment, so they are compared on the same runs."""
    sched = Schedule(run_secret(seed, run), model.n_modes, model.epoch_length, model.n)
    return sched.modes(horizon), int(np.random.SeedSequence([seed, run]).generate_state(1)[0])


def _scenario_result(model: Model, scenario: str, run: int, kappa: float, attacked: tuple[int, ...], rec: Recording,
                     keep: bool, modes: np.ndarray) -> dict[str, Any]:
    ef = np.linalg.norm(rec.err_fused, axis=1)
    ek = np.linalg.norm(rec.err_kf, axis=1)
    out: dict[str, Any] = {"scenario": scenario, "run": run, "kappa": kappa, "err_fused": ef, "err_kf": ek,
                           "tr_fused": rec.tr_fused, "tr_kf": rec.tr_kf,
                           "honest_quarantined": rec.honest_quarantined(),
                           "quarantines": int(sum(1 for e in rec.events if e.action == "quarantine")),
                           "detect": rec.first_alarm(), "identify": rec.identify_step()}
    honest = [s for s in range(model.m) if s not in attacked]
    out["alarm_rate_attacked"] = float(rec.alarms[:, list(attacked)].mean())
    out["alarm_rate_honest"] = float(rec.alarms[:, honest].mean())
    out["central_alarm_rate"] = float(rec.central_alarm.mean())
    hits = np.flatnonzero(rec.alarms[:, list(attacked)].any(axis=1))
    out["attacked_alarm_steps"] = [int(h) for h in hits]
    if keep:
        out["z"] = rec.z
        out["stats"] = rec.stats
        out["thresholds"] = rec.thresholds
        out["quarantined"] = rec.quarantined
        out["central_alarm"] = rec.central_alarm
        out["modes"] = modes
    return out


def _worker_init() -> None:
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = "1"


def run_jobs(fn: Callable[[Any], Any], jobs: list[Any], workers: int,
             progress: Callable[[int, int, float], None] | None = None, *, chunksize: int = 1) -> list[Any]:
    """``[fn(job) for job in jobs]`` in completion order, on ``workers`` spawned processes (BLAS pinned
    to one thread in each) when ``workers > 1``; ``progress(done, total, seconds)`` after each."""
    t0 = time.perf_counter()
    results: list[Any] = []

    def done(res: Any) -> None:
        results.append(res)
        if progress:
            progress(len(results), len(jobs), time.perf_counter() - t0)

    if workers > 1:
        # spawn, not fork: a forked child of a process running threads (a Zenoh session, BLAS) can hang.
        with mp.get_context("spawn").Pool(workers, initializer=_worker_init) as pool:
            for res in pool.imap_unordered(fn, jobs, chunksize=chunksize):
                done(res)
    else:
        for job in jobs:
            done(fn(job))
    return results


def _pctl(values: list[float | None], horizon: int) -> dict[str, Any]:
    """median / p90 over runs; runs without the event count as 'never' (reported separately)."""
    got = np.array([v for v in values if v is not None], dtype=float)
    res: dict[str, Any] = {"runs": len(values), "happened": int(got.size),
                           "never": int(len(values) - got.size)}
    if len(values):
        # A run where it never happened ranks above every run where it did (np.inf), so the median and
        # p90 over *all* runs stay honest.
        allv = np.array([np.inf if v is None else v for v in values], dtype=float)
        med, p90 = np.percentile(allv, [50, 90], method="inverted_cdf")
        res["median"] = None if not np.isfinite(med) else float(med)
        res["p90"] = None if not np.isfinite(p90) else float(p90)
        res["max"] = None if got.size < len(values) else float(got.max())
        res["within_10"] = float(np.mean(allv <= 10))
    return res


def run_paper(model: Model, settings: PaperSettings, *, config: DefenderConfig | None = None,
              progress: Callable[[int, int, float], None] | None = None,
              reference: bool = False) -> tuple[dict[str, Any], dict[str, Any]]:
    """Run the experiment. Returns (summary for summary.json, arrays for the figures).

    By default the scenarios of each run go in lockstep (one job per run, :func:`_one_batch`);
    ``reference=True`` runs every scenario of every run on its own through :func:`mtd.sim.simulate`
    (one job per scenario and run, as before the batching): the same numbers, slower.
    """
    cfg = config or DefenderConfig()
    st = settings
    t0 = time.perf_counter()
    if reference:
        jobs = [(model, sc, r, st.seed, st.horizon, kappa, st.attacked, st.start, cfg, r == 0)
                for r in range(st.runs) for sc, kappa in _scenarios(st.kappas)]
        results = run_jobs(_one_run, jobs, st.workers, progress, chunksize=4)
    else:
        reduced = reduce_all(model)
        gains = lqr_gains(model) if model.B is not None else None
        batches = [(model, r, st.seed, st.horizon, st.kappas, st.attacked, st.start, cfg, r == 0, reduced, gains)
                   for r in range(st.runs)]
        results = [res for batch in run_jobs(_one_batch, batches, st.workers, progress) for res in batch]
    elapsed = time.perf_counter() - t0
    return _summarize(model, settings, cfg, results, elapsed)


def _summarize(model: Model, st: PaperSettings, cfg: DefenderConfig, results: list[dict[str, Any]],
               elapsed: float) -> tuple[dict[str, Any], dict[str, Any]]:
    def by(sc: str, kappa: float | None = None) -> list[dict[str, Any]]:
        return sorted((r for r in results if r["scenario"] == sc and (kappa is None or r["kappa"] == kappa)),
                      key=lambda r: r["run"])

    normal = by("normal")
    ef2 = np.array([r["err_fused"] ** 2 for r in normal])
    ek2 = np.array([r["err_kf"] ** 2 for r in normal])
    trf = np.array([r["tr_fused"] for r in normal])
    trk = np.array([r["tr_kf"] for r in normal])

    def consistency(err2: np.ndarray, tr: np.ndarray) -> dict[str, Any]:
        # Per run: time-averaged squared error minus time-averaged covariance trace; mean within 2 SE?
        d = err2.mean(axis=1) - tr.mean(axis=1)
        se = float(d.std(ddof=1) / np.sqrt(len(d))) if len(d) > 1 else float("nan")
        return {"mse": float(err2.mean()), "mean_trace": float(tr.mean()), "difference": float(d.mean()),
                "standard_error": se, "within_2se": bool(abs(d.mean()) <= 2 * se) if len(d) > 1 else None}

    oracle = by("oracle")
    of = np.array([r["err_fused"] for r in oracle])
    ok_ = np.array([r["err_kf"] for r in oracle])
    summary: dict[str, Any] = {
        "settings": {"runs": st.runs, "horizon": st.horizon, "kappas": list(st.kappas), "seed": st.seed,
                     "attacked": list(st.attacked), "start": st.start, "epoch_length": model.epoch_length,
                     "detector": {"window": cfg.window, "alpha": cfg.alpha, "central_window": cfg.central_window,
                                  "central_alpha": cfg.central_alpha},
                     "feedback": True,
                     "input": ("feedback u = -L(mode) x_hat through the model's B" if model.B is not None else
                               "error form: the model has no B; virtual input u = -A(mode) x_hat through B = I")},
        "seeds": {"experiment": st.seed, "runs": "SeedSequence([seed, run]) for the plant, "
                  "SeedSequence([seed, run, 0x5EC7E7]) for the schedule secret"},
        "normal": {
            "mse_kf": float(ek2.mean()), "mse_fusion": float(ef2.mean()),
            "ratio_fusion_over_kf": float(ef2.mean() / ek2.mean()),
            "kf": consistency(ek2, trk), "fusion": consistency(ef2, trf),
            "false_quarantines": int(sum(r["quarantines"] for r in normal)),
            "runs_with_false_quarantine": int(sum(1 for r in normal if r["quarantines"])),
            "central_alarm_rate": float(np.mean([r["central_alarm_rate"] for r in normal])),
        },
        "oracle": {
            "kappa": st.kappas[0],
            "error_growth": float(of[:, -1].mean() / of[:, 0].mean()),
            "error_growth_median_per_run": float(np.median(of[:, -1] / of[:, 0])),
            "error_growth_kf": float(ok_[:, -1].mean() / ok_[:, 0].mean()),
            "alarm_rate_attacked": float(np.mean([r["alarm_rate_attacked"] for r in oracle])),
            "alarm_rate_honest": float(np.mean([r["alarm_rate_honest"] for r in oracle])),
            "central_alarm_rate": float(np.mean([r["central_alarm_rate"] for r in oracle])),
            "false_quarantines": int(sum(len(r["honest_quarantined"]) for r in oracle)),
            "identified_runs": int(sum(1 for r in oracle if r["identify"] is not None)),
            "runs_with_attacked_alarm": int(sum(1 for r in oracle if r["attacked_alarm_steps"])),
            "last_attacked_alarm_step": max((r["attacked_alarm_steps"][-1] for r in oracle
                                             if r["attacked_alarm_steps"]), default=None),
        },
        "guess_by_kappa": {},
        "elapsed_s": elapsed,
    }
    for kappa in st.kappas:
        g = by("guess", kappa)
        summary["guess_by_kappa"][str(kappa)] = {
            "detect_steps": _pctl([r["detect"] for r in g], st.horizon),
            "identify_steps": _pctl([r["identify"] for r in g], st.horizon),
            "false_quarantines": int(sum(len(r["honest_quarantined"]) for r in g)),
            "identified_all_runs": bool(all(r["identify"] is not None for r in g)),
        }
    summary["guess"] = summary["guess_by_kappa"][str(st.kappas[0])] | {"kappa": st.kappas[0]}
    checks = design_report(model)
    summary["design_check"] = {"ok": all(c.ok for c in checks),
                               "failed": [c.name for c in checks if not c.ok]}
    figs = {"normal": {"mse_kf": ek2.mean(axis=0), "mse_fusion": ef2.mean(axis=0), "tr_kf": trk.mean(axis=0),
                       "tr_fusion": trf.mean(axis=0)},
            "oracle": {"err_fused": of, "err_kf": ok_, "run0": oracle[0]},
            "guess": {str(k): by("guess", k) for k in st.kappas},
            "attacked": st.attacked}
    return summary, figs


def print_progress(done: int, total: int, elapsed: float) -> None:
    eta = elapsed / done * (total - done) if done else 0.0
    width = 30
    filled = int(width * done / total)
    sys.stderr.write(f"\r  [{'#' * filled}{'.' * (width - filled)}] {done}/{total} runs  "
                     f"{elapsed:5.1f}s elapsed, ~{eta:4.0f}s left")
    if done == total:
        sys.stderr.write("\n")
    sys.stderr.flush()
