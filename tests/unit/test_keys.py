"""Unit tests for mtd.keys: HKDF derivation, who holds what, and key files."""

from __future__ import annotations

import json
import os
import stat
from pathlib import Path

import pytest

from mtd import keys, wire
from mtd.keys import KeyFileError
from mtd.seal import SealKey, open_sealed, seal, verify_header

ROOT = bytes(range(32))
ATTACKED = (1, 2)
NODES = keys.default_nodes(3, attacker=True)
ALL_STREAMS = sorted({s for n in NODES for s in keys.node_keys(ROOT, n, NODES, attacked=(0, 1, 2)).streams})


def mode_of(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def held(node: str) -> keys.NodeKeys:
    return keys.node_keys(ROOT, node, NODES, attacked=ATTACKED)


# --------------------------------------------------------------------------- derivation


def test_derived_keys_are_deterministic_and_distinct() -> None:
    """Every stream's MAC and AEAD key and the schedule secret are 32 bytes, reproducible, all different."""
    derived = [keys.stream_mac_key(ROOT, s) for s in ALL_STREAMS] + [keys.stream_aead_key(ROOT, s) for s in ALL_STREAMS]
    derived.append(keys.schedule_secret(ROOT))
    assert all(len(k) == 32 for k in derived)
    assert len(set(derived)) == len(derived)
    assert keys.stream_mac_key(ROOT, "input") == keys.stream_mac_key(bytes(range(32)), "input")
    assert keys.stream_mac_key(bytes(32), "input") != keys.stream_mac_key(ROOT, "input")
    with pytest.raises(ValueError, match="stream"):
        keys.stream_mac_key(ROOT, "Bad Stream")


def test_new_root_is_random() -> None:
    """Two fresh roots are 32 bytes and differ."""
    a, b = keys.new_root(), keys.new_root()
    assert len(a) == 32 and a != b


def test_default_nodes() -> None:
    """The standard deployment lists the five service nodes, the sensors, and the attacker if asked."""
    assert keys.default_nodes(2) == ["plant", "fusion", "scheduler", "operator", "observer", "console", "sensor-0",
                                     "sensor-1"]
    assert keys.default_nodes(1, attacker=True)[-1] == "attacker"
    with pytest.raises(ValueError, match="n_sensors"):
        keys.default_nodes(0)


@pytest.mark.parametrize("node", ["", "Sensor-1", "sensor_1", "sensor-", "router-1", "-x", "noise"])
def test_invalid_node_ids_are_refused(node: str) -> None:
    """Node ids must be lowercase dash-separated and have a known role."""
    with pytest.raises(ValueError, match="node id"):
        keys.role(node)


ROWS = {
    "plant": {"transducer/0": "write", "transducer/1": "write", "transducer/2": "write", "input": "write",
              "control": "read", "switch": "read", "query/plant": "write", "query/fusion": "read",
              "query/sensor-0": "read", "query/sensor-1": "read", "query/sensor-2": "read"},
    "fusion": {"estimates/0": "read", "estimates/1": "read", "estimates/2": "read", "input": "read",
               "control": "write", "fused": "write", "event": "write", "switch": "read", "admin": "read",
               "query/fusion": "write"},
    "scheduler": {"switch": "write", "input": "verify", "query/plant": "read", "query/fusion": "read",
                  "query/sensor-0": "read", "query/sensor-1": "read", "query/sensor-2": "read"},
    "operator": {"admin": "write"},
    "observer": {"fused": "read", "event": "read"},
    "console": {"fused": "read", "event": "read", "admin": "write"},
    "sensor-1": {"transducer/1": "read", "input": "read", "estimates/1": "write", "switch": "read",
                 "query/sensor-1": "write"},
    "attacker": {"transducer/1": "readwrite", "transducer/2": "readwrite"},
}


@pytest.mark.parametrize("node", sorted(ROWS))
def test_each_node_holds_exactly_its_table_row(node: str) -> None:
    """A node's grants are its row of the role x stream table (docs/security.md), with the derived keys."""
    got = held(node)
    assert {s: g.access for s, g in got.streams.items()} == ROWS[node]
    for stream, g in got.streams.items():
        assert g.mac == keys.stream_mac_key(ROOT, stream)
        assert g.aead == (None if g.access == "verify" else keys.stream_aead_key(ROOT, stream))
        assert keys.allowed(node, stream, g.access)


@pytest.mark.parametrize("node", NODES)
def test_a_key_file_opens_no_stream_outside_its_row(node: str) -> None:
    """For every stream of the deployment, a message sealed with that stream's true keys opens with the
    node's keys exactly when its row holds the stream (read or write: the keys are symmetric); a
    header-only grant verifies but cannot open; ``grant(stream, "read")`` is refused without read access."""
    mine = held(node)
    for stream in ALL_STREAMS:
        true_key = SealKey(keys.stream_mac_key(ROOT, stream), keys.stream_aead_key(ROOT, stream))
        payload = seal(wire.Envelope("reading", "x", 1, 5, 0, {"y": 1.5}), true_key)
        grant = mine.streams.get(stream)
        can_open = grant is not None and grant.aead is not None
        can_read = grant is not None and grant.can_read
        # Try everything the file holds, not just the matching grant.
        opened = []
        for g in mine.streams.values():
            if g.aead is None:
                continue
            try:
                opened.append(open_sealed(payload, {"x": SealKey(g.mac, g.aead)}).body["y"])
            except wire.WireError:
                pass
        assert opened == ([1.5] if can_open else []), (node, stream)
        if grant is not None and grant.access == "verify":
            assert verify_header(payload, {"x": SealKey(grant.mac)}).step == 5
        with pytest.raises(keys.MissingKey) if not can_read else _nothing():
            mine.grant(stream, "read")


class _nothing:
    def __enter__(self) -> None:
        return None

    def __exit__(self, *exc: object) -> None:
        return None


def test_the_attacker_holds_only_its_transducers() -> None:
    """The attacker's file grants read and write of exactly the compromised transducers, nothing else."""
    got = held("attacker")
    assert set(got.streams) == {f"transducer/{i}" for i in ATTACKED}
    assert got.schedule_secret is None
    with pytest.raises(ValueError, match="out of range"):
        keys.node_keys(ROOT, "attacker", NODES, attacked=(7,))
    with pytest.raises(ValueError, match="no 'attacker' node"):
        keys.init_keys(Path("/nonexistent/never-written"), keys.default_nodes(3), attacked=(1,))


def test_only_the_scheduler_holds_the_schedule_secret() -> None:
    """The schedule secret goes to the scheduler and nobody else."""
    for node in NODES:
        expected = keys.schedule_secret(ROOT) if node == "scheduler" else None
        assert held(node).schedule_secret == expected


def test_missing_grant_names_node_stream_and_use() -> None:
    """Asking for a grant not held raises MissingKey with what was asked."""
    with pytest.raises(keys.MissingKey, match="'sensor-1' holds no key for stream 'estimates/2'"):
        held("sensor-1").grant("estimates/2", "write")
    with pytest.raises(keys.MissingKey, match="only verify access"):
        held("scheduler").grant("input", "read")


def test_repr_shows_no_key_material() -> None:
    """The repr of NodeKeys names the node and prints no keys."""
    got = held("scheduler")
    text = repr(got) + repr(list(got.streams.values()))
    assert "scheduler" in repr(got)
    secrets = [got.schedule_secret] + [g.mac for g in got.streams.values()] + [g.aead for g in got.streams.values()]
    for secret in secrets:
        if secret is not None:
            assert secret.hex() not in text and repr(secret) not in text


# --------------------------------------------------------------------------- files


def test_init_keys_writes_private_files(tmp_path: Path) -> None:
    """The directory is 0700, every file 0600, and each node file loads to the derived keys."""
    directory = tmp_path / "keys"
    paths = keys.init_keys(directory, NODES, attacked=ATTACKED)
    assert [p.name for p in paths] == ["root.key"] + [f"{n}.key" for n in NODES]
    assert mode_of(directory) == 0o700
    assert all(mode_of(p) == 0o600 for p in paths)
    root = keys.load_root(paths[0])
    for node in NODES:
        assert keys.load_node_keys(directory / f"{node}.key") == keys.node_keys(root, node, NODES, attacked=ATTACKED)


def test_init_keys_refuses_to_overwrite(tmp_path: Path) -> None:
    """A second init_keys fails, naming the existing files, and leaves them untouched."""
    directory = tmp_path / "keys"
    keys.init_keys(directory, NODES, attacked=ATTACKED)
    before = (directory / "root.key").read_bytes()
    (directory / "sensor-2.key").unlink()
    with pytest.raises(KeyFileError, match="refusing to overwrite"):
        keys.init_keys(directory, NODES, attacked=ATTACKED)
    assert (directory / "root.key").read_bytes() == before
    assert not (directory / "sensor-2.key").exists()


def test_init_keys_overwrite_replaces_everything(tmp_path: Path) -> None:
    """With overwrite=True a new root is written and the files stay 0600."""
    directory = tmp_path / "keys"
    keys.init_keys(directory, NODES, attacked=ATTACKED)
    before = keys.load_root(directory / "root.key")
    paths = keys.init_keys(directory, NODES, attacked=ATTACKED, overwrite=True)
    assert keys.load_root(directory / "root.key") != before
    assert all(mode_of(p) == 0o600 for p in paths)
    assert sorted(p.name for p in directory.iterdir()) == sorted(p.name for p in paths)


def test_init_keys_refuses_a_shared_directory(tmp_path: Path) -> None:
    """An existing key directory that others can enter is refused."""
    directory = tmp_path / "keys"
    directory.mkdir()
    os.chmod(directory, 0o755)
    with pytest.raises(KeyFileError, match="chmod 700"):
        keys.init_keys(directory, NODES, attacked=ATTACKED)


def test_save_node_keys_refuses_to_overwrite(tmp_path: Path) -> None:
    """save_node_keys will not replace an existing file unless asked."""
    path = tmp_path / "plant.key"
    plant = held("plant")
    keys.save_node_keys(path, plant)
    with pytest.raises(KeyFileError, match="already exists"):
        keys.save_node_keys(path, plant)
    keys.save_node_keys(path, plant, overwrite=True)
    assert keys.load_node_keys(path) == plant


def test_load_refuses_group_or_world_readable_files(tmp_path: Path) -> None:
    """A key file readable by group or others is refused with the chmod to run."""
    path = keys.save_node_keys(tmp_path / "plant.key", held("plant"))
    os.chmod(path, 0o640)
    with pytest.raises(KeyFileError, match="chmod 600"):
        keys.load_node_keys(path)


def test_load_refuses_missing_file(tmp_path: Path) -> None:
    """A missing key file is a KeyFileError naming the path."""
    with pytest.raises(KeyFileError, match=r"nope\.key"):
        keys.load_node_keys(tmp_path / "nope.key")


def write_doc(path: Path, doc: object) -> Path:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(doc if isinstance(doc, str) else json.dumps(doc))
    return path


def good_doc(node: str = "observer") -> dict[str, object]:
    got = held(node)
    return {
        "format": "mtd-node-key",
        "version": 3,
        "node": node,
        "streams": {s: {"access": g.access, "mac": g.mac.hex(), "aead": None if g.aead is None else g.aead.hex(),
                        **({"sensors": list(g.sensors)} if s.startswith("estimates/") else {})}
                    for s, g in got.streams.items()},
        "schedule_secret": None if got.schedule_secret is None else got.schedule_secret.hex(),
    }


GRANT = {"access": "read", "mac": "ab" * 32, "aead": "cd" * 32}


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"format": "other"}, "'format'"),
        ({"version": 2}, "'version' must be 3.*mtd keys init --force"),
        ({"streams": {"fused": {**GRANT, "mac": "zz" * 32}}}, "'streams.fused.mac' is not hex"),
        ({"streams": {"fused": {**GRANT, "mac": "ab" * 16}}}, "'streams.fused.mac' must be 64 hex"),
        ({"node": "Bad Node"}, "'node'"),
        ({"streams": {"input": GRANT}}, "observer may not hold 'read' access to 'input'"),
        ({"streams": {"fused": {**GRANT, "access": "write"}}}, "may not hold 'write' access to 'fused'"),
        ({"streams": {"fused": {**GRANT, "aead": None}}}, "streams.fused.aead must be a key"),
        ({"streams": {"fused": {"access": "read"}}}, "must be an object with access, mac, aead"),
        ({"streams": []}, "'streams' must be an object"),
        ({"schedule_secret": "ab" * 32}, "'schedule_secret' must be null"),
        ({"extra": 1}, "unexpected \\['extra'\\]"),
    ],
)
def test_load_validates_content(tmp_path: Path, change: dict[str, object], match: str) -> None:
    """A malformed node key file, or one holding a grant its role may not hold, is refused naming the field."""
    path = write_doc(tmp_path / "observer.key", {**good_doc(), **change})
    with pytest.raises(KeyFileError, match=match) as info:
        keys.load_node_keys(path)
    assert info.value.path == path and str(path) in str(info.value)


