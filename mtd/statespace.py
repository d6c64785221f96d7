"""Models from python-control: a list of ``control.StateSpace`` modes -> an mtd model.

Discrete modes are taken as they are; continuous ones are discretised with ``control.c2d(sys, dt, method)``
(zero-order hold by default: A_d = e^{A dt}, B_d = int_0^dt e^{A s} ds B). Every mode must have the same
numbers of states, inputs and outputs and, if discrete, the same sampling time; the feedthrough D must be
zero (the model has y = C x + v). ``(A, B, C, D)`` tuples are accepted too. Errors name the mode and the
matrix (:class:`StateSpaceError` subclasses :class:`mtd.model.ModelError`, a ``ValueError``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from .model import Model, ModelError


class StateSpaceError(ModelError):
    """A state-space mode does not fit (shape, sampling time, feedthrough); the message names it."""


def _matrices(mode: Any, j: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, Any]:
    """(A, B, C, D, dt) of one mode; dt None for a tuple (taken as discrete)."""
    if isinstance(mode, (tuple, list)):
        if len(mode) not in (3, 4):
            raise StateSpaceError(f"mode {j}: a tuple must be (A, B, C) or (A, B, C, D), found {len(mode)} items")
        mats = []
        for name, M in zip("ABCD"[:len(mode)], mode, strict=True):  # D is optional
            try:
                arr = np.atleast_2d(np.array(M, dtype=float))
            except (TypeError, ValueError) as exc:
                raise StateSpaceError(f"mode {j}: {name} is not a numeric matrix: {exc}") from None
            if arr.ndim != 2:
                raise StateSpaceError(f"mode {j}: {name} must be a matrix, found shape {arr.shape}")
            mats.append(arr)
        A, B, C = mats[:3]
        D = mats[3] if len(mats) == 4 else np.zeros((C.shape[0], B.shape[1]))
        return A, B, C, D, None
    for attr in ("A", "B", "C", "D", "dt"):
        if not hasattr(mode, attr):
            raise StateSpaceError(f"mode {j}: expected a control.StateSpace or an (A, B, C[, D]) tuple, "
                                  f"found {type(mode).__name__}")
    return (np.atleast_2d(np.asarray(mode.A, float)), np.atleast_2d(np.asarray(mode.B, float)),
            np.atleast_2d(np.asarray(mode.C, float)), np.atleast_2d(np.asarray(mode.D, float)), mode.dt)


def _check_shapes(j: int, A: np.ndarray, B: np.ndarray, C: np.ndarray, D: np.ndarray) -> None:
    """Mode ``j``'s matrices agree in size and D is zero (mtd models have no feedthrough)."""
    if A.shape[0] != A.shape[1]:
        raise StateSpaceError(f"mode {j}: A must be square, found {A.shape}")
    n = A.shape[0]
    if B.shape[0] != n:
        raise StateSpaceError(f"mode {j}: incompatible dimensions of B; expected ({n}, p) but found {B.shape}")
    if C.shape[1] != n:
        raise StateSpaceError(f"mode {j}: incompatible dimensions of C; expected (m, {n}) but found {C.shape}")
    if D.shape != (C.shape[0], B.shape[1]):
        raise StateSpaceError(f"mode {j}: incompatible dimensions of D; expected {(C.shape[0], B.shape[1])} "
                              f"but found {D.shape}")
    if np.any(D != 0):
        raise StateSpaceError(f"mode {j}: D is nonzero; mtd models have no feedthrough (y = C x + v)")


