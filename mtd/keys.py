"""Key material: a root secret, per-stream keys derived from it with HKDF, and node key files.

Least privilege (DESIGN section 5): every stream of the deployment has its own pair of keys, and a
node holds only the pairs of the streams its role reads or writes.

=====================  ==========================================  =================================
key                    HKDF-SHA256 info (no salt, 32 bytes)        what it does
=====================  ==========================================  =================================
stream MAC key         ``b"mtd/stream/" + stream + b"/mac"``       HMAC tag over the whole envelope
stream AEAD key        ``b"mtd/stream/" + stream + b"/aead"``      ChaCha20-Poly1305 seal of the body
schedule secret        ``b"mtd/schedule/modes"``                   computes the mode schedule
storage key            ``b"mtd/storage/" + node ids`` over every   MACs of the process's checkpoint
                       key the process holds (:func:`storage_key`) and audit rows (mtd/storage.py)
=====================  ==========================================  =================================

A grant of a stream is ``write`` (seal and send), ``read`` (open), ``readwrite`` (both: the
attacker on the transducer wire it owns) or ``verify`` (the MAC key only: the header is
authenticated, the body stays sealed; the scheduler on ``plant/input``, which needs the plant's step,
never the input). Streams, and who holds them (``m`` sensors; the attacker's sensors are given when
the keys are made, since a compromise is a fact of the scenario, not of a role):

==================  ==============================================  =================================
stream              topics                                          grants
==================  ==============================================  =================================
``transducer/<i>``  ``plant/reading/<name_i>``, ``tampered/<name_i>``  plant W, the host of sensor i R,
                                                                    attacker RW (only the sensors it owns)
``input``           ``plant/input``, its history replies            plant W, sensors R, fusion R,
                                                                    scheduler V
``estimates/<h>``   ``sensor/<h>/estimates``                        sensor-<h> W, fusion R (both grants
                                                                    list the sensors host h owns)
``control``         ``fusion/control`` (the input for the plant)    fusion W, plant R
``fused``           ``fusion/estimate``                             fusion W, observer R, console R
``event``           ``fusion/event``                                fusion W, observer R, console R
``switch``          ``sched/switch``, ``sched/epoch/<e>`` replies   scheduler W, plant, sensors,
                                                                    fusion R
``admin``           ``admin/**``                                    operator W, console W, fusion R
``query/<node>``    the node's queries (epochs, input history)      that node W, scheduler R, plant R
==================  ==============================================  =================================

Sensor hosts (DESIGN section 4, amended): a sensor *process* is the trust unit. Host ``h`` is node
``sensor-<h>`` and holds one key file with the transducer keys of the sensors it hosts and the write
key of its one estimates stream ``estimates/<h>``; the ``sensors`` of that grant (in its file and in
fusion's) are the sensors it owns, so fusion refuses an entry for any other. The layout is a fact of
the deployment, given when the keys are made (``hosts``: ``{"c1": (0, 1, 2, 3, 4), ...}``); without
one every sensor is its own host, named by its index (``sensor-3`` hosts sensor 3).

A node's role is the part of its id before the first ``"-"`` (``"sensor-3"`` has role ``"sensor"``).
The only file functions are the explicit :func:`init_keys`, :func:`save_node_keys`,
:func:`load_node_keys` and :func:`load_root`; files are JSON with hex strings, mode 0600, in a 0700
directory, and loading refuses a file that the group or others can read, or that holds a grant its
role may not hold (:func:`allowed`).

Exceptions
----------
::

    ValueError
    └── KeyFileError     a key file that cannot be written, read or trusted; .path names it
    KeyError
    └── MissingKey       a node asked for a stream it holds no (or not this) grant for
"""

from __future__ import annotations

import json
import os
import re
import secrets
import stat
from collections.abc import Collection, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.kdf.hkdf import HKDF

__all__ = [
    "KEY_SIZE",
    "ROLES",
    "ACCESS",
    "KeyFileError",
    "MissingKey",
    "Grant",
    "NodeKeys",
    "new_root",
    "role",
    "stream_mac_key",
    "stream_aead_key",
    "schedule_secret",
    "storage_key",
    "grants",
    "allowed",
    "node_keys",
    "default_nodes",
    "default_hosts",
    "host_of",
    "sensor_hosts",
    "init_keys",
    "save_node_keys",
    "load_node_keys",
    "load_root",
]