@pytest.mark.parametrize(("node", "stream", "access"), [
    ("sensor-1", "transducer/2", "read"),       # another sensor's transducer
    ("sensor-1", "estimates/1", "read"),        # only fusion reads estimates
    ("sensor-1", "estimates/2", "write"),       # another host's stream
    ("attacker", "input", "read"),              # the attacker owns transducers, nothing else
    ("attacker", "transducer/1", "read"),       # ... read and write, as a whole
    ("scheduler", "input", "read"),             # header only
    ("plant", "query/operator", "read"),
    ("fusion", "query/plant", "write"),
])
def test_load_refuses_grants_outside_the_role(tmp_path: Path, node: str, stream: str, access: str) -> None:
    """A file that grants a stream its role must not hold is refused, whatever the deployment."""
    doc = good_doc(node)
    doc["streams"][stream] = {"access": access, "mac": "ab" * 32, "aead": None if access == "verify" else "cd" * 32,
                              **({"sensors": [1]} if stream.startswith("estimates/") else {})}
    path = write_doc(tmp_path / f"{node}.key", doc)
    # (a host's transducer of a sensor it does not own: refused against its estimates grant's sensors)
    with pytest.raises(KeyFileError, match="may not hold|are not those of the sensors the host owns"):
        keys.load_node_keys(path)


