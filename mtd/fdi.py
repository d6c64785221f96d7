"""The classic stealthy false-data injection (FDI) attack and what switching C(j) does against it.

Static state estimation with y = H theta + v: an injection a = H c changes the estimate by c and leaves
the residual r = (I - H (H^T R^-1 H)^-1 H^T R^-1) y unchanged, so no residue test sees it (Liu, Ning and
Reiter). An attacker who owns only the sensors K needs a supported on K: c in null(H_{S\\K}). Moving target
(D-FACTS in power grids): the defender switches H among H(j); an attack built for a believed H' is seen
through (I - Pi_j) a, Pi_j the (R^-1-weighted) projection onto col H(j).

* :class:`FdiAttack`: the policy ``fdi`` (registered in :mod:`mtd.attacks`).
* :func:`static_checks`: what the design check reports for a static plant (A(j) = I), where the paper's
  spectral recommendations decide nothing: the subspace conditions of the DC-MTD literature on H(j),
  and the number of single-state attacks (c = e_i) detectable and identifiable with and without switching.
"""

from __future__ import annotations

from collections.abc import Sequence
from itertools import combinations
from typing import TYPE_CHECKING, Any, cast

import numpy as np

if TYPE_CHECKING:  # annotations only: design and attacks import this module
    from .attacks import PublicKnowledge
    from .design import Check
    from .model import Model

#: Whitened residual fraction ||(I - Pi) a|| / ||a|| above which an attack counts as exposed.
EXPOSE_RTOL = 1e-6


def null_basis(M: np.ndarray, rtol: float = 1e-9) -> np.ndarray:
    """Orthonormal basis (n, d) of null(M) (SVD, relative tolerance)."""
    n = M.shape[1]
    if M.shape[0] == 0:
        return np.eye(n)
    _, s, Vt = np.linalg.svd(M)
    rank = int(np.sum(s > rtol * s[0])) if s.size and s[0] > 0 else 0
    return Vt[rank:].T


def stealthy_direction(H: np.ndarray, sensors: Sequence[int], reference: np.ndarray) -> np.ndarray:
    """c in null(H_{S\\K}) closest to ``reference`` (its projection), so a = H c is supported on K."""
    honest = [s for s in range(H.shape[0]) if s not in set(sensors)]
    N = null_basis(H[honest])
    if N.shape[1] == 0:
        raise ValueError(f"no stealthy attack exists on sensors {list(sensors)}: the other sensors' rows of H "
                         "have full column rank (every state change is seen by an honest sensor)")
    c = N @ (N.T @ reference)
    if np.linalg.norm(c) < 1e-12 * max(1.0, float(np.linalg.norm(reference))):
        c = N[:, 0]
    return cast("np.ndarray", c)


