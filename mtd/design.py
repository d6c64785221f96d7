"""Design checks ("System Design for Deterministic Identification") and deterministic identification.

Each check returns a :class:`Check` with its evidence and with how the decision was made: ``exact``
(structure, integer arithmetic), or ``tolerance`` (a floating-point decision with the stated relative
tolerance). See docs/design.md for the reasoning behind each tolerance.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import scipy.linalg as sla

from .model import Model
from .observability import PBH_RTOL, pbh_margin, subspaces
from .schedule import Schedule

#: Eigenvalues of two modes closer than this (relative to the largest modulus) count as shared.
SPECTRAL_RTOL = 1e-6
#: Relative residual above which y^s_{0:t} is declared outside Im O(s, t).
IDENT_RTOL = 1e-6


@dataclass
class Check:
    name: str
    ok: bool
    method: str                 # "exact" or "tolerance (...)"
    evidence: dict[str, Any] = field(default_factory=dict)
    #: False when the check decides nothing for this model (e.g. spectral checks on a static plant);
    #: ``note`` says why and what replaces it. Overall pass/fail counts only checks that apply.
    applies: bool = True
    note: str = ""

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def _eig(model: Model) -> list[np.ndarray]:
    return [np.linalg.eigvals(model.A[j]) for j in range(model.n_modes)]


def check_disjoint_spectra(model: Model, rtol: float = SPECTRAL_RTOL) -> Check:
    """Recommendation 1: Lambda^i and Lambda^j disjoint for i != j."""
    eig = _eig(model)
    scale = max(float(np.max(np.abs(np.concatenate(eig)))), 1e-300)
    worst: tuple[float, tuple[int, int] | None] = (np.inf, None)
    for i in range(model.n_modes):
        for j in range(i + 1, model.n_modes):
            d = np.abs(eig[i][:, None] - eig[j][None, :])
            if d.min() < worst[0]:
                worst = (float(d.min()), (i, j))
    ok = worst[0] > rtol * scale
    return Check("1. spectra of different modes disjoint", ok, f"tolerance (relative {rtol:g})",
                 {"min_distance": worst[0], "closest_modes": worst[1], "max_modulus": scale})


def check_epoch_length(model: Model) -> Check:
    return Check("2. epoch length N >= 2n", model.epoch_length >= 2 * model.n, "exact",
                 {"N": model.epoch_length, "2n": 2 * model.n})


def check_guess_probability(model: Model, schedule: Schedule | None = None) -> Check:
    sched = schedule or Schedule(b"\0" * 16, model.n_modes, model.epoch_length)
    ok, why = sched.no_fixed_guess_has_positive_probability()
    return Check("3. no fixed guess sequence has positive probability", ok, "exact",
                 {"schedule": sched.kind, "reason": why})


def check_observable(model: Model, rtol: float = PBH_RTOL) -> Check:
    margins = [pbh_margin(model.A[j], model.C[j]) for j in range(model.n_modes)]
    return Check("4. each (A(j), C(j)) observable", min(margins) > rtol,
                 f"tolerance (PBH, relative {rtol:g})", {"pbh_margin_per_mode": margins})


def check_invertible(model: Model, rtol: float = 1e-10) -> Check:
    smin = [float(np.linalg.svd(model.A[j], compute_uv=False)[-1] / np.linalg.norm(model.A[j], 2))
            for j in range(model.n_modes)]
    mins = [float(np.min(np.abs(e))) for e in _eig(model)]
    return Check("5. every A(j) invertible (0 not an eigenvalue)", min(smin) > rtol,
                 f"tolerance (relative singular value {rtol:g})",
                 {"relative_sigma_min": smin, "min_abs_eigenvalue": mins})


def check_sensor_subspaces(model: Model, rtol: float = PBH_RTOL) -> tuple[Check, Check]:
    """Fusion's assumptions: NS(O^s_{n,j}) equal across modes, and all sensors together observe."""
    subs = subspaces(model.A, model.C, rtol=rtol)
    per_sensor = []
    ok_equal = True
    for s, sub in enumerate(subs):
        if sub.method == "structure":
            same = True
        else:
            # Compare each mode's own unobservable subspace with the common one (principal angles).
            from .observability import unobservable_basis_per_mode
            same = True
            for j in range(model.n_modes):
                N = unobservable_basis_per_mode(model.A[j], model.C[j, s])
                if N.shape[1] != sub.T_uo.shape[1] or (N.size and np.max(sla.subspace_angles(N, sub.T_uo)) > 1e-6):
                    same = False
        ok_equal &= same
        per_sensor.append({"sensor": model.sensor_names[s], "reduced_dim": sub.dim, "method": sub.method,
                           "pbh_margin": sub.pbh_margin, "equal_across_modes": same})
    T = np.hstack([s.T_o for s in subs])
    sv = np.linalg.svd(T, compute_uv=False)
    rank = int(np.sum(sv > 1e-9 * sv[0]))
    methods = {s.method for s in subs}
    how = "exact (structure)" if methods == {"structure"} else f"tolerance (relative {rtol:g})"
    return (Check("each sensor's unobservable subspace is the same in every mode", ok_equal, how,
                  {"sensors": per_sensor}),
            Check("all sensors together observe the whole state", rank == model.n, how,
                  {"rank": rank, "n": model.n}))


