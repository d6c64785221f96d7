"""A node's files at rest: one small disk seam, sealed checkpoints, a chained audit log, a sync policy.

Everything a runtime stores for a node (its checkpoint, fusion's audit rows) goes through
:class:`Store`, which talks to a :class:`Disk` (a directory: ``read``, ``write``, ``append``,
``fsync``, ``rename``, ``fsync_dir``) and to an :class:`AuditSink`. Two disks implement the seam:
``services.checkpoint.FileDisk`` (the real directory, ``os`` calls) and
``mtd.dst.disk.VirtualDisk`` (the in-memory twin of the simulator, which keeps what was synced apart
from what was only written, so a host crash can drop the rest). The algorithms here run unchanged on
both, so the simulator exercises the very order of writes and syncs the services use.

Checkpoint file (``CHECKPOINT_MAGIC`` = ``b"MTDCKPT\\x02"``)::

    magic (8) || tag (32) || payload
    tag     = HMAC-SHA-256(storage key, "mtd/checkpoint\\0" || magic || payload)
    payload = msgpack {"state": msgpack of the node's state (arrays as dtype, shape, little-endian bytes),
                       "audit": [rows, mac of the last row] of the audit log's durable part, or nil,
                       "rows":  the audit rows appended since then (committed right after the file)}

written by :func:`durable_replace`: the bytes to ``<name>.tmp``, fsync it, rename over ``<name>``,
fsync the directory (without the last fsync a host crash may bring the old name back). A file whose
tag does not verify (changed at rest, or written under other keys) or that has no tag (the unsealed
msgpack of releases before this one) is refused: :meth:`Store.resume` says why in one
``checkpoint.refused`` event and the node starts fresh. It is never obeyed.

Audit rows are chained: row i carries ``mac_i = HMAC-SHA-256(storage key, "mtd/audit\\0" || mac_{i-1}
|| canonical(row_i))`` (``mac_{-1}`` 32 zero bytes; ``canonical`` the msgpack list of
:data:`AUDIT_FIELDS`). A changed row fails its own tag; a removed or reordered one breaks the next
row's chain; rows cut off at the end are caught by the audit head each checkpoint carries.
:func:`verify_chain` reports each row that fails, and the reader keeps only the rows that verify.
:class:`AuditFile` stores the rows as frames in an append-only file (the simulator's audit log; the
services keep SQLite, ``services.recording.AuditLog``, with the same tags in a ``mac`` column)::

    frame = b"AR" || length (u32 little-endian) || mac (32) || canonical row (length bytes)

A frame cut short by a crash (the last one, never synced) is dropped when the file is opened, and
said so (``audit.torn``).

Sync policy (write-ahead barrier, group commit; docs/faults.md "Durability"): a ``Checkpoint``
action only encodes the state and an ``Audit`` row is appended uncommitted; at the next barrier,
which the runtime puts before anything leaves the process (a publication, a reply) and at the end,
the newest checkpoint is written with :func:`durable_replace`, carrying the rows appended since the
last barrier, then those rows are committed. So nothing leaves the process before what the node
stored ahead of it is on disk, a burst of steps costs one checkpoint and one commit, and a crash
between the two writes loses no row (a resume appends the carried rows again). A checkpoint or audit
row is *acknowledged* once the process has published anything after the node emitted it; a host
crash loses only what was not acknowledged.

Exceptions::

    ValueError
    └── StorageError         a stored file cannot be used
        └── CheckpointError  not a checkpoint, an older format, or its tag does not verify
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import struct
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import msgpack
import numpy as np

from mtd.nodes.actions import Log

__all__ = ["Disk", "durable_replace", "StorageError", "CheckpointError", "CHECKPOINT_MAGIC", "AUDIT_FIELDS",
           "AuditHead", "AuditProblem", "AuditScan", "AuditSink", "AuditFile", "CheckpointStore", "Loaded", "Store",
           "seal_checkpoint", "open_checkpoint", "audit_fields", "audit_key", "row_mac", "verify_chain", "GENESIS",
           "encode_state", "decode_state"]

CHECKPOINT_MAGIC = b"MTDCKPT\x02"
TAG_SIZE = 32
#: The mac before the first audit row.
GENESIS = bytes(TAG_SIZE)
_CKPT_LABEL = b"mtd/checkpoint\x00"
_AUDIT_LABEL = b"mtd/audit\x00"
_FRAME = b"AR"
_FRAME_HEAD = struct.Struct("<2sI")
#: An audit row larger than this is not a row (a frame length past it is corruption, not a row).
MAX_ROW = 1 << 20
#: The columns of an audit row, in the order they are tagged.
AUDIT_FIELDS = ("step", "time", "sensor", "action", "reason", "statistic", "threshold", "detail")
_ND = "__ckpt_nd__"


class StorageError(ValueError):
    """A stored file cannot be used; the message names it and says why."""


class CheckpointError(StorageError):
    """A checkpoint that is not restored: not a checkpoint, an older format, or a tag that fails."""


# --------------------------------------------------------------------------- the disk seam


class Disk(Protocol):
    """One directory of plain files named without ``/``. Nothing is durable until synced."""

    def read(self, name: str) -> bytes | None:
        """The file's current contents, or None if there is no such file."""

    def write(self, name: str, data: bytes) -> None:
        """Create or truncate ``name`` and write ``data`` (not durable)."""

    def append(self, name: str, data: bytes) -> None:
        """Append ``data`` to ``name``, creating it (not durable)."""

    def fsync(self, name: str) -> None:
        """Make the contents of ``name`` durable (not its directory entry)."""

    def rename(self, src: str, dst: str) -> None:
        """Atomically replace ``dst`` by ``src`` (not durable until :meth:`fsync_dir`)."""

    def fsync_dir(self) -> None:
        """Make the directory's entries (creations, renames) durable."""


