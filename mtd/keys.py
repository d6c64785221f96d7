"""Key material: a root secret, per-node keys derived from it with HKDF, and node key files.

Every key is HKDF-SHA256 (no salt, 32 bytes) of the 32-byte root secret with a label:

=========================  ==========================================  ===========================
key                        HKDF info                                    held by
=========================  ==========================================  ===========================
MAC key of node ``X``      ``b"mtd/mac/" + X``                          ``X`` and the nodes that
                                                                        verify ``X`` (:data:`VERIFIES`)
schedule AEAD key          ``b"mtd/schedule/aead"``                     plant, sensors, fusion,
                                                                        scheduler
schedule secret            ``b"mtd/schedule/modes"``                    scheduler only
=========================  ==========================================  ===========================

A node's role is the part of its id before the first ``"-"`` (``"sensor-3"`` has role ``"sensor"``).
The only file functions are the explicit :func:`init_keys`, :func:`save_node_keys`,
:func:`load_node_keys` and :func:`load_root`; files are JSON with hex strings, mode 0600, in a 0700
directory, and loading refuses a file that the group or others can read.

Exceptions
----------
::

    ValueError
    └── KeyFileError     a key file that cannot be written, read or trusted; .path names it
"""

from __future__ import annotations

import json
import os
import re
import secrets
import stat
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.kdf.hkdf import HKDF

__all__ = [
    "KEY_SIZE",
    "ROLES",
    "VERIFIES",
    "AEAD_ROLES",
    "SECRET_ROLES",
    "KeyFileError",
    "NodeKeys",
    "new_root",
    "role",
    "mac_key",
    "schedule_aead_key",
    "schedule_secret",
    "node_keys",
    "default_nodes",
    "init_keys",
    "save_node_keys",
    "load_node_keys",
    "load_root",
]

KEY_SIZE = 32
ROOT_FILE = "root.key"
ROOT_FORMAT = "mtd-root-key"
NODE_FORMAT = "mtd-node-key"
FILE_VERSION = 1
MAX_FILE_SIZE = 1 << 20

#: Roles, and the roles whose messages each role verifies.
VERIFIES: Mapping[str, frozenset[str]] = MappingProxyType(
    {
        "sensor": frozenset({"plant", "scheduler"}),
        "fusion": frozenset({"sensor", "plant", "scheduler", "operator"}),
        "plant": frozenset({"scheduler", "fusion"}),
        "scheduler": frozenset({"operator", "plant"}),
        "observer": frozenset({"fusion"}),
        "operator": frozenset(),
    }
)
ROLES = frozenset(VERIFIES)
#: Roles that must know the current mode, so hold the schedule AEAD key.
AEAD_ROLES = frozenset({"plant", "sensor", "fusion", "scheduler"})
#: Roles that compute the mode schedule, so hold the schedule secret.
SECRET_ROLES = frozenset({"scheduler"})

_NODE_ID = re.compile(r"[a-z][a-z0-9]*(-[a-z0-9]+)*")
_MAX_NODE_LEN = 64


class KeyFileError(ValueError):
    """A key file cannot be written, read or trusted.

    Parameters
    ----------
    path : Path
        The file (or directory) concerned.
    message : str
        What is wrong, naming the field where there is one.
    """

    def __init__(self, path: Path, message: str) -> None:
        self.path = Path(path)
        super().__init__(f"{path}: {message}")


def role(node_id: str) -> str:
    """Role of a node id: the part before the first ``"-"``.

    Raises
    ------
    ValueError
        If ``node_id`` is not lowercase letters, digits and single dashes, or its role is unknown.
    """
    if not isinstance(node_id, str) or len(node_id) > _MAX_NODE_LEN or _NODE_ID.fullmatch(node_id) is None:
        raise ValueError(f"node id {node_id!r} must look like 'fusion' or 'sensor-3'")
    name = node_id.split("-", 1)[0]
    if name not in ROLES:
        raise ValueError(f"node id {node_id!r} has unknown role {name!r}, expected one of {sorted(ROLES)}")
    return name