def _generalized_eigenspace(A: np.ndarray, lam: complex, rtol: float) -> np.ndarray:
    n = A.shape[0]
    M = np.linalg.matrix_power(A - lam * np.eye(n), n)
    result: np.ndarray = sla.null_space(M, rcond=rtol ** 0.5)
    return result


def stealthy_guess(model: Model, sensor: int, true_mode: int, guessed_mode: int,
                   rtol: float = SPECTRAL_RTOL) -> tuple[bool, dict[str, Any]]:
    """Theorem "theorem:det": can an attack on ``sensor`` built along ``guessed_mode`` while the truth
    is ``true_mode`` stay not unambiguously identifiable for all time?

    Decided per shared eigenvalue lambda: the theorem's rank condition on V_s^{lambda,j} (built from
    Jordan chains) is evaluated in its equivalent form, on the joint system restricted to the two
    generalized eigenspaces of lambda: diag(A1|G1, A2|G2) with output [c1 G1, -c2 G2]. The condition
    null([V1 V2]) > null(V1) + null(V2) holds iff that joint system has an unobservable direction
    with nonzero output from each component (i.e. a common nonzero output sequence).
    """
    A1, A2 = model.A[true_mode], model.A[guessed_mode]
    c1, c2 = model.C[true_mode, sensor], model.C[guessed_mode, sensor]
    e1, e2 = np.linalg.eigvals(A1), np.linalg.eigvals(A2)
    scale = max(float(np.max(np.abs(np.concatenate([e1, e2])))), 1e-300)
    d = np.abs(e1[:, None] - e2[None, :])
    shared = [(e1[i] + e2[j]) / 2 for i, j in zip(*np.nonzero(d <= rtol * scale), strict=True)]
    if not shared:
        return False, {"shared_eigenvalues": [], "min_distance": float(d.min())}
    found = []
    for lam in shared:
        G1 = _generalized_eigenspace(A1, lam, rtol)
        G2 = _generalized_eigenspace(A2, lam, rtol)
        if G1.shape[1] == 0 or G2.shape[1] == 0:
            continue
        B1 = np.linalg.lstsq(G1, A1 @ G1, rcond=None)[0]
        B2 = np.linalg.lstsq(G2, A2 @ G2, rcond=None)[0]
        o1 = c1 @ G1
        o2 = c2 @ G2
        q1, q2 = B1.shape[0], B2.shape[0]
        Aj = sla.block_diag(B1, B2)
        cj = np.concatenate([o1, -o2])
        O = np.vstack([cj @ np.linalg.matrix_power(Aj, k) for k in range(q1 + q2)])
        O1 = O[:, :q1]
        O2 = -O[:, q1:]
        tol = 1e-8 * max(1.0, float(np.linalg.norm(O)))
        null_joint = q1 + q2 - np.linalg.matrix_rank(O, tol)
        null_1 = q1 - np.linalg.matrix_rank(O1, tol)
        null_2 = q2 - np.linalg.matrix_rank(O2, tol)
        if null_joint > null_1 + null_2:
            found.append({"eigenvalue": [float(np.real(lam)), float(np.imag(lam))],
                          "null_joint": int(null_joint), "null_true": int(null_1), "null_guess": int(null_2)})
    return bool(found), {"shared_eigenvalues": [[float(np.real(x)), float(np.imag(x))] for x in shared],
                         "stealthy": found}


