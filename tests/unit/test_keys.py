"""Unit tests for mtd.keys: HKDF derivation, who holds what, and key files."""

from __future__ import annotations

import json
import os
import stat
from pathlib import Path

import pytest

from mtd import keys, wire
from mtd.keys import KeyFileError

ROOT = bytes(range(32))
NODES = keys.default_nodes(3)


def mode_of(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


# --------------------------------------------------------------------------- derivation


def test_derived_keys_are_deterministic_and_distinct() -> None:
    """Each node's MAC key and each schedule key is 32 bytes, reproducible, and unlike the others."""
    derived = [keys.mac_key(ROOT, node) for node in NODES]
    derived += [keys.schedule_aead_key(ROOT), keys.schedule_secret(ROOT)]
    assert all(len(k) == 32 for k in derived)
    assert len(set(derived)) == len(derived)
    assert keys.mac_key(ROOT, "sensor-1") == keys.mac_key(bytes(range(32)), "sensor-1")
    assert keys.mac_key(bytes(32), "sensor-1") != keys.mac_key(ROOT, "sensor-1")


def test_new_root_is_random() -> None:
    """Two fresh roots are 32 bytes and differ."""
    a, b = keys.new_root(), keys.new_root()
    assert len(a) == 32 and a != b


def test_default_nodes() -> None:
    """The standard deployment lists the five service nodes and then the sensors."""
    assert keys.default_nodes(2) == [
        "plant",
        "fusion",
        "scheduler",
        "operator",
        "observer",
        "sensor-0",
        "sensor-1",
    ]
    with pytest.raises(ValueError, match="n_sensors"):
        keys.default_nodes(0)


@pytest.mark.parametrize("node", ["", "Sensor-1", "sensor_1", "sensor-", "attacker", "router-1", "-x"])
def test_invalid_node_ids_are_refused(node: str) -> None:
    """Node ids must be lowercase dash-separated and have a known role."""
    with pytest.raises(ValueError, match="node id"):
        keys.mac_key(ROOT, node)


@pytest.mark.parametrize(
    ("node", "verifies"),
    [
        ("sensor-0", {"plant", "scheduler"}),
        ("fusion", {"sensor-0", "sensor-1", "sensor-2", "plant", "scheduler", "operator"}),
        ("plant", {"scheduler", "fusion"}),
        ("scheduler", {"operator", "plant"}),
        ("observer", {"fusion"}),
        ("operator", set()),
    ],
)
def test_each_node_verifies_exactly_its_table_row(node: str, verifies: set[str]) -> None:
    """A node holds the MAC keys of the sources its role verifies and no others."""
    held = keys.node_keys(ROOT, node, NODES)
    assert set(held.verify) == verifies
    assert all(held.verify[other] == keys.mac_key(ROOT, other) for other in verifies)
    assert held.mac == keys.mac_key(ROOT, node)


def test_schedule_keys_go_only_to_the_roles_that_need_them() -> None:
    """Plant, sensors, fusion and scheduler hold the AEAD key; only the scheduler the schedule secret."""
    for node in NODES:
        held = keys.node_keys(ROOT, node, NODES)
        needs_aead = keys.role(node) in {"plant", "sensor", "fusion", "scheduler"}
        assert (
            (held.schedule_aead == keys.schedule_aead_key(ROOT)) if needs_aead else held.schedule_aead is None
        )
        expected_secret = keys.schedule_secret(ROOT) if node == "scheduler" else None
        assert held.schedule_secret == expected_secret


def test_keyring_includes_own_key_and_works_with_decode() -> None:
    """A node's keyring verifies its own messages and those of the sources it verifies."""
    fusion = keys.node_keys(ROOT, "fusion", NODES)
    sensor = keys.node_keys(ROOT, "sensor-1", NODES)
    assert fusion.keyring()["fusion"] == fusion.mac
    payload = wire.encode(wire.Envelope("estimate", "sensor-1", 1, 0, 0, {}), sensor.mac)
    assert wire.decode(payload, fusion.keyring()).source == "sensor-1"
    with pytest.raises(wire.WireError, match="unknown_source"):
        wire.decode(payload, keys.node_keys(ROOT, "observer", NODES).keyring())


def test_repr_shows_no_key_material() -> None:
    """The repr of NodeKeys names the node and prints no keys."""
    held = keys.node_keys(ROOT, "scheduler", NODES)
    text = repr(held)
    assert "scheduler" in text
    for secret in (held.mac, held.schedule_aead, held.schedule_secret, *held.verify.values()):
        assert secret is not None and secret.hex() not in text and repr(secret) not in text


# --------------------------------------------------------------------------- files


def test_init_keys_writes_private_files(tmp_path: Path) -> None:
    """The directory is 0700, every file 0600, and each node file loads to the derived keys."""
    directory = tmp_path / "keys"
    paths = keys.init_keys(directory, NODES)
    assert [p.name for p in paths] == ["root.key"] + [f"{n}.key" for n in NODES]
    assert mode_of(directory) == 0o700
    assert all(mode_of(p) == 0o600 for p in paths)
    root = keys.load_root(paths[0])
    for node in NODES:
        assert keys.load_node_keys(directory / f"{node}.key") == keys.node_keys(root, node, NODES)


def test_init_keys_refuses_to_overwrite(tmp_path: Path) -> None:
    """A second init_keys fails, naming the existing files, and leaves them untouched."""
    directory = tmp_path / "keys"
    keys.init_keys(directory, NODES)
    before = (directory / "root.key").read_bytes()
    (directory / "sensor-2.key").unlink()
    with pytest.raises(KeyFileError, match="refusing to overwrite"):
        keys.init_keys(directory, NODES)
    assert (directory / "root.key").read_bytes() == before
    assert not (directory / "sensor-2.key").exists()


def test_init_keys_overwrite_replaces_everything(tmp_path: Path) -> None:
    """With overwrite=True a new root is written and the files stay 0600."""
    directory = tmp_path / "keys"
    keys.init_keys(directory, NODES)
    before = keys.load_root(directory / "root.key")
    paths = keys.init_keys(directory, NODES, overwrite=True)
    assert keys.load_root(directory / "root.key") != before
    assert all(mode_of(p) == 0o600 for p in paths)
    assert sorted(p.name for p in directory.iterdir()) == sorted(p.name for p in paths)


def test_init_keys_refuses_a_shared_directory(tmp_path: Path) -> None:
    """An existing key directory that others can enter is refused."""
    directory = tmp_path / "keys"
    directory.mkdir()
    os.chmod(directory, 0o755)
    with pytest.raises(KeyFileError, match="chmod 700"):
        keys.init_keys(directory, NODES)


def test_save_node_keys_refuses_to_overwrite(tmp_path: Path) -> None:
    """save_node_keys will not replace an existing file unless asked."""
    path = tmp_path / "plant.key"
    held = keys.node_keys(ROOT, "plant", NODES)
    keys.save_node_keys(path, held)
    with pytest.raises(KeyFileError, match="already exists"):
        keys.save_node_keys(path, held)
    keys.save_node_keys(path, held, overwrite=True)
    assert keys.load_node_keys(path) == held


def test_load_refuses_group_or_world_readable_files(tmp_path: Path) -> None:
    """A key file readable by group or others is refused with the chmod to run."""
    path = keys.save_node_keys(tmp_path / "plant.key", keys.node_keys(ROOT, "plant", NODES))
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
    path_doc = keys.node_keys(ROOT, node, NODES)
    return {
        "format": "mtd-node-key",
        "version": 1,
        "node": node,
        "mac": path_doc.mac.hex(),
        "verify": {k: v.hex() for k, v in path_doc.verify.items()},
        "schedule_aead": None if path_doc.schedule_aead is None else path_doc.schedule_aead.hex(),
        "schedule_secret": None,
    }


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"format": "other"}, "'format'"),
        ({"version": 2}, "'version'"),
        ({"mac": "zz" * 32}, "'mac' is not hex"),
        ({"mac": "ab" * 16}, "'mac' must be 64 hex"),
        ({"node": "Bad Node"}, "'node'"),
        ({"verify": {"plant": "ab" * 32}}, "observer does not verify 'plant'"),
        ({"verify": {"fusion": "ab"}}, "'verify.fusion'"),
        ({"verify": []}, "'verify' must be an object"),
        ({"schedule_aead": "ab" * 32}, "'schedule_aead' must be null"),
        ({"extra": 1}, "unexpected \\['extra'\\]"),
    ],
)
def test_load_validates_content(tmp_path: Path, change: dict[str, object], match: str) -> None:
    """A malformed node key file is refused with the file and field named."""
    path = write_doc(tmp_path / "observer.key", {**good_doc(), **change})
    with pytest.raises(KeyFileError, match=match) as info:
        keys.load_node_keys(path)
    assert info.value.path == path and str(path) in str(info.value)


def test_load_requires_the_keys_a_role_needs(tmp_path: Path) -> None:
    """A sensor file without the schedule AEAD key is refused."""
    path = write_doc(tmp_path / "sensor-0.key", {**good_doc("sensor-0"), "schedule_aead": None})
    with pytest.raises(KeyFileError, match="'schedule_aead' is required"):
        keys.load_node_keys(path)


def test_load_refuses_non_json(tmp_path: Path) -> None:
    """A file that is not a JSON object is refused."""
    with pytest.raises(KeyFileError, match="not a JSON"):
        keys.load_node_keys(write_doc(tmp_path / "a.key", "{nope"))
    with pytest.raises(KeyFileError, match="not a JSON object"):
        keys.load_node_keys(write_doc(tmp_path / "b.key", "[1]"))