def test_load_requires_the_secret_a_role_needs(tmp_path: Path) -> None:
    """A scheduler file without the schedule secret is refused."""
    path = write_doc(tmp_path / "scheduler.key", {**good_doc("scheduler"), "schedule_secret": None})
    with pytest.raises(KeyFileError, match="'schedule_secret' is required"):
        keys.load_node_keys(path)


def test_load_refuses_non_json(tmp_path: Path) -> None:
    """A file that is not a JSON object is refused."""
    with pytest.raises(KeyFileError, match="not a JSON"):
        keys.load_node_keys(write_doc(tmp_path / "a.key", "{nope"))
    with pytest.raises(KeyFileError, match="not a JSON object"):
        keys.load_node_keys(write_doc(tmp_path / "b.key", "[1]"))


# --------------------------------------------------------------------------- sensor hosts

HOSTS = {"c1": (0, 1), "c2": (2,)}
HOST_NODES = keys.default_nodes(3, attacker=True, hosts=HOSTS)


def test_a_host_holds_one_estimates_key_and_its_transducers() -> None:
    """Host c1 (sensors 0, 1) holds its transducers, one estimates stream naming what it owns, and the
    shared streams; fusion holds every host's estimates stream with the same ownership."""
    c1 = keys.node_keys(ROOT, "sensor-c1", HOST_NODES, attacked=ATTACKED, hosts=HOSTS)
    assert {s: g.access for s, g in c1.streams.items()} == {
        "transducer/0": "read", "transducer/1": "read", "input": "read", "estimates/c1": "write", "switch": "read",
        "query/sensor-c1": "write"}
    assert c1.streams["estimates/c1"].sensors == (0, 1)
    fusion = keys.node_keys(ROOT, "fusion", HOST_NODES, attacked=ATTACKED, hosts=HOSTS)
    assert {s: g.sensors for s, g in fusion.streams.items() if s.startswith("estimates/")} == {
        "estimates/c1": (0, 1), "estimates/c2": (2,)}
    assert fusion.streams["estimates/c1"].mac == c1.streams["estimates/c1"].mac == keys.stream_mac_key(ROOT, "estimates/c1")
    assert HOST_NODES[6:8] == ["sensor-c1", "sensor-c2"]