KEY_SIZE = 32
ROOT_FILE = "root.key"
ROOT_FORMAT = "mtd-root-key"
NODE_FORMAT = "mtd-node-key"
ROOT_VERSION = 1
FILE_VERSION = 3   # 3: one estimates stream per sensor host (its grant lists the sensors)
MAX_FILE_SIZE = 1 << 20

ROLES = frozenset({"plant", "sensor", "fusion", "scheduler", "operator", "observer", "console", "attacker"})
#: Grant kinds: what the holder may do with the stream.
ACCESS = frozenset({"write", "read", "readwrite", "verify"})
#: Roles that compute the mode schedule, so hold the schedule secret.
SECRET_ROLES = frozenset({"scheduler"})
#: Roles whose queries the scheduler and the plant answer.
QUERY_ROLES = frozenset({"plant", "sensor", "fusion"})

_NODE_ID = re.compile(r"[a-z][a-z0-9]*(-[a-z0-9]+)*")
_STREAM = re.compile(r"[a-z]+(/[a-z0-9-]+)?")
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


class MissingKey(KeyError):
    """A node asked for a key it does not hold; the message names the node, the stream and the use."""

    def __str__(self) -> str:
        return str(self.args[0])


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


def host_of(node_id: str) -> str:
    """The host name of a sensor node: ``"c1"`` for ``sensor-c1``, ``"3"`` for ``sensor-3``.

    Raises
    ------
    ValueError
        If ``node_id`` is not a sensor node with a host name.
    """
    if role(node_id) != "sensor" or "-" not in node_id:
        raise ValueError(f"sensor node {node_id!r} must be sensor-<host>, e.g. sensor-c1 or sensor-3")
    return node_id.split("-", 1)[1]


def default_hosts(n_sensors: int) -> dict[str, tuple[int, ...]]:
    """One host per sensor, named by its index: ``{"0": (0,), "1": (1,), ...}``."""
    return {str(i): (i,) for i in range(n_sensors)}


def _check_hosts(hosts: Mapping[str, Sequence[int]]) -> dict[str, tuple[int, ...]]:
    """``hosts`` with its sensors as sorted tuples; refused unless the hosts partition 0..m-1."""
    out: dict[str, tuple[int, ...]] = {}
    for host, ids in hosts.items():
        role(f"sensor-{host}")  # a host name is one or more lowercase chunks: c1, rtu-7, 3
        ids = tuple(sorted(ids))
        if not ids or any(isinstance(i, bool) or not isinstance(i, int) or i < 0 for i in ids):
            raise ValueError(f"host {host!r} must own at least one sensor index >= 0, got {ids}")
        if len(set(ids)) != len(ids):
            raise ValueError(f"host {host!r} lists a sensor twice: {ids}")
        out[host] = ids
    owned = sorted(i for ids in out.values() for i in ids)
    if owned != list(range(len(owned))):
        twice = sorted({i for i in owned if owned.count(i) > 1})
        raise ValueError(f"the hosts must own each of the sensors 0..m-1 exactly once; "
                         f"{f'owned twice: {twice}' if twice else f'got {owned}'}")
    return out


def sensor_hosts(nodes: Sequence[str], hosts: Mapping[str, Sequence[int]] | None = None) -> dict[str, tuple[int, ...]]:
    """The sensor hosts of a deployment of ``nodes``: host name -> the sensors it owns.

    Without ``hosts`` every sensor node must be ``sensor-<i>`` (one host per sensor, i = 0..m-1).
    With it, the sensor nodes must be exactly ``sensor-<h>`` for its hosts.

    Raises
    ------
    ValueError
        If the sensor nodes and the layout disagree, or the hosts do not own 0..m-1 once each.
    """
    names = [host_of(n) for n in nodes if role(n) == "sensor"]
    if hosts is None:
        idx = sorted(int(h) for h in names if h.isdigit())
        if len(idx) != len(names) or idx != list(range(len(idx))):
            raise ValueError(f"sensor nodes must be sensor-0 .. sensor-<m-1> unless a host layout is given, got "
                             f"{['sensor-' + h for h in names]}")
        return default_hosts(len(idx))
    layout = _check_hosts(hosts)
    if sorted(names) != sorted(layout):
        raise ValueError(f"sensor nodes {sorted('sensor-' + h for h in names)} do not match the hosts "
                         f"{sorted('sensor-' + h for h in layout)}")
    return layout