def durable_replace(disk: Disk, name: str, data: bytes) -> None:
    """Replace ``name`` by ``data`` so that a crash at any point leaves the old or the new file whole,
    and the new one survives a host crash once this returns: write tmp, fsync it, rename, fsync dir."""
    tmp = name + ".tmp"
    disk.write(tmp, data)
    disk.fsync(tmp)
    disk.rename(tmp, name)
    disk.fsync_dir()


# --------------------------------------------------------------------------- checkpoint codec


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


def encode_state(state: Mapping[str, Any]) -> bytes:
    """msgpack of a nested structure of dicts, lists, numbers, strings, None and numpy arrays (arrays
    as raw little-endian bytes, so floats come back bit for bit)."""
    out: bytes = msgpack.packb(_enc(dict(state)), use_bin_type=True)
    return out


def decode_state(raw: bytes) -> Any:
    """The inverse of :func:`encode_state` (raises msgpack's errors on bytes that are not msgpack)."""
    return _dec(msgpack.unpackb(raw, raw=False, strict_map_key=False))


@dataclass(frozen=True)
class AuditHead:
    """How far an audit log reached: its number of rows and the mac of the last one."""

    rows: int
    mac: bytes


def seal_checkpoint(key: bytes, state: Mapping[str, Any] | bytes, audit: AuditHead | None = None,
                    rows: Sequence[Mapping[str, Any]] = ()) -> bytes:
    """The checkpoint file's bytes: magic || HMAC tag || payload (module docstring). ``state`` is the
    node's state, or its :func:`encode_state` bytes; ``rows``: audit rows not yet durable in the log,
    which a resume appends again."""
    raw = state if isinstance(state, bytes) else encode_state(state)
    payload: bytes = msgpack.packb({"state": raw, "audit": None if audit is None else [audit.rows, audit.mac],
                                    "rows": [dict(r) for r in rows]}, use_bin_type=True)
    tag = hmac.new(key, _CKPT_LABEL + CHECKPOINT_MAGIC + payload, hashlib.sha256).digest()
    return CHECKPOINT_MAGIC + tag + payload


@dataclass(frozen=True, kw_only=True)
class Loaded:
    """A checkpoint read back: the state (None: none, or refused, and then why), the audit log's
    durable head when it was written, and the audit rows it carries (not yet durable then)."""

    state: dict[str, Any] | None
    audit: AuditHead | None = None
    rows: tuple[dict[str, Any], ...] = ()
    refused: str | None = None


