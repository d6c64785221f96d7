"""Moving target on IEEE grids: the stealthy FDI attack with and without D-FACTS switching (issue 14).

Per case, two models from :func:`mtd.grid.build`: the static grid (one nominal mode: no switching) and the
switching grid (l modes of +-size reactance perturbations on the D-FACTS lines). Run r has its own secret
schedule, plant noise and attacker randomness (``SeedSequence`` as in :mod:`mtd.experiment`), shared by all
streams of the run:

* static: normal operation; ``fdi`` built for the one (true) mode;
* switching: normal operation; ``fdi`` built for the nominal H (the static matrix the attacker learned
  before the D-FACTS moved); ``fdi`` with a new uniform guess of the mode each epoch.

The attack starts at k = 0 on every meter of the attacked units K, the units of the single-state attack
(c = e_i) that the design check reports exposed in every mode with the fewest exposed units (ties: fewest
units, then the lowest state index). Detectors on the same readings: the paper's (per-sensor windowed
chi-square with quarantine, and the centralized chi-square, :class:`mtd.defender.Defender`); exclusion
(:class:`mtd.exclusion.ExclusionBank`, candidates = unions of at most q units, q the largest whose bank fits
the per-step budget); and, for comparison with the literature, the single-snapshot WLS residual test
J = r^T R^-1 r > chi2.isf(0.05, m - n) under the true H(j).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from .detect import chi2_isf
from .exclusion import ExclusionBank, ExclusionConfig
from .experiment import _pctl, run_jobs, run_secret
from .fdi import attack_table, exact_explanations, identifiable_units
from .grid import GridCase, build, load_case, unit_candidates, units_of
from .model import Model
from .schedule import Schedule
from .sim import AttackSpec, recorded, simulate


@dataclass(frozen=True)
class GridSettings:
    case: str = "case14"
    size: float = 0.2
    n_dfacts: int | None = None
    modes: int = 4
    kappa: float = 30.0
    runs: int = 100
    horizon: int | None = None           # default 3N (exclusion identifies at switches)
    seed: int = 0
    alpha: float = 1e-6                  # exclusion: per-step false-flag bound
    budget_ms: float = 15.0              # exclusion bank CPU per step (one stream) that q must fit
    q: int | None = None                 # None: the largest that fits the budget
    bdd_alpha: float = 0.05
    workers: int = 2
    patterns: str = "random"             # sign patterns of the modes (mtd.grid.sign_patterns)


def bank_cost_ms(model: Model, units: list[tuple[int, ...]], q: int, steps: int = 4) -> float:
    bank = ExclusionBank(model, ExclusionConfig(q=q), candidates=unit_candidates(units, q), batch=1)
    y = model.C[0] @ model.x0
    t0 = time.perf_counter()
    for k in range(steps):
        bank.step(0, 0 if k else None, y[None])
    return 1e3 * (time.perf_counter() - t0) / steps


def choose_q(model: Model, units: list[tuple[int, ...]], budget_ms: float, q_max: int = 4) -> tuple[int, dict[int, float]]:
    costs: dict[int, float] = {}
    q = 0
    for cand in range(1, q_max + 1):
        from math import comb
        n_c = sum(comb(len(units), r) for r in range(cand + 1))
        # extrapolate from the last measured cost before building a bank far over budget
        if costs and costs[cand - 1] * n_c / sum(comb(len(units), r) for r in range(cand)) > 4 * budget_ms:
            break
        costs[cand] = bank_cost_ms(model, units, cand)
        if costs[cand] > budget_ms:
            break
        q = cand
    return q, costs


def choose_target(model: Model, meta: dict[str, Any], units: list[tuple[int, ...]]) -> dict[str, Any]:
    rows = attack_table(model, units, np.asarray(meta["grid_H_nominal"], float), list(range(model.n_modes)))
    ok = [r for r in rows if min(r["exposure"]) > 1e-6]
    if not ok:
        raise ValueError("no single-state attack is exposed in every mode: nothing to target")
    best = min(ok, key=lambda r: (max(len(D) for D in r["exposed_units"]), len(r["units"]), r["state"]))
    return best


class Identifiable:
    """What the data of a run can name at most, epoch by epoch (:func:`mtd.fdi.exact_explanations`): the
    units every exact explanation of at most q units contains, given the (true mode, injection) of every
    epoch so far. Cached by that set, which is all the answer depends on."""

    def __init__(self, model: Model, units: list[tuple[int, ...]], q: int) -> None:
        self.model, self.units, self.q = model, units, q
        self._cache: dict[frozenset[tuple[int, bytes]], list[int]] = {}

    def __call__(self, seen: list[tuple[int, np.ndarray]]) -> list[int]:
        key = frozenset((int(j), np.round(a, 12).tobytes()) for j, a in seen)
        if key not in self._cache:
            self._cache[key] = identifiable_units(exact_explanations(self.model, self.units, seen, self.q))
        return self._cache[key]

    def per_epoch(self, modes: np.ndarray, d: np.ndarray, N: int) -> list[list[int]]:
        """Identifiable units at the end of each epoch (cumulative over the epochs so far)."""
        seen, out = [], []
        for e in range(0, len(modes), N):
            seen.append((int(modes[e]), d[e]))
            out.append(self(seen))
        return out


def _first(mask: np.ndarray) -> int | None:
    hit = np.flatnonzero(mask)
    return int(hit[0]) if hit.size else None


def _all_named(flag_unit: dict[int, int], want: list[int], by: int) -> int | None:
    """The step by which every unit in ``want`` was flagged, or None if one was not flagged by step ``by``."""
    if not want or any(u not in flag_unit or flag_unit[u] > by for u in want):
        return None
    return max(flag_unit[u] for u in want)


def _one_run(args: tuple[Any, ...]) -> dict[str, Any]:
    models, st, run, target, q, units, T = args
    static, switching = models
    sched = Schedule(run_secret(st.seed, run), switching.n_modes, switching.epoch_length)
    modes = sched.modes(T)
    plant_seed = int(np.random.SeedSequence([st.seed, run]).generate_state(1)[0])
    K_sens = tuple(s for u in target["units"] for s in units[u])
    out: dict[str, Any] = {"run": run, "streams": {}}
    cand = unit_candidates(units, q)
    unit_of = np.empty(switching.m, dtype=int)
    for u, ss in enumerate(units):
        unit_of[list(ss)] = u
    can_name = {"static": Identifiable(static, units, q), "switching": Identifiable(switching, units, q)}
    for label, model, mseq, streams in (
            ("static", static, np.zeros(T, dtype=int), [("normal", None), ("fdi", 0)]),
            ("switching", switching, modes, [("normal", None), ("fdi_nominal", "nominal"), ("fdi_guess", "guess")])):
        recs = []
        for _name, belief in streams:
            attack = None
            if belief is not None:
                b = target["H_nominal"] if belief == "nominal" else belief
                attack = AttackSpec("fdi", K_sens, st.kappa, 0, b)
            recs.append(simulate(model, mseq, seed=plant_seed, attack=attack, feedback=False))
        bank = ExclusionBank(model, ExclusionConfig(q=q, alpha=st.alpha), candidates=cand, batch=len(recs))
        ident = np.full((len(recs), model.m), -1)
        empty_rej = np.full(len(recs), -1)
        t_bank = 0.0
        bdd = np.zeros((len(recs), T), dtype=bool)
        gamma = chi2_isf(st.bdd_alpha, model.m - model.n)
        Rinv = np.linalg.inv(model.R)
        for k in range(T):
            y = np.stack([recorded(r.y)[k] for r in recs])
            t0 = time.perf_counter()
            acc, new = bank.step(int(mseq[k]), int(mseq[k - 1]) if k else None, y)
            t_bank += time.perf_counter() - t0
            ident[new] = k
            empty_rej[(empty_rej < 0) & ~acc[:, 0]] = k
            # single-snapshot WLS: x = (H^T R^-1 H)^-1 H^T R^-1 y ; J = r^T R^-1 r
            H = model.C[int(mseq[k])]
            G = np.linalg.solve(H.T @ Rinv @ H, H.T @ Rinv)
            r = y - (H @ (G @ y.T)).T
            bdd[:, k] = np.einsum("bi,ij,bj->b", r, Rinv, r) > gamma
        for i, (name, belief) in enumerate(streams):
            rec = recs[i]
            attacked = set(K_sens) if belief is not None else set()
            honest = [s for s in range(model.m) if s not in attacked]
            id_units = sorted({int(unit_of[s]) for s in np.flatnonzero(ident[i] >= 0)})
            att_units = [u for u in id_units if u in target["units"]]
            D = target["exposed_units"][int(mseq[0])] if label == "switching" else []
            t_att = [int(ident[i][list(units[u])].max()) for u in att_units]
            t_D = [int(ident[i][list(units[u])].max()) if u in att_units else None for u in D]
            epoch = model.epoch_length
            # What any test can name, epoch by epoch, and when each of those units was flagged.
            ident_ep = can_name[label].per_epoch(mseq, recorded(rec.d), epoch) if attacked else []
            flag_unit = {u: int(ident[i][list(units[u])].max()) for u in id_units}

            det_paper = rec.first_alarm()
            det_ex = None if empty_rej[i] < 0 else int(empty_rej[i])
            out["streams"][f"{label}/{name}"] = {
                "detect_paper": det_paper, "detect_exclusion": det_ex,
                "detect_any_first_epoch": bool((det_paper is not None and det_paper < epoch)
                                               or (det_ex is not None and det_ex < epoch)),
                "identify_first_unit": min(t_att) if t_att else None,
                "identify_exposed": (max(t for t in t_D if t is not None) if D and all(t is not None for t in t_D)
                                     else None),
                "identified_units": id_units,
                "identifiable_per_epoch": ident_ep,
                # every unit identifiable within epoch 1 flagged within epoch 1; everything identifiable by
                # the end flagged by the end (None: not, or nothing identifiable)
                "identify_identifiable_epoch1": _all_named(flag_unit, ident_ep[0], epoch - 1) if ident_ep else None,
                "identify_identifiable_end": _all_named(flag_unit, ident_ep[-1], T - 1) if ident_ep else None,
                # the step each unit became identifiable (start of the epoch that broke its tie) -> flagged
                "identifiable_lag": {str(u): [next(e for e, I in enumerate(ident_ep) if u in I) * epoch,
                                              flag_unit.get(u)] for u in (ident_ep[-1] if ident_ep else [])},
                "named_not_identifiable": [u for u in id_units if ident_ep and u not in ident_ep[-1]],
                "honest_flags_exclusion": [s for s in honest if ident[i][s] >= 0],
                "honest_quarantined_paper": [s for s in rec.honest_quarantined() if s in honest],
                "attacked_quarantined_paper": sorted({int(unit_of[s]) for s in np.flatnonzero(rec.quarantined[-1])}
                                                     & set(target["units"])) if attacked else [],
                "bdd_rate_first_epoch": float(bdd[i, :epoch].mean()),
                "err_kf_deg": float(np.degrees(np.sqrt(np.mean(np.sum(rec.err_kf ** 2, axis=1))))),
                "err_fused_deg": float(np.degrees(np.sqrt(np.mean(np.sum(rec.err_fused ** 2, axis=1))))),
            }
        out[f"bank_ms_{label}"] = 1e3 * t_bank / T
    return out


def prepare(st: GridSettings, case: GridCase | None = None) -> dict[str, Any]:
    case = case if case is not None else load_case(st.case)
    static, _ = build(st.case, modes=0, case=case)
    switching, meta = build(st.case, size=st.size, modes=st.modes, n_dfacts=st.n_dfacts, case=case, seed=st.seed,
                            patterns=st.patterns)
    units = units_of(meta, switching.m)
    target = choose_target(switching, meta, units)
    target["H_nominal"] = np.asarray(meta["grid_H_nominal"], float)
    if st.q is None:
        q, costs = choose_q(switching, units, st.budget_ms)
    else:
        q, costs = st.q, {st.q: bank_cost_ms(switching, units, st.q)}
    return {"static": static, "switching": switching, "meta": meta, "units": units, "target": target, "q": q,
            "q_costs_ms": costs}


def run_grid(st: GridSettings, progress: Callable[[int, int, float], None] | None = None,
             prepared: dict[str, Any] | None = None) -> dict[str, Any]:
    p = prepared or prepare(st)
    static, switching, units, target, q = p["static"], p["switching"], p["units"], p["target"], p["q"]
    T = st.horizon or 3 * switching.epoch_length
    jobs = [((static, switching), st, r, target, q, units, T) for r in range(st.runs)]
    t0 = time.perf_counter()
    results = sorted(run_jobs(_one_run, jobs, st.workers, progress), key=lambda r: r["run"])
    elapsed = time.perf_counter() - t0
    meta = p["meta"]
    N = switching.epoch_length
    summary: dict[str, Any] = {
        "settings": {**{k: v for k, v in st.__dict__.items()}, "horizon": T, "epoch_length": N,
                     "n": switching.n, "m": switching.m, "units": len(units),
                     "dfacts": [str(x) for x in meta["grid_branch_names"][meta["grid_dfacts"]]],
                     "q": q, "q_costs_ms": p["q_costs_ms"],
                     "candidates": len(unit_candidates(units, q))},
        "target": {"state": target["state"], "bus": str(meta["grid_bus_names"][meta["grid_state_buses"][target["state"]]]),
                   "units": [str(meta["units"][u]) for u in target["units"]],
                   "exposed_units_per_mode": [[str(meta["units"][u]) for u in D] for D in target["exposed_units"]],
                   "exposure_per_mode": target["exposure"],
                   # at this run's q, one epoch in mode j (a = H' e_i; the policy's scale does not matter)
                   "identifiable_units_per_mode": [
                       [str(meta["units"][u]) for u in Identifiable(switching, units, q)(
                           [(j, target["H_nominal"][:, target["state"]])])] for j in range(switching.n_modes)]},
        "streams": {}, "elapsed_s": elapsed,
        "cost_ms_per_step": {"exclusion_bank_static_per_step": float(np.median([r["bank_ms_static"] for r in results])),
                             "exclusion_bank_switching_per_step_3_streams":
                                 float(np.median([r["bank_ms_switching"] for r in results]))},
    }
    for name in results[0]["streams"]:
        rs = [r["streams"][name] for r in results]
        n = len(rs)
        summary["streams"][name] = {
            "runs": n,
            "detected_first_epoch": sum(x["detect_any_first_epoch"] for x in rs) / n,
            "detect_paper": _pctl([x["detect_paper"] for x in rs], T),
            "detect_exclusion": _pctl([x["detect_exclusion"] for x in rs], T),
            "identify_first_unit": _pctl([x["identify_first_unit"] for x in rs], T),
            "identify_exposed_units": _pctl([x["identify_exposed"] for x in rs], T),
            "runs_with_identifiable_unit_epoch1": sum(1 for x in rs if x["identifiable_per_epoch"]
                                                      and x["identifiable_per_epoch"][0]),
            "runs_all_identifiable_named_epoch1": sum(1 for x in rs if x["identify_identifiable_epoch1"] is not None),
            "identify_identifiable_epoch1": _pctl([x["identify_identifiable_epoch1"] for x in rs], T),
            "runs_identifiable_grew": sum(1 for x in rs if x["identifiable_per_epoch"]
                                          and len(x["identifiable_per_epoch"][-1]) > len(x["identifiable_per_epoch"][0])),
            "runs_all_identifiable_named_end": sum(1 for x in rs if x["identify_identifiable_end"] is not None),
            "identify_identifiable_end": _pctl([x["identify_identifiable_end"] for x in rs], T),
            "runs_named_beyond_identifiable": sum(1 for x in rs if x["named_not_identifiable"]),
            "runs_with_honest_flag_exclusion": sum(1 for x in rs if x["honest_flags_exclusion"]),
            "runs_with_honest_quarantine_paper": sum(1 for x in rs if x["honest_quarantined_paper"]),
            "runs_paper_quarantined_an_attacked_unit": sum(1 for x in rs if x["attacked_quarantined_paper"]),
            "bdd_snapshot_rate_first_epoch": float(np.mean([x["bdd_rate_first_epoch"] for x in rs])),
            "err_kf_deg_rms": float(np.mean([x["err_kf_deg"] for x in rs])),
            "err_fused_deg_rms": float(np.mean([x["err_fused_deg"] for x in rs])),
        }
    summary["_per_run"] = results
    return summary


def sweep_settings(base: GridSettings, sizes: Sequence[int], n_dfacts: Sequence[int]) -> list[GridSettings]:
    out = [replace(base, size=s) for s in sizes]
    out += [replace(base, n_dfacts=k) for k in n_dfacts]
    return out


def grid_figure(summaries: list[dict[str, Any]], path: str | Path, key: str) -> None:
    """Detection in the first epoch vs ``key`` (size or n_dfacts), with and without switching."""
    from .plots import _plt

    plt = _plt()
    fig, ax = plt.subplots(figsize=(5, 3.4))
    xs = [s["settings"][key] if s["settings"][key] is not None else len(s["settings"]["dfacts"]) for s in summaries]
    for stream, style in (("switching/fdi_nominal", "o-"), ("switching/fdi_guess", "s-"), ("static/fdi", "x--"),
                          ("switching/normal", ".:")):
        ax.plot(xs, [s["streams"][stream]["detected_first_epoch"] for s in summaries], style, label=stream)
    ax.set_xlabel({"size": "reactance perturbation size", "n_dfacts": "D-FACTS lines"}[key])
    ax.set_ylabel("detected within the first epoch")
    ax.set_ylim(-0.02, 1.02)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