def _derive(root: bytes, info: bytes) -> bytes:
    if not isinstance(root, bytes) or len(root) != KEY_SIZE:
        raise ValueError(f"root secret must be {KEY_SIZE} bytes")
    return HKDF(algorithm=hashes.SHA256(), length=KEY_SIZE, salt=None, info=info).derive(root)


def _check_stream(stream: str) -> str:
    if not isinstance(stream, str) or _STREAM.fullmatch(stream) is None:
        raise ValueError(f"stream {stream!r} must look like 'input' or 'estimate/3'")
    return stream


def new_root() -> bytes:
    """A fresh 32-byte root secret from the OS CSPRNG."""
    return secrets.token_bytes(KEY_SIZE)


def stream_mac_key(root: bytes, stream: str) -> bytes:
    """MAC key of ``stream``: HKDF-SHA256(root, info=b"mtd/stream/" + stream + b"/mac")."""
    return _derive(root, b"mtd/stream/" + _check_stream(stream).encode("ascii") + b"/mac")


def stream_aead_key(root: bytes, stream: str) -> bytes:
    """AEAD key of ``stream``: HKDF-SHA256(root, info=b"mtd/stream/" + stream + b"/aead")."""
    return _derive(root, b"mtd/stream/" + _check_stream(stream).encode("ascii") + b"/aead")


def schedule_secret(root: bytes) -> bytes:
    """Secret the mode schedule is computed from (info b"mtd/schedule/modes")."""
    return _derive(root, b"mtd/schedule/modes")


def storage_key(*keys: NodeKeys) -> bytes:
    """Key of one process's files at rest (its checkpoint and audit rows; :mod:`mtd.storage`).

    HKDF-SHA256 with ``info = b"mtd/storage/" + "+".join(sorted node ids)`` over the length-prefixed
    list of every (stream, access, MAC key, AEAD key) and the schedule secret of every key file the
    process holds (a sensor process holds one per hosted sensor). Derived from what the key files
    already hold, so they need no new field and files of earlier releases keep working; only a
    holder of all of those keys (the process itself, or the root secret) can compute it: another
    node's key file, read or stolen, cannot forge this one's checkpoints. New keys (``mtd keys init
    --force``) make the old checkpoints unreadable, which is then said and the node starts fresh.
    """
    if not keys:
        raise ValueError("storage_key needs at least one NodeKeys")

    def part(b: bytes) -> bytes:
        return len(b).to_bytes(4, "big") + b

    ikm = b""
    for nk in sorted(keys, key=lambda k: k.node):
        ikm += part(nk.node.encode())
        for stream, g in sorted(nk.streams.items()):
            ikm += part(stream.encode()) + part(g.access.encode()) + part(g.mac) + part(g.aead or b"")
        ikm += part(nk.schedule_secret or b"")
    info = b"mtd/storage/" + "+".join(sorted(k.node for k in keys)).encode()
    return HKDF(algorithm=hashes.SHA256(), length=KEY_SIZE, salt=None, info=info).derive(ikm)


# --------------------------------------------------------------------------- who holds what