def open_checkpoint(key: bytes, raw: bytes, *, name: str = "checkpoint") -> Loaded:
    """The state, audit head and carried rows of a sealed checkpoint.

    Raises
    ------
    CheckpointError
        If ``raw`` is not a sealed checkpoint of this release (the message says whether it is an
        older unsealed one), or its tag does not verify under ``key`` (changed at rest, or written
        under other keys).
    """
    if not raw.startswith(CHECKPOINT_MAGIC):
        if raw[:1] and (0x80 <= raw[0] <= 0x8F or raw[0] in (0xDE, 0xDF)):
            raise CheckpointError(f"{name}: an unsealed checkpoint of an older release (no MAC): not restored")
        raise CheckpointError(f"{name}: not a checkpoint (no {CHECKPOINT_MAGIC!r} header)")
    head_len = len(CHECKPOINT_MAGIC)
    tag, payload = raw[head_len:head_len + TAG_SIZE], raw[head_len + TAG_SIZE:]
    want = hmac.new(key, _CKPT_LABEL + CHECKPOINT_MAGIC + payload, hashlib.sha256).digest()
    if len(tag) != TAG_SIZE or not hmac.compare_digest(tag, want):
        raise CheckpointError(f"{name}: MAC does not verify (changed at rest, or written under other keys): "
                              "not restored")
    try:
        doc = msgpack.unpackb(payload, raw=False, strict_map_key=False)
        state = decode_state(doc["state"])
    except (ValueError, TypeError, KeyError, msgpack.ExtraData, msgpack.FormatError,
            msgpack.StackError) as exc:   # pragma: no cover - a verified tag over bytes we did not write
        raise CheckpointError(f"{name}: tag verifies but the payload does not decode ({exc})") from exc
    if not isinstance(state, dict):
        raise CheckpointError(f"{name}: tag verifies but the payload holds no state")
    head = doc.get("audit")
    return Loaded(state=state, audit=None if head is None else AuditHead(int(head[0]), bytes(head[1])),
                  rows=tuple(dict(r) for r in doc.get("rows", ())))


class CheckpointStore:
    """The checkpoint file ``name`` on ``disk``, sealed with ``key``."""

    def __init__(self, disk: Disk, name: str, key: bytes, *, label: str | None = None) -> None:
        if len(key) < 16:
            raise ValueError("a storage key must be at least 16 bytes")
        self.disk, self.name, self.key = disk, name, key
        self.label = label or name          # how messages name the file (e.g. its full path)

    def save(self, state: Mapping[str, Any] | bytes, audit: AuditHead | None = None,
             rows: Sequence[Mapping[str, Any]] = ()) -> None:
        durable_replace(self.disk, self.name, seal_checkpoint(self.key, state, audit, rows))

    def load(self) -> Loaded:
        raw = self.disk.read(self.name)
        if raw is None:
            return Loaded(state=None)
        try:
            return open_checkpoint(self.key, raw, name=self.label)
        except CheckpointError as exc:
            return Loaded(state=None, refused=str(exc))


# --------------------------------------------------------------------------- audit rows


def audit_key(row: Mapping[str, Any]) -> tuple[int, int | None, str, str]:
    """The identity of an event: (step, sensor, action, reason), the audit log's unique index."""
    sensor = row.get("sensor")
    return int(row["step"]), None if sensor is None else int(sensor), str(row["action"]), str(row["reason"])


def audit_fields(row: Mapping[str, Any]) -> tuple[Any, ...]:
    """A row's values in :data:`AUDIT_FIELDS` order, as SQLite gives them back (int, float, str or None)."""
    def num(x: Any) -> float | None:
        return None if x is None else float(x)
    sensor = row.get("sensor")
    return (int(row["step"]), float(row["time"]), None if sensor is None else int(sensor), str(row["action"]),
            str(row["reason"]), num(row.get("statistic")), num(row.get("threshold")), str(row.get("detail") or ""))


def row_mac(key: bytes, prev: bytes, fields: Sequence[Any]) -> bytes:
    """mac_i = HMAC-SHA-256(key, "mtd/audit\\0" || mac_{i-1} || msgpack(fields))."""
    body: bytes = msgpack.packb(list(fields), use_bin_type=True)
    return hmac.new(key, _AUDIT_LABEL + prev + body, hashlib.sha256).digest()


@dataclass(frozen=True)
class AuditProblem:
    """One row (0-based position in the log) that is not kept: ``tampered`` (its tag fails: changed, or
    a row before it removed or changed), ``unsealed`` (no tag: an older release), ``torn`` (a frame cut
    short at the end), ``unreadable`` (framing broken from here on)."""

    index: int
    kind: str
    detail: str = ""


@dataclass
class AuditScan:
    """Every row read back: ``rows`` the ones that verify (in order, with ``index``), ``problems`` the
    others, ``macs`` the stored mac of every row (None: unsealed), ``torn_bytes`` cut at the end."""

    rows: list[dict[str, Any]] = field(default_factory=list)
    problems: list[AuditProblem] = field(default_factory=list)
    macs: list[bytes | None] = field(default_factory=list)
    torn_bytes: int = 0

    @property
    def head(self) -> AuditHead:
        return AuditHead(len(self.macs), next((m for m in reversed(self.macs) if m is not None), GENESIS))