@pytest.mark.parametrize(("hosts", "match"), [
    ({"c1": (0, 1), "c2": (1, 2)}, "owned twice: \\[1\\]"),
    ({"c1": (0, 1), "c2": (3,)}, "exactly once"),
    ({"C1": (0, 1, 2)}, "node id"),
    ({"c1": ()}, "at least one sensor"),
])
def test_a_host_layout_must_partition_the_sensors(hosts, match) -> None:
    """Hosts own each sensor 0..m-1 exactly once, under valid names; anything else is refused."""
    with pytest.raises(ValueError, match=match):
        keys.default_nodes(3, hosts=hosts)


def test_host_key_files_round_trip_and_list_the_owned_sensors(tmp_path: Path) -> None:
    """init_keys with a layout writes sensor-<host>.key files; loading gives back the same keys, sensors included."""
    directory = tmp_path / "keys"
    keys.init_keys(directory, HOST_NODES, attacked=ATTACKED, hosts=HOSTS)
    root = keys.load_root(directory / "root.key")
    for node in HOST_NODES:
        assert keys.load_node_keys(directory / f"{node}.key") == keys.node_keys(root, node, HOST_NODES,
                                                                                attacked=ATTACKED, hosts=HOSTS)
    assert not (directory / "sensor-0.key").exists()