def grants(node: str, *, n_sensors: int, attacked: Collection[int] = (),
           askers: Iterable[str] = (), hosts: Mapping[str, Sequence[int]] | None = None) -> dict[str, str]:
    """The row of the role x stream table for ``node``: stream -> access.

    Parameters
    ----------
    node : str
        Node id.
    n_sensors : int
        Number of sensors m of the deployment.
    attacked : Collection of int, optional
        The sensors whose transducers the attacker owns (only the ``attacker`` row uses it).
    askers : Iterable of str, optional
        Node ids whose queries the scheduler and the plant answer (they read ``query/<asker>``).
    hosts : Mapping of str to sequence of int, optional
        The sensor hosts (host name -> its sensors; default :func:`default_hosts`); the sensors of an
        ``estimates/<h>`` grant are ``hosts[h]`` (:func:`node_keys` puts them in the grant).
    """
    mine = role(node)
    m = n_sensors
    layout = default_hosts(m) if hosts is None else _check_hosts(hosts)
    if mine == "plant":
        row = {f"transducer/{i}": "write" for i in range(m)}
        row |= {"input": "write", "control": "read", "switch": "read", "query/plant": "write"}
        row |= {f"query/{a}": "read" for a in askers if a != node and role(a) in ("sensor", "fusion")}
        return row
    if mine == "sensor":
        host = host_of(node)
        if host not in layout or max(layout[host]) >= m:
            raise ValueError(f"sensor node {node!r} is no host of this deployment of {m} sensors "
                             f"(hosts: {', '.join(sorted(layout))})")
        row = {f"transducer/{i}": "read" for i in layout[host]}
        return row | {"input": "read", f"estimates/{host}": "write", "switch": "read", f"query/{node}": "write"}
    if mine == "fusion":
        row = {f"estimates/{h}": "read" for h in layout}
        return row | {"input": "read", "control": "write", "fused": "write", "event": "write",
                      "switch": "read", "admin": "read", f"query/{node}": "write"}
    if mine == "scheduler":
        return {"switch": "write", "input": "verify"} | {
            f"query/{a}": "read" for a in askers if role(a) in QUERY_ROLES}
    if mine == "operator":
        return {"admin": "write"}
    if mine == "observer":
        return {"fused": "read", "event": "read"}
    if mine == "console":  # an observer that also sends the operator's commands on their behalf
        return {"fused": "read", "event": "read", "admin": "write"}
    # attacker: exactly the transducers it compromised
    bad = [i for i in attacked if not 0 <= i < m]
    if bad:
        raise ValueError(f"attacked sensors {bad} out of range 0..{m - 1}")
    return {f"transducer/{i}": "readwrite" for i in sorted(set(attacked))}


def allowed(node: str, stream: str, access: str) -> bool:
    """Whether ``node``'s role may ever hold ``stream`` with ``access`` (whatever the deployment size).

    This is the check :func:`load_node_keys` applies to every grant in a file.
    """
    mine = role(node)
    kind, _, arg = stream.partition("/")
    if mine == "attacker":
        return kind == "transducer" and arg.isdigit() and access == "readwrite"
    if kind == "query":
        if arg == node:
            return access == "write" and mine in QUERY_ROLES
        if mine == "scheduler" and access == "read":
            return True
        return mine == "plant" and access == "read" and arg.split("-", 1)[0] in ("sensor", "fusion")
    if mine == "sensor":
        if kind == "transducer":  # which ones: load_node_keys checks them against the estimates grant
            return arg.isdigit() and access == "read"
        return {("estimates", host_of(node)): "write", ("input", ""): "read",
                ("switch", ""): "read"}.get((kind, arg)) == access
    if kind == "transducer":
        return arg.isdigit() and mine == "plant" and access == "write"
    if kind == "estimates":
        return bool(arg) and mine == "fusion" and access == "read"
    fixed = {
        "plant": {"input": "write", "control": "read", "switch": "read"},
        "fusion": {"input": "read", "control": "write", "fused": "write", "event": "write",
                   "switch": "read", "admin": "read"},
        "scheduler": {"switch": "write", "input": "verify"},
        "operator": {"admin": "write"},
        "observer": {"fused": "read", "event": "read"},
        "console": {"fused": "read", "event": "read", "admin": "write"},
    }
    return not arg and fixed.get(mine, {}).get(kind) == access


@dataclass(frozen=True)
class Grant:
    """One stream's keys as a node holds them. ``repr`` shows no key material.

    ``aead`` is None for a ``verify`` grant (header only). ``sensors``: for an ``estimates/<h>``
    grant, the sensors host h owns (sorted); empty for every other stream.
    """

    access: str
    mac: bytes = field(repr=False)
    aead: bytes | None = field(repr=False, default=None)
    sensors: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if self.access not in ACCESS:
            raise ValueError(f"access must be one of {sorted(ACCESS)}, got {self.access!r}")
        if (self.aead is None) != (self.access == "verify"):
            raise ValueError("a verify grant holds the MAC key only; every other grant both keys")
        object.__setattr__(self, "sensors", tuple(self.sensors))

    @property
    def can_write(self) -> bool:
        return self.access in ("write", "readwrite")

    @property
    def can_read(self) -> bool:
        return self.access in ("read", "readwrite")


