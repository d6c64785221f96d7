"""The launcher's plan: what ``up`` and ``down`` would do, as data, checked without starting a process."""

from __future__ import annotations

import textwrap
import tomllib
from pathlib import Path

import pytest

from deploy.launcher import DeployError, Deployment, Observation, parse_spec, plan_down, plan_up
from deploy.launcher.preflight import Missing

TEXT = textwrap.dedent(
    """
    [deployment]
    name = "t"
    router = "tcp/127.0.0.1:7999"
    [services.router]
    command = ["{python}", "-m", "services.router"]
    [services.scheduler]
    command = ["{python}", "-m", "services.scheduler"]
    depends_on = ["router"]
    ready = { liveliness = "alive/scheduler/scheduler" }
    restart = "on-failure"
    [services.sensor]
    command = ["{python}", "-m", "services.sensor", "--id", "{replica}"]
    replicas = 2
    depends_on = ["scheduler", "remote"]
    [services.remote]
    command = ["{python}", "-m", "services.fusion"]
    depends_on = ["router"]
    host = "hostB"
    ready = { liveliness = "alive/fusion/fusion" }
    [services.elsewhere]
    command = ["{python}", "-m", "services.plant"]
    depends_on = ["sensor", "remote"]
    host = "hostB"
    """
)


@pytest.fixture
def spec(tmp_path: Path):
    return parse_spec(tomllib.loads(TEXT), source="t.toml", base_dir=tmp_path, python="/py")


def actions(plan) -> list[list[tuple[str, str]]]:
    return [[(s.action, s.instance.name) for s in level] for level in plan.levels]


def test_fresh_plan_spawns_local_instances_level_by_level(spec) -> None:
    """Nothing runs: every local instance is spawned in dependency order, remote ones a local one
    depends on are waited for (liveliness) or skipped (any other check)."""
    plan = plan_up(spec, Observation(), local_host="local")
    assert actions(plan) == [
        [("spawn", "router")],
        [("spawn", "scheduler"), ("wait-remote", "remote")],
        [("spawn", "sensor.0"), ("spawn", "sensor.1")],
        [("skip", "elsewhere")],
    ]
    assert plan.to_spawn() == ["router", "scheduler", "sensor.0", "sensor.1"]


def test_plan_prints_one_line_per_step_with_command_and_readiness(spec) -> None:
    """describe() shows each level, the action, the command line, the check and the restart policy."""
    lines = plan_up(spec, Observation(), local_host="local").describe().splitlines()
    assert lines[0] == "level 0:"
    assert lines[1] == "  spawn       router: /py -m services.router"
    assert lines[2].strip() == "ready: log marker 'MTD-READY', restart: no"
    assert "  wait-remote remote: host hostB, not local; waiting for mtd/t/alive/fusion/fusion" in lines
    assert "  skip        elsewhere: host hostB, not local; started by its launcher" in lines
    assert "  spawn       sensor.1: /py -m services.sensor --id 1" in lines
    assert not any("missing" in line for line in lines)


def test_running_instances_are_kept_and_only_the_closure_is_planned(spec) -> None:
    """up(["sensor"]) plans sensor and its dependencies only; what already runs is kept, not spawned."""
    plan = plan_up(spec, Observation(running=frozenset({"router"})), ["sensor"], local_host="local")
    assert actions(plan) == [
        [("keep", "router")], [("spawn", "scheduler"), ("wait-remote", "remote")],
        [("spawn", "sensor.0"), ("spawn", "sensor.1")], [],
    ]
    assert plan.to_spawn() == ["scheduler", "sensor.0", "sensor.1"]
    with pytest.raises(DeployError, match="unknown service 'nope'"):
        plan_up(spec, Observation(), ["nope"], local_host="local")


def test_host_label_decides_what_is_local(spec) -> None:
    """With --host hostB the hostB services are spawned and the local ones become remote/skip."""
    plan = plan_up(spec, Observation(), local_host="hostB")
    assert actions(plan)[1] == [("wait-remote", "scheduler"), ("spawn", "remote")]
    assert actions(plan)[0] == [("skip", "router")]


def test_plan_refuses_when_another_supervisor_or_launcher_runs_it(spec) -> None:
    """A live supervisor elsewhere, or an instance another launcher started, makes up() refuse."""
    with pytest.raises(DeployError, match="already up under supervisor pid 4242"):
        plan_up(spec, Observation(other_supervisor=4242), local_host="local")
    with pytest.raises(DeployError, match=r"instance 'router' is already running \(pid 77\), started by another"):
        plan_up(spec, Observation(running=frozenset({"router"}), foreign={"router": 77}), local_host="local")


def test_missing_files_are_narrowed_to_what_the_plan_spawns(spec, tmp_path: Path) -> None:
    """A missing file needed only by kept or remote instances does not block; the plan names the rest."""
    missing = (
        Missing("model file", tmp_path / "m.npz", "not found", ("router", "sensor.0"), "mtd model generate"),
        Missing("key directory", tmp_path / "keys", "empty", ("router",), "mtd keys init"),
    )
    plan = plan_up(spec, Observation(running=frozenset({"router"}), missing=missing), local_host="local")
    assert [(m.what, m.needed_by) for m in plan.missing] == [("model file", ("sensor.0",))]
    assert "missing files (nothing is started until they exist):" in plan.describe()
    with pytest.raises(DeployError, match="nothing started, files the services need are missing"):
        plan.check_files()


def test_down_plan_stops_leftovers_then_dependents_first(spec) -> None:
    """plan_down: names unknown to the file first, then the levels in reverse order."""
    names = ["router", "scheduler", "sensor.0", "sensor.1", "remote", "old.0"]
    assert plan_down(spec, names).batches == (
        ("old.0",), ("sensor.0", "sensor.1"), ("scheduler", "remote"), ("router",),
    )
    assert plan_down(spec, ["router"]).describe() == "stop 0: router"


def test_deployment_plan_observes_without_starting_anything(tmp_path: Path) -> None:
    """Deployment.plan_up on a fresh run folder: every instance spawned, no event, no file written."""
    path = tmp_path / "d.toml"
    path.write_text(TEXT.replace('name = "t"', f'name = "t"\nrun_dir = "{tmp_path / "run"}"'))
    dep = Deployment.from_file(path)
    assert dep.plan_up().to_spawn() == ["router", "scheduler", "sensor.0", "sensor.1"]
    assert dep.events == [] and not (tmp_path / "run").exists()
