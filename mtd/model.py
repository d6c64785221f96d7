"""Switched linear models: the model file, its validation, and the paper's example generator.

A model is the set Gamma = {(A(j), C(j))}, j = 0..l-1 of the paper ("Moving Target Approach for
Identification"), with the stochastic part of "False Data Injection Detection":

    x_{k+1} = A_k x_k + B_k u_k + w_k,   y_k = C_k x_k + D d_k + v_k,
    w ~ N(0, Q),  v ~ N(0, R),  x_0 ~ N(x0, P0).

Errors::

    ValueError
     └── ModelError            bad shape, non-finite entry, asymmetric or indefinite covariance
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

FORMAT = "mtd-model/1"


class ModelError(ValueError):
    """A model array has the wrong shape or content; the message names the array."""


def _as_array(value: Any, name: str, ndim: int) -> np.ndarray:
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ModelError(f"{name} is not a numeric array: {exc}") from None
    if arr.ndim != ndim:
        raise ModelError(f"{name} must have {ndim} dimensions, found shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ModelError(f"{name} has non-finite entries")
    arr.setflags(write=False)
    return arr


def _check_shape(arr: np.ndarray, expected: tuple[int, ...], name: str) -> None:
    if arr.shape != expected:
        raise ModelError(f"incompatible dimensions of {name}; expected {expected} but found {arr.shape}")


def _check_covariance(arr: np.ndarray, name: str, *, definite: bool) -> None:
    scale = max(1.0, float(np.max(np.abs(arr))))
    if not np.allclose(arr, arr.T, rtol=0.0, atol=1e-10 * scale):
        raise ModelError(f"{name} is not symmetric (max asymmetry {np.max(np.abs(arr - arr.T)):.3g})")
    eig_min = float(np.min(np.linalg.eigvalsh(arr)))
    if definite and eig_min <= 1e-12 * scale:
        raise ModelError(f"{name} must be positive definite; smallest eigenvalue {eig_min:.3g}")
    if not definite and eig_min < -1e-10 * scale:
        raise ModelError(f"{name} must be positive semidefinite; smallest eigenvalue {eig_min:.3g}")


@dataclass(frozen=True, eq=False)
class Model:
    """A validated switched linear model (immutable arrays).

    Parameters
    ----------
    A : (l, n, n) array_like
        Dynamics of each mode.
    C : (l, m, n) array_like
        Output matrix of each mode; sensor s reads row ``C[j, s]``.
    Q : (n, n) array_like
        Process noise covariance (positive semidefinite).
    R : (m, m) array_like
        Measurement noise covariance (positive definite, may be full: correlated sensors).
    B : (l, n, p) array_like or None
        Input matrix per mode (an (n, p) input is broadcast to every mode).
    x0, P0 : (n,), (n, n) array_like
        Prior mean and covariance of the initial state.
    epoch_length : int
        Steps per epoch N (the mode is constant inside an epoch).
    sensor_names : tuple of str
        One name per sensor (defaults to ``s0 .. s{m-1}``).
    """

    A: np.ndarray
    C: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    x0: np.ndarray
    P0: np.ndarray
    epoch_length: int
    B: np.ndarray | None = None
    sensor_names: tuple[str, ...] = field(default=())

    def __post_init__(self) -> None:
        A = _as_array(self.A, "A", 3)
        l, n, n2 = A.shape
        if n != n2 or l < 1 or n < 1:
            raise ModelError(f"A must have shape (l, n, n) with l, n >= 1, found {A.shape}")
        C = _as_array(self.C, "C", 3)
        if C.shape[0] != l or C.shape[2] != n:
            raise ModelError(f"incompatible dimensions of C; expected ({l}, m, {n}) but found {C.shape}")
        m = C.shape[1]
        Q = _as_array(self.Q, "Q", 2)
        _check_shape(Q, (n, n), "Q")
        _check_covariance(Q, "Q", definite=False)
        R = _as_array(self.R, "R", 2)
        _check_shape(R, (m, m), "R")
        _check_covariance(R, "R", definite=True)
        x0 = _as_array(self.x0, "x0", 1)
        _check_shape(x0, (n,), "x0")
        P0 = _as_array(self.P0, "P0", 2)
        _check_shape(P0, (n, n), "P0")
        _check_covariance(P0, "P0", definite=True)
        B = self.B
        if B is not None:
            B = np.array(B, dtype=float)
            if B.ndim == 2:
                B = np.broadcast_to(B, (l, *B.shape)).copy()
            B = _as_array(B, "B", 3)
            if B.shape[0] != l or B.shape[1] != n:
                raise ModelError(f"incompatible dimensions of B; expected (n, p) or ({l}, {n}, p) "
                                 f"but found {B.shape}")
        N = self.epoch_length
        if isinstance(N, np.ndarray):
            N = N.item()
        if not isinstance(N, (int, np.integer)) or isinstance(N, bool) or int(N) < 1:
            raise ModelError(f"epoch_length must be a positive integer, found {self.epoch_length!r}")
        names = tuple(str(s) for s in self.sensor_names) or tuple(f"s{i}" for i in range(m))
        if len(names) != m:
            raise ModelError(f"sensor_names must have {m} entries, found {len(names)}")
        if len(set(names)) != m:
            raise ModelError("sensor_names must be unique")
        for attr, value in (("A", A), ("C", C), ("Q", Q), ("R", R), ("x0", x0), ("P0", P0), ("B", B),
                            ("epoch_length", int(N)), ("sensor_names", names)):
            object.__setattr__(self, attr, value)

    @property
    def n_modes(self) -> int:
        return int(self.A.shape[0])

    @property
    def n(self) -> int:
        return int(self.A.shape[1])

    @property
    def m(self) -> int:
        return int(self.C.shape[1])

    @property
    def p(self) -> int:
        return 0 if self.B is None else int(self.B.shape[2])

    def with_epoch_length(self, epoch_length: int) -> Model:
        return Model(A=self.A, C=self.C, Q=self.Q, R=self.R, x0=self.x0, P0=self.P0,
                     epoch_length=epoch_length, B=self.B, sensor_names=self.sensor_names)


#: Prefix of the optional metadata keys (what a model was built from); readers of mtd-model/1 that do
#: not know them ignore them, so a file with metadata stays a valid mtd-model/1 file.
META_PREFIX = "meta_"


def save_model(model: Model, path: str | Path, metadata: dict[str, Any] | None = None) -> None:
    """Write ``model`` as an ``.npz`` model file (``format = "mtd-model/1"``).

    ``metadata`` (optional): name -> array-like of numbers or strings, stored as ``meta_<name>``
    (no pickled objects: the file is read with ``allow_pickle=False``).
    """
    arrays: dict[str, Any] = dict(format=np.array(FORMAT), A=model.A, C=model.C, Q=model.Q, R=model.R,
                                  x0=model.x0, P0=model.P0, epoch_length=np.array(model.epoch_length),
                                  sensor_names=np.array(model.sensor_names))
    if model.B is not None:
        arrays["B"] = model.B
    for key, value in (metadata or {}).items():
        arr = np.asarray(value)
        if not key.isidentifier() or arr.dtype == object:
            raise ModelError(f"metadata {key!r} must have an identifier name and a numeric or string value")
        arrays[META_PREFIX + key] = arr
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)


def load_model(path: str | Path) -> Model:
    """Read and validate a model file; errors name the offending array."""
    try:
        with np.load(path, allow_pickle=False) as data:
            content = {key: data[key] for key in data.files}
    except FileNotFoundError:
        raise ModelError(f"model file not found: {path}") from None
    except (OSError, ValueError) as exc:
        raise ModelError(f"{path} is not a readable .npz model file: {exc}") from None
    fmt = str(content.get("format", ""))
    if fmt != FORMAT:
        raise ModelError(f"{path}: format must be {FORMAT!r}, found {fmt!r}")
    missing = [k for k in ("A", "C", "Q", "R", "x0", "P0", "epoch_length") if k not in content]
    if missing:
        raise ModelError(f"{path}: missing arrays {missing}")
    names = content.get("sensor_names")
    return Model(A=content["A"], C=content["C"], Q=content["Q"], R=content["R"], x0=content["x0"],
                 P0=content["P0"], epoch_length=int(content["epoch_length"]), B=content.get("B"),
                 sensor_names=tuple(str(s) for s in names) if names is not None else ())


def load_metadata(path: str | Path) -> dict[str, np.ndarray]:
    """The optional ``meta_*`` arrays of a model file, keyed without the prefix (empty if none)."""
    try:
        with np.load(path, allow_pickle=False) as data:
            return {k[len(META_PREFIX):]: data[k] for k in data.files if k.startswith(META_PREFIX)}
    except FileNotFoundError:
        raise ModelError(f"model file not found: {path}") from None
    except (OSError, ValueError) as exc:
        raise ModelError(f"{path} is not a readable .npz model file: {exc}") from None


def save_model_atomic(model: Model, path: str | Path, metadata: dict[str, Any] | None = None) -> None:
    """:func:`save_model` to a temporary file beside ``path``, then rename: a failure writes nothing."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    try:
        save_model(model, tmp, metadata)
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)