def verify_chain(key: bytes, stored: Iterable[tuple[Sequence[Any], bytes | None]]) -> AuditScan:
    """Check each (fields, stored mac) in order against the chain (the previous row's *stored* mac,
    so one changed row is reported alone and a removed one breaks only the row after it)."""
    scan = AuditScan()
    prev = GENESIS
    for i, (fields, mac) in enumerate(stored):
        scan.macs.append(mac)
        if mac is None:
            scan.problems.append(AuditProblem(i, "unsealed", "no mac: written by an older release"))
            continue
        if hmac.compare_digest(row_mac(key, prev, fields), mac):
            scan.rows.append({"index": i, **dict(zip(AUDIT_FIELDS, fields, strict=True))})
        else:
            scan.problems.append(AuditProblem(i, "tampered", "mac does not verify: this row, or the one "
                                                             "before it, was changed or removed"))
        prev = mac
    return scan


class AuditSink(Protocol):
    """An append-only audit log as :class:`Store` uses it."""

    def add(self, row: Mapping[str, Any]) -> bool:
        """Append one event (not yet durable); False if that event is already in the log."""

    def sync(self) -> None:
        """Make every appended row durable."""

    def head(self) -> AuditHead:
        """Rows and last mac of the log as appended so far."""

    def scan(self) -> AuditScan:
        """Read every row back and verify it."""


class AuditFile:
    """Audit rows as chained frames in the append-only file ``name`` on ``disk`` (module docstring).

    Opening reads the file back: a torn last frame is cut off (the file rewritten without it, durably)
    and reported in :attr:`opened`; the events already there (verified or not, as SQLite's unique
    index would) are not appended again. ``clock`` gives each row's ``time``.
    """

    def __init__(self, disk: Disk, name: str, key: bytes, clock: Callable[[], float]) -> None:
        self.disk, self.name, self.key, self.clock = disk, name, key, clock
        raw = disk.read(name)
        self._new = raw is None                  # its directory entry must be synced with its first rows
        self.opened, keys = self._parse(raw or b"")
        if self.opened.torn_bytes:
            assert raw is not None
            durable_replace(disk, name, raw[:len(raw) - self.opened.torn_bytes])
        self._head = self.opened.head
        self._seen = set(keys)
        self._appended = False

    def _parse(self, raw: bytes) -> tuple[AuditScan, list[tuple[int, int | None, str, str]]]:
        stored: list[tuple[Sequence[Any], bytes | None]] = []
        keys: list[tuple[int, int | None, str, str]] = []
        pos, unreadable = 0, None
        while pos < len(raw):
            if len(raw) - pos < _FRAME_HEAD.size + TAG_SIZE:
                break                                            # torn inside the frame header
            magic, length = _FRAME_HEAD.unpack_from(raw, pos)
            if magic != _FRAME or length > MAX_ROW:
                unreadable = pos
                break
            end = pos + _FRAME_HEAD.size + TAG_SIZE + length
            if end > len(raw):
                break                                            # torn inside the row
            mac = raw[pos + _FRAME_HEAD.size:pos + _FRAME_HEAD.size + TAG_SIZE]
            fields: Sequence[Any]
            try:
                fields = msgpack.unpackb(raw[end - length:end], raw=False)
                keys.append(audit_key(dict(zip(AUDIT_FIELDS, fields, strict=True))))
            except (ValueError, TypeError, KeyError, msgpack.ExtraData, msgpack.FormatError, msgpack.StackError):
                fields = [None] * len(AUDIT_FIELDS)              # a body changed past decoding: its mac fails
            stored.append((fields, mac))
            pos = end
        scan = verify_chain(self.key, stored)
        if unreadable is not None:
            scan.problems.append(AuditProblem(len(stored), "unreadable",
                                              f"framing broken at byte {unreadable}: the rest is not read"))
        elif pos < len(raw):
            scan.torn_bytes = len(raw) - pos
            scan.problems.append(AuditProblem(len(stored), "torn",
                                              f"last frame cut short ({scan.torn_bytes} bytes dropped)"))
        return scan, keys

    def add(self, row: Mapping[str, Any]) -> bool:
        ident = audit_key(row)
        if ident in self._seen:
            return False
        fields = audit_fields({**row, "time": self.clock()})
        mac = row_mac(self.key, self._head.mac, fields)
        body: bytes = msgpack.packb(list(fields), use_bin_type=True)
        self.disk.append(self.name, _FRAME_HEAD.pack(_FRAME, len(body)) + mac + body)
        self._head = AuditHead(self._head.rows + 1, mac)
        self._seen.add(ident)
        self._appended = True
        return True

    def sync(self) -> None:
        if not self._appended:
            return
        self.disk.fsync(self.name)
        if self._new:
            self.disk.fsync_dir()
            self._new = False
        self._appended = False

    def head(self) -> AuditHead:
        return self._head

    def scan(self) -> AuditScan:
        return self._parse(self.disk.read(self.name) or b"")[0]


