"""The defender's pipeline for one step, shared by the in-process simulation and the fusion service.

Order inside step k (DESIGN section 3): per-sensor chi-square detectors on the received residues ->
quarantine -> cross-covariance ledger (data independent) -> MVUB fusion over the active sensors that
delivered -> centralized Kalman filter on the same sensors' readings and its chi-square detector ->
feedback input u_k when enabled.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np

from .control import lqr_gains
from .detect import CentralDetector, SensorDetectors
from .exclusion import CovarianceShare, ExclusionBank, ExclusionConfig
from .filters import CentralGain, CentralKF, CrossCovarianceLedger, ReducedModel, reduce_all
from .fusion import EPS_REL, FusedEstimate, GlsGain, Quarantine, QuarantineEvent, gls_gain, lost_subspace
from .model import Model
from .resilient import (DefenderEvent, ResilientConfig, enclosing_ball, lasso_decoder, median_decoder,
                        precision_margins, PrecisionGate, finite_or_zero, safe_input)


@dataclass(frozen=True)
class DefenderConfig:
    """Detector and quarantine settings (paper defaults). Thresholds are false-alarm probabilities."""

    window: int = 5
    alpha: float = 6.9e-8
    central_window: int = 3
    central_alpha: float = 4.2e-4
    strikes: int = 1
    readmit_after: int | None = None
    eps_rel: float = EPS_REL
    feedback: bool = False
    #: identification by exclusion beside the per-sensor detectors (None: off)
    exclusion: ExclusionConfig | None = None
    #: resilient estimate and safe control between alarm and identification (needs ``exclusion``;
    #: None: the MVUB fusion is published and used for feedback throughout, as before)
    resilient: ResilientConfig | None = field(default_factory=ResilientConfig)
    #: no decision is taken while float64 rounding of an innovation exceeds this many noise standard
    #: deviations (see :func:`mtd.resilient.precision_margin`); None: never checked
    precision_tol: float | None = 1e-7

    def __post_init__(self) -> None:
        for name in ("alpha", "central_alpha"):
            a = getattr(self, name)
            if not 0.0 < a < 1.0:
                raise ValueError(f"{name} must be a false-alarm probability in (0, 1), found {a}")
        if self.window < 1 or self.central_window < 1:
            raise ValueError("detector windows must be >= 1")
        if self.precision_tol is not None and not 0.0 < self.precision_tol < 1.0:
            raise ValueError(f"precision_tol must be in (0, 1) or None, found {self.precision_tol}")


@dataclass
class StepResult:
    k: int
    x_fused: np.ndarray
    P_fused: np.ndarray
    x_kf: np.ndarray
    P_kf: np.ndarray
    z: np.ndarray                 # (m,) residues received (NaN where missing)
    stats: np.ndarray             # (m,) per-sensor chi-square statistics
    thresholds: np.ndarray        # (m,)
    alarms: np.ndarray            # (m,) bool
    central_stat: float
    central_threshold: float
    central_alarm: bool
    used: tuple[int, ...]
    quarantined: tuple[int, ...]
    degraded: bool
    events: list[QuarantineEvent] = field(default_factory=list)
    u: np.ndarray | None = None
    #: the estimate to publish: the resilient one while ``resilient``, else ``x_fused``
    x_resilient: np.ndarray | None = None
    #: True from the step the current explanation is rejected until it is accepted again for a while
    resilient: bool = False
    #: where ``x_resilient`` comes from: "fusion", "centre", "likely", "lasso", "median", "prediction"
    resilient_source: str = "fusion"
    #: rho = max over the accepted explanations of ||x_resilient - x_hat_c|| (NaN when not resilient)
    resilient_radius: float = float("nan")
    #: accepted explanations that contain the quarantined set (up to 16) and how many there are
    accepted: tuple[tuple[int, ...], ...] = ()
    n_accepted: int = 0
    #: the safe control policy acting at this step (None: nominal feedback)
    safe: str | None = None
    #: rounding of an innovation in noise standard deviations; True: no decision at this step
    precision_margin: float = 0.0
    precision_lost: bool = False
    #: audited mode changes (resilient on/off, safe on/off, precision lost/ok)
    notices: list[DefenderEvent] = field(default_factory=list)


@dataclass(frozen=True, eq=False)
class _Plan:
    """The data-independent part of one defender step (see :meth:`Defender.prepare`)."""

    modes: tuple[int, int | None]      # (mode_k, mode_{k-1})
    updated: np.ndarray                # update mask the ledger step assumed
    ledger_base: np.ndarray | None     # ledger posterior of k-1 it started from (identity)
    P: np.ndarray                      # ledger posterior of k
    gains: np.ndarray                  # stacked local gains of k
    used: tuple[int, ...]              # fused sensor set the gains are for
    fusion: GlsGain
    central: CentralGain


class Defender:
    """Fusion-side state: ledger, detectors, quarantine, centralized baseline, feedback."""

    def __init__(self, model: Model, config: DefenderConfig = DefenderConfig(),
                 reduced: list[ReducedModel] | None = None, share: CovarianceShare | None = None,
                 candidates: list[tuple[int, ...]] | None = None):
        self.model = model
        self.config = config
        self.reduced = reduced if reduced is not None else reduce_all(model)
        self.ledger = CrossCovarianceLedger(model, self.reduced)
        self.detectors = SensorDetectors(model.m, config.window, config.alpha)
        self.central = CentralKF(model)
        self.central_detector = CentralDetector(config.central_window, config.central_alpha)
        self.quarantine = Quarantine(model.m, strikes=config.strikes, readmit_after=config.readmit_after)
        self.L = lqr_gains(model) if config.feedback else None
        # candidates: the exclusion bank's attacked sets (default all of <= q sensors; grid models:
        # unions of <= q trust units, mtd.grid.unit_candidates)
        self.exclusion = (ExclusionBank(model, config.exclusion, candidates=candidates, share=share)
                          if config.exclusion is not None else None)
        self._prepared: tuple[int, int | None] | None = None
        self._prepared_k: int | None = None          # the step the preparation was for
        self._bank_restarted: str | None = None   # why the exclusion bank restarted, for the next notice
        self._central_restarted = False            # the centralized baseline restarted, for the next notice
        self._gain_trouble: str | None = None      # why the fusion gain needed a larger eps, for the next notice
        self._next: _Plan | None = None
        self._layout_cache: dict[tuple[int, ...], tuple[Any, ...]] = {}
        self.last: StepResult | None = None
        # Resilient estimate / safe control / precision state (issue 10)
        self.resilient_config = config.resilient if self.exclusion is not None else None
        self._cand_index = ({c: i for i, c in enumerate(self.exclusion.candidates)}
                            if self.exclusion is not None else {})
        self._accepted: np.ndarray | None = None       # (N,) accepted at the last complete bank step
        self._accepted_fresh = False                    # ... and that step is this one
        self._res_active = False
        self._res_clean = 0
        self._res_alive = np.zeros(len(self._cand_index), dtype=bool)
        self._safe_active = False
        self._precision_lost = False
        # Steps a statistic remembers: the longest window of any test that decides (per-sensor chi-square,
        # the exclusion bank's windows, its GLR, and an epoch for tests that look back to the epoch start).
        horizons = [config.window]
        if config.exclusion is not None:
            horizons += [*config.exclusion.windows, config.exclusion.glr_window, model.epoch_length]
        self._taint_horizon = max(horizons)
        #: the steps whose magnitudes float64 could not resolve against the noise, and what it allows
        self._gate = PrecisionGate((model.m,), self._taint_horizon, config.window)
        self._noise_sd = np.sqrt(np.diag(model.R))
        self._abs_C = np.abs(model.C)                  # |C(j)| of every mode, for the precision margins
        self._nan_m = np.full(model.m, np.nan)
        # the update mask of a step where every sensor updated (read-only: plans compare it by identity)
        self._all_updated = np.ones(model.m, dtype=bool)
        self._all_updated.flags.writeable = False

    def _layout(self, used: tuple[int, ...]) -> tuple[np.ndarray, list[np.ndarray], np.ndarray]:
        """Ledger rows, T_o blocks and lost subspace of a fused sensor set (cached: sets change rarely)."""
        if used not in self._layout_cache:
            sl = self.ledger.slices
            idx = np.concatenate([np.arange(sl[s].start, sl[s].stop) for s in used]) if used else np.zeros(0, int)
            T_blocks = [self.reduced[s].T_o for s in used]
            self._layout_cache[used] = (idx, T_blocks, lost_subspace(T_blocks, self.model.n))
        return self._layout_cache[used]

    def _ledger_next(self, mode: int, prev_mode: int | None, updated: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The ledger's posterior of the next step without committing it (the ledger is left as it was)."""
        ledger = self.ledger
        saved = (ledger.P, ledger.gains)
        try:
            P = ledger.step(mode, prev_mode, updated)
            assert ledger.gains is not None  # set by step
            return P, ledger.gains
        finally:
            ledger.P, ledger.gains = saved

    def _fusion_gain(self, P: np.ndarray, used: tuple[int, ...]) -> GlsGain:
        idx, T_blocks, lost = self._layout(used)
        if not used:
            return gls_gain([], P, n=self.model.n, used=used)
        Pu = P[np.ix_(idx, idx)]
        # GLS with any positive definite weight is unbiased ("Fusion"): when the ledger's block stops
        # being positive definite in float64 (a long outage propagates it unobserved), a larger eps keeps
        # an unbiased, no longer minimum-variance estimate; past that, the prediction alone (degraded).
        # Said once per step (gain_regularised), instead of ending fusion.
        for scale in (1.0, 1e3, 1e6):
            try:
                gain = gls_gain(T_blocks, Pu, eps_rel=self.config.eps_rel * scale, used=used, lost=lost)
            except np.linalg.LinAlgError:
                continue
            if scale > 1.0:
                self._gain_trouble = f"the ledger's block is not positive definite: eps scaled by {scale:g}"
            return gain
        self._gain_trouble = "the ledger's block is not positive definite at any eps tried: prediction only"
        return gls_gain([], P, n=self.model.n, used=())

    def _plan(self, mode: int, prev_mode: int | None, updated: np.ndarray, used: tuple[int, ...]) -> _Plan:
        """The data-independent part of this step: the one :meth:`prepare` computed if it was computed
        for exactly this step (modes, update mask, fused set, and the ledger and centralized covariances
        it started from), else whatever part does not fit, computed now. Same functions either way, so
        the result does not depend on whether :meth:`prepare` ran."""
        plan, self._next = self._next, None
        fits = (plan is not None and plan.modes == (mode, prev_mode) and plan.ledger_base is self.ledger.P
                and (plan.updated is updated or np.array_equal(plan.updated, updated)))
        if not fits:
            P, gains = self._ledger_next(mode, prev_mode, updated)
            return _Plan((mode, prev_mode), updated, self.ledger.P, P, gains, used, self._fusion_gain(P, used),
                         self._central_gain(mode, prev_mode, used))
        assert plan is not None
        if plan.used == used and plan.central.base is self.central.P:
            return plan
        return _Plan(plan.modes, updated, plan.ledger_base, plan.P, plan.gains, used,
                     self._fusion_gain(plan.P, used), self._central_gain(mode, prev_mode, used))

    def step(self, k: int, mode: int, prev_mode: int | None, u_prev: np.ndarray | None,
             estimates: Mapping[int, tuple[np.ndarray, float]], readings: np.ndarray,
             updated: np.ndarray | None = None) -> StepResult:
        """One step of the defender.

        Parameters
        ----------
        estimates : {sensor: (zeta_hat, z)}
            Local estimates that arrived for step k (missing sensors are simply absent).
        readings : (m,) array
            The readings y^s_k carried by those messages (NaN where missing), for the centralized filter.
        updated : (m,) bool, optional
            Which sensors updated their filter at k (default: all).
        """
        m = self.model
        received = np.zeros(m.m, dtype=bool)
        z = self._nan_m.copy()
        for s, (_, zs) in estimates.items():
            received[s] = True
            z[s] = zs
        prediction = prediction_pub = None
        if self.last is not None:
            prev = prev_mode if prev_mode is not None else mode
            # x^-_k = A x_{k-1} + B u_{k-1}, from the fused and from the published estimate (the same
            # vector unless the resilient estimate was published: then computed once)
            Bu = m.B[prev] @ u_prev if u_prev is not None and m.B is not None else None
            prediction = m.A[prev] @ self.last.x_fused
            if Bu is not None:
                prediction = prediction + Bu
            x_pub = self.last.x_resilient
            if x_pub is None or x_pub is self.last.x_fused:
                prediction_pub = prediction
            else:
                prediction_pub = m.A[prev] @ x_pub
                if Bu is not None:
                    prediction_pub = prediction_pub + Bu
        notices: list[DefenderEvent] = []
        margin, lost, margins = self._precision(k, mode, readings, prediction, notices)
        alarms, stats, thr = self.detectors.update(finite_or_zero(z), received)
        # Past what float64 resolves against the noise the statistics say nothing: no decision on them,
        # nor on a window that still holds a sample of such a step (the taint horizon after it), except
        # a per-sensor alarm that the rounding of every sample its window may hold cannot have made
        # (mtd.resilient.robust_alarms, with the sensor's largest margin since blind began: PrecisionGate).
        obeyed, blind_arr = self._gate.obey(k, lost, margins, alarms, stats, thr)
        blind = bool(blind_arr)
        events = self.quarantine.update(k, obeyed, stats, thr, received)
        if self.exclusion is not None:
            events += self._exclusion_step(k, mode, prev_mode, u_prev, readings, received, decide=not blind)
            if self._bank_restarted is not None:
                notices.append(DefenderEvent(k, "exclusion_restart", {"why": self._bank_restarted}))
                self._bank_restarted = None
        upd = self._all_updated if updated is None else np.asarray(updated, dtype=bool)
        used = tuple(np.flatnonzero(~self.quarantine.quarantined & received).tolist())
        plan = self._plan(mode, prev_mode, upd, used)
        if self._gain_trouble is not None:
            notices.append(DefenderEvent(k, "gain_regularised", {"why": self._gain_trouble}))
            self._gain_trouble = None
        if self._central_restarted:
            notices.append(DefenderEvent(k, "central_restart", {"why": "the centralized baseline's covariance "
                                                                       "stopped being positive definite"}))
            self._central_restarted = False
        # Commit the ledger: P_{k|k} of every local filter pair (data independent).
        self.ledger.P, self.ledger.gains = plan.P, plan.gains
        # With nothing fused the gain is empty and the estimate is the prediction (0 at k = 0), degraded.
        fused = plan.fusion.apply([estimates[s][0] for s in used], prediction)
        kf = self.central.apply(plan.central, finite_or_zero(readings), u_prev)
        c_alarm, c_stat, c_thr = self.central_detector.update(kf.z)
        q = self.quarantine.quarantined
        quarantined = tuple(np.flatnonzero(q).tolist()) if np.count_nonzero(q) else ()
        res = StepResult(k, fused.x, fused.P, kf.x, kf.P, z, stats, thr, alarms, c_stat, c_thr, bool(c_alarm),
                         used, quarantined, fused.degraded, events, None, x_resilient=fused.x,
                         precision_margin=margin, precision_lost=lost, notices=notices)
        spread = None
        if self.resilient_config is not None:
            spread = self._resilient(res, fused, estimates, used, prediction_pub, lost, notices)
        if self.L is not None:
            # u_k = -L(mode_k) x_hat_k on the published (resilient while on) estimate
            res.u = -self.L[mode] @ res.x_resilient
            self._safe_control(res, mode, spread, notices)
        self.last = res
        return res

    def _precision(self, k: int, mode: int, readings: np.ndarray, prediction: np.ndarray | None,
                   notices: list[DefenderEvent]) -> tuple[float, bool, np.ndarray]:
        """Is float64 still resolving the noise at these magnitudes? Event on each change. Returns the
        largest margin of the active sensors, whether it is past the tolerance, and each sensor's margin
        (0 for a quarantined one)."""
        tol = self.config.precision_tol
        if tol is None:
            return 0.0, False, np.zeros(self.model.m)
        x_ref = prediction if prediction is not None else self.model.x0
        # Only readings that still enter a decision: a quarantined sensor's (an attacker's, growing
        # without bound) is zeroed in every candidate the rule looks at and in the per-sensor windows.
        quarantined = self.quarantine.quarantined
        if not np.count_nonzero(quarantined):     # the usual step: no selection
            margins = precision_margins(readings, self.model.C[mode], x_ref, self._noise_sd,
                                        abs_C=self._abs_C[mode])
        else:
            margins = np.zeros(self.model.m)
            active = ~quarantined
            if not active.any():
                return 0.0, self._precision_lost, margins
            margins[active] = precision_margins(np.asarray(readings, float)[active], self.model.C[mode][active],
                                                x_ref, self._noise_sd[active])
        margin = float(margins.max())
        lost = bool(margin > tol)
        if lost != self._precision_lost:
            notices.append(DefenderEvent(k, "precision_lost" if lost else "precision_ok",
                                         {"margin": margin, "tolerance": tol,
                                          "max_abs_reading": float(np.nanmax(np.abs(readings)))}))
            self._precision_lost = lost
        return margin, lost, margins

    def _resilient(self, res: StepResult, fused: FusedEstimate, estimates: Mapping[int, tuple[np.ndarray, float]],
                   used: tuple[int, ...], prediction_pub: np.ndarray | None, lost: bool,
                   notices: list[DefenderEvent]) -> np.ndarray | None:
        """Switch the resilient estimate on/off and compute it (see :mod:`mtd.resilient`).

        On when the current explanation (the quarantined set as candidate attacked set) is rejected;
        off after it has been accepted ``release`` steps in a row. Frozen while precision is lost, while
        the bank decides nothing after a restart, and on steps without a complete set of readings.
        Returns the accepted explanations' estimates minus x_resilient (for the safe policy)."""
        cfg, bank = self.resilient_config, self.exclusion
        assert cfg is not None and bank is not None  # only called with both configured
        acc = self._accepted
        qmask = self.quarantine.quarantined
        k = res.k
        if acc is None:
            # No complete bank step yet (missing readings from the start, or just restored): while on,
            # coast on the prediction of the last published estimate.
            if self._res_active:
                res.resilient, res.resilient_source = True, "prediction"
                res.x_resilient = prediction_pub if prediction_pub is not None else self.model.x0
            return None
        contains = np.all(bank.member | ~qmask[None, :], axis=1)          # K' contains the quarantined set
        A = np.flatnonzero(acc & contains)
        res.n_accepted = int(A.size)
        res.accepted = tuple(bank.candidates[c] for c in A[:16])
        fresh = self._accepted_fresh
        if fresh and not lost and bank.holdoff == 0:
            idx = self._cand_index.get(res.quarantined)
            current_ok = idx is not None and bool(acc[idx])
            if not self._res_active and not current_ok:
                self._res_active, self._res_clean = True, 0
                self._res_alive = acc.copy()
                notices.append(DefenderEvent(k, "resilient_on", {"method": cfg.method, "accepted":
                                             [list(c) for c in res.accepted], "n_accepted": res.n_accepted,
                                             "quarantined": list(res.quarantined)}))
            elif self._res_active:
                # An explanation rejected once while the estimate is on stays out until it is off: the
                # true one is rejected at some step of a T-step activation with probability <= T alpha.
                self._res_alive &= acc
                self._res_clean = self._res_clean + 1 if current_ok else 0
                if self._res_clean >= cfg.release:
                    self._res_active = False
                    notices.append(DefenderEvent(k, "resilient_off", {"accepted": [list(c) for c in res.accepted],
                                                                      "n_accepted": res.n_accepted,
                                                                      "quarantined": list(res.quarantined)}))
        res.resilient = self._res_active
        if not self._res_active:
            return None
        alive = np.flatnonzero(self._res_alive & acc & contains & bank.full)
        # Nothing accepted throughout (the true set rejected once by chance, or more than q attacked):
        # the explanations accepted now.
        full = alive if alive.size else A[bank.full[A]]
        assert bank.x is not None  # a bank that accepted something has its means
        X = bank.x[full, :, 0]
        fallback = prediction_pub if prediction_pub is not None else self.model.x0
        if cfg.method == "centre":
            if X.shape[0]:
                x, _ = enclosing_ball(X, cfg.ball_iterations)
                source = "centre"
            else:
                x, source = fallback, "prediction"
        elif cfg.method == "likely":
            if X.shape[0]:
                x, source = X[int(np.argmin(bank.last_ratio[0, full]))], "likely"
            else:
                x, source = fallback, "prediction"
        else:
            active = [s for s in used if s in estimates]
            T_blocks = [self.reduced[s].T_o for s in active]
            zetas = [np.asarray(estimates[s][0], float) for s in active]
            covs = [self.ledger.block(s, s) for s in active]
            if not active:
                x, source = fallback, "prediction"
            else:
                x = median_decoder(T_blocks, zetas, covs, fallback)
                if cfg.method == "lasso":
                    x = lasso_decoder(T_blocks, zetas, covs, x, cfg.lasso_level)
                source = cfg.method
        res.x_resilient, res.resilient_source = np.asarray(x, float), source
        if X.shape[0]:
            spread = X - res.x_resilient
            res.resilient_radius = float(np.sqrt((spread ** 2).sum(axis=1).max()))
            return cast("np.ndarray | None", spread)
        return None

    def _safe_control(self, res: StepResult, mode: int, spread: np.ndarray | None,
                      notices: list[DefenderEvent]) -> None:
        """Apply the safe policy while the accepted explanations disagree by more than the radius."""
        cfg = self.resilient_config
        engaged = False
        if cfg is not None and res.resilient and cfg.safe_policy != "none" and spread is not None:
            radius = cfg.safe_radius
            if radius is None:
                tr = float(np.trace(res.P_fused))
                radius = 3.0 * np.sqrt(tr) if np.isfinite(tr) else np.inf
            rho = res.resilient_radius
            if rho > radius:
                engaged = True
                assert res.u is not None and self.L is not None and res.x_resilient is not None  # feedback on
                res.u = safe_input(cfg.safe_policy, res.u, self.L[mode], res.x_resilient, spread, rho, radius)
                res.safe = cfg.safe_policy
        if engaged != self._safe_active:
            notices.append(DefenderEvent(res.k, "safe_on" if engaged else "safe_off",
                                         {"policy": cfg.safe_policy if cfg else None,
                                          "rho": res.resilient_radius}))
            self._safe_active = engaged

    def prepare(self, next_mode: int, mode: int) -> None:
        """Compute the next step's data-independent part now, off the critical path: call after
        publishing step k, with the modes of k+1 and k.

        It assumes that every sensor delivers and updates at k+1 and that no sensor is quarantined or
        readmitted there: the ledger's next posterior, the GLS gain of the currently active sensors, the
        centralized filter's gain and covariance, and (with exclusion) the candidate filters'
        covariances. :meth:`step` uses what fits and recomputes the rest, so results are the same
        with or without this call (only faster).
        """
        if self.exclusion is not None and self._prepared is None:
            try:
                k_next = self.last.k + 1 if self.last is not None else None
                self.exclusion.advance_covariance(next_mode, mode, k_next)
                self._prepared, self._prepared_k = (next_mode, mode), k_next
            except np.linalg.LinAlgError:
                self._restart_exclusion("a candidate covariance stopped being positive definite")
        used = tuple(np.flatnonzero(~self.quarantine.quarantined).tolist())
        updated = self._all_updated
        P, gains = self._ledger_next(next_mode, mode, updated)
        self._next = _Plan((next_mode, mode), updated, self.ledger.P, P, gains, used, self._fusion_gain(P, used),
                           self._central_gain(next_mode, mode, used))

    def _exclusion_step(self, k: int, mode: int, prev_mode: int | None, u_prev: np.ndarray | None,
                        readings: np.ndarray, received: np.ndarray, decide: bool = True) -> list[QuarantineEvent]:
        bank = self.exclusion
        assert bank is not None  # only called with exclusion configured
        u = None if u_prev is None else np.asarray(u_prev, float)[None]
        prepared, self._prepared = self._prepared, None
        self._accepted_fresh = False
        if prepared is not None and (prepared != (mode, prev_mode) or not received.all()
                                     or self._prepared_k not in (None, k)):
            bank.undo_covariance()
            prepared = None
        if not received.all():
            bank.skip_step(mode, prev_mode, u, k)
            return []
        if prepared is None:
            try:
                bank.advance_covariance(mode, prev_mode, k)
            except np.linalg.LinAlgError:
                self._restart_exclusion("a candidate covariance stopped being positive definite")
                return []
        accepted = bank.update_means(np.asarray(readings, float)[None], u)
        self._accepted, self._accepted_fresh = accepted[0], True
        if not decide:
            return []
        new = bank.identify(accepted)
        events: list[QuarantineEvent] = []
        if new.any():
            ev = bank.evidence(accepted)
            for s in np.flatnonzero(new[0]):
                events += self.quarantine.quarantine(k, int(s), "exclusion", float(ev["n_rejected"]),
                                                     float(bank.n_candidates), ev)
        return events

    def checkpoint(self) -> dict[str, Any]:
        """Everything a restarted fusion needs to resume after the last completed step.

        Plain numbers and arrays (the caller chooses the file format): ledger covariance, detector
        windows, quarantine set, centralized filter, and the last fused estimate (for the prediction
        along a lost subspace).
        """
        last = None
        if self.last is not None:
            last = {"k": self.last.k, "x_fused": self.last.x_fused.copy()}
            if self.last.x_resilient is not None:
                last["x_resilient"] = self.last.x_resilient.copy()
        return {"ledger": self.ledger.state(), "detectors": self.detectors.state(),
                "central": self.central.state(), "central_detector": self.central_detector.state(),
                "quarantine": self.quarantine.state(), "last": last,
                "resilient": {"active": self._res_active, "clean": self._res_clean, "safe": self._safe_active,
                              "precision_lost": self._precision_lost,
                              "lost_at": int(self._gate.lost_at) if self._gate.ever else None,
                              "blind_margin": self._gate.margin.copy()}}

    def restore(self, state: dict[str, Any]) -> None:
        self.ledger.restore(state["ledger"])
        self.detectors.restore(state["detectors"])
        self.central.restore(state["central"])
        self.central_detector.restore(state["central_detector"])
        self.quarantine.restore(state["quarantine"])
        last = state.get("last")
        self.last = None
        if last is not None:
            n = self.model.n
            nan = np.full(self.model.m, np.nan)
            self.last = StepResult(int(last["k"]), np.array(last["x_fused"], dtype=float), np.full((n, n), np.nan),
                                   np.full(n, np.nan), np.full((n, n), np.nan), nan, nan, nan,
                                   np.zeros(self.model.m, bool), np.nan, np.nan, False, (), (), False)
            if last.get("x_resilient") is not None:
                self.last.x_resilient = np.array(last["x_resilient"], dtype=float)
        self._prepared = None
        self._next = None
        r = state.get("resilient") or {}
        self._res_active, self._res_clean = bool(r.get("active", False)), int(r.get("clean", 0))
        self._safe_active, self._precision_lost = bool(r.get("safe", False)), bool(r.get("precision_lost", False))
        lost_at = r.get("lost_at")
        self._gate.ever = np.asarray(lost_at is not None)
        self._gate.lost_at = np.asarray(-1 if lost_at is None else int(lost_at), dtype=np.int64)
        # A checkpoint from before the per-sensor margins: every sensor as blind as the worst can be.
        self._gate.margin = (np.array(r["blind_margin"], dtype=float) if r.get("blind_margin") is not None
                             else np.full(self.model.m, np.inf if lost_at is not None else 0.0))
        self._accepted = None
        self._res_alive = np.ones(len(self._cand_index), dtype=bool)
        if self.exclusion is not None:
            # The candidate filters are not checkpointed (~1 MB per step): they restart from the last
            # fused estimate with an inflated prior and decide nothing for two epochs.
            x = self.last.x_fused if self.last is not None else self.model.x0
            self.exclusion.restart(x, 100.0 * self.model.P0, 2 * self.model.epoch_length)

    def _central_gain(self, mode: int, prev_mode: int | None, used: tuple[int, ...]) -> CentralGain:
        """The centralized baseline's next gain; a covariance that stopped being positive definite
        (nothing fused for long on an unstable mode: it grows like rho(A)^2k until Cholesky fails)
        restarts the baseline from the prior and says so (``central_restart``) instead of ending fusion."""
        try:
            return self.central.gain(mode, prev_mode, np.array(used, dtype=int))
        except np.linalg.LinAlgError:
            self.central = CentralKF(self.model)
            self._central_restarted = True
            return self.central.gain(mode, prev_mode, np.array(used, dtype=int))

    def _restart_exclusion(self, why: str) -> None:
        """Start the candidate filters afresh from the last fused estimate, as after a fusion restart,
        when their numbers fail (e.g. predicted for long with no complete step: every sensor gone);
        the next step's notices say so (``exclusion_restart``). Nothing is decided meanwhile."""
        x = self.last.x_fused if self.last is not None else self.model.x0
        assert self.exclusion is not None  # only called with exclusion configured
        self.exclusion.restart(x, 100.0 * self.model.P0, 2 * self.model.epoch_length)
        self._prepared = None
        self._bank_restarted = why

    def rejoin(self) -> None:
        """Fusion joins a run under way without a checkpoint (the caller has rebuilt the ledger, which
        is data independent, by its recursion over the steps before): what depends on data cannot be
        known, so it starts afresh as at step 0. No previous fused estimate (the first one is fused from
        the local estimates alone); the centralized baseline and the candidate filters from the prior
        mean with 100 P0 (their innovations stay small while they forget it), the candidate filters
        identifying nothing for two epochs; empty detector windows, no quarantine, no precision history,
        the resilient estimate and safe control off (a fusion that fused steps with no data before it
        found the run under way learnt nothing from them)."""
        cfg, m = self.config, self.model.m
        self.last = None
        self._prepared = None
        self._next = None
        self.detectors = SensorDetectors(m, cfg.window, cfg.alpha)
        self.central_detector = CentralDetector(cfg.central_window, cfg.central_alpha)
        self.quarantine = Quarantine(m, strikes=cfg.strikes, readmit_after=cfg.readmit_after)
        self._gate = PrecisionGate((m,), self._taint_horizon, cfg.window)
        self._precision_lost = self._res_active = self._safe_active = False
        self._res_clean = 0
        self.central = CentralKF(self.model)
        self.central.x, self.central.P = self.model.x0.copy(), 100.0 * self.model.P0
        if self.exclusion is not None:
            self.exclusion.restart(self.model.x0, 100.0 * self.model.P0, 2 * self.model.epoch_length)

    def reset_sensor(self, sensor: int) -> None:
        """Sensor ``sensor``'s filter restarted from the prior (or its ledger blocks can no longer be
        corrected): its ledger blocks start again (:meth:`CrossCovarianceLedger.reset_blocks`) and its
        detector window empties. The caller does not fuse it until the blocks have forgotten the reset."""
        self.ledger.reset_blocks([sensor])
        self.detectors.clear(sensor)
        self._prepared = None
        self._next = None

    def readmit(self, k: int, sensor: int) -> list[QuarantineEvent]:
        return self.quarantine.readmit(k, sensor)