def _derive(root: bytes, info: bytes) -> bytes:
    if not isinstance(root, bytes) or len(root) != KEY_SIZE:
        raise ValueError(f"root secret must be {KEY_SIZE} bytes")
    return HKDF(algorithm=hashes.SHA256(), length=KEY_SIZE, salt=None, info=info).derive(root)


def new_root() -> bytes:
    """A fresh 32-byte root secret from the OS CSPRNG."""
    return secrets.token_bytes(KEY_SIZE)


def mac_key(root: bytes, node_id: str) -> bytes:
    """MAC key of ``node_id``: HKDF-SHA256(root, info=b"mtd/mac/" + node_id), 32 bytes."""
    role(node_id)
    return _derive(root, b"mtd/mac/" + node_id.encode("ascii"))


def schedule_aead_key(root: bytes) -> bytes:
    """Key that encrypts the mode in switching commands (info b"mtd/schedule/aead")."""
    return _derive(root, b"mtd/schedule/aead")


def schedule_secret(root: bytes) -> bytes:
    """Secret the mode schedule is computed from (info b"mtd/schedule/modes")."""
    return _derive(root, b"mtd/schedule/modes")


@dataclass(frozen=True)
class NodeKeys:
    """The keys one node holds. ``repr`` shows no key material.

    Parameters
    ----------
    node : str
        Node id.
    mac : bytes
        The node's own MAC key, for tagging what it sends.
    verify : Mapping[str, bytes]
        MAC keys of the sources the node accepts messages from.
    schedule_aead : bytes or None
        Schedule AEAD key, for roles in :data:`AEAD_ROLES`.
    schedule_secret : bytes or None
        Schedule secret, for roles in :data:`SECRET_ROLES`.
    """

    node: str
    mac: bytes = field(repr=False)
    verify: Mapping[str, bytes] = field(repr=False)
    schedule_aead: bytes | None = field(repr=False)
    schedule_secret: bytes | None = field(repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "verify", MappingProxyType(dict(self.verify)))

    @property
    def role(self) -> str:
        """The node's role."""
        return role(self.node)

    def keyring(self) -> Mapping[str, bytes]:
        """Source id -> MAC key for :func:`mtd.wire.decode`: the verify keys and the node's own."""
        return MappingProxyType({**self.verify, self.node: self.mac})


def _check_nodes(nodes: Sequence[str]) -> list[str]:
    nodes = list(nodes)
    for node in nodes:
        role(node)
    if len(set(nodes)) != len(nodes):
        raise ValueError(f"node ids must be unique, got {nodes}")
    if ROOT_FILE.removesuffix(".key") in nodes:
        raise ValueError("'root' cannot be a node id")
    return nodes


def node_keys(root: bytes, node: str, nodes: Sequence[str]) -> NodeKeys:
    """Derive the keys that ``node`` holds in a deployment of ``nodes``.

    Parameters
    ----------
    root : bytes
        The 32-byte root secret.
    node : str
        The node, one of ``nodes``.
    nodes : Sequence[str]
        All node ids of the deployment; ``node`` verifies those whose role it verifies.

    Returns
    -------
    NodeKeys
    """
    nodes = _check_nodes(nodes)
    if node not in nodes:
        raise ValueError(f"node {node!r} is not in {nodes}")
    mine = role(node)
    verify = {
        other: mac_key(root, other) for other in nodes if other != node and role(other) in VERIFIES[mine]
    }
    return NodeKeys(
        node=node,
        mac=mac_key(root, node),
        verify=verify,
        schedule_aead=schedule_aead_key(root) if mine in AEAD_ROLES else None,
        schedule_secret=schedule_secret(root) if mine in SECRET_ROLES else None,
    )


def default_nodes(n_sensors: int) -> list[str]:
    """Node ids of the standard deployment: plant, fusion, scheduler, operator, observer, sensor-0..."""
    if isinstance(n_sensors, bool) or not isinstance(n_sensors, int) or n_sensors < 1:
        raise ValueError(f"n_sensors must be an int >= 1, got {n_sensors!r}")
    return ["plant", "fusion", "scheduler", "operator", "observer"] + [
        f"sensor-{i}" for i in range(n_sensors)
    ]


