"""The launcher's preflight: files the commands read (--model, --keys, --tls-dir) are checked before
anything starts, and each missing one is named with the command that creates it."""

from __future__ import annotations

import json
import textwrap
import tomllib
from pathlib import Path

import pytest

from deploy.launcher import Deployment, MissingFilesError, main, parse_spec
from deploy.launcher.preflight import check, requirements

SERVICES = """
[services.scheduler]
command = ["{python}", "-m", "services.scheduler", "--model", "{run_dir}/model.npz", "--keys", "{run_dir}/keys"]
[services.sensor]
command = ["{python}", "-m", "services.sensor", "--model={run_dir}/model.npz", "--keys", "keys",
           "--tls-dir", "{run_dir}/certs", "--tls-name", "sensors-{replica}"]
replicas = 2
depends_on = ["scheduler"]
cwd = "sub"
[services.other]
command = ["{python}", "-m", "services.attacker", "--model", "{run_dir}/model.npz"]
host = "hostB"
"""


def deploy_file(tmp_path: Path) -> Path:
    path = tmp_path / "d.toml"
    path.write_text(f'[deployment]\nname = "t"\nrun_dir = "{tmp_path / "run"}"\nworkdir = "{tmp_path}"\n'
                    + textwrap.dedent(SERVICES))
    return path


def spec_of(tmp_path: Path):
    return parse_spec(tomllib.loads(deploy_file(tmp_path).read_text()), source="d.toml", python="/py")


def test_requirements_come_from_the_expanded_command(tmp_path: Path) -> None:
    """--model P, --model=P, --keys D (relative to the instance's cwd) and --tls-dir with --tls-name."""
    sensor = spec_of(tmp_path).instance("sensor.1")
    reqs = {(r.what, str(r.path)) for r in requirements(sensor)}
    run = tmp_path / "run"
    assert reqs == {
        ("model file", str(run / "model.npz")),
        ("key directory", str(tmp_path / "sub" / "keys")),
        ("certificate directory", str(run / "certs")),
        ("certificate", str(run / "certs" / "ca.pem")),
        ("certificate", str(run / "certs" / "sensors-1.pem")),
        ("certificate", str(run / "certs" / "sensors-1-key.pem")),
    }


def test_nothing_there_reports_each_path_once_with_its_command(tmp_path: Path) -> None:
    """Missing model, key folders and certificate folder: one item per path, users listed, fix given."""
    spec = spec_of(tmp_path)
    run = tmp_path / "run"
    found = check(spec.instances())  # start order: scheduler and other (level 0), then the sensors
    assert [(m.what, m.path) for m in found] == [
        ("model file", run / "model.npz"),
        ("key directory", run / "keys"),
        ("key directory", tmp_path / "sub" / "keys"),
        ("certificate directory", run / "certs"),  # the folder is reported, not each file in it
    ]
    model = found[0]
    assert model.needed_by == ("scheduler", "other", "sensor.0", "sensor.1")
    assert model.reason == "not found"
    assert model.fix == f"mtd model generate --paper --seed 0 --out {run / 'model.npz'}"
    assert found[3].needed_by == ("sensor.0", "sensor.1")
    # sensors-0/1 are not among `mtd keys certs`' default names: the command lists them after the defaults
    assert found[3].fix.startswith(f"mtd keys certs {run / 'certs'} --names router,")
    assert found[3].fix.endswith(",sensors-0,sensors-1")
    key_dirs = [m for m in check(spec.instances()) if m.what == "key directory"]
    assert [(m.path, m.fix) for m in key_dirs] == [
        (tmp_path / "run" / "keys", f"mtd keys init {tmp_path / 'run' / 'keys'}"),
        (tmp_path / "sub" / "keys", f"mtd keys init {tmp_path / 'sub' / 'keys'}"),
    ]


def test_empty_key_folder_and_missing_certificate_are_reported(tmp_path: Path) -> None:
    """An empty key directory counts as missing (any file in it will do); so does a node's certificate."""
    spec = spec_of(tmp_path)
    run = tmp_path / "run"
    (run / "keys").mkdir(parents=True)
    (run / "model.npz").write_bytes(b"x")
    (tmp_path / "sub" / "keys").mkdir(parents=True)
    (tmp_path / "sub" / "keys" / "whatever-the-services-read.key").write_text("k")
    (run / "certs").mkdir()
    for name in ("ca.pem", "sensors-0.pem", "sensors-0-key.pem", "sensors-1.pem"):
        (run / "certs" / name).write_text("c")
    missing = check(spec.instances())
    assert [(m.what, m.path.name, m.reason, m.needed_by) for m in missing] == [
        ("key directory", "keys", "empty", ("scheduler",)),
        ("certificate", "sensors-1-key.pem", "not found", ("sensor.1",)),
    ]
    (run / "keys" / "fusion.key").write_text("k")
    (run / "certs" / "sensors-1-key.pem").write_text("c")
    assert check(spec.instances()) == ()


def test_up_refuses_before_starting_anything(tmp_path: Path) -> None:
    """Deployment.up raises MissingFilesError naming the commands; no event, no log, no state file."""
    dep = Deployment.from_file(deploy_file(tmp_path))
    with pytest.raises(MissingFilesError, match=r"create it with: mtd keys init .*run/keys") as info:
        dep.up(["scheduler"])
    assert "mtd model generate --paper --seed 0 --out" in str(info.value)
    assert all(m.needed_by == ("scheduler",) for m in info.value.missing)  # only what up(["scheduler"]) starts
    assert dep.events == [] and not (tmp_path / "run").exists()


@pytest.mark.parametrize("detach", [[], ["-d"]], ids=["foreground", "detached"])
def test_cli_up_names_missing_files_and_exits_1(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], detach: list[str]
) -> None:
    """`up` (foreground or -d) prints what is missing and how to create it, exits 1, starts no process."""
    path = deploy_file(tmp_path)
    assert main(["up", str(path), *detach]) == 1
    err = capsys.readouterr().err
    assert "nothing started, files the services need are missing" in err
    assert "model file" in err and "mtd model generate --paper --seed 0 --out" in err
    assert "mtd keys init" in err and "mtd keys certs" in err
    assert "other" not in err.split("model.npz", 1)[1].split("\n")[0]  # host hostB: not checked here
    assert not (tmp_path / "run" / "supervisor.log").exists()
    state = tmp_path / "run" / "state.json"
    assert not state.exists() or json.loads(state.read_text())["supervisor"] is None


def test_a_transducer_attacker_needs_its_key_file_and_the_hint_says_how(tmp_path: Path) -> None:
    """With a transducer attacker in the deploy file, the key command named carries its sensors, and a
    key directory made without them is reported for the missing attacker.key."""
    text = f'''[deployment]
name = "t"
run_dir = "{tmp_path / 'run'}"
workdir = "{tmp_path}"
[services.attacker]
command = ["{{python}}", "-m", "services.attacker", "--keys", "{{run_dir}}/keys", "--sensors", "5-9"]
[services.plant]
command = ["{{python}}", "-m", "services.plant", "--keys", "{{run_dir}}/keys"]
'''
    spec = parse_spec(tomllib.loads(text), source="d.toml", python="/py")
    instances = [inst for svc in spec.services.values() for inst in svc.instances]
    (missing,) = check(instances)
    assert missing.fix.endswith("--attacker 5-9"), missing
    keys = tmp_path / "run" / "keys"
    keys.mkdir(parents=True)
    (keys / "plant.key").write_text("{}")
    (missing,) = check(instances)
    assert missing.path == keys / "attacker.key" and "--attacker 5-9" in missing.fix, missing
