"""The sensor service's host options: a process is one host with one key file (issue 11)."""

from __future__ import annotations

from pathlib import Path

import pytest

from mtd import keys
from mtd.model import paper_model, save_model
from services.sensor.__main__ import SensorConfig, build_node, build_parser

HOSTS = {"c1": (0, 1, 2, 3, 4), "c2": (5, 6, 7, 8, 9)}


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("run")
    save_model(paper_model(0), d / "model.npz")
    keys.init_keys(d / "keys", keys.default_nodes(10, hosts=HOSTS), hosts=HOSTS)
    return d


def _cfg(run_dir: Path, *args: str) -> SensorConfig:
    return SensorConfig.from_args(build_parser().parse_args(
        ["--model", str(run_dir / "model.npz"), "--keys", str(run_dir / "keys"), *args]))


def test_the_host_key_file_says_which_sensors_it_hosts(run_dir):
    """--host alone takes its sensors from sensor-<host>.key; the node seals as sensor-<host>."""
    cfg = _cfg(run_dir, "--host", "c2", "--tampered", "5-9")
    assert (cfg.host, cfg.ids, cfg.node_id) == ("c2", HOSTS["c2"], "sensor-c2")
    node = build_node(cfg)
    assert node.node == "sensor-c2" and node.layout.ids == HOSTS["c2"]
    assert node.estimates_topic.endswith("/sensor/c2/estimates")


def test_several_sensors_need_a_host_and_ids_must_match_the_key_file(run_dir):
    """--ids 0-4 without --host is refused naming the fix; --ids that the host does not own too."""
    with pytest.raises(SystemExit, match="--host NAME: a process that hosts several sensors is one host"):
        _cfg(run_dir, "--ids", "0-4")
    with pytest.raises(SystemExit, match="owns sensors \\[0, 1, 2, 3, 4\\], not \\[0, 1, 2\\]"):
        build_node(_cfg(run_dir, "--host", "c1", "--ids", "0-2"))
    with pytest.raises(SystemExit, match="a host name is lowercase"):
        _cfg(run_dir, "--host", "C_1", "--ids", "0-4")
    with pytest.raises(SystemExit, match="sensor-c3.key"):
        _cfg(run_dir, "--host", "c3")
    with pytest.raises(SystemExit, match="subset of the hosted sensors"):
        _cfg(run_dir, "--host", "c1", "--tampered", "5")