def discretise(modes: Sequence[Any], dt: float | None = None,
               method: str = "zoh") -> tuple[list[tuple[np.ndarray, np.ndarray, np.ndarray]], float | None]:
    """The modes as discrete (A, B, C, D) with one sampling time; continuous ones through control.c2d."""
    if len(modes) == 0:
        raise StateSpaceError("no modes given")
    out = []
    dts = []
    for j, mode in enumerate(modes):
        A, B, C, D, mdt = _matrices(mode, j)
        _check_shapes(j, A, B, C, D)
        if mdt == 0:        # continuous
            if dt is None:
                raise StateSpaceError(f"mode {j} is continuous-time: give the sampling time dt to discretise it")
            import control

            sysd = control.c2d(control.ss(A, B, C, D), dt, method=method)
            A, B, C = (np.asarray(sysd.A, float), np.asarray(sysd.B, float), np.asarray(sysd.C, float))
            mdt = dt
        elif mdt is not None and mdt is not True:
            if dt is not None and not np.isclose(float(mdt), dt):
                raise StateSpaceError(f"mode {j} is discrete with dt = {mdt:g}, not the requested {dt:g}")
            dts.append(float(mdt))
        out.append((A, B, C))
    ref = out[0]
    for j, (A, B, C) in enumerate(out[1:], start=1):
        for name, M, R in (("A", A, ref[0]), ("B", B, ref[1]), ("C", C, ref[2])):
            if M.shape != R.shape:
                raise StateSpaceError(f"mode {j}: {name} has shape {M.shape}, mode 0 has {R.shape} "
                                      "(every mode needs the same states, inputs and outputs)")
    if dts and not np.allclose(dts, dts[0]):
        raise StateSpaceError(f"discrete modes have different sampling times {sorted(set(dts))}")
    return out, (dt if dt is not None else (dts[0] if dts else None))


def _matrix_option(value: Any, size: int, name: str) -> np.ndarray:
    """A scalar (times I), a vector (diagonal) or a matrix."""
    arr = np.atleast_1d(np.asarray(value, dtype=float))
    if arr.size == 1:
        return float(arr[0]) * np.eye(size)
    if arr.ndim == 1:
        if arr.size != size:
            raise StateSpaceError(f"{name} must have {size} diagonal entries, found {arr.size}")
        return np.diag(arr)
    if arr.shape != (size, size):
        raise StateSpaceError(f"incompatible dimensions of {name}; expected {(size, size)} but found {arr.shape}")
    return arr


def model_from_statespace(modes: Sequence[Any], *, Q: Any = 1.0, R: Any = 1.0, x0: Any = None, P0: Any = 1.0,
                          epoch_length: int | None = None, dt: float | None = None, method: str = "zoh",
                          sensor_names: Sequence[str] = ()) -> tuple[Model, dict[str, Any]]:
    """`mtd model import`: (model, metadata). Q, R, P0: scalar (x I), diagonal or full; x0 default 0;
    epoch_length default 2n."""
    mats, ts = discretise(modes, dt, method)
    A = np.array([m[0] for m in mats])
    B = np.array([m[1] for m in mats])
    C = np.array([m[2] for m in mats])
    n, m = A.shape[1], C.shape[1]
    x0v = np.zeros(n) if x0 is None else np.atleast_1d(np.asarray(x0, float))
    if x0v.size == 1 and n > 1:
        x0v = np.full(n, float(x0v[0]))
    model = Model(A=A, C=C, Q=_matrix_option(Q, n, "Q"), R=_matrix_option(R, m, "R"), x0=x0v,
                  P0=_matrix_option(P0, n, "P0"), epoch_length=epoch_length or 2 * n,
                  B=B if B.shape[2] > 0 else None, sensor_names=tuple(sensor_names))
    meta = {"kind": "python-control", "statespace_dt": np.nan if ts is None else float(ts),
            "statespace_method": method if any(_matrices(md, j)[4] == 0 for j, md in enumerate(modes)) else "none"}
    return model, meta


def load_modes(spec: str) -> list[Any]:
    """``file.py:name`` or ``package.module:name``: the list of modes that attribute holds."""
    import importlib
    import importlib.util
    from pathlib import Path

    target, _, attr = spec.partition(":")
    attr = attr or "modes"
    if target.endswith(".py"):
        path = Path(target)
        if not path.exists():
            raise StateSpaceError(f"modes file not found: {target}")
        mod_spec = importlib.util.spec_from_file_location("_mtd_imported_modes", path)
        assert mod_spec and mod_spec.loader
        module = importlib.util.module_from_spec(mod_spec)
        mod_spec.loader.exec_module(module)
    else:
        module = importlib.import_module(target)
    if not hasattr(module, attr):
        raise StateSpaceError(f"{target} has no attribute {attr!r} (expected a list of StateSpace modes)")
    modes = getattr(module, attr)
    if not isinstance(modes, (list, tuple)):
        raise StateSpaceError(f"{target}:{attr} must be a list of modes, found {type(modes).__name__}")
    return list(modes)