# --------------------------------------------------------------------------- the policy


class Store:
    """What a runtime does with a node's ``Checkpoint`` and ``Audit`` actions (module docstring).

    ``checkpoints`` or ``audit`` may be None (nothing of that kind is kept). Call :meth:`resume` once
    before the node starts, :meth:`barrier` before anything leaves the process, :meth:`close` at
    the end. :meth:`checkpoint` only encodes the state (so later changes to the node's arrays cannot
    reach it); the barrier writes the newest one, with the audit rows appended since the last
    barrier inside it, then commits those rows. A runtime that delays its publications to the end of
    a burst of messages (``services.runtime``) so writes one checkpoint and one commit per burst.
    """

    def __init__(self, checkpoints: CheckpointStore | None, audit: AuditSink | None) -> None:
        self.checkpoints, self.audit_log = checkpoints, audit
        self.pending: bytes | None = None          # the newest checkpoint, encoded, not yet written
        self.unsynced: list[dict[str, Any]] = []   # audit rows appended since the last barrier
        self.durable = audit.head() if audit is not None else None
        self.syncs = 0                             # barriers that wrote or committed something

    def resume(self, opened: AuditScan | None = None) -> tuple[dict[str, Any] | None, list[Log]]:
        """The checkpoint to restore (None: start fresh) and the events that say what was found:
        ``checkpoint.refused`` (and why), ``audit.refused`` (the rows that fail), ``audit.torn`` (a
        cut-short last row dropped), ``audit.behind_checkpoint`` (rows the checkpoint saw are gone),
        ``audit.recovered`` (rows the checkpoint carried were missing from the log, now appended).
        ``opened``: the audit log's scan when it was opened, if the sink made one."""
        logs: list[Log] = []
        scan = None
        if self.audit_log is not None:
            scan = opened if opened is not None else self.audit_log.scan()
            bad = [p for p in scan.problems if p.kind != "torn"]
            if bad:
                logs.append(Log("audit.refused", logging.ERROR, {
                    "rows": [p.index for p in bad], "kinds": sorted({p.kind for p in bad}),
                    "why": bad[0].detail, "kept": len(scan.rows)}))
            torn = [p for p in scan.problems if p.kind == "torn"]
            if torn:
                logs.append(Log("audit.torn", logging.WARNING, {"row": torn[0].index, "why": torn[0].detail}))
        if self.checkpoints is None:
            return None, logs
        loaded = self.checkpoints.load()
        if loaded.refused is not None:
            logs.append(Log("checkpoint.refused", logging.ERROR, {"why": loaded.refused, "start": "fresh"}))
            return None, logs
        if loaded.audit is not None and scan is not None:
            want = loaded.audit
            if want.rows == 0:
                have: bytes | None = GENESIS
            else:
                have = scan.macs[want.rows - 1] if want.rows <= len(scan.macs) else None
            if have != want.mac:
                logs.append(Log("audit.behind_checkpoint", logging.ERROR, {
                    "checkpoint_rows": want.rows, "log_rows": len(scan.macs),
                    "why": "the audit log lost or changed rows that were durable before the checkpoint"}))
        if loaded.rows and self.audit_log is not None:
            again = sum(self.audit_log.add(row) for row in loaded.rows)
            self.audit_log.sync()
            self.durable = self.audit_log.head()
            if again:
                logs.append(Log("audit.recovered", logging.WARNING, {
                    "rows": again, "why": "rows the checkpoint carried were not in the log (a host crash)"}))
        return loaded.state, logs

    def audit(self, row: Mapping[str, Any]) -> bool:
        if self.audit_log is None:
            return True
        added = self.audit_log.add(row)
        if added:
            self.unsynced.append(dict(row))
        return added

    def checkpoint(self, state: Mapping[str, Any]) -> None:
        if self.checkpoints is not None:
            self.pending = encode_state(state)

    def barrier(self) -> None:
        """Make what the node stored so far durable: the newest checkpoint (carrying the rows not yet
        committed, and the log's durable head), then the rows."""
        if self.pending is None and not self.unsynced:
            return
        if self.pending is not None and self.checkpoints is not None:
            self.checkpoints.save(self.pending, self.durable, self.unsynced)
            self.pending = None
        if self.unsynced and self.audit_log is not None:
            self.audit_log.sync()
            self.durable = self.audit_log.head()
            self.unsynced = []
        self.syncs += 1

    def close(self) -> None:
        self.barrier()