@dataclass(frozen=True)
class NodeKeys:
    """The keys one node holds: one :class:`Grant` per stream of its row. ``repr`` shows no keys.

    Parameters
    ----------
    node : str
        Node id.
    streams : Mapping[str, Grant]
        Stream name -> grant.
    schedule_secret : bytes or None
        Schedule secret, for roles in :data:`SECRET_ROLES` only.
    """

    node: str
    streams: Mapping[str, Grant] = field(repr=False)
    schedule_secret: bytes | None = field(repr=False, default=None)

    def __post_init__(self) -> None:
        object.__setattr__(self, "streams", MappingProxyType(dict(self.streams)))

    @property
    def role(self) -> str:
        """The node's role."""
        return role(self.node)

    def grant(self, stream: str, use: str = "read") -> Grant:
        """The grant of ``stream`` that allows ``use`` (``"read"``, ``"write"`` or ``"verify"``).

        Raises
        ------
        MissingKey
            If the node holds no grant of ``stream``, or one that does not allow ``use``.
        """
        g = self.streams.get(stream)
        ok = g is not None and (use == "verify" or (g.can_read if use == "read" else g.can_write))
        if not ok:
            held = "no key" if g is None else f"only {g.access} access"
            raise MissingKey(f"node {self.node!r} holds {held} for stream {stream!r} (needs {use}); "
                             "see the role x stream table in docs/security.md")
        assert g is not None
        return g


def _grant(root: bytes, stream: str, access: str, sensors: Sequence[int] = ()) -> Grant:
    aead = None if access == "verify" else stream_aead_key(root, stream)
    return Grant(access, stream_mac_key(root, stream), aead, tuple(sensors))


def _check_nodes(nodes: Sequence[str]) -> list[str]:
    nodes = list(nodes)
    for node in nodes:
        role(node)
    if len(set(nodes)) != len(nodes):
        raise ValueError(f"node ids must be unique, got {nodes}")
    return nodes


def _n_sensors(nodes: Sequence[str], hosts: Mapping[str, Sequence[int]] | None = None) -> int:
    return sum(len(ids) for ids in sensor_hosts(nodes, hosts).values())


def node_keys(root: bytes, node: str, nodes: Sequence[str], *, attacked: Collection[int] = (),
              n_sensors: int | None = None, hosts: Mapping[str, Sequence[int]] | None = None) -> NodeKeys:
    """Derive the keys that ``node`` holds in a deployment of ``nodes``.

    Parameters
    ----------
    root : bytes
        The 32-byte root secret.
    node : str
        The node, one of ``nodes``.
    nodes : Sequence[str]
        All node ids of the deployment (the sensors ``sensor-0 .. sensor-<m-1>`` give m, the nodes
        that may query give the scheduler's and the plant's query grants).
    attacked : Collection of int, optional
        Sensors whose transducers the ``attacker`` node owns.
    n_sensors : int, optional
        m, when the deployment lists no sensor nodes (defaults to the sensors the hosts own).
    hosts : Mapping of str to sequence of int, optional
        The sensor hosts, host name -> its sensors (see :func:`sensor_hosts`); the sensor nodes of
        ``nodes`` are then ``sensor-<h>``. Default: one host per sensor, ``sensor-<i>``.

    Returns
    -------
    NodeKeys
    """
    nodes = _check_nodes(nodes)
    if node not in nodes:
        raise ValueError(f"node {node!r} is not in {nodes}")
    has_sensors = any(role(n) == "sensor" for n in nodes)
    layout = sensor_hosts(nodes, hosts) if has_sensors or hosts is not None else None
    m = sum(len(ids) for ids in layout.values()) if layout is not None and has_sensors else n_sensors
    if n_sensors is not None and has_sensors and n_sensors != m:
        raise ValueError(f"n_sensors={n_sensors} but the sensor hosts own {m} sensors")
    m = 0 if m is None else m
    askers = [n for n in nodes if role(n) in QUERY_ROLES]
    row = grants(node, n_sensors=m, attacked=attacked, askers=askers, hosts=layout)
    layout = layout if layout is not None else default_hosts(m)

    def owned(stream: str) -> tuple[int, ...]:
        kind, _, host = stream.partition("/")
        return layout[host] if kind == "estimates" else ()

    return NodeKeys(
        node=node,
        streams={stream: _grant(root, stream, access, owned(stream)) for stream, access in row.items()},
        schedule_secret=schedule_secret(root) if role(node) in SECRET_ROLES else None,
    )


