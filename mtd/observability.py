"""Observable and unobservable subspaces of each sensor, decided by structure where exact.

For sensor s the unobservable subspace is the largest A(j)-invariant subspace inside ker C^s(j)
("Robust Estimation and Identification": NS(O^s_{n,j})). Two ways to find it:

* **structure (exact)**: if state coordinate i cannot reach sensor s in the influence graph
  (edge i -> r when some A(j)[r, i] != 0, and i is read when C^s(j)[i] != 0), the column i of every
  observability matrix is exactly zero, whatever the numbers. Those coordinates span an exactly
  unobservable subspace, common to all modes sharing the zero pattern.
* **numeric (tolerance)**: on the coordinates that do reach the sensor, a PBH test
  ``sigma_min([lambda I - A; c]) / ||[A; c]||`` at every eigenvalue lambda decides whether anything
  else is unobservable. PBH is used instead of the powers A^k because the observability matrix of the
  paper's model has relative singular values near 1e-10 (the coupling goes through up to three
  off-diagonal blocks), while PBH stays around 1e-3. If PBH finds a deficiency, the subspace is
  computed numerically by an SVD of the observability matrix with the stated tolerance.
"""

from __future__ import annotations

from dataclasses import dataclass

from typing import cast

import numpy as np
import scipy.linalg as sla

#: Relative tolerance on PBH singular values below which a mode is declared unobservable.
PBH_RTOL = 1e-8


@dataclass(frozen=True, eq=False)
class SensorSubspace:
    """Orthonormal split T_s = [T_uo T_o] of the state space for one sensor.

    ``T_o`` has orthonormal columns spanning a complement of the unobservable subspace, so the
    reduced state is ``zeta = T_o^T x`` ("Robust Estimation and Identification").
    """

    T_uo: np.ndarray
    T_o: np.ndarray
    method: str            # "structure" or "numeric"
    pbh_margin: float      # smallest relative PBH singular value over modes on the observable part
    coordinates: tuple[int, ...] | None  # observable coordinates when found by structure

    @property
    def dim(self) -> int:
        return int(self.T_o.shape[1])


def reachable_coordinates(A: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Boolean mask of the coordinates that structurally reach the output ``c`` in any mode.

    Parameters
    ----------
    A : (l, n, n) array
    c : (l, n) array
        One sensor's row in every mode.
    """
    adj = np.any(A != 0.0, axis=0)          # adj[r, i]: x_i drives x_r
    seen = np.any(c != 0.0, axis=0)
    frontier = seen.copy()
    while frontier.any():
        new = np.any(adj[frontier, :], axis=0) & ~seen
        seen |= new
        frontier = new
    return cast("np.ndarray", seen)


def pbh_margin(A: np.ndarray, c: np.ndarray) -> float:
    """Smallest relative singular value of [lambda I - A; c] over the eigenvalues of A (PBH test)."""
    n = A.shape[0]
    if n == 0:
        return np.inf
    c2 = np.atleast_2d(c)
    scale = np.linalg.norm(np.vstack([A, c2]), 2)
    worst = np.inf
    for lam in np.linalg.eigvals(A):
        M = np.vstack([lam * np.eye(n) - A, c2])
        worst = min(worst, np.linalg.svd(M, compute_uv=False)[-1] / scale)
    return float(worst)


def observability_matrix(A: np.ndarray, c: np.ndarray, steps: int) -> np.ndarray:
    """[c; c A; ...; c A^{steps-1}] for one mode."""
    c2 = np.atleast_2d(c)
    rows = [c2]
    for _ in range(steps - 1):
        rows.append(rows[-1] @ A)
    return np.vstack(rows)


def sensor_subspace(A: np.ndarray, c: np.ndarray, *, rtol: float = PBH_RTOL) -> SensorSubspace:
    """Split the state space for one sensor; see the module docstring for the method.

    Parameters
    ----------
    A : (l, n, n) array
    c : (l, n) array
    """
    l, n, _ = A.shape
    mask = reachable_coordinates(A, c)
    idx = np.flatnonzero(mask)
    margin = min(pbh_margin(A[j][np.ix_(idx, idx)], c[j, idx]) for j in range(l)) if idx.size else np.inf
    eye = np.eye(n)
    if margin > rtol:
        return SensorSubspace(T_uo=eye[:, ~mask], T_o=eye[:, mask], method="structure",
                              pbh_margin=margin, coordinates=tuple(int(i) for i in idx))
    # Numeric fallback: common null space of the observability matrices of all modes.
    # Scaling A(j) by its norm leaves the null space unchanged and keeps the powers bounded.
    O = np.vstack([observability_matrix(A[j] / max(1.0, np.linalg.norm(A[j], 2)), c[j], n) for j in range(l)])
    _, s, Vt = np.linalg.svd(O)
    rank = int(np.sum(s > rtol * s[0])) if s.size and s[0] > 0 else 0
    T_o = Vt[:rank].T
    T_uo = sla.null_space(T_o.T) if rank < n else np.zeros((n, 0))
    return SensorSubspace(T_uo=T_uo, T_o=T_o, method="numeric", pbh_margin=margin, coordinates=None)


def subspaces(A: np.ndarray, C: np.ndarray, *, rtol: float = PBH_RTOL) -> list[SensorSubspace]:
    """:func:`sensor_subspace` for every sensor of the model arrays A (l,n,n), C (l,m,n)."""
    return [sensor_subspace(A, C[:, s, :], rtol=rtol) for s in range(C.shape[1])]


def unobservable_basis_per_mode(A: np.ndarray, c: np.ndarray, *, rtol: float = 1e-9) -> np.ndarray:
    """Numerical NS(O^s_{n}) of one mode from the observability matrix (for cross-checks only)."""
    n = A.shape[0]
    O = observability_matrix(A, c, n)
    _, s, Vt = np.linalg.svd(O)
    rank = int(np.sum(s > rtol * s[0])) if s[0] > 0 else 0
    return Vt[rank:].T