def check_theorem_det(model: Model, rtol: float = SPECTRAL_RTOL) -> Check:
    stealthy = []
    pairs = 0
    for s in range(model.m):
        for i in range(model.n_modes):
            for j in range(model.n_modes):
                if i == j:
                    continue
                pairs += 1
                bad, ev = stealthy_guess(model, s, i, j, rtol)
                if bad:
                    stealthy.append({"sensor": model.sensor_names[s], "true_mode": i, "guessed_mode": j, **ev})
    return Check('Theorem "theorem:det": no stealthy wrong guess for any (sensor, true, guessed)',
                 not stealthy, f"tolerance (shared eigenvalue: relative distance {rtol:g}; ranks: relative 1e-8)",
                 {"pairs_checked": pairs, "stealthy": stealthy})


#: What replaces each dynamic check on a static plant (every A(j) = I, e.g. a DC power grid).
STATIC_NOTES = {
    "1.": "all eigenvalues are 1 in every mode; exposure comes from col H(j) changing, see the subspace checks",
    "2.": "with A = I a wrong H is exposed in one snapshot; N sets how long a mode is kept, not exposure",
    "each sensor's": "A = I leaves every subspace invariant, so each reduced filter is exact anyway",
    "Theorem": "one scalar reading of a constant state is always explainable; identification is cross-sensor "
               "(rank of [H(j), E_K']), see the single-state attack check",
}


def design_report(model: Model, schedule: Schedule | None = None, metadata: dict[str, Any] | None = None,
                  units: list[tuple[int, ...]] | None = None) -> list[Check]:
    """All checks of ``mtd design check``, in order.

    For a static plant (every A(j) = I) the spectral checks and Theorem "theorem:det" are reported as
    not applicable (with what replaces them) and the subspace checks of :func:`mtd.fdi.static_checks`
    follow; ``metadata`` (model-file ``meta_*``) and ``units`` (sensor groups) feed them.
    """
    from .fdi import is_static, static_checks

    eq, joint = check_sensor_subspaces(model)
    static = is_static(model)
    theorem = check_theorem_det(model) if not static else Check(
        'Theorem "theorem:det": no stealthy wrong guess for any (sensor, true, guessed)', False, "exact")
    checks = [check_disjoint_spectra(model), check_epoch_length(model), check_guess_probability(model, schedule),
              check_observable(model), check_invertible(model), eq, joint, theorem]
    if static:
        for c in checks:
            for prefix, note in STATIC_NOTES.items():
                if c.name.startswith(prefix):
                    c.applies, c.note = False, note
        checks += static_checks(model, metadata, units)
    return checks


# --- deterministic identification ("Moving Target Approach for Identification") -----------------

def time_varying_observability(A: np.ndarray, c: np.ndarray, modes: np.ndarray) -> np.ndarray:
    """O(s, t): rows C^s_k prod_{j<k} A_j for k = 0..t, from the true mode sequence (length t+1)."""
    n = A.shape[1]
    rows = np.empty((len(modes), n))
    Phi = np.eye(n)
    for k, j in enumerate(modes):
        rows[k] = c[j] @ Phi
        Phi = A[j] @ Phi
    return rows


def unambiguously_identified(y: np.ndarray, A: np.ndarray, c: np.ndarray, modes: np.ndarray,
                             rtol: float = IDENT_RTOL) -> tuple[bool, float]:
    """Is the attack on sensor s unambiguously identified at t = len(y) - 1?

    True when y^s_{0:t} is not in Im O(s, t), decided by the least-squares residual
    ||y - O x*|| / ||y|| > rtol (x* the minimum-norm least-squares solution, via SVD).

    Parameters
    ----------
    y : (t+1,) array   the sensor's readings
    A : (l, n, n), c : (l, n)   the modes and that sensor's row
    modes : (t+1,) int array    the true mode sequence
    """
    O = time_varying_observability(A, c, modes)
    # Column scaling keeps the SVD's rank decision independent of the state's units.
    norms = np.linalg.norm(O, axis=0)
    norms[norms == 0] = 1.0
    x, *_ = np.linalg.lstsq(O / norms, y, rcond=None)
    res = float(np.linalg.norm(y - (O / norms) @ x))
    rel = res / max(float(np.linalg.norm(y)), 1e-300)
    return rel > rtol, rel


def first_identification(y: np.ndarray, A: np.ndarray, c: np.ndarray, modes: np.ndarray,
                         rtol: float = IDENT_RTOL) -> int | None:
    """Smallest t at which the attack is unambiguously identified (None if never within len(y))."""
    for t in range(len(y)):
        if unambiguously_identified(y[:t + 1], A, c, modes[:t + 1], rtol)[0]:
            return t
    return None