# --------------------------------------------------------------------------- files


def _hex(key: bytes | None) -> str | None:
    return None if key is None else key.hex()


def _write_private(path: Path, content: bytes, *, overwrite: bool) -> None:
    """Write ``content`` to a new file of mode 0600; with ``overwrite``, atomically replace."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0)
    target = path.with_name(path.name + ".tmp") if overwrite else path
    if overwrite and target.exists():
        target.unlink()
    try:
        fd = os.open(target, flags, 0o600)
    except FileExistsError as exc:
        raise KeyFileError(path, "already exists; refusing to overwrite (pass overwrite=True)") from exc
    try:
        os.fchmod(fd, 0o600)  # the umask can only remove bits; make the mode exact
        with os.fdopen(fd, "wb") as f:
            f.write(content)
            f.flush()
            os.fsync(f.fileno())
    except BaseException:
        target.unlink(missing_ok=True)
        raise
    if overwrite:
        os.replace(target, path)


def _private_dir(directory: Path) -> None:
    directory.mkdir(mode=0o700, parents=True, exist_ok=True)
    mode = stat.S_IMODE(directory.stat().st_mode)
    if mode & 0o077:
        raise KeyFileError(directory, f"key directory has mode {mode:04o}; run chmod 700 on it")


def save_node_keys(path: Path, keys: NodeKeys, *, overwrite: bool = False) -> Path:
    """Write one node's keys to ``path`` (JSON, mode 0600).

    Raises
    ------
    KeyFileError
        If ``path`` exists and ``overwrite`` is false.
    """
    path = Path(path)
    doc = {
        "format": NODE_FORMAT,
        "version": FILE_VERSION,
        "node": keys.node,
        "mac": keys.mac.hex(),
        "verify": {node: key.hex() for node, key in sorted(keys.verify.items())},
        "schedule_aead": _hex(keys.schedule_aead),
        "schedule_secret": _hex(keys.schedule_secret),
    }
    _write_private(path, (json.dumps(doc, indent=2) + "\n").encode(), overwrite=overwrite)
    return path


def init_keys(directory: Path, nodes: Sequence[str], *, overwrite: bool = False) -> list[Path]:
    """Create a root secret and one key file per node.

    Parameters
    ----------
    directory : Path
        Created with mode 0700 if missing; refused if the group or others have access to it.
    nodes : Sequence[str]
        Node ids, e.g. :func:`default_nodes`.
    overwrite : bool, optional
        Replace existing files (atomically, each one). Without it nothing is written if any of the
        files exists.

    Returns
    -------
    list of Path
        ``root.key`` first, then ``<node>.key`` in the order of ``nodes``.

    Raises
    ------
    KeyFileError
        If a file exists and ``overwrite`` is false, or the directory is not private.
    ValueError
        If a node id is invalid or repeated.
    """
    nodes = _check_nodes(nodes)
    directory = Path(directory)
    _private_dir(directory)
    paths = [directory / ROOT_FILE] + [directory / f"{node}.key" for node in nodes]
    if not overwrite:
        existing = [p.name for p in paths if p.exists() or p.is_symlink()]
        if existing:
            raise KeyFileError(directory, f"key files already exist: {existing}; refusing to overwrite")
    root = new_root()
    doc = {"format": ROOT_FORMAT, "version": FILE_VERSION, "root": root.hex()}
    _write_private(paths[0], (json.dumps(doc, indent=2) + "\n").encode(), overwrite=overwrite)
    for node, path in zip(nodes, paths[1:], strict=True):
        save_node_keys(path, node_keys(root, node, nodes), overwrite=overwrite)
    return paths


def _read_private(path: Path) -> dict[str, Any]:
    path = Path(path)
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
    except OSError as exc:
        raise KeyFileError(path, f"cannot open: {exc.strerror}") from exc
    with os.fdopen(fd, "rb") as f:
        info = os.fstat(f.fileno())
        mode = stat.S_IMODE(info.st_mode)
        if not stat.S_ISREG(info.st_mode):
            raise KeyFileError(path, "not a regular file")
        if mode & 0o077:
            raise KeyFileError(path, f"readable by group or others (mode {mode:04o}); run chmod 600 on it")
        content = f.read(MAX_FILE_SIZE + 1)
    if len(content) > MAX_FILE_SIZE:
        raise KeyFileError(path, f"larger than {MAX_FILE_SIZE} bytes")
    try:
        doc = json.loads(content.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise KeyFileError(path, f"not a JSON key file: {exc}") from exc
    if not isinstance(doc, dict):
        raise KeyFileError(path, "not a JSON object")
    return doc


def _key_field(path: Path, value: object, name: str) -> bytes:
    if not isinstance(value, str) or len(value) != 2 * KEY_SIZE:
        raise KeyFileError(path, f"field {name!r} must be {2 * KEY_SIZE} hex digits")
    try:
        key = bytes.fromhex(value)
    except ValueError as exc:
        raise KeyFileError(path, f"field {name!r} is not hex") from exc
    if len(key) != KEY_SIZE:
        raise KeyFileError(path, f"field {name!r} must be {KEY_SIZE} bytes of hex")
    return key


def _check_header(path: Path, doc: dict[str, Any], fmt: str, fields: set[str]) -> None:
    if doc.get("format") != fmt:
        raise KeyFileError(path, f"field 'format' must be {fmt!r}, got {doc.get('format')!r}")
    if doc.get("version") != FILE_VERSION:
        raise KeyFileError(path, f"field 'version' must be {FILE_VERSION}, got {doc.get('version')!r}")
    if set(doc) != fields:
        missing, extra = sorted(fields - set(doc)), sorted(set(doc) - fields)
        raise KeyFileError(path, f"fields missing {missing}, unexpected {extra}")


def load_root(path: Path) -> bytes:
    """Read ``root.key``.

    Raises
    ------
    KeyFileError
        If the file is missing, readable by others, or malformed.
    """
    path = Path(path)
    doc = _read_private(path)
    _check_header(path, doc, ROOT_FORMAT, {"format", "version", "root"})
    return _key_field(path, doc["root"], "root")


def load_node_keys(path: Path) -> NodeKeys:
    """Read and validate one node key file.

    Raises
    ------
    KeyFileError
        If the file is missing, readable by group or others, malformed, or holds keys its role
        must not hold (or lacks keys it needs); the message names the file and the field.
    """
    path = Path(path)
    doc = _read_private(path)
    fields = {"format", "version", "node", "mac", "verify", "schedule_aead", "schedule_secret"}
    _check_header(path, doc, NODE_FORMAT, fields)
    node = doc["node"]
    try:
        mine = role(node)
    except ValueError as exc:
        raise KeyFileError(path, f"field 'node': {exc}") from exc
    verify_doc = doc["verify"]
    if not isinstance(verify_doc, dict):
        raise KeyFileError(path, "field 'verify' must be an object of node id -> hex key")
    verify = {}
    for other, value in verify_doc.items():
        try:
            other_role = role(other)
        except ValueError as exc:
            raise KeyFileError(path, f"field 'verify': {exc}") from exc
        if other == node or other_role not in VERIFIES[mine]:
            raise KeyFileError(path, f"field 'verify': a {mine} does not verify {other!r}")
        verify[other] = _key_field(path, value, f"verify.{other}")
    optional = {}
    for name, roles in (("schedule_aead", AEAD_ROLES), ("schedule_secret", SECRET_ROLES)):
        value = doc[name]
        if mine in roles and value is None:
            raise KeyFileError(path, f"field {name!r} is required for role {mine!r}")
        if mine not in roles and value is not None:
            raise KeyFileError(path, f"field {name!r} must be null for role {mine!r}")
        optional[name] = None if value is None else _key_field(path, value, name)
    return NodeKeys(
        node=node,
        mac=_key_field(path, doc["mac"], "mac"),
        verify=verify,
        schedule_aead=optional["schedule_aead"],
        schedule_secret=optional["schedule_secret"],
    )
