"""Checkpoint files and skip bookkeeping shared by the sensor and fusion services.

- :func:`save` / :func:`load`: a nested structure of dicts, lists, numbers, strings, None and numpy
  arrays, as msgpack (arrays as raw little-endian bytes, so floats come back bit for bit), written
  atomically: the bytes go to ``<file>.tmp`` which then replaces the file with ``os.replace``. A process
  killed at any instant leaves either the old or the new checkpoint, never a torn one. There is no
  fsync: the faults in scope are process crashes, and the page cache outlives the process.
- :class:`SkipRanges` (from :mod:`mtd.nodes.protocol`): the steps one sensor skipped (predict-only, its reading never arrived), kept as
  merged ``[first, last]`` ranges so a long outage is one entry. Every estimate carries the ranges that
  end within the report horizon (docs/services.md, "Skipped steps and the ledger").
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from mtd.nodes.protocol import SkipRanges

__all__ = ["save", "load", "SkipRanges", "CheckpointError"]

_ND = "__ckpt_nd__"


class CheckpointError(ValueError):
    """A checkpoint file that cannot be read back (wrong format or version)."""


def _enc(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        a = np.ascontiguousarray(obj)
        dt = a.dtype.newbyteorder("<") if a.dtype.byteorder not in ("|", "=") else a.dtype
        return {_ND: 1, "dtype": np.dtype(dt).str, "shape": list(a.shape), "data": a.astype(dt).tobytes()}
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, dict):
        return {str(k): _enc(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_enc(v) for v in obj]
    return obj


def _dec(obj: Any) -> Any:
    if isinstance(obj, dict):
        if obj.get(_ND) == 1:
            return np.frombuffer(obj["data"], dtype=np.dtype(obj["dtype"])).reshape(obj["shape"]).copy()
        return {k: _dec(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_dec(v) for v in obj]
    return obj


def save(path: str | Path, state: dict[str, Any]) -> None:
    """Write ``state`` to ``path`` atomically (tmp file + ``os.replace``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fh:
        fh.write(msgpack.packb(_enc(state), use_bin_type=True))
    os.replace(tmp, path)


def load(path: str | Path) -> dict[str, Any] | None:
    """The state saved at ``path``, or ``None`` if there is no file."""
    try:
        raw = Path(path).read_bytes()
    except FileNotFoundError:
        return None
    try:
        state = _dec(msgpack.unpackb(raw, raw=False, strict_map_key=False))
    except (ValueError, msgpack.ExtraData, msgpack.FormatError, msgpack.StackError) as exc:
        raise CheckpointError(f"{path}: not a checkpoint ({exc})") from exc
    if not isinstance(state, dict):
        raise CheckpointError(f"{path}: not a checkpoint (top level is {type(state).__name__})")
    return state
