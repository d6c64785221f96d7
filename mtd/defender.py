"""The defender's pipeline for one step, shared by the in-process simulation and the fusion service.

Order inside step k (DESIGN section 3): per-sensor chi-square detectors on the received residues ->
quarantine -> cross-covariance ledger (data independent) -> MVUB fusion over the active sensors that
delivered -> centralized Kalman filter on the same sensors' readings and its chi-square detector ->
feedback input u_k when enabled.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

from .control import lqr_gains
from .detect import CentralDetector, SensorDetectors
from .exclusion import ExclusionBank, ExclusionConfig
from .filters import CentralKF, CrossCovarianceLedger, ReducedModel, reduce_all
from .fusion import EPS_REL, FusedEstimate, Quarantine, QuarantineEvent, fuse_gls, lost_subspace
from .model import Model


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

    def __post_init__(self) -> None:
        for name in ("alpha", "central_alpha"):
            a = getattr(self, name)
            if not 0.0 < a < 1.0:
                raise ValueError(f"{name} must be a false-alarm probability in (0, 1), found {a}")
        if self.window < 1 or self.central_window < 1:
            raise ValueError("detector windows must be >= 1")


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


class Defender:
    """Fusion-side state: ledger, detectors, quarantine, centralized baseline, feedback."""

    def __init__(self, model: Model, config: DefenderConfig = DefenderConfig(),
                 reduced: list[ReducedModel] | None = None):
        self.model = model
        self.config = config
        self.reduced = reduced if reduced is not None else reduce_all(model)
        self.ledger = CrossCovarianceLedger(model, self.reduced)
        self.detectors = SensorDetectors(model.m, config.window, config.alpha)
        self.central = CentralKF(model)
        self.central_detector = CentralDetector(config.central_window, config.central_alpha)
        self.quarantine = Quarantine(model.m, strikes=config.strikes, readmit_after=config.readmit_after)
        self.L = lqr_gains(model) if config.feedback else None
        self.exclusion = ExclusionBank(model, config.exclusion) if config.exclusion is not None else None
        self._prepared: tuple[int, int | None] | None = None
        self._layout_cache: dict[tuple[int, ...], tuple] = {}
        self.last: StepResult | None = None

    def _layout(self, used: tuple[int, ...]) -> tuple[np.ndarray, list[np.ndarray], np.ndarray]:
        """Ledger rows, T_o blocks and lost subspace of a fused sensor set (cached: sets change rarely)."""
        if used not in self._layout_cache:
            sl = self.ledger.slices
            idx = np.concatenate([np.arange(sl[s].start, sl[s].stop) for s in used]) if used else np.zeros(0, int)
            T_blocks = [self.reduced[s].T_o for s in used]
            self._layout_cache[used] = (idx, T_blocks, lost_subspace(T_blocks, self.model.n))
        return self._layout_cache[used]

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
        z = np.full(m.m, np.nan)
        for s, (_, zs) in estimates.items():
            received[s] = True
            z[s] = zs
        alarms, stats, thr = self.detectors.update(np.nan_to_num(z), received)
        events = self.quarantine.update(k, alarms, stats, thr, received)
        if self.exclusion is not None:
            events += self._exclusion_step(k, mode, prev_mode, u_prev, readings, received)
        P = self.ledger.step(mode, prev_mode, updated)
        active = ~self.quarantine.quarantined
        used = tuple(int(s) for s in np.flatnonzero(active & received))
        idx, T_blocks, lost = self._layout(used)
        prediction = None
        if self.last is not None:
            prev = prev_mode if prev_mode is not None else mode
            prediction = m.A[prev] @ self.last.x_fused
            if u_prev is not None and m.B is not None:
                prediction = prediction + m.B[prev] @ u_prev
        if used:
            fused = fuse_gls(T_blocks, [estimates[s][0] for s in used], P[np.ix_(idx, idx)],
                             eps_rel=self.config.eps_rel, prediction=prediction, used=used, lost=lost)
        else:
            n = m.n
            x = np.zeros(n) if prediction is None else prediction
            fused = FusedEstimate(x, np.full((n, n), np.nan), used, True, np.eye(n))
        kf = self.central.step(np.nan_to_num(readings), mode, prev_mode, u_prev, used=np.array(used, dtype=int))
        c_alarm, c_stat, c_thr = self.central_detector.update(kf.z)
        u = None
        if self.L is not None:
            # u_k = -L(mode_k) x_hat_k
            u = -self.L[mode] @ fused.x
        res = StepResult(k, fused.x, fused.P, kf.x, kf.P, z, stats, thr, alarms, c_stat, c_thr, bool(c_alarm),
                         used, tuple(int(s) for s in np.flatnonzero(self.quarantine.quarantined)),
                         fused.degraded, events, u)
        self.last = res
        return res

    def prepare(self, next_mode: int, mode: int) -> None:
        """Compute the next step's data-independent exclusion covariances now, off the critical path
        (call after publishing step k, with the modes of k+1 and k)."""
        if self.exclusion is not None and self._prepared is None:
            self.exclusion.advance_covariance(next_mode, mode)
            self._prepared = (next_mode, mode)

    def _exclusion_step(self, k, mode, prev_mode, u_prev, readings, received) -> list[QuarantineEvent]:
        bank = self.exclusion
        u = None if u_prev is None else np.asarray(u_prev, float)[None]
        prepared, self._prepared = self._prepared, None
        if prepared is not None and (prepared != (mode, prev_mode) or not received.all()):
            bank.undo_covariance()
            prepared = None
        if not received.all():
            bank.skip_step(mode, prev_mode, u)
            return []
        if prepared is None:
            bank.advance_covariance(mode, prev_mode)
        accepted = bank.update_means(np.asarray(readings, float)[None], u)
        new = bank.identify(accepted)
        events: list[QuarantineEvent] = []
        if new.any():
            ev = bank.evidence(accepted)
            for s in np.flatnonzero(new[0]):
                events += self.quarantine.quarantine(k, int(s), "exclusion", float(ev["n_rejected"]),
                                                     float(bank.n_candidates), ev)
        return events

    def checkpoint(self) -> dict:
        """Everything a restarted fusion needs to resume after the last completed step.

        Plain numbers and arrays (the caller chooses the file format): ledger covariance, detector
        windows, quarantine set, centralized filter, and the last fused estimate (for the prediction
        along a lost subspace).
        """
        last = None
        if self.last is not None:
            last = {"k": self.last.k, "x_fused": self.last.x_fused.copy()}
        return {"ledger": self.ledger.state(), "detectors": self.detectors.state(),
                "central": self.central.state(), "central_detector": self.central_detector.state(),
                "quarantine": self.quarantine.state(), "last": last}

    def restore(self, state: dict) -> None:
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
        self._prepared = None
        if self.exclusion is not None:
            # The candidate filters are not checkpointed (~1 MB per step): they restart from the last
            # fused estimate with an inflated prior and decide nothing for two epochs.
            x = self.last.x_fused if self.last is not None else self.model.x0
            self.exclusion.restart(x, 100.0 * self.model.P0, 2 * self.model.epoch_length)

    def readmit(self, k: int, sensor: int) -> list[QuarantineEvent]:
        return self.quarantine.readmit(k, sensor)
