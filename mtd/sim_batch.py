"""Several attacks on one mode sequence and one plant seed, in lockstep: the scenarios of one Monte
Carlo run, with the same numbers as :func:`mtd.sim.simulate` run once per scenario.

What the scenarios share is computed once per step:

* the plant noise (same seed: the same draws in the same order; only the states differ, by the input);
* everything that depends only on the modes (never on data): the local filters' covariances and gains,
  the cross-covariance ledger, the GLS gain of each fused sensor set in use, and the centralized
  filter's covariance and gain for scenarios that have fused the same sets so far (they share the
  covariance object, as :class:`mtd.exclusion.CovarianceShare` does for the exclusion bank);

and the data-dependent part runs once for all scenarios, vectorised across them. The arithmetic is
the per-scenario path's: the same functions for the shared part (``local_gain``, the ledger,
``gls_gain``, ``central_gain``), and every matrix-vector product as a stacked
``np.matmul(M, x[..., None])``, which numpy evaluates per scenario with the kernel of ``M @ x``
(gemv; inner products likewise with ddot), detectors and quarantine elementwise over a (scenario x
sensor) row. So the recordings equal the per-scenario ones except where BLAS rounds differently for
operands at other memory addresses (the per-scenario path is not reproducible to the last bit
either), a difference float64 then carries through filters fed readings of up to 1e8 noise standard
deviations (a quarantined sensor under a guessing attack); tests/unit/test_sim_batch.py holds every
recorded number to 1e-9 (z on the scale of its reading) and every decision to equality.

Measured (bench/experiments.py, docs/bench.md): 2.5-4 x less time than the per-scenario path for the
three scenarios of ``mtd experiment paper``, more for the six of ``identify``.

Scope: the defender without identification by exclusion (``DefenderConfig.exclusion`` None, hence no
resilient estimate), every sensor delivering every step, as in :func:`mtd.sim.simulate`. Other
configurations fall back to :func:`mtd.sim.simulate` per scenario.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from typing import Any

import numpy as np

from .attacks import Attacker, make_policy
from .control import lqr_gains
from .defender import DefenderConfig
from .detect import CentralDetector, SensorDetectors
from .filters import (CentralGain, CrossCovarianceLedger, ReducedModel, central_gain, local_gain, reduce_all,
                      with_input)
from .fusion import GlsGain, Quarantine, QuarantineEvent, gls_gain, lost_subspace
from .linalg import solve_lower
from .model import Model
from .plant import _sqrt_psd
from .resilient import UNIT_ROUNDOFF, DefenderEvent, PrecisionGate
from .sim import AttackSpec, Recording, error_form, simulate



def _local_filters(reduced: list[ReducedModel], P_local: list[np.ndarray | None], eyes: list[np.ndarray],
                   slices: list[slice], mode: int, prev: int | None, a: int, Zeta: np.ndarray,
                   U: np.ndarray | None, Y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One step of every sensor's reduced filter for all S scenarios at once: the new stacked
    posteriors (S, ledger size) and normalised innovations (S, m); ``P_local`` is updated in place.

    The gains are shared (data independent; the same function as ReducedFilter.gain: the ledger's
    diagonal blocks equal them only to rounding, which a filter fed readings of 1e7 sigma (the
    oracle's) turns into visible differences).
    """
    S, m = Y.shape
    Z = np.empty((S, m))
    Zeta_new = np.empty_like(Zeta)
    for s, rm in enumerate(reduced):
        g = local_gain(rm, P_local[s], mode, prev, eyes[s])
        sl = slices[s]
        if P_local[s] is None:
            Zp = np.repeat(rm.zeta0[None], S, axis=0)
        else:
            # zeta^- = A_{k-1,s} zeta + B_{k-1,s} u_{k-1}
            Zp = _mv(rm.A[a], Zeta[:, sl])
            if U is not None and rm.B is not None:
                Zp = Zp + _mv(rm.B[a], U)
        # r = y - c zeta^- ; zeta = zeta^- + K r ; z = r / sqrt(S)
        r = Y[:, s] - _dot(Zp, g.c)
        Zeta_new[:, sl] = Zp + g.K * r[:, None]
        Z[:, s] = r / np.sqrt(g.S)
        P_local[s] = g.P
    return Zeta_new, Z