def default_nodes(n_sensors: int, *, attacker: bool = False,
                  hosts: Mapping[str, Sequence[int]] | None = None) -> list[str]:
    """Node ids of the standard deployment: plant, fusion, scheduler, operator, observer, console, the
    sensor hosts (``sensor-0 ...`` one per sensor, or ``sensor-<h>`` for each of ``hosts``).

    With ``attacker`` the list ends with ``"attacker"`` (the scenario's compromised transducers).
    """
    if isinstance(n_sensors, bool) or not isinstance(n_sensors, int) or n_sensors < 1:
        raise ValueError(f"n_sensors must be an int >= 1, got {n_sensors!r}")
    layout = default_hosts(n_sensors) if hosts is None else _check_hosts(hosts)
    if sum(map(len, layout.values())) != n_sensors:
        raise ValueError(f"the hosts own {sum(map(len, layout.values()))} sensors, not n_sensors={n_sensors}")
    nodes = ["plant", "fusion", "scheduler", "operator", "observer", "console"] + [f"sensor-{h}" for h in layout]
    return nodes + (["attacker"] if attacker else [])


# --------------------------------------------------------------------------- files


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


def _grant_doc(stream: str, g: Grant) -> dict[str, Any]:
    doc: dict[str, Any] = {"access": g.access, "mac": g.mac.hex(), "aead": None if g.aead is None else g.aead.hex()}
    if stream.startswith("estimates/"):
        doc["sensors"] = list(g.sensors)
    return doc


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
        "streams": {stream: _grant_doc(stream, g) for stream, g in sorted(keys.streams.items())},
        "schedule_secret": None if keys.schedule_secret is None else keys.schedule_secret.hex(),
    }
    _write_private(path, (json.dumps(doc, indent=2) + "\n").encode(), overwrite=overwrite)
    return path


def init_keys(directory: Path, nodes: Sequence[str], *, attacked: Collection[int] = (),
              overwrite: bool = False, hosts: Mapping[str, Sequence[int]] | None = None) -> list[Path]:
    """Create a root secret and one key file per node.

    Parameters
    ----------
    directory : Path
        Created with mode 0700 if missing; refused if the group or others have access to it.
    nodes : Sequence[str]
        Node ids, e.g. :func:`default_nodes`.
    attacked : Collection of int, optional
        The sensors whose transducer keys the ``attacker`` node gets (it must be in ``nodes``).
    overwrite : bool, optional
        Replace existing files (atomically, each one). Without it nothing is written if any of the
        files exists.
    hosts : Mapping of str to sequence of int, optional
        The sensor hosts (see :func:`node_keys`); default one host per sensor.

    Returns
    -------
    list of Path
        ``root.key`` first, then ``<node>.key`` in the order of ``nodes``.

    Raises
    ------
    KeyFileError
        If a file exists and ``overwrite`` is false, or the directory is not private.
    ValueError
        If a node id is invalid or repeated, or ``attacked`` is given without an attacker node.
    """
    nodes = _check_nodes(nodes)
    if attacked and "attacker" not in nodes:
        raise ValueError("attacked sensors given but no 'attacker' node in the list")
    m = _n_sensors(nodes, hosts)
    directory = Path(directory)
    _private_dir(directory)
    paths = [directory / ROOT_FILE] + [directory / f"{node}.key" for node in nodes]
    if not overwrite:
        existing = [p.name for p in paths if p.exists() or p.is_symlink()]
        if existing:
            raise KeyFileError(directory, f"key files already exist: {existing}; refusing to overwrite")
    root = new_root()
    # Validate every row before writing anything (nothing half-written on bad input).
    rows = [node_keys(root, node, nodes, attacked=attacked, n_sensors=m, hosts=hosts) for node in nodes]
    doc = {"format": ROOT_FORMAT, "version": ROOT_VERSION, "root": root.hex()}
    _write_private(paths[0], (json.dumps(doc, indent=2) + "\n").encode(), overwrite=overwrite)
    for keys, path in zip(rows, paths[1:], strict=True):
        save_node_keys(path, keys, overwrite=overwrite)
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
        return bytes.fromhex(value)
    except ValueError as exc:
        raise KeyFileError(path, f"field {name!r} is not hex") from exc