class FdiAttack:
    """a_k = H(j') c on the attacked sensors from step ``start`` (constant within a believed mode).

    Parameters
    ----------
    pub : PublicKnowledge
    sensors : tuple of int
    belief : int, (m, n) array, "guess" or None
        The mode j' the attacker builds for: a fixed mode index, a matrix it believes (the static H it
        learned before the D-FACTS moved), or "guess" (a new uniform guess from the public mode
        distribution each epoch). None: mode 0.
    kappa : float
        Size: RMS over the attacked sensors of a_s / sigma_s = kappa, sigma_s^2 = R_ss.
    direction : (n,) array, optional
        Preferred state change c (projected onto the stealthy subspace); default a random direction.
    """

    def __init__(self, pub: PublicKnowledge, sensors: Sequence[int], *, belief: Any = None, kappa: float = 10.0, start: int = 0,
                 rng: np.random.Generator, direction: np.ndarray | None = None):
        self.pub, self.sensors, self.start, self.kappa = pub, tuple(int(s) for s in sensors), start, kappa
        n = int(pub.C.shape[2])
        self._ref = rng.standard_normal(n) if direction is None else np.asarray(direction, float)
        self._sigma = np.sqrt(np.diag(pub.R))[list(self.sensors)]
        self._guess_rng = np.random.default_rng(rng.integers(2 ** 63))
        self.belief = belief
        self.guesses: dict[int, int] = {}
        self._cache: dict[Any, np.ndarray] = {}
        if isinstance(belief, str) and belief != "guess":
            raise ValueError(f"fdi belief must be a mode index, a matrix or 'guess', found {belief!r}")
        if belief is not None and not isinstance(belief, (str, int, np.integer)):
            H = np.asarray(belief, float)
            if H.shape != pub.C.shape[1:]:
                raise ValueError(f"fdi belief matrix must have shape {pub.C.shape[1:]}, found {H.shape}")
            self._static: np.ndarray | None = H
        else:
            self._static = None
        self._epoch = None
        self._a = self._injection_for(self._belief_of(start // pub.epoch_length))

    def _belief_of(self, epoch: int) -> int | str:
        if self._static is not None:
            return "static"
        if self.belief == "guess":
            if epoch not in self.guesses:
                p = self.pub.mode_probabilities
                self.guesses[epoch] = int(self._guess_rng.choice(len(p), p=p))
            return self.guesses[epoch]
        return int(self.belief or 0)

    def matrix(self, which: int | str) -> np.ndarray:
        if isinstance(which, str):
            assert self._static is not None  # "static" comes from _belief_of only with a matrix
            return self._static
        result: np.ndarray = self.pub.C[which]
        return result

    def _injection_for(self, which: int | str) -> np.ndarray:
        if which not in self._cache:
            H = self.matrix(which)
            c = stealthy_direction(H, self.sensors, self._ref)
            a = H[list(self.sensors)] @ c
            # scale: sqrt(mean((a_s / sigma_s)^2)) = kappa
            rms = float(np.sqrt(np.mean((a / self._sigma) ** 2)))
            if rms == 0.0:
                raise ValueError(f"the stealthy attack on sensors {list(self.sensors)} changes none of them")
            self._cache[which] = a * (self.kappa / rms)
        return self._cache[which]

    def injection(self, k: int) -> np.ndarray:
        if k < self.start:
            return np.zeros(len(self.sensors))
        return self._injection_for(self._belief_of(k // self.pub.epoch_length)).copy()


# --- design checks for a static plant ------------------------------------------------------------

def is_static(model: Model) -> bool:
    """Every A(j) is the identity (quasi-static state: x_{k+1} = x_k + w)."""
    return bool(np.allclose(model.A, np.eye(model.n)[None], rtol=0.0, atol=1e-12))


def _whitened(model: Model) -> np.ndarray:
    # W = R^-1/2 (R may be full)
    w, V = np.linalg.eigh(model.R)
    result: np.ndarray = (V / np.sqrt(w)) @ V.T
    return result


def _residual_fraction(M: np.ndarray, a: np.ndarray) -> float:
    """||a - M M^+ a|| / ||a|| (least squares, SVD)."""
    if not np.any(a):
        return 0.0
    if M.shape[1] == 0:
        return 1.0
    coef, *_ = np.linalg.lstsq(M, a, rcond=None)
    return float(np.linalg.norm(a - M @ coef) / np.linalg.norm(a))


#: Candidate explanations enumerated at most (above this the exact-explanation analysis is skipped).
MAX_EXPLANATIONS = 2000


def unit_sets(n_units: int, q: int) -> list[tuple[int, ...]]:
    """All unions of at most ``q`` of ``n_units`` units, as tuples of unit indices, smallest first."""
    return [c for r in range(min(q, n_units) + 1) for c in combinations(range(n_units), r)]


def exact_explanations(model: Model, units: list[tuple[int, ...]], seen: Sequence[tuple[int, np.ndarray]], q: int,
                       rtol: float = EXPOSE_RTOL) -> list[tuple[int, ...]]:
    """Unions K' of at most ``q`` units that explain the injections *exactly* over the epochs ``seen``.

    ``seen`` lists (true mode j_e, injection a_e (m,)) of the epochs so far. K' explains them when one
    constant state shift d makes every a_e - H(j_e) d vanish outside K' (the retained meters then read like
    honest meters at the state theta + d, in every epoch): the stacked least-squares residual

        min_d sum_e || S^-1 (a_e - H(j_e) d)_{S \\ K'} ||^2,   S = diag(sigma)

    is zero (relative to the attack's whitened norm, ``rtol``). Such a K' is accepted by every consistency
    test as long as the attack stays as it is, so no test can reject it; a unit is identifiable only if
    every exact explanation contains it (:func:`identifiable_units`). A shift that jumps between epochs is
    not allowed here: under the random-walk state model a jump of the size the attack implies is
    improbable, not impossible, so this is what the data can rule out with high confidence.
    """
    sig = np.sqrt(np.diag(model.R))
    rows = [(model.C[j] / sig[:, None], np.asarray(a, float) / sig) for j, a in seen]
    total = float(np.sqrt(sum(np.sum(b ** 2) for _, b in rows)))
    sets = unit_sets(len(units), q)
    if len(sets) > MAX_EXPLANATIONS:
        raise ValueError(f"{len(sets)} candidate explanations (q = {q} of {len(units)} units) is over the "
                         f"analysis limit {MAX_EXPLANATIONS}")
    if total == 0.0:
        return sets
    out = []
    for K in sets:
        drop = np.zeros(model.m, dtype=bool)
        for u in K:
            drop[list(units[u])] = True
        keep = ~drop
        M = np.vstack([H[keep] for H, _ in rows])
        b = np.concatenate([a[keep] for _, a in rows])
        if not np.any(b):
            out.append(K)
            continue
        coef, *_ = np.linalg.lstsq(M, b, rcond=None)
        if np.linalg.norm(b - M @ coef) <= rtol * total:
            out.append(K)
    return out


def identifiable_units(explanations: Sequence[tuple[int, ...]]) -> list[int]:
    """Units in every exact explanation: what identification by exclusion can name at most (none when no
    explanation of at most q units is exact: then every one of them is rejectable and the rule names
    nothing either)."""
    if not explanations:
        return []
    common = set(explanations[0])
    for K in explanations[1:]:
        common &= set(K)
    return sorted(common)


def attack_table(model: Model, units: list[tuple[int, ...]], belief: np.ndarray,
                 true_modes: Sequence[int], q: int | None = None) -> list[dict[str, Any]]:
    """For each single-state attack a = H' e_i (H' = ``belief``) and each true mode j: the whitened
    fraction of a outside col H(j) (exposure; 0 = invisible) and the units that can be identified at most.

    a = H(j) e_i + delta_j with delta_j = (H' - H(j)) e_i: the data are explained exactly by "state shifted
    by e_i, attack delta_j on supp(delta_j)", so no test can name an attacked unit outside supp(delta_j) (its
    readings are those of an honest meter at the shifted state). The units of supp(delta_j) (a subset of the
    attack's units) bound what an identification can name. The bound is not tight: other exact
    explanations may exist (on case14 the attack on bus 3 is explained exactly both by {bus2, bus3} and by
    {bus3, bus4} in every mode), so per mode the entry also gives ``identifiable_units``, the units every
    exact explanation of at most q units contains (:func:`exact_explanations`), and ``explanations``, how
    many there are. q defaults to the largest number of exposed units over the modes: the smallest q for
    which "state shifted by e_i, the meters of supp(delta_j) lie" (a subset of the attacked units) is a
    candidate, so the false-flag bound of exclusion holds against this attack. A larger q admits more
    exact explanations (on case14 at q = 3, {bus1, bus2, bus4} explains the bus 3 attack too), so fewer
    units are identifiable. Those lists are empty (and ``identifiable_skipped`` says why) when the enumeration would
    exceed :data:`MAX_EXPLANATIONS` candidates.
    """
    W = _whitened(model)
    unit_of = np.empty(model.m, dtype=int)
    for u, ss in enumerate(units):
        unit_of[list(ss)] = u
    rows = []
    for i in range(model.n):
        a = belief[:, i]
        scale = np.max(np.abs(a))
        sens = np.flatnonzero(np.abs(a) > 1e-12 * scale)
        K = sorted({int(unit_of[s]) for s in sens})
        entry: dict[str, Any] = {"state": i, "units": K, "exposure": [], "exposed_units": [],
                                 "identifiable_units": [], "explanations": []}
        for j in true_modes:
            rho = _residual_fraction(W @ model.C[j], W @ a)
            delta = a - model.C[j][:, i]
            D = sorted({int(unit_of[s]) for s in np.flatnonzero(np.abs(delta) > 1e-9 * scale)})
            entry["exposure"].append(rho)
            entry["exposed_units"].append(D if rho > EXPOSE_RTOL else [])
        qi = max((len(D) for D in entry["exposed_units"]), default=0) if q is None else q
        entry["q"] = qi
        skip = len(unit_sets(len(units), qi)) > MAX_EXPLANATIONS
        if skip:
            entry["identifiable_skipped"] = f"over {MAX_EXPLANATIONS} candidate explanations at q = {qi}"
        for j, rho in zip(true_modes, entry["exposure"], strict=True):
            if not skip:
                ex = exact_explanations(model, units, [(j, a)], qi)
                entry["explanations"].append(len(ex))
                entry["identifiable_units"].append(identifiable_units(ex) if rho > EXPOSE_RTOL else [])
        rows.append(entry)
    return rows


def static_checks(model: Model, meta: dict[str, Any] | None = None,
                  units: list[tuple[int, ...]] | None = None) -> list[Check]:
    """Checks that replace the spectral ones when every A(j) = I (see the module docstring)."""
    from .design import Check  # design imports this module
    meta = meta or {}
    units = units or [(s,) for s in range(model.m)]
    l, n = model.n_modes, model.n
    checks = []
    # Composite rank: dim(col H(b) ∩ col H(j)) = rank H(b) + rank H(j) - rank [H(b) H(j)]
    pairs: list[dict[str, Any]] = []
    beliefs: list[tuple[str, np.ndarray]] = []
    if "grid_H_nominal" in meta:
        beliefs.append(("nominal", np.asarray(meta["grid_H_nominal"], float)))
    beliefs += [(f"mode {b}", model.C[b]) for b in range(l)]
    for name, Hb in beliefs:
        for j in range(l):
            if name == f"mode {j}":
                continue
            r = np.linalg.matrix_rank(np.hstack([Hb, model.C[j]]), tol=1e-9 * np.linalg.norm(Hb, 2))
            pairs.append({"belief": name, "true_mode": j, "rank": int(r), "invisible_dim": int(2 * n - r)})
    if pairs:
        worst = min(pairs, key=lambda p: p["rank"])
        checks.append(Check("switching changes col H: rank [H' H(j)] > n for every believed H' != H(j)",
                            worst["rank"] > n, "tolerance (relative 1e-9)",
                            {"n": n, "2n": 2 * n, "m": model.m, "min_rank": worst["rank"], "worst_pair": worst,
                             "complete (rank 2n for every pair: every attack exposed)":
                                 all(p["invisible_dim"] == 0 for p in pairs),
                             "max_invisible_dim": max(p["invisible_dim"] for p in pairs)}))
    else:
        checks.append(Check("switching changes col H (needs >= 2 modes or a recorded nominal H)", False, "exact",
                            {"modes": l, "reason": "one mode and no nominal matrix: nothing switches"}))
    # Single-state attacks, believed H' = nominal (if recorded) else each mode against the others.
    if "grid_H_nominal" in meta:
        Hb, true_modes, who = np.asarray(meta["grid_H_nominal"], float), list(range(l)), "the nominal H"
        same = [j for j in range(l) if np.allclose(model.C[j], Hb)]
        true_modes = [j for j in true_modes if j not in same]
    else:
        Hb, true_modes, who = model.C[0], list(range(1, l)), "mode 0"
    rows = attack_table(model, units, Hb, true_modes) if true_modes else []
    every = sum(1 for r in rows if r["exposure"] and min(r["exposure"]) > EXPOSE_RTOL)
    full = sum(1 for r in rows if r["exposure"] and all(set(D) == set(r["units"]) for D in r["exposed_units"]))
    named = sum(1 for r in rows if r["identifiable_units"] and all(r["identifiable_units"]))
    checks.append(Check(f"single-state stealthy attacks a = H' e_i built for {who}: what switching buys",
                        every > 0, "tolerance (whitened residual fraction 1e-6)",
                        {"attacks": n, "without_switching": {"detectable": 0, "identifiable": 0},
                         "with_switching": {"detectable_in_every_mode": every,
                                            "all_attacked_units_identifiable_in_every_mode": full,
                                            "some_unit_identifiable_within_one_epoch_in_every_mode": named,
                                            "identifiable_at_most": "the units of supp((H' - H(j)) e_i); "
                                            "the other attacked units read like honest meters at the shifted state",
                                            "identifiable_within_one_epoch": "the units every exact explanation "
                                            "of at most q units contains (q = the attack's largest number of exposed "
                                            "units; mtd.fdi.exact_explanations); others only at a switch that "
                                            "breaks a tie"},
                         "true_modes": true_modes, "per_attack": rows}))
    return checks
