"""In-process simulation: plant, attacker, sensors' reduced filters and the defender, one step at a time.

It calls exactly the code the services call (Plant, Attacker, ReducedFilter, Defender), in the order of
DESIGN section 3, so a lockstep distributed run with the same seeds reproduces it.

Accuracy: the paper's open-loop plant grows like 1.1^k (about 1e10 over 240 steps), and subtracting
such states in the nearly singular fusion (the ledger's condition number is ~1e12 on the paper model)
loses every digit. The estimation errors of linear filters do not depend on the known input, so the
simulation runs the literal plant with the stabilizing feedback on by default (``feedback=True``): the
errors, residues and detector statistics are exactly those of the paper's u = 0 experiment, while the
numbers stay of the size of the noise. ``feedback=False`` is the literal open loop, for short runs.

A model without an input matrix B (the paper's own setting) runs in *error form* with feedback on
(:func:`error_form`): a virtual input u_k = -A(mode_k) x_hat_k through B = I, known to every filter,
makes the simulated state x_{k+1} = A_k (x_k - x_hat_k) + w_k the propagated estimation error, bounded
over any horizon; the errors, residues and statistics are again exactly those of u = 0.

:func:`mtd.sim_batch.simulate_batch` runs several attacks on one mode sequence and plant seed in
lockstep (the scenarios of one Monte Carlo run) with the same numbers, several times faster.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .attacks import Attacker, make_policy
from .defender import Defender, DefenderConfig
from .exclusion import CovarianceShare
from .filters import ReducedFilter, ReducedModel, reduce_all, with_input
from .model import Model
from .plant import Plant


def error_form(model: Model) -> tuple[Model, np.ndarray]:
    """The model with the virtual input matrix B = I and the feedback gains L(j) = A(j) of the error
    form, for a model without B.

    With u_k = -A(mode_k) x_hat_k:  x_{k+1} = A_k x_k + u_k + w_k = A_k (x_k - x_hat_k) + w_k, so the
    state stays of the size of the estimation error; every filter is told u_k, so the errors
    x_k - x_hat_k are those of the open loop u = 0 (linear filters: the error does not depend on a
    known input).
    """
    if model.B is not None:
        raise ValueError("error_form is for a model without an input matrix B")
    virtual = Model(A=model.A, C=model.C, Q=model.Q, R=model.R, x0=model.x0, P0=model.P0,
                    epoch_length=model.epoch_length, B=np.eye(model.n), sensor_names=model.sensor_names)
    return virtual, np.array(model.A)


@dataclass(frozen=True)
class AttackSpec:
    policy: str = "guess"
    sensors: tuple[int, ...] = (5, 6, 7, 8, 9)
    kappa: float = 2.0
    start: int = 0
    belief: Any = None          # fdi: believed mode index, matrix or "guess"
    #: adaptive policy only: posterior needed before it injects in an epoch, and how its bank treats u
    threshold: float = 0.0
    input_model: str = "closed_loop"


def recorded(values: np.ndarray | None) -> np.ndarray:
    """An optional array of a :class:`Recording` that the run filled (every simulate path fills them)."""
    if values is None:
        raise ValueError("this recording does not hold that array (a Recording built by hand?)")
    return values


@dataclass
class Recording:
    """Per-step history of one run (arrays indexed by step)."""

    modes: np.ndarray
    x: np.ndarray               # (T, n) true state
    x_fused: np.ndarray
    x_kf: np.ndarray
    tr_fused: np.ndarray        # trace of the fused covariance
    tr_kf: np.ndarray
    z: np.ndarray               # (T, m) local normalized residues
    stats: np.ndarray           # (T, m) per-sensor chi-square statistics
    thresholds: np.ndarray      # (T, m)
    alarms: np.ndarray          # (T, m)
    central_stat: np.ndarray
    central_threshold: np.ndarray
    central_alarm: np.ndarray
    quarantined: np.ndarray     # (T, m) after the step's decisions
    degraded: np.ndarray
    events: list[Any] = field(default_factory=list)
    attacked: tuple[int, ...] = ()
    y: np.ndarray | None = None         # (T, m) readings the sensors saw (after the attack)
    d: np.ndarray | None = None         # (T, m) what the attacker changed (tampered - true reading)
    u: np.ndarray | None = None         # (T, p) input applied at each step (zeros without feedback)
    #: adaptive attacker only (evaluation, never an input of anything): its most probable mode at each
    #: step and that mode's posterior probability; -1 / NaN for other policies
    believed_mode: np.ndarray | None = None
    believed_prob: np.ndarray | None = None
    x_resilient: np.ndarray | None = None   # (T, n) the published estimate (resilient while on)
    resilient: np.ndarray | None = None     # (T,) resilient estimate on
    resilient_radius: np.ndarray | None = None  # (T,) rho (NaN when off)
    safe: np.ndarray | None = None          # (T,) safe policy acting
    precision_lost: np.ndarray | None = None    # (T,)
    notices: list[Any] = field(default_factory=list)

    @property
    def err_published(self) -> np.ndarray:
        """Error of the estimate the defender publishes (and feeds back)."""
        result: np.ndarray = self.x - (self.x_resilient if self.x_resilient is not None else self.x_fused)
        return result

    @property
    def err_fused(self) -> np.ndarray:
        result: np.ndarray = self.x - self.x_fused
        return result

    @property
    def err_kf(self) -> np.ndarray:
        result: np.ndarray = self.x - self.x_kf
        return result

    def first_alarm(self) -> int | None:
        any_alarm = self.alarms.any(axis=1) | self.central_alarm
        hit = np.flatnonzero(any_alarm)
        return int(hit[0]) if hit.size else None

    def identify_step(self) -> int | None:
        """First step by which every attacked sensor is quarantined (None if not within the run)."""
        if not self.attacked:
            return None
        q = self.quarantined[:, list(self.attacked)].all(axis=1)
        hit = np.flatnonzero(q)
        return int(hit[0]) if hit.size else None

    def honest_quarantined(self) -> list[int]:
        honest = [s for s in range(self.quarantined.shape[1]) if s not in self.attacked]
        return [s for s in honest if self.quarantined[:, s].any()]


def simulate(model: Model, modes: np.ndarray, *, seed: int, attack: AttackSpec | None = None,
             config: DefenderConfig | None = None, feedback: bool = True,
             reduced: list[ReducedModel] | None = None,
             share: CovarianceShare | None = None) -> Recording:
    """One run of ``len(modes)`` steps.

    Random streams (all from ``seed``): the plant's noise, and the attacker's own generator (its
    direction and guesses), independent so that the same plant noise can be replayed with different
    attacks.
    """
    sim = Simulation(model, modes, seed=seed, attack=attack, config=config, feedback=feedback, reduced=reduced,
                     share=share)
    for k in range(len(modes)):
        sim.step(k)
    return sim.rec


class Simulation:
    """:func:`simulate` one step at a time, so several runs on the same mode sequence can go in
    lockstep and share the exclusion bank's data-independent covariances (``share``)."""

    def __init__(self, model: Model, modes: np.ndarray, *, seed: int, attack: AttackSpec | None = None,
                 config: DefenderConfig | None = None, feedback: bool = True,
                 reduced: list[ReducedModel] | None = None,
                 share: CovarianceShare | None = None):
        T = len(modes)
        cfg = config or DefenderConfig()
        if feedback != cfg.feedback:
            cfg = DefenderConfig(**{**cfg.__dict__, "feedback": feedback})
        gains = None
        if cfg.feedback and model.B is None:
            model, gains = error_form(model)
        seq = np.random.SeedSequence(seed)
        plant_ss, attack_ss = seq.spawn(2)
        self.model, self.modes = model, np.asarray(modes)
        self.plant = Plant(model, np.random.default_rng(plant_ss))
        reduced = with_input(reduced, model) if reduced is not None else reduce_all(model)
        self.sensors = [ReducedFilter(rm) for rm in reduced]
        self.defender = Defender(model, cfg, reduced, share=share)
        if gains is not None:
            self.defender.L = gains
        self.attacker: Attacker | None = None
        attacked: tuple[int, ...] = ()
        if attack is not None:
            attacked = tuple(attack.sensors)
            policy = make_policy(attack.policy, model, attacked, kappa=attack.kappa, start=attack.start,
                                 rng=np.random.default_rng(attack_ss),
                                 leaked_schedule=lambda e: int(modes[min(e * model.epoch_length, T - 1)]),
                                 feedback_gains=self.defender.L, threshold=attack.threshold,
                                 input_model=attack.input_model, belief=attack.belief)
            self.attacker = Attacker(policy)
        self.attacked = attacked
        n, m = model.n, model.m
        self.rec = Recording(modes=np.asarray(modes), x=np.zeros((T, n)), x_fused=np.zeros((T, n)),
                             x_kf=np.zeros((T, n)), tr_fused=np.zeros(T), tr_kf=np.zeros(T), z=np.zeros((T, m)),
                             stats=np.zeros((T, m)), thresholds=np.zeros((T, m)), alarms=np.zeros((T, m), bool),
                             central_stat=np.zeros(T), central_threshold=np.zeros(T),
                             central_alarm=np.zeros(T, bool), quarantined=np.zeros((T, m), bool),
                             degraded=np.zeros(T, bool), attacked=attacked, y=np.zeros((T, m)), d=np.zeros((T, m)),
                             u=np.zeros((T, max(model.p, 0))), x_resilient=np.zeros((T, n)),
                             resilient=np.zeros(T, bool), resilient_radius=np.full(T, np.nan),
                             safe=np.zeros(T, bool), precision_lost=np.zeros(T, bool),
                             believed_mode=np.full(T, -1), believed_prob=np.full(T, np.nan))
        self.u_prev: np.ndarray | None = None

    def step(self, k: int) -> None:
        modes, rec, plant, attacked = self.modes, self.rec, self.plant, self.attacked
        # __init__ gives this Recording every optional array
        assert rec.y is not None and rec.d is not None and rec.u is not None and rec.believed_mode is not None
        assert rec.believed_prob is not None and rec.x_resilient is not None and rec.resilient is not None
        assert rec.resilient_radius is not None and rec.safe is not None and rec.precision_lost is not None
        mode = int(modes[k])
        prev = int(modes[k - 1]) if k else None
        u_prev = self.u_prev
        y = plant.read(mode)
        rec.x[k] = plant.x
        if self.attacker is not None:
            true_y = y
            y = y.copy()
            y[list(attacked)] = self.attacker.tamper(k, y[list(attacked)])
            rec.d[k] = y - true_y
            believed = getattr(self.attacker.policy, "believed", {}).get(k)
            if believed is not None:
                rec.believed_mode[k], rec.believed_prob[k] = believed
        rec.y[k] = y
        estimates = {}
        for s, f in enumerate(self.sensors):
            est = f.step(y[s], mode, prev, u_prev)
            estimates[s] = (est.zeta, est.z)
        res = self.defender.step(k, mode, prev, u_prev, estimates, y)
        rec.x_fused[k], rec.x_kf[k] = res.x_fused, res.x_kf
        rec.tr_fused[k], rec.tr_kf[k] = np.trace(res.P_fused), np.trace(res.P_kf)
        rec.z[k], rec.stats[k], rec.thresholds[k], rec.alarms[k] = res.z, res.stats, res.thresholds, res.alarms
        rec.central_stat[k], rec.central_threshold[k], rec.central_alarm[k] = (res.central_stat,
                                                                              res.central_threshold,
                                                                              res.central_alarm)
        rec.quarantined[k, list(res.quarantined)] = True
        rec.degraded[k] = res.degraded
        rec.events.extend(res.events)
        rec.x_resilient[k] = res.x_resilient
        rec.resilient[k], rec.resilient_radius[k] = res.resilient, res.resilient_radius
        rec.safe[k], rec.precision_lost[k] = res.safe is not None, res.precision_lost
        rec.notices.extend(res.notices)
        plant.advance(mode, res.u)
        if res.u is not None:
            rec.u[k] = res.u
        self.u_prev = res.u