def test_a_host_file_with_a_transducer_it_does_not_own_is_refused(tmp_path: Path) -> None:
    """A host file whose transducers are not those its estimates grant owns is refused, naming both."""
    c2 = keys.node_keys(ROOT, "sensor-c2", HOST_NODES, attacked=ATTACKED, hosts=HOSTS)
    path = keys.save_node_keys(tmp_path / "sensor-c2.key", c2)
    doc = json.loads(path.read_text())
    doc["streams"]["transducer/0"] = {"access": "read", "mac": "ab" * 32, "aead": "cd" * 32}
    with pytest.raises(KeyFileError, match="transducers .*transducer/0.* are not those of the sensors the host owns"):
        keys.load_node_keys(write_doc(tmp_path / "bad.key", doc))
    doc = json.loads(path.read_text())
    doc["streams"]["estimates/c2"]["sensors"] = [2, 2]
    with pytest.raises(KeyFileError, match="sensors must be a non-empty sorted list"):
        keys.load_node_keys(write_doc(tmp_path / "bad2.key", doc))
    doc = json.loads(path.read_text())
    del doc["streams"]["estimates/c2"]["sensors"]
    with pytest.raises(KeyFileError, match="access, mac, aead, sensors"):
        keys.load_node_keys(write_doc(tmp_path / "bad3.key", doc))


def test_cli_keys_init_takes_a_host_layout(tmp_path: Path) -> None:
    """mtd keys init --host NAME=IDS writes one file per host; a layout that does not partition is refused."""
    from cli.main import main

    assert main(["keys", "init", str(tmp_path / "k"), "--host", "c1=0-1", "--host", "c2=2", "--attacker", "2"]) == 0
    assert keys.load_node_keys(tmp_path / "k" / "sensor-c1.key").streams["estimates/c1"].sensors == (0, 1)
    with pytest.raises(SystemExit, match="owned twice"):
        main(["keys", "init", str(tmp_path / "k2"), "--host", "c1=0-1", "--host", "c2=1-2"])
    with pytest.raises(SystemExit, match="use NAME=SENSORS"):
        main(["keys", "init", str(tmp_path / "k3"), "--host", "c1"])
