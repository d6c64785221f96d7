"""Identification-time experiment: the paper's per-sensor chi-square vs identification by exclusion.

Every method sees the same runs: run r has its own secret schedule, plant noise and attacker
randomness (``SeedSequence`` as in :mod:`mtd.experiment`), shared by all scenarios of the run. The
default scenarios are: normal operation (honest flags), the guessing attacker on the C2 sensors from
k = 0 at each kappa, the guessing attacker starting mid-epoch (k = 10, kappa 2) and the oracle
(kappa 2). With ``policies`` set, the scenarios are instead each of those policies at each kappa from
k = 0 (``adaptive`` with ``threshold`` and ``input_model``; docs/adaptive.md); every scenario also
reports the damage (peak fused error), and the adaptive ones the attacker's learning curve.

Methods:

* ``paper``: per-sensor windowed chi-square (window 5, alpha 6.9e-8) with quarantine, as in
  :func:`mtd.sim.simulate`;
* ``exclusion``: :class:`mtd.exclusion.ExclusionBank` on the same readings;
* ``combined``: a sensor counts as identified at the first of the two.

Yardstick: for each run, the first step by which a test that knew the attack signal exactly could
reject every competing explanation (every candidate K' not containing all attacked sensors) at the
same false-alarm probability: the accumulated bias energy sum_k ||Delta z_k||^2 of each competitor's
retained filter (computed by running the bank on the attack signal alone, from a zero prior) must
reach (Phi^-1(1 - alpha))^2 = chi2.isf(2 alpha, 1), the level at which a one-dimensional matched test
detects with probability 1/2.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .detect import chi2_isf
from .exclusion import ExclusionBank, ExclusionConfig
from .experiment import _pctl, run_jobs, run_modes
from .model import Model
from .control import lqr_gains
from .filters import reduce_all
from .sim import AttackSpec, error_form, recorded, simulate
from .sim_batch import simulate_batch


@dataclass(frozen=True)
class IdentifySettings:
    runs: int = 100
    horizon: int = 240
    kappas: tuple[float, ...] = (1.0, 2.0, 5.0)
    seed: int = 0
    attacked: tuple[int, ...] = (5, 6, 7, 8, 9)
    q: int = 5
    alpha: float = 1e-6
    windows: tuple[int, ...] = (1, 3, 10, 30)
    glr_window: int = 0
    glr_share: float = 0.5
    #: add the matched-subspace GLR (per candidate, guessed mode and retained sensor; alpha / 3)
    matched: bool = False
    workers: int = 2
    #: None: the default scenario set; else each of these policies at each kappa from k = 0
    policies: tuple[str, ...] | None = None
    threshold: float = 0.0
    input_model: str = "closed_loop"
    #: the stabilizing feedback (False: the paper's literal u = 0, for short horizons only)
    feedback: bool = True


def model_variant(model: Model, *, epoch_length: int | None = None, n_modes: int | None = None,
                  alike: float = 0.0, sensors: tuple[int, ...] = (5, 6, 7, 8, 9)) -> Model:
    """The model with another epoch length, only its first ``n_modes`` modes, or modes that look
    alike to ``sensors``: A(j) <- A(0) + (1 - alike)(A(j) - A(0)) and the same for C^K(j) (the
    attacked sensors see the whole state through A, so both are blended; the other sensors' rows stay).
    """
    if not 0.0 <= alike <= 1.0:
        raise ValueError(f"alike must be in [0, 1], found {alike}")
    l = model.n_modes if n_modes is None else int(n_modes)
    if not 1 <= l <= model.n_modes:
        raise ValueError(f"n_modes must be in 1..{model.n_modes}, found {n_modes}")
    A, C = np.array(model.A[:l]), np.array(model.C[:l])
    K = list(sensors)
    A = A[0] + (1.0 - alike) * (A - A[0])
    C[:, K, :] = C[0, K, :] + (1.0 - alike) * (C[:, K, :] - C[0, K, :])
    return Model(A=A, C=C, Q=model.Q, R=model.R, x0=model.x0, P0=model.P0,
                 epoch_length=model.epoch_length if epoch_length is None else int(epoch_length),
                 B=None if model.B is None else model.B[:l], sensor_names=model.sensor_names)


def scenarios(st: IdentifySettings) -> list[tuple[str, str, float, int]]:
    """(name, policy, kappa, start) of every scenario."""
    if st.policies is not None:
        attacks = [(f"{p}_k{k:g}", p, k, 0) for p in st.policies for k in st.kappas]
        return [("normal", "none", 0.0, 0), *attacks]
    out = [("normal", "none", 0.0, 0)]
    out += [(f"guess_k{k:g}", "guess", k, 0) for k in st.kappas]
    out += [("guess_mid_k2", "guess", 2.0, 10), ("oracle_k2", "oracle", 2.0, 0)]
    return out


def _first(mask: np.ndarray) -> int | None:
    hit = np.flatnonzero(mask)
    return int(hit[0]) if hit.size else None


def _one_run(args: tuple[Any, ...]) -> dict[str, Any]:
    model, st, run, reference, reduced, gains = (*args, False, None, None)[:6]
    modes, plant_seed = run_modes(model, st.seed, run, st.horizon)
    scen = scenarios(st)
    attacks = [None if policy == "none" else AttackSpec(policy, st.attacked, kappa, start, threshold=st.threshold,
                                                        input_model=st.input_model)
               for name, policy, kappa, start in scen]
    t_sim = time.perf_counter()
    if reference:   # every scenario on its own (the path before the batching; the same numbers)
        recs = [simulate(model, modes, seed=plant_seed, attack=a, feedback=st.feedback) for a in attacks]
    else:           # the scenarios in lockstep, sharing the data-independent recursions (mtd.sim_batch)
        recs = simulate_batch(model, modes, seed=plant_seed, attacks=attacks, feedback=st.feedback,
                              reduced=reduced, feedback_gains=gains)
    t_sim = time.perf_counter() - t_sim
    if st.feedback and model.B is None:
        model = error_form(model)[0]    # the simulation's virtual input u_k (mtd.sim.error_form) is known
    t_bank = time.perf_counter()
    S = len(scen)
    attacked_idx = [i for i, s in enumerate(scen) if s[1] != "none"]
    # Streams: the data of every scenario, then the attack signal alone for each attacked scenario.
    B = S + len(attacked_idx)
    cfg = ExclusionConfig(q=st.q, windows=st.windows, alpha=st.alpha, glr_window=st.glr_window,
                          glr_share=st.glr_share, matched=st.matched)
    bank = ExclusionBank(model, cfg, batch=B)
    prior = np.concatenate([np.ones(S), np.zeros(len(attacked_idx))])
    competitor = ~np.all(bank.member[:, list(st.attacked)], axis=1)          # K' not containing all of K
    energy = np.zeros((len(attacked_idx), bank.n_candidates))
    reached = np.full((len(attacked_idx), bank.n_candidates), -1)
    gamma_star = chi2_isf(2 * st.alpha, 1)
    T, m = st.horizon, model.m
    ident_time = np.full((B, m), -1)
    empty_rejected = np.full(B, -1)
    t_cov = t_mean = 0.0
    p = model.p
    for k in range(T):
        y = np.concatenate([np.stack([recorded(r.y)[k] for r in recs]),
                            np.stack([recorded(recs[i].d)[k] for i in attacked_idx])])
        u = None
        if k:
            u = np.concatenate([np.stack([recorded(r.u)[k - 1] for r in recs]), np.zeros((len(attacked_idx), p))])
        t0 = time.perf_counter()
        bank.advance_covariance(int(modes[k]), int(modes[k - 1]) if k else None)
        t1 = time.perf_counter()
        acc = bank.update_means(y, u, prior)
        new = bank.identify(acc)
        t2 = time.perf_counter()
        t_cov += t1 - t0
        t_mean += t2 - t1
        ident_time[new] = k
        empty_rejected[(empty_rejected < 0) & ~acc[:, 0]] = k
        e = bank.last_sq[S:]
        energy += e
        reached[(reached < 0) & (energy >= gamma_star)] = k
    t_bank = time.perf_counter() - t_bank
    out: dict[str, Any] = {"run": run, "cost_cov_s": t_cov / T, "cost_mean_s_per_stream": t_mean / T / B,
                           "time_simulation_s": t_sim, "time_exclusion_s": t_bank,
                           "n_candidates": bank.n_candidates, "scenarios": {}}
    honest = [s for s in range(m) if s not in st.attacked]
    for i, (name, policy, _kappa, start) in enumerate(scen):
        rec = recs[i]
        q_time = np.array([_first(rec.quarantined[:, s]) if rec.quarantined[:, s].any() else -1 for s in range(m)])
        ex_time = ident_time[i]
        both = np.where((q_time >= 0) & (ex_time >= 0), np.minimum(q_time, ex_time), np.maximum(q_time, ex_time))
        res: dict[str, Any] = {}
        for meth, times, det in (("paper", q_time, rec.first_alarm()),
                                 ("exclusion", ex_time, None if empty_rejected[i] < 0 else int(empty_rejected[i])),
                                 ("combined", both, None)):
            att = times[list(st.attacked)]
            ident = int(att.max() - start) if policy != "none" and np.all(att >= 0) else None
            if meth == "combined":
                d1, d2 = rec.first_alarm(), empty_rejected[i]
                cands = [v for v in (d1, None if d2 < 0 else int(d2)) if v is not None]
                det = min(cands) if cands else None
            res[meth] = {"identify": ident, "detect": None if det is None else int(det) - start,
                         "honest_flags": [int(s) for s in honest if times[s] >= 0]}
        if policy != "none":
            j = attacked_idx.index(i)
            comp = reached[j][competitor]
            res["yardstick"] = int(comp.max() - start) if np.all(comp >= 0) else None
        # damage: peak fused estimation error ||x_k - x_hat_k|| over the run (only the paper's detector
        # quarantines in the simulation), and up to the step at which exclusion identifies every
        # attacked sensor (what the error would be with exclusion quarantining; whole run if never)
        err = np.linalg.norm(rec.err_fused, axis=1)
        res["peak_error"] = float(err.max())
        ex_att = ex_time[list(st.attacked)]
        t_ex = int(ex_att.max()) if policy != "none" and np.all(ex_att >= 0) else T - 1
        res["peak_error_exclusion"] = float(err[: t_ex + 1].max())
        if policy == "adaptive":
            N = model.epoch_length
            tau = np.arange(T) % N
            right = np.asarray(recorded(rec.believed_mode) == modes)
            res["learning"] = [float(np.mean(right[tau == t])) for t in range(N)]
            res["confidence"] = [float(np.mean(recorded(rec.believed_prob)[tau == t])) for t in range(N)]
            res["right_overall"] = float(np.mean(right))
        out["scenarios"][name] = res
    return out


def run_identify(model: Model, st: IdentifySettings,
                 progress: Callable[[int, int, float], None] | None = None, *,
                 reference: bool = False) -> dict[str, Any]:
    """Run the experiment. ``reference=True``: each scenario simulated on its own (the path before the
    scenarios of a run went in lockstep); the same numbers, slower."""
    reduced = None if reference else reduce_all(model)
    gains = lqr_gains(model) if not reference and st.feedback and model.B is not None else None
    jobs = [(model, st, r, reference, reduced, gains) for r in range(st.runs)]
    t0 = time.perf_counter()
    results = run_jobs(_one_run, jobs, st.workers, progress)
    results.sort(key=lambda r: r["run"])
    summary: dict[str, Any] = {
        "settings": {"runs": st.runs, "horizon": st.horizon, "kappas": list(st.kappas), "seed": st.seed,
                     "policies": None if st.policies is None else list(st.policies),
                     "threshold": st.threshold,
                     "input_model": st.input_model, "feedback": st.feedback,
                     "input": (None if not st.feedback else "feedback u = -L(mode) x_hat through the model's B"
                               if model.B is not None else
                               "error form: the model has no B; virtual input u = -A(mode) x_hat through B = I"),
                     "epoch_length": model.epoch_length,
                     "n_modes": model.n_modes,
                     "attacked": list(st.attacked), "q": st.q, "alpha": st.alpha, "windows": list(st.windows),
                     "glr_window": st.glr_window, "matched": st.matched,
                     "false_flag_bound_per_step": st.alpha, "n_candidates": results[0]["n_candidates"]},
        "time": {"simulation_s": float(sum(r["time_simulation_s"] for r in results)),
                 "exclusion_s": float(sum(r["time_exclusion_s"] for r in results)),
                 "note": "CPU-side wall time summed over runs (all workers); exclusion = the bank's loop",
                 "reference_path": reference},
        "cost": {"covariance_ms_per_step": 1e3 * float(np.median([r["cost_cov_s"] for r in results])),
                 "means_and_rule_ms_per_step_per_stream":
                     1e3 * float(np.median([r["cost_mean_s_per_stream"] for r in results]))},
        "scenarios": {},
        "elapsed_s": time.perf_counter() - t0,
    }
    for name, policy, kappa, start in scenarios(st):
        per: dict[str, Any] = {}
        for meth in ("paper", "exclusion", "combined"):
            rs = [r["scenarios"][name][meth] for r in results]
            entry: dict[str, Any] = {"honest_flags": int(sum(len(x["honest_flags"]) for x in rs)),
                     "runs_with_honest_flag": int(sum(1 for x in rs if x["honest_flags"]))}
            if policy != "none":
                entry["identify_steps"] = _pctl([x["identify"] for x in rs], st.horizon)
                entry["detect_steps"] = _pctl([x["detect"] for x in rs], st.horizon)
            per[meth] = entry
        if policy != "none":
            per["yardstick"] = _pctl([r["scenarios"][name]["yardstick"] for r in results], st.horizon)
        for key in ("peak_error", "peak_error_exclusion"):
            peaks = np.array([r["scenarios"][name][key] for r in results])
            per[key] = {"median": float(np.median(peaks)), "p90": float(np.percentile(peaks, 90)),
                        "max": float(peaks.max())}
        if policy == "adaptive":
            runs_of = [r["scenarios"][name] for r in results]
            per["learning"] = {
                "p_right_by_step": np.mean([x["learning"] for x in runs_of], axis=0).tolist(),
                "mean_confidence_by_step": np.mean([x["confidence"] for x in runs_of], axis=0).tolist(),
                "p_right_overall": float(np.mean([x["right_overall"] for x in runs_of])),
                "chance": 1.0 / model.n_modes}
        summary["scenarios"][name] = {"policy": policy, "kappa": kappa, "start": start, **per}
    summary["_distributions"] = {name: {meth: [r["scenarios"][name][meth]["identify"] for r in results]
                                        for meth in ("paper", "exclusion", "combined")}
                                 | {"yardstick": [r["scenarios"][name].get("yardstick") for r in results]}
                                 for name, policy, _, _ in scenarios(st) if policy != "none"}
    return summary


def learning_figure(curves: dict[str, dict[str, Any]], path: str | Path) -> None:
    """P(the adaptive attacker's mode is right) vs steps into the epoch, one line per entry of
    ``curves`` (label -> a scenario's ``learning`` summary)."""
    from .plots import _plt

    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 3.6))
    chance = None
    for label, c in curves.items():
        p = np.asarray(c["p_right_by_step"])
        ax.plot(np.arange(p.size), p, marker=".", label=label)
        chance = c["chance"]
    if chance is not None:
        ax.axhline(chance, color="k", ls=":", lw=1, label="chance 1/l")
    ax.set_ylim(0, 1.02)
    ax.set_xlabel("steps into the epoch")
    ax.set_ylabel("P(attacker's mode is right)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def identify_figure(summary: dict[str, Any], path: str | Path) -> None:
    from .plots import _plt, finish

    plt = _plt()
    dists = summary["_distributions"]
    names = [n for n in dists if n.startswith("guess")]
    if not names:
        return
    fig, axes = plt.subplots(1, len(names), figsize=(4 * len(names), 3.6), sharey=True, squeeze=False)
    for ax, name in zip(axes[0], names, strict=True):
        for meth, color in (("paper", "C0"), ("exclusion", "C1"), ("combined", "C2"), ("yardstick", "k")):
            vals = [v for v in dists[name][meth] if v is not None]
            total = len(dists[name][meth])
            if vals:
                v = np.sort(vals)
                ax.step(v, np.arange(1, v.size + 1) / total, where="post", color=color,
                        ls="--" if meth == "yardstick" else "-", label=meth)
        ax.set_title(name, fontsize=9)
        ax.set_xscale("symlog", linthresh=10)
        ax.set_xlabel("steps after attack start")
        ax.legend(fontsize=7)
    axes[0][0].set_ylabel("fraction of runs identified")
    finish(fig, axes[0][-1], Path(path), xlabel="steps after attack start", ylabel="",
           title=axes[0][-1].get_title(), legend=True)