def _column(arr: np.ndarray, i: int) -> np.ndarray:
    """Scenario ``i``'s slice of a (T, S, ...) record."""
    return np.ascontiguousarray(arr[:, i])


def _mv(M: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Row i is ``M @ X[i]`` (numpy runs a stacked matmul on a column per row: gemv, as ``M @ x``)."""
    result: np.ndarray = np.matmul(M, X[..., None])[..., 0]
    return result


def _dot(X: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Entry i is ``c @ X[i]`` (ddot per row, as ``c @ x``)."""
    result: np.ndarray = np.matmul(X[:, None, :], c[:, None])[:, 0, 0]
    return result


def simulate_batch(model: Model, modes: np.ndarray, *, seed: int, attacks: Sequence[AttackSpec | None],
                   config: DefenderConfig | None = None, feedback: bool = True,
                   reduced: list[ReducedModel] | None = None,
                   feedback_gains: np.ndarray | None = None) -> list[Recording]:
    """``[simulate(model, modes, seed=seed, attack=a, config=config, feedback=feedback) for a in attacks]``,
    in one lockstep pass.

    ``reduced`` (from :func:`mtd.filters.reduce_all`) and ``feedback_gains`` (from
    :func:`mtd.control.lqr_gains`) may be passed to save recomputing them for every run of a model.
    """
    cfg = config or DefenderConfig()
    if feedback != cfg.feedback:
        cfg = replace(cfg, feedback=feedback)
    if cfg.exclusion is not None:
        return [simulate(model, modes, seed=seed, attack=a, config=cfg, feedback=feedback, reduced=reduced)
                for a in attacks]
    return _Batch(model, np.asarray(modes), seed, list(attacks), cfg, reduced, feedback_gains).run()


class _Batch:
    def __init__(self, model: Model, modes: np.ndarray, seed: int, attacks: list[AttackSpec | None],
                 cfg: DefenderConfig, reduced: list[ReducedModel] | None, gains: np.ndarray | None):
        if cfg.feedback and model.B is None:
            model, gains = error_form(model)
        elif cfg.feedback and gains is None:
            gains = lqr_gains(model)
        self.model, self.modes, self.cfg = model, modes, cfg
        self.L = gains if cfg.feedback else None
        self._absC = np.abs(model.C)
        self.reduced = with_input(reduced, model) if reduced is not None else reduce_all(model)
        seq = np.random.SeedSequence(seed)
        plant_ss, attack_ss = seq.spawn(2)
        # The plant (mtd.plant.Plant), once for all scenarios: x_0 ~ N(x0, P0), then v_k and w_k per step.
        self.rng = np.random.default_rng(plant_ss)
        self.sq_Q, self.sq_R = _sqrt_psd(model.Q), _sqrt_psd(model.R)
        self.x_init = model.x0 + _sqrt_psd(model.P0) @ self.rng.standard_normal(model.n)
        T = len(modes)
        self.attackers: list[Attacker | None] = []
        self.attacked: list[tuple[int, ...]] = []
        for a in attacks:
            if a is None:
                self.attackers.append(None)
                self.attacked.append(())
                continue
            policy = make_policy(a.policy, model, tuple(a.sensors), kappa=a.kappa, start=a.start,
                                 rng=np.random.default_rng(attack_ss),
                                 leaked_schedule=lambda e: int(modes[min(e * model.epoch_length, T - 1)]),
                                 feedback_gains=self.L, threshold=a.threshold, input_model=a.input_model,
                                 belief=a.belief)
            self.attackers.append(Attacker(policy))
            self.attacked.append(tuple(a.sensors))

    def _tamper(self, k: int, Y: np.ndarray, d: np.ndarray, bmode: np.ndarray, bprob: np.ndarray) -> None:
        """Each scenario's attack on its readings ``Y`` (S, m) in place; the injected ``d`` and the
        attacker's belief of the mode, if it has one, into the step's records."""
        for i, att in enumerate(self.attackers):
            if att is None:
                continue
            K = list(self.attacked[i])
            true_y = Y[i].copy()
            Y[i, K] = att.tamper(k, Y[i, K])
            d[i] = Y[i] - true_y
            believed = getattr(att.policy, "believed", {}).get(k)
            if believed is not None:
                bmode[i], bprob[i] = believed

    def run(self) -> list[Recording]:
        model, modes, cfg, reduced = self.model, self.modes, self.cfg, self.reduced
        S, T, n, m, p = len(self.attackers), len(modes), model.n, model.m, model.p
        ledger = CrossCovarianceLedger(model, reduced)
        slices = self.slices = ledger.slices
        eyes = [np.eye(rm.dim) for rm in reduced]
        P_local: list[np.ndarray | None] = [None] * m      # local filters' covariances (shared)
        detectors = SensorDetectors(S * m, cfg.window, cfg.alpha)
        quarantine = Quarantine(S * m, strikes=cfg.strikes, readmit_after=cfg.readmit_after)
        central_detectors = [CentralDetector(cfg.central_window, cfg.central_alpha) for _ in range(S)]
        noise_sd = np.sqrt(np.diag(model.R))
        layouts: dict[tuple[int, ...], tuple[Any, ...]] = {}

        # Per-step records, (T, S, ...), split into one Recording per scenario at the end.
        r_x, r_xf, r_xk = (np.zeros((T, S, n)) for _ in range(3))
        r_trf, r_trk = np.zeros((T, S)), np.zeros((T, S))
        r_z, r_stats, r_thr, r_y, r_d = (np.zeros((T, S, m)) for _ in range(5))
        r_alarms, r_q = np.zeros((T, S, m), bool), np.zeros((T, S, m), bool)
        r_cstat, r_cthr = np.zeros((T, S)), np.zeros((T, S))
        r_calarm, r_deg, r_lost = (np.zeros((T, S), bool) for _ in range(3))
        r_u = np.zeros((T, S, max(p, 0)))
        r_bmode, r_bprob = np.full((T, S), -1), np.full((T, S), np.nan)
        events: list[list[Any]] = [[] for _ in range(S)]
        notices: list[list[Any]] = [[] for _ in range(S)]

        X = np.repeat(self.x_init[None], S, axis=0)        # plant states
        Zeta = np.zeros((S, ledger.size))                  # local posteriors, stacked as the ledger's rows
        XF: np.ndarray | None = None                       # last fused (= published) estimates
        XK = np.zeros((S, n))                              # centralized filter's estimates
        U: np.ndarray | None = None                        # inputs of the last step
        P_central: list[np.ndarray | None] = [None] * S
        lost_prev = np.zeros(S, bool)
        gate = PrecisionGate((S, m), cfg.window, cfg.window)   # no exclusion: the taint horizon is the window

        for k in range(T):
            mode = int(modes[k])
            prev = int(modes[k - 1]) if k else None
            a = prev if prev is not None else mode
            # y_k = C_k x_k + v_k (the plant's draw of v_k, shared), then the attacks
            v = self.sq_R @ self.rng.standard_normal(m)
            Y = _mv(model.C[mode], X) + v
            r_x[k] = X
            self._tamper(k, Y, r_d[k], r_bmode[k], r_bprob[k])
            r_y[k] = Y

            # Local filters, all scenarios at once
            Zeta, Z = _local_filters(reduced, P_local, eyes, slices, mode, prev, a, Zeta, U, Y)
            # Ledger (data independent, every sensor updated)
            P_led = ledger.step(mode, prev, np.ones(m, bool))

            # Defender (mtd.defender.Defender.step without exclusion): prediction of the last fused estimate
            pred = None
            if XF is not None:
                pred = _mv(model.A[a], XF)
                if U is not None and model.B is not None:
                    pred = pred + _mv(model.B[a], U)
            active_before = ~quarantine.quarantined.reshape(S, m)
            lost, margins = self._precision(k, mode, Y, pred, active_before, noise_sd, lost_prev, notices)
            lost_prev = lost
            alarms, stats, thr = detectors.update((Z if np.isfinite(Z).all() else np.nan_to_num(Z)).ravel())
            obeyed, _ = gate.obey(k, lost, margins, alarms, stats, thr)   # Defender.step's precision rule
            for ev in quarantine.update(k, obeyed, stats, thr):
                events[ev.sensor // m].append(QuarantineEvent(ev.step, ev.sensor % m, ev.action, ev.reason,
                                                              ev.statistic, ev.threshold, ev.evidence))
            qmask = quarantine.quarantined.reshape(S, m).copy()
            XF_new = np.empty((S, n))
            groups: dict[tuple[int, ...], list[int]] = {}
            for i in range(S):
                groups.setdefault(tuple(int(s) for s in np.flatnonzero(~qmask[i])), []).append(i)
            central_groups: dict[tuple[Any, ...], tuple[CentralGain, list[int]]] = {}
            for used, rows in groups.items():
                fg = self._fusion_gain(P_led, used, layouts)
                idx = layouts[used][0]
                if not fg.G.shape[1]:
                    XF_new[rows] = 0.0 if pred is None else pred[rows]
                else:
                    # x_hat = G zeta_hat (+ H x_pred along the lost subspace)
                    x = _mv(fg.G, Zeta[rows][:, idx])
                    if fg.H is not None and pred is not None:
                        x = x + _mv(fg.H, pred[rows])
                    XF_new[rows] = x
                r_trf[k, rows] = np.trace(fg.P)
                r_deg[k, rows] = fg.degraded
                for i in rows:
                    key = (id(P_central[i]), used)
                    if key not in central_groups:
                        central_groups[key] = (central_gain(model, P_central[i], mode, prev,
                                                            np.array(used, dtype=int)), [])
                    central_groups[key][1].append(i)
            Yc = Y if np.isfinite(Y).all() else np.nan_to_num(Y)
            for cg, rows in central_groups.values():
                self._central(cg, rows, Yc, XK, U, P_central, central_detectors, r_cstat, r_cthr, r_calarm, k)
                r_trk[k, rows] = np.trace(cg.P)
            XF = XF_new
            r_xf[k], r_xk[k], r_z[k] = XF, XK, Z
            r_stats[k], r_thr[k], r_alarms[k] = stats.reshape(S, m), thr.reshape(S, m), alarms.reshape(S, m)
            r_q[k], r_lost[k] = qmask, lost
            # u_k = -L(mode_k) x_hat_k on the published (= fused) estimate
            U = _mv(-self.L[mode], XF) if self.L is not None else None
            # x_{k+1} = A_k x_k + w_k + B_k u_k
            w = self.sq_Q @ self.rng.standard_normal(n)
            X = _mv(model.A[mode], X) + w
            if U is not None and model.B is not None:
                X = X + _mv(model.B[mode], U)
            if U is not None:
                r_u[k] = U

        recs = []
        for i in range(S):
            recs.append(Recording(
                modes=np.asarray(modes), x=_column(r_x, i), x_fused=_column(r_xf, i), x_kf=_column(r_xk, i), tr_fused=_column(r_trf, i),
                tr_kf=_column(r_trk, i), z=_column(r_z, i), stats=_column(r_stats, i), thresholds=_column(r_thr, i), alarms=_column(r_alarms, i),
                central_stat=_column(r_cstat, i), central_threshold=_column(r_cthr, i), central_alarm=_column(r_calarm, i),
                quarantined=_column(r_q, i), degraded=_column(r_deg, i), events=events[i], attacked=self.attacked[i],
                y=_column(r_y, i), d=_column(r_d, i), u=_column(r_u, i), believed_mode=_column(r_bmode, i), believed_prob=_column(r_bprob, i),
                x_resilient=_column(r_xf, i), resilient=np.zeros(T, bool), resilient_radius=np.full(T, np.nan),
                safe=np.zeros(T, bool), precision_lost=_column(r_lost, i), notices=notices[i]))
        return recs

    def _fusion_gain(self, P: np.ndarray, used: tuple[int, ...], layouts: dict[tuple[int, ...], tuple[Any, ...]]) -> GlsGain:
        """GLS gain of one fused set (as ``Defender._fusion_gain``; layouts cached by set)."""
        if used not in layouts:
            sl = self.slices
            idx = np.concatenate([np.arange(sl[s].start, sl[s].stop) for s in used]) if used else np.zeros(0, int)
            T_blocks = [self.reduced[s].T_o for s in used]
            layouts[used] = (idx, T_blocks, lost_subspace(T_blocks, self.model.n),
                             np.hstack(T_blocks) if used else None, idx.size == P.shape[0])
        idx, T_blocks, lost, stacked, every = layouts[used]
        if not used:
            return gls_gain([], P, n=self.model.n, used=used)
        return gls_gain(T_blocks, P if every else P[np.ix_(idx, idx)], eps_rel=self.cfg.eps_rel, used=used,
                        lost=lost, stacked=stacked)

    def _central(self, cg: CentralGain, rows: list[int], Y: np.ndarray, XK: np.ndarray, U: np.ndarray | None,
                 P_central: list[Any], detectors: list[CentralDetector], r_cstat: np.ndarray, r_cthr: np.ndarray,
                 r_calarm: np.ndarray, k: int) -> None:
        """Finish the centralized filter's step (``CentralKF.apply``) for the scenarios sharing ``cg``."""
        model = self.model
        if P_central[rows[0]] is None:
            Xp = np.repeat(model.x0[None], len(rows), axis=0)
        else:
            # x^- = A x + B u
            Xp = _mv(model.A[cg.prev_mode], XK[rows])
            if U is not None and model.B is not None:
                Xp = Xp + _mv(model.B[cg.prev_mode], U[rows])
        if cg.idx.size == 0:
            XK[rows] = Xp
            zs = [np.zeros(0)] * len(rows)
        else:
            # r = y - C x^- ; x = x^- + K r ; z = L^-1 r
            assert cg.C is not None and cg.K is not None and cg.L is not None  # a gain with sensors
            r = Y[rows][:, cg.idx] - _mv(cg.C, Xp)
            XK[rows] = Xp + _mv(cg.K, r)
            zs = list(solve_lower(cg.L, r.T).T)
        for i, z in zip(rows, zs, strict=True):
            P_central[i] = cg.P
            alarm, stat, thr = detectors[i].update(z)
            r_calarm[k, i], r_cstat[k, i], r_cthr[k, i] = bool(alarm), stat, thr

    def _precision(self, k: int, mode: int, Y: np.ndarray, pred: np.ndarray | None, active: np.ndarray,
                   noise_sd: np.ndarray, lost_prev: np.ndarray,
                   notices: list[list[Any]]) -> tuple[np.ndarray, np.ndarray]:
        """``Defender._precision`` for every scenario: max_s u (|y_s| + |C^s| |x_ref|) / sigma_s over the
        active sensors against the tolerance (see :func:`mtd.resilient.precision_margin`). Returns
        whether it is lost (S,) and each sensor's margin (S, m; 0 for a quarantined one)."""
        tol = self.cfg.precision_tol
        S = Y.shape[0]
        if tol is None:
            return np.zeros(S, bool), np.zeros(Y.shape)
        x_ref = pred if pred is not None else np.repeat(self.model.x0[None], S, axis=0)
        finite = np.isfinite(Y).all() and np.isfinite(x_ref).all()
        scale = (np.abs(Y if finite else np.nan_to_num(Y))
                 + _mv(self._absC[mode], np.abs(x_ref if finite else np.nan_to_num(x_ref))))
        ratio = np.where(active, UNIT_ROUNDOFF * scale / noise_sd, 0.0)
        margin = ratio.max(axis=1)
        any_active = active.any(axis=1)
        lost = np.where(any_active, margin > tol, lost_prev)
        for i in np.flatnonzero(lost != lost_prev):
            notices[i].append(DefenderEvent(k, "precision_lost" if lost[i] else "precision_ok",
                                            {"margin": float(margin[i]), "tolerance": tol,
                                             "max_abs_reading": float(np.nanmax(np.abs(Y[i])))}))
        return lost, ratio
