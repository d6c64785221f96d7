"""Checkpoint files on the real disk, and skip bookkeeping shared by the sensor and fusion services.

- :class:`FileDisk`: the real-directory implementation of :class:`mtd.storage.Disk` (``os`` calls,
  ``fsync`` on the file and on the directory). ``fsync=False`` turns both syncs into no-ops: the
  baseline of ``bench/durability.py``, never what a service runs.
- :func:`save` / :func:`load`: one sealed checkpoint file (format, tag and sync order in
  :mod:`mtd.storage`): written with :func:`mtd.storage.durable_replace` (tmp, fsync, rename, fsync
  of the directory), so a process *or host* crash at any instant leaves the old or the new checkpoint
  whole, and the new one survives a host crash once :func:`save` returns. :func:`load` raises
  :class:`CheckpointError` for a file changed at rest, written under other keys, or unsealed (an older
  release); the runtime then starts fresh and says so (``checkpoint.refused``).
- :class:`SkipRanges` (from :mod:`mtd.nodes.protocol`): the steps one sensor skipped (predict-only,
  its reading never arrived), kept as merged ``[first, last]`` ranges so a long outage is one entry.
  Every estimate carries the ranges that end within the report horizon (docs/services.md, "Skipped
  steps and the ledger").
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, BinaryIO

from mtd.nodes.protocol import SkipRanges
from mtd.storage import CheckpointError, CheckpointStore

__all__ = ["save", "load", "SkipRanges", "CheckpointError", "FileDisk"]


class FileDisk:
    """A directory as a :class:`mtd.storage.Disk`. Appends keep their file open (one ``open`` per file)."""

    def __init__(self, directory: str | Path, *, fsync: bool = True) -> None:
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.sync = fsync
        self._appends: dict[str, BinaryIO] = {}

    def _path(self, name: str) -> Path:
        if not name or "/" in name or name in (".", ".."):
            raise ValueError(f"a file name without '/', got {name!r}")
        return self.dir / name

    def read(self, name: str) -> bytes | None:
        try:
            return self._path(name).read_bytes()
        except FileNotFoundError:
            return None

    def write(self, name: str, data: bytes) -> None:
        self._drop(name)
        with open(self._path(name), "wb") as fh:
            fh.write(data)

    def append(self, name: str, data: bytes) -> None:
        fh = self._appends.get(name)
        if fh is None:
            fh = self._appends[name] = open(self._path(name), "ab")  # noqa: SIM115 - closed in close()
        fh.write(data)
        fh.flush()

    def fsync(self, name: str) -> None:
        fh = self._appends.get(name)
        if fh is not None:
            fh.flush()
            if self.sync:
                os.fsync(fh.fileno())
            return
        if self.sync:
            fd = os.open(self._path(name), os.O_RDONLY)   # Linux syncs the file's pages from any fd
            try:
                os.fsync(fd)
            finally:
                os.close(fd)

    def rename(self, src: str, dst: str) -> None:
        self._drop(src)
        self._drop(dst)
        os.replace(self._path(src), self._path(dst))

    def fsync_dir(self) -> None:
        if not self.sync:
            return
        fd = os.open(self.dir, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
        try:
            os.fsync(fd)
        finally:
            os.close(fd)

    def _drop(self, name: str) -> None:
        fh = self._appends.pop(name, None)
        if fh is not None:
            fh.close()

    def close(self) -> None:
        for name in list(self._appends):
            self._drop(name)


def save(path: str | Path, state: dict[str, Any], key: bytes, *, fsync: bool = True) -> None:
    """Write ``state`` to ``path``, sealed with ``key``, durably (tmp, fsync, rename, fsync dir)."""
    path = Path(path)
    CheckpointStore(FileDisk(path.parent, fsync=fsync), path.name, key).save(state)


def load(path: str | Path, key: bytes) -> dict[str, Any] | None:
    """The state saved at ``path``, or ``None`` if there is no file.

    Raises
    ------
    CheckpointError
        The file is not a sealed checkpoint, or its MAC does not verify under ``key``.
    """
    path = Path(path)
    loaded = CheckpointStore(FileDisk(path.parent), path.name, key, label=str(path)).load()
    if loaded.refused is not None:
        raise CheckpointError(loaded.refused)
    return loaded.state