def _check_header(path: Path, doc: dict[str, Any], fmt: str, version: int, fields: set[str]) -> None:
    if doc.get("format") != fmt:
        raise KeyFileError(path, f"field 'format' must be {fmt!r}, got {doc.get('format')!r}")
    if doc.get("version") != version:
        hint = " (a key file of an older release: run mtd keys init --force)" if fmt == NODE_FORMAT else ""
        raise KeyFileError(path, f"field 'version' must be {version}, got {doc.get('version')!r}{hint}")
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
    _check_header(path, doc, ROOT_FORMAT, ROOT_VERSION, {"format", "version", "root"})
    return _key_field(path, doc["root"], "root")


def _load_grant(path: Path, node: str, stream: str, value: object) -> Grant:
    where = f"streams.{stream}"
    hosted = stream.startswith("estimates/")
    fields = {"access", "mac", "aead"} | ({"sensors"} if hosted else set())
    if not isinstance(value, dict) or set(value) != fields:
        listed = "access, mac, aead" + (", sensors" if hosted else "")
        raise KeyFileError(path, f"field {where!r} must be an object with {listed}")
    try:
        _check_stream(stream)
    except ValueError as exc:
        raise KeyFileError(path, f"field {where!r}: {exc}") from exc
    access = value["access"]
    if access not in ACCESS or not allowed(node, stream, access):
        raise KeyFileError(path, f"field {where!r}: a {role(node)} may not hold {access!r} access to {stream!r}")
    if (value["aead"] is None) != (access == "verify"):
        raise KeyFileError(path, f"field {where}.aead must be {'null' if access == 'verify' else 'a key'}")
    aead = None if value["aead"] is None else _key_field(path, value["aead"], f"{where}.aead")
    sensors: tuple[int, ...] = ()
    if hosted:
        ids = value["sensors"]
        if (not isinstance(ids, list) or not ids or len(ids) > 65536
                or any(isinstance(i, bool) or not isinstance(i, int) or i < 0 for i in ids) or ids != sorted(set(ids))):
            raise KeyFileError(path, f"field {where}.sensors must be a non-empty sorted list of distinct sensor "
                                     "indices >= 0")
        sensors = tuple(ids)
    return Grant(access, _key_field(path, value["mac"], f"{where}.mac"), aead, sensors)


def _check_host_file(path: Path, node: str, streams: Mapping[str, Grant]) -> None:
    """A sensor host's file holds its one estimates grant and exactly the transducers of its sensors."""
    mine = f"estimates/{host_of(node)}"
    if mine not in streams:
        raise KeyFileError(path, f"field 'streams' holds no {mine!r} grant (a key file of an older release: "
                                 "run mtd keys init --force)")
    owned = {f"transducer/{i}" for i in streams[mine].sensors}
    held = {s for s in streams if s.startswith("transducer/")}
    if held != owned:
        raise KeyFileError(path, f"field 'streams': transducers {sorted(held)} are not those of the sensors the host "
                                 f"owns ({mine}.sensors: {list(streams[mine].sensors)})")


def load_node_keys(path: Path) -> NodeKeys:
    """Read and validate one node key file.

    Raises
    ------
    KeyFileError
        If the file is missing, readable by group or others, malformed, or holds a grant or a secret
        its role must not hold (or lacks one it needs); the message names the file and the field.
    """
    path = Path(path)
    doc = _read_private(path)
    _check_header(path, doc, NODE_FORMAT, FILE_VERSION, {"format", "version", "node", "streams", "schedule_secret"})
    node = doc["node"]
    try:
        mine = role(node)
    except ValueError as exc:
        raise KeyFileError(path, f"field 'node': {exc}") from exc
    if not isinstance(doc["streams"], dict):
        raise KeyFileError(path, "field 'streams' must be an object of stream -> grant")
    streams = {stream: _load_grant(path, node, stream, value) for stream, value in doc["streams"].items()}
    if mine == "sensor":
        _check_host_file(path, node, streams)
    secret = doc["schedule_secret"]
    if (mine in SECRET_ROLES) != (secret is not None):
        need = "is required" if mine in SECRET_ROLES else "must be null"
        raise KeyFileError(path, f"field 'schedule_secret' {need} for role {mine!r}")
    return NodeKeys(node=node, streams=streams,
                    schedule_secret=None if secret is None else _key_field(path, secret, "schedule_secret"))
