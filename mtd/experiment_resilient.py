"""Resilient-estimate experiment (issue 10): safety of the plant between first alarm and identification.

Every variant sees the same runs: run r has its own secret schedule, plant noise and attacker
randomness (``SeedSequence`` as in :mod:`mtd.experiment`), shared by all variants and scenarios of the
run; feedback is on, so each variant's plant follows its own closed loop. The variants of one run go
in lockstep and share the exclusion bank's data-independent covariances
(:class:`mtd.exclusion.CovarianceShare`).

Variants (:data:`VARIANTS`):

* ``paper``: the paper's per-sensor detector only; feedback on the MVUB fusion (the demo until now);
* ``today``: plus identification by exclusion (windowed chi-square only, issue 5); feedback on the fusion;
* ``centre`` / ``likely`` / ``lasso`` / ``median``: exclusion with the sequential (GLR) test added, and
  the resilient estimate of that method published and fed back while the current explanation is
  rejected (:mod:`mtd.resilient`); ``lasso`` and ``median`` are the literature's decoders;
* ``<method>_<policy>``: the same with a safe control policy (``limit``, ``zero``, ``agreed``).

Per attacked run: identification step (every attacked sensor quarantined, counted from the attack's
start), honest quarantines, peak error of the published estimate and peak state norm from the
attack's start on, and which detector identified each sensor. Per clean run: MSE of the published
estimate, median error and state norm, resilient activations. The per-step information I of the
competitor that is rejected last is computed from the attack signal alone (a bank fed with the
injections only, zero prior: the innovations' bias b_k), I = mean ||b_k||^2 / 2 up to identification,
to set the measured delay against log(1/alpha) / I.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .defender import DefenderConfig
from .exclusion import CovarianceShare, ExclusionBank, ExclusionConfig
from .experiment import _pctl, run_jobs, run_modes
from .experiment_identify import _first
from .filters import reduce_all
from .model import Model
from .resilient import ResilientConfig
from .sim import AttackSpec, Simulation, recorded


def variant_config(name: str, glr_window: int = 30, alpha: float = 1e-6, matched: bool = False) -> DefenderConfig:
    """The defender configuration of a variant name (see the module docstring)."""
    if name == "paper":
        return DefenderConfig(feedback=True)
    if name == "today":
        return DefenderConfig(feedback=True, exclusion=ExclusionConfig(alpha=alpha, glr_window=0), resilient=None)
    method, _, policy = name.partition("_")
    ex = ExclusionConfig(alpha=alpha, glr_window=glr_window, matched=matched)
    return DefenderConfig(feedback=True, exclusion=ex,
                          resilient=ResilientConfig(method=method, safe_policy=policy or "none"))


METHODS = ("centre", "likely", "lasso", "median")
POLICY_VARIANTS = tuple(f"{m}_{p}" for m in ("centre", "likely") for p in ("limit", "zero", "agreed"))
VARIANTS = ("paper", "today") + METHODS + POLICY_VARIANTS


@dataclass(frozen=True)
class ResilientSettings:
    runs: int = 200
    horizon: int = 120
    seed: int = 0
    kappas: tuple[float, ...] = (2.0, 5.0)
    attacked: tuple[int, ...] = (5, 6, 7, 8, 9)
    glr_window: int = 30
    alpha: float = 1e-6
    #: the resilient variants also run the matched-subspace GLR (mtd.exclusion, ``matched``)
    matched: bool = False
    #: variants run on every main scenario (kappas)
    variants: tuple[str, ...] = ("paper", "today") + METHODS
    #: variants run in normal operation
    normal_variants: tuple[str, ...] = ("paper", "today", "centre", "likely")
    #: variants also run at kappa 1, mid-epoch start and under the oracle
    extra_variants: tuple[str, ...] = ("today", "centre", "likely")
    workers: int = 2
    policy: str = "guess"
    info_variant: str = "centre"
    extra_scenarios: tuple[tuple[str, str, float, int], ...] = field(default=(
        ("guess_k1", "guess", 1.0, 0), ("guess_mid_k2", "guess", 2.0, 10), ("oracle_k2", "oracle", 2.0, 0)))


def scenarios(st: ResilientSettings) -> list[tuple[str, str, float, int, tuple[str, ...]]]:
    """(name, policy, kappa, start, variants) of every scenario."""
    out = [("normal", "none", 0.0, 0, st.normal_variants)]
    out += [(f"{st.policy}_k{k:g}", st.policy, k, 0, st.variants) for k in st.kappas]
    out += [(n, p, k, s, st.extra_variants) for n, p, k, s in st.extra_scenarios if n not in [o[0] for o in out]]
    return out


def _one_run(args: tuple[Any, ...]) -> dict[str, Any]:
    model, st, run = args
    modes, plant_seed = run_modes(model, st.seed, run, st.horizon)
    reduced = reduce_all(model)
    share = CovarianceShare()
    sims: dict[tuple[str, str], Simulation] = {}
    scen = scenarios(st)
    for name, policy, kappa, start, variants in scen:
        attack = None if policy == "none" else AttackSpec(policy, st.attacked, kappa, start)
        for v in variants:
            sims[(name, v)] = Simulation(model, modes, seed=plant_seed, attack=attack,
                                         config=variant_config(v, st.glr_window, st.alpha, st.matched), reduced=reduced,
                                         share=share)
    # Attack signal alone through a bank like the info variant's (zero prior): the innovation bias b_k.
    info_key = (f"{st.policy}_k2", st.info_variant)
    info_bank = None
    if info_key in sims:
        info_bank = ExclusionBank(model, ExclusionConfig(alpha=st.alpha, glr_window=st.glr_window), batch=1,
                                  share=share)
        energy = np.zeros((st.horizon, info_bank.n_candidates))
    t0 = time.perf_counter()
    for k in range(st.horizon):
        for sim in sims.values():
            sim.step(k)
        if info_bank is not None:
            info_bank.advance_covariance(int(modes[k]), int(modes[k - 1]) if k else None)
            info_bank.update_means(recorded(sims[info_key].rec.d)[k][None], None, np.zeros(1))
            energy[k] = info_bank.last_sq[0]
    elapsed = time.perf_counter() - t0
    out: dict[str, Any] = {"run": run, "elapsed_s": elapsed, "steps": st.horizon * len(sims), "scenarios": {}}
    honest = [s for s in range(model.m) if s not in st.attacked]
    for name, policy, _kappa, start, variants in scen:
        res: dict[str, Any] = {}
        for v in variants:
            rec = sims[(name, v)].rec
            err = np.linalg.norm(rec.err_published, axis=1)
            xn = np.linalg.norm(rec.x, axis=1)
            q_time = {s: _first(rec.quarantined[:, s]) for s in range(model.m)}
            by: dict[str, Any] = {}
            for e in rec.events:
                if e.action == "quarantine":
                    by.setdefault(e.sensor, e.reason)
            on = recorded(rec.resilient).astype(int)
            entry: dict[str, Any] = {
                "honest_flags": [s for s in honest if q_time[s] is not None],
                "activations": int(np.sum(np.diff(np.r_[0, on]) == 1)),
                "resilient_steps": int(on.sum()),
                "safe_steps": int(recorded(rec.safe).sum()),
                "precision_lost_steps": int(recorded(rec.precision_lost).sum()),
                "err_sq_mean": float(np.mean(err ** 2)),
                "err_median": float(np.median(err)),
                "state_median": float(np.median(xn)),
            }
            if policy != "none":
                att = [q_time[s] for s in st.attacked]
                ident = max(t for t in att if t is not None) if all(t is not None for t in att) else None
                entry["identify"] = None if ident is None else int(ident - start)
                entry["identified_by"] = {str(s): by.get(s) for s in st.attacked}
                entry["peak_error"] = float(err[start:].max())
                entry["peak_state"] = float(xn[start:].max())
                entry["median_error_after_identification"] = (float(np.median(err[ident + 1:]))
                                                              if ident is not None and ident + 1 < st.horizon else None)
                if (name, v) == info_key and ident is not None and info_bank is not None:
                    comp = ~np.all(info_bank.member[:, list(st.attacked)], axis=1)
                    acc_e = energy[start:ident + 1][:, comp].sum(axis=0)
                    # The competitor with the least bias energy by identification is the binding one.
                    c = int(np.argmin(acc_e))
                    entry["info_per_step"] = float(0.5 * acc_e[c] / (ident - start + 1))
            res[v] = entry
        out["scenarios"][name] = res
    return out


def run_resilient(model: Model, st: ResilientSettings,
                  progress: Callable[[int, int, float], None] | None = None) -> dict[str, Any]:
    jobs = [(model, st, r) for r in range(st.runs)]
    t0 = time.perf_counter()
    results = run_jobs(_one_run, jobs, st.workers, progress)
    results.sort(key=lambda r: r["run"])
    return summarize(st, results, time.perf_counter() - t0)


def summarize(st: ResilientSettings, results: list[dict[str, Any]], elapsed: float) -> dict[str, Any]:
    summary: dict[str, Any] = {
        "settings": {"runs": st.runs, "horizon": st.horizon, "seed": st.seed, "kappas": list(st.kappas),
                     "attacked": list(st.attacked), "glr_window": st.glr_window, "alpha": st.alpha,
                     "matched": st.matched,
                     "policy": st.policy, "variants": list(st.variants), "feedback": True,
                     "false_flag_bound_per_step": st.alpha},
        "elapsed_s": elapsed,
        "cpu_s_per_simulated_step": float(sum(r["elapsed_s"] for r in results) / sum(r["steps"] for r in results)),
        "scenarios": {},
    }
    normal = {v: [r["scenarios"]["normal"][v] for r in results] for v in results[0]["scenarios"]["normal"]}
    base = "today" if "today" in normal else next(iter(normal))
    clean_err = float(np.median([e["err_median"] for e in normal[base]]))
    clean_state = float(np.median([e["state_median"] for e in normal[base]]))
    mse_base = float(np.mean([e["err_sq_mean"] for e in normal[base]]))
    summary["clean"] = {"baseline": base, "median_error": clean_err, "median_state_norm": clean_state,
                        "mse": mse_base}
    for name, policy, kappa, start, variants in scenarios(st):
        per: dict[str, Any] = {}
        for v in variants:
            rs = [r["scenarios"][name][v] for r in results]
            e: dict[str, Any] = {
                "honest_flags": int(sum(len(x["honest_flags"]) for x in rs)),
                "runs_with_honest_flag": int(sum(1 for x in rs if x["honest_flags"])),
                "activations_per_run": float(np.mean([x["activations"] for x in rs])),
                "resilient_steps_per_run": float(np.mean([x["resilient_steps"] for x in rs])),
                "safe_steps_per_run": float(np.mean([x["safe_steps"] for x in rs])),
                "precision_lost_steps": int(sum(x["precision_lost_steps"] for x in rs)),
            }
            if policy == "none":
                mse = float(np.mean([x["err_sq_mean"] for x in rs]))
                e |= {"mse": mse, "mse_ratio_to_baseline": mse / mse_base,
                      "median_error": float(np.median([x["err_median"] for x in rs])),
                      "median_state_norm": float(np.median([x["state_median"] for x in rs])),
                      "activation_rate_per_step": float(np.mean([x["activations"] for x in rs]) / st.horizon)}
            else:
                pe = np.array([x["peak_error"] for x in rs])
                ps = np.array([x["peak_state"] for x in rs])
                e["identify_steps"] = _pctl([x["identify"] for x in rs], st.horizon)
                e["peak_error"] = {"median": float(np.median(pe)), "p90": float(np.percentile(pe, 90)),
                                   "max": float(pe.max()),
                                   "median_over_clean": float(np.median(pe) / clean_err),
                                   "p90_over_clean": float(np.percentile(pe, 90) / clean_err),
                                   "runs_within_10x": int(np.sum(pe <= 10 * clean_err))}
                e["peak_state"] = {"median": float(np.median(ps)), "p90": float(np.percentile(ps, 90)),
                                   "max": float(ps.max()),
                                   "median_over_clean": float(np.median(ps) / clean_state),
                                   "p90_over_clean": float(np.percentile(ps, 90) / clean_state),
                                   "runs_within_10x": int(np.sum(ps <= 10 * clean_state))}
                after = [x["median_error_after_identification"] for x in rs
                         if x["median_error_after_identification"] is not None]
                e["median_error_after_identification"] = float(np.median(after)) if after else None
                counts: dict[str, int] = {}
                for x in rs:
                    for reason in x["identified_by"].values():
                        counts[str(reason)] = counts.get(str(reason), 0) + 1
                e["identified_by"] = counts
                infos = [(x["info_per_step"], x["identify"]) for x in rs if "info_per_step" in x]
                if infos:
                    I = np.array([i for i, _ in infos])
                    t = np.array([d + 1 for _, d in infos], float)
                    bound = np.log(1.0 / st.alpha) / I
                    e["information"] = {"median_I_per_step": float(np.median(I)),
                                        "median_log_inv_alpha_over_I": float(np.median(bound)),
                                        "median_measured_over_bound": float(np.median(t / bound))}
            per[v] = e
        summary["scenarios"][name] = {"policy": policy, "kappa": kappa, "start": start, **per}
    return summary