# --- the paper's numerical example ("Numerical Example") -------------------------------------------

#: Nonzero 3x3 blocks of A(j) (1-based block indices, as in the paper).
PAPER_BLOCKS = ((1, 1), (1, 2), (2, 2), (2, 4), (3, 3), (3, 5), (4, 4), (4, 5), (5, 5))


def _scaled_block(rng: np.random.Generator, radius: float, size: int) -> np.ndarray:
    M = rng.uniform(0.0, 1.0, (size, size))
    result: np.ndarray = M * (radius / np.max(np.abs(np.linalg.eigvals(M))))
    return result


def paper_model(seed: int, *, n_modes: int = 7, n_blocks: int = 5, block: int = 3,
                radius_range: tuple[float, float] = (1.02, 1.10), offdiag_radius: float = 0.5,
                spectral_margin: float = 1e-3, min_abs_eig: float = 0.05,
                sensor_groups: int = 2, max_redraws: int = 10_000) -> Model:
    """The paper's example from a seed: l = 7 modes, n = 15 (five 3x3 blocks), m = 10 sensors.

    ``A(j)`` is block upper triangular with the blocks of :data:`PAPER_BLOCKS`; each diagonal block
    is U[0,1] rescaled to its own spectral radius (a distinct value per (mode, block), evenly spaced in
    ``radius_range`` and shuffled), each off-diagonal block to ``offdiag_radius``. A diagonal block
    whose eigenvalues come within ``spectral_margin`` of another mode's eigenvalues, or whose smallest
    eigenvalue modulus is below ``min_abs_eig`` (design recommendations 1 and 5), is redrawn.
    ``C(j) = [C1(j); C2(j)]``, each block diagonal with U[0,1] 1x3 rows, so sensor ``g*5 + b`` of
    group g reads block b. ``Q = U U^T`` and ``R = U U^T`` with U[0,1] entries, ``x0 ~ N(0, I)``,
    ``P0 = I``, ``N = 2n``. ``B = I`` (full actuation) so the stabilizing feedback can be turned on;
    the paper's example has no input.
    """
    rng = np.random.default_rng(seed)
    n = n_blocks * block
    m = sensor_groups * n_blocks
    lo, hi = radius_range
    radii = rng.permutation(np.linspace(lo, hi, n_modes * n_blocks)).reshape(n_modes, n_blocks)
    A = np.zeros((n_modes, n, n))
    accepted: list[list[np.ndarray]] = [[] for _ in range(n_modes)]
    redraws = 0
    for j in range(n_modes):
        for b in range(n_blocks):
            while True:
                D = _scaled_block(rng, radii[j, b], block)
                eig = np.linalg.eigvals(D)
                others = [e for jj in range(n_modes) if jj != j for e in accepted[jj]]
                ok = np.min(np.abs(eig)) >= min_abs_eig
                if ok and others:
                    ok = np.min(np.abs(eig[:, None] - np.concatenate(others)[None, :])) >= spectral_margin
                if ok:
                    break
                redraws += 1
                if redraws > max_redraws:
                    raise ModelError("could not draw a model meeting the design recommendations")
            accepted[j].append(eig)
            A[j, b * block:(b + 1) * block, b * block:(b + 1) * block] = D
        for (bi, bj) in PAPER_BLOCKS:
            if bi != bj:
                A[j, (bi - 1) * block:bi * block, (bj - 1) * block:bj * block] = \
                    _scaled_block(rng, offdiag_radius, block)
    C = np.zeros((n_modes, m, n))
    for j in range(n_modes):
        for g in range(sensor_groups):
            for b in range(n_blocks):
                C[j, g * n_blocks + b, b * block:(b + 1) * block] = rng.uniform(0.0, 1.0, block)
    U = rng.uniform(0.0, 1.0, (n, n))
    Q = U @ U.T
    V = rng.uniform(0.0, 1.0, (m, m))
    R = V @ V.T
    x0 = rng.standard_normal(n)
    names = tuple(f"s{i}" for i in range(m))
    return Model(A=A, C=C, Q=(Q + Q.T) / 2, R=(R + R.T) / 2, x0=x0, P0=np.eye(n), epoch_length=2 * n,
                 B=np.eye(n), sensor_names=names)
