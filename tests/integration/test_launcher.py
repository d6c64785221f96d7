"""The deploy launcher with real processes on 127.0.0.1: order, readiness, restarts, faults, cleanup.

Every test bounds its time (``time_limit`` marker, SIGALRM in conftest) and registers every pid the
launcher spawned with the ``reaper``, so nothing survives a failing test. Order is judged from the
launcher's recorded events (wall-clock times) and the services' own logs, never from sleeps.
"""

from __future__ import annotations

import json
import re
import signal
import subprocess
import textwrap
import time
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from tests.integration.conftest import PYTHON, REPO_ROOT, ProcessReaper, group_members, pid_running, wait_for
from deploy.launcher import (
    DeployError,
    DeployFileError,
    Deployment,
    NotReadyError,
    RestartPolicy,
    load_spec,
    main,
    parse_spec,
)

pytestmark = pytest.mark.integration

DUMMY = str(REPO_ROOT / "tests" / "integration" / "_dummy_service.py")


def deploy_text(run_dir: Path, router: str, services: str, *, name: str = "t", router_service: bool = True) -> str:
    head = f"""
        [deployment]
        name = "{name}"
        run_dir = "{run_dir}"
        router = "{router}"
        workdir = "{REPO_ROOT}"

        [env]
        MTD_TEST = "1"
        """
    router_block = """
        [services.router]
        command = ["{python}", "-m", "services.router", "--listen", "{router}", "--deployment", "{deployment}"]
        ready = { log = "MTD-READY" }
        ready_timeout_s = 10
        """
    return textwrap.dedent(head) + (textwrap.dedent(router_block) if router_service else "") + textwrap.dedent(services)


def dummy(*args: str) -> str:
    """TOML array for a dummy-service command connected to this deployment's router."""
    argv = ["{python}", DUMMY, "--connect", "{router}", "--deployment", "{deployment}", *args]
    return "[" + ", ".join(json.dumps(a) for a in argv) + "]"


def spawned_pids(dep: Deployment) -> list[int]:
    return [e.pid for e in dep.events if e.kind in ("spawn", "restart") and e.pid is not None]


def event(dep: Deployment, instance: str, kind: str, nth: int = 0) -> Any:
    matches = [e for e in dep.events if e.instance == instance and e.kind == kind]
    assert len(matches) > nth, f"no {kind!r} event #{nth} for {instance}: {dep.events}"
    return matches[nth]


def token_times(dep: Deployment, instance: str) -> list[float]:
    return [float(t) for t in re.findall(r"token-declared at=([0-9.]+)", dep.logs(instance))]


@pytest.fixture
def make_deployment(
    tmp_path: Path, router_endpoint: str, reaper: ProcessReaper
) -> Callable[..., Deployment]:
    """``make_deployment(services_toml, **kw)``: a Deployment on a fresh router port, taken down and
    swept (every pid it ever spawned) at teardown."""

    def make(services: str, **kwargs: Any) -> Deployment:
        path = tmp_path / "deploy.toml"
        path.write_text(deploy_text(tmp_path / "run", router_endpoint, services, **kwargs))
        dep = Deployment.from_file(path)

        def cleanup() -> None:
            reaper.add_many(spawned_pids(dep))
            dep.down(timeout=2.0)

        reaper.on_cleanup(cleanup)
        return dep

    return make


# ==================================================================================================
# Deploy files (no processes)
# ==================================================================================================

BAD_FILES = [
    ('[services.a]\ncommand = ["x"]\nreplica = 3\n', r"services\.a\.replica: unknown field \(did you mean 'replicas'\?\)"),
    ('[deploymnet]\nname = "x"\n[services.a]\ncommand = ["x"]\n', r"deploymnet: unknown field \(did you mean 'deployment'\?\)"),
    ("[services.a]\nreplicas = 2\n", r"services\.a\.command: missing"),
    ('[services.a]\ncommand = "python -m x"\n', r"services\.a\.command: expected a non-empty list of non-empty strings"),
    ('[services.a]\ncommand = ["x"]\ndepends_on = ["b"]\n', r"services\.a\.depends_on: unknown service 'b'"),
    (
        '[services.a]\ncommand = ["x"]\ndepends_on = ["b"]\n[services.b]\ncommand = ["x"]\ndepends_on = ["a"]\n',
        r"dependency cycle a -> b -> a",
    ),
    ('[services.a]\ncommand = ["x"]\ndepends_on = ["a"]\n', r"services\.a\.depends_on: dependency cycle a -> a"),
    ('[services.a]\ncommand = ["x"]\nrestart = "sometimes"\n', r"services\.a\.restart: expected one of 'no', 'on-failure'"),
    (
        '[services.a]\ncommand = ["x"]\nready = { log = "X", none = true }\n',
        r"services\.a\.ready: expected exactly one of",
    ),
    ('[services.a]\ncommand = ["x"]\nready = { none = false }\n', r"services\.a\.ready\.none: expected true"),
    ('[services.a]\ncommand = ["{pyhton}"]\n', r"services\.a\.command\[0\]: unknown placeholder \{pyhton\}"),
    ('[services.a]\ncommand = ["x"]\nreplicas = 0\n', r"services\.a\.replicas: expected an integer >= 1, got 0"),
    ('[services.a]\ncommand = ["x"]\nreplicas = true\n', r"services\.a\.replicas: expected an integer >= 1"),
    (
        '[services.a]\ncommand = ["x"]\nready = { liveliness = "mtd/t/alive/a" }\n',
        r"services\.a\.ready\.liveliness: the key is relative to mtd/t/",
    ),
    (
        '[services.a]\ncommand = ["x"]\nready = { liveliness = "alive//a" }\n',
        r"services\.a\.ready\.liveliness: invalid key expression 'mtd/t/alive//a'",
    ),
    ('[services.a]\ncommand = ["x"]\nenv = { N = [1] }\n', r"services\.a\.env\.N: environment values are strings"),
    ('[services."a.b"]\ncommand = ["x"]\n', r"services\.a\.b: service names start with a letter"),
    ('[deployment]\nname = "t"\n', r"services: expected at least one \[services\.<name>\] table"),
    ('[deployment]\nname = "a/b"\n[services.a]\ncommand = ["x"]\n', r"deployment\.name: expected one key chunk"),
]


@pytest.mark.parametrize(("text", "match"), BAD_FILES, ids=[m for _, m in BAD_FILES])
def test_bad_deploy_file_names_service_and_field(text: str, match: str) -> None:
    """An invalid deploy file raises DeployFileError naming the offending field path."""
    if "[deployment]" not in text:
        text = '[deployment]\nname = "t"\n' + text
    with pytest.raises(DeployFileError, match=match):
        parse_spec(tomllib.loads(text), source="bad.toml")


def test_all_problems_are_reported_together() -> None:
    """Every problem of a file is listed at once, one per line."""
    text = '[services.a]\nreplicas = "two"\nrestart = "x"\n[services.b]\ncommand = ["x"]\ndepends_on = ["c"]\n'
    with pytest.raises(DeployFileError) as info:
        parse_spec(tomllib.loads(text), source="bad.toml")
    assert len(info.value.problems) == 4, info.value.problems
    assert str(info.value).startswith("deploy file bad.toml has 4 problems:")
    assert isinstance(info.value, ValueError)


def test_file_errors_from_disk_and_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Bad TOML and missing files are DeployFileErrors; the CLI prints them and exits 2."""
    bad = tmp_path / "bad.toml"
    bad.write_text("[services.a\ncommand = 1\n")
    with pytest.raises(DeployFileError, match=r"bad\.toml: not valid TOML"):
        load_spec(bad)
    with pytest.raises(DeployFileError, match="file not found"):
        load_spec(tmp_path / "missing.toml")
    bad.write_text('[services.a]\ncommand = ["x"]\nreplica = 3\n')
    assert main(["check", str(bad)]) == 2
    assert "services.a.replica: unknown field" in capsys.readouterr().err


def test_replicas_placeholders_env_and_levels(tmp_path: Path) -> None:
    """Replicas get {replica}/{name} substituted in command, env and ready; levels follow depends_on."""
    text = textwrap.dedent(
        """
        [deployment]
        name = "paper"
        router = "tcp/127.0.0.1:7999"
        [env]
        WHO = "{name}@{deployment}"
        [services.sensor]
        command = ["{python}", "-m", "services.sensor", "--id", "sensor-{replica:02d}", "--connect", "{router}"]
        replicas = 3
        depends_on = ["scheduler"]
        ready = { liveliness = "alive/sensor/sensor-{replica:02d}" }
        env = { LITERAL = "{{braces}}" }
        restart = "on-failure"
        max_restarts = 2
        backoff_s = 0
        [services.scheduler]
        command = ["{python}", "-m", "services.scheduler"]
        host = "hostB"
        """
    )
    spec = parse_spec(tomllib.loads(text), source=str(tmp_path / "paper.toml"), base_dir=tmp_path, python="/py")
    assert spec.levels == (("scheduler",), ("sensor",))
    assert [i.name for i in spec.instances()] == ["scheduler", "sensor.0", "sensor.1", "sensor.2"]
    s1 = spec.instance("sensor.1")
    assert s1.argv == ("/py", "-m", "services.sensor", "--id", "sensor-01", "--connect", "tcp/127.0.0.1:7999")
    assert s1.env["WHO"] == "sensor.1@paper" and s1.env["LITERAL"] == "{braces}"
    assert s1.env["MTD_INSTANCE"] == "sensor.1" and s1.env["PYTHONUNBUFFERED"] == "1"
    assert s1.ready.key == "mtd/paper/alive/sensor/sensor-01"
    assert s1.restart == RestartPolicy("on-failure", 2, 0.0)
    assert spec.instance("scheduler").host == "hostB"
    assert spec.run_dir == (tmp_path / "runs" / "paper").resolve()  # no pyproject.toml above tmp_path


def test_restart_policy_decisions() -> None:
    """on-failure restarts non-zero and signal exits, always restarts any exit, both within max_restarts."""
    on_failure = RestartPolicy("on-failure", max_restarts=2)
    assert on_failure.should_restart(3, 0) and on_failure.should_restart(-9, 1)
    assert not on_failure.should_restart(0, 0)
    assert not on_failure.should_restart(3, 2)
    assert on_failure.should_restart(None, 0)  # unknown exit status counts as a failure
    assert RestartPolicy("always", max_restarts=None).should_restart(0, 1000)
    assert not RestartPolicy("no").should_restart(1, 0)


# ==================================================================================================
# Real processes
# ==================================================================================================


@pytest.mark.time_limit(30)
def test_dependents_start_only_after_liveliness_token(make_deployment: Callable[..., Deployment]) -> None:
    """Each level is spawned only after the previous one's readiness check passed (token seen)."""
    dep = make_deployment(
        f"""
        [services.a]
        command = {dummy("--id", "a", "--ready-delay", "0.5")}
        depends_on = ["router"]
        ready = {{ liveliness = "alive/dummy/a" }}
        [services.b]
        command = {dummy("--id", "b")}
        depends_on = ["a"]
        ready = {{ liveliness = "alive/dummy/b" }}
        """
    )
    assert dep.up() == ["router", "a", "b"]
    assert event(dep, "router", "ready").time <= event(dep, "a", "spawn").time
    (a_token,) = token_times(dep, "a")
    assert a_token <= event(dep, "a", "ready").time <= event(dep, "b", "spawn").time
    (b_token,) = token_times(dep, "b")
    assert b_token <= event(dep, "b", "ready").time
    # a waited 0.5 s before declaring its token, and b was not spawned in the meantime
    assert event(dep, "b", "spawn").time - event(dep, "a", "spawn").time >= 0.5
    assert [row.status for row in dep.ps()] == ["alive", "alive", "alive"]
    dep.down(timeout=5.0)
    assert not any(pid_running(pid) for pid in spawned_pids(dep))


@pytest.mark.time_limit(30)
def test_replicas_substitute_replica_and_name(make_deployment: Callable[..., Deployment]) -> None:
    """replicas = 3 starts dummy.0..2, each with its own id, token and environment."""
    dep = make_deployment(
        f"""
        [services.dummy]
        command = {dummy("--id", "d-{replica}", "--print-env", "MTD_INSTANCE", "--print-env", "WHO")}
        replicas = 3
        depends_on = ["router"]
        ready = {{ liveliness = "alive/dummy/d-{{replica}}" }}
        env = {{ WHO = "{{name}}" }}
        """
    )
    dep.up()
    rows = {row.instance: row for row in dep.ps()}
    assert sorted(rows) == ["dummy.0", "dummy.1", "dummy.2", "router"]
    for i in range(3):
        text = dep.logs(f"dummy.{i}")
        assert f"env MTD_INSTANCE=dummy.{i}" in text and f"env WHO=dummy.{i}" in text
        assert f"key=mtd/t/alive/dummy/d-{i}" in text
        assert rows[f"dummy.{i}"].status == "alive"
        assert Path(dep.pid_path(f"dummy.{i}")).read_text().strip() == str(rows[f"dummy.{i}"].pid)
    # Readiness here is the liveliness token, which the dummy declares just before it prints
    # MTD-READY: the line may land a moment after up() returns (it failed CI once).
    wait_for(lambda: all(re.search(rf"^dummy\.{i} \| MTD-READY$", dep.logs("dummy"), re.MULTILINE) for i in range(3)),
             timeout=5.0, what="MTD-READY in the combined log of dummy.0..2")
    with pytest.raises(DeployError, match="has 3 instances"):
        dep.kill("dummy")


@pytest.mark.time_limit(30)
def test_crashing_service_is_restarted_on_failure_and_counted(make_deployment: Callable[..., Deployment]) -> None:
    """supervise_once restarts an on-failure service that exits 3, up to max_restarts; "no" stays down."""
    dep = make_deployment(
        f"""
        [services.crashy]
        command = {dummy("--no-zenoh", "--crash-after", "0.3", "--exit-code", "3")}
        restart = "on-failure"
        max_restarts = 2
        backoff_s = 0
        [services.once]
        command = {dummy("--no-zenoh", "--crash-after", "0.3", "--exit-code", "3")}
        restart = "no"
        """,
        router_service=False,
    )
    dep.up()
    first = dep.pid("crashy")

    def settled() -> bool:
        dep.supervise_once()
        rows = {r.instance: r for r in dep.ps()}
        return rows["crashy"].restarts == 2 and rows["crashy"].status == "exited(3)" and rows["once"].status == "exited(3)"

    wait_for(settled, 20.0, interval=0.05, what="two restarts of crashy and both exited")
    restarts = [e for e in dep.events if e.instance == "crashy" and e.kind == "restart"]
    assert len(restarts) == 2 and len({first, *(e.pid for e in restarts)}) == 3
    exits = [e for e in dep.events if e.instance == "crashy" and e.kind == "exit"]
    assert [e.detail for e in exits] == ["code 3"] * 3
    assert all(x.time <= r.time for x, r in zip(exits, restarts, strict=False))  # each restart follows an exit
    assert dep.logs("crashy").count("MTD-READY") == 3
    assert dep.supervise_once() == []  # budget used: nothing more happens
    assert {r.instance: r.restarts for r in dep.ps()} == {"crashy": 2, "once": 0}


@pytest.mark.time_limit(30)
@pytest.mark.parametrize(
    ("command", "match", "log_line"),
    [
        (dummy("--id", "n", "--never-ready"), r"'never' was not ready within 1\.5 s \(liveliness token", "never ready"),
        (
            '["{python}", "-c", "import sys; print(\'boom\'); sys.exit(4)"]',
            r"'never' exited with code 4 before it was ready",
            "boom",
        ),
    ],
    ids=["never-ready", "exits-early"],
)
def test_service_that_never_gets_ready_fails_up_and_leaves_nothing(
    make_deployment: Callable[..., Deployment], command: str, match: str, log_line: str
) -> None:
    """up() raises NotReadyError with the instance's last log lines and takes down what it started."""
    dep = make_deployment(
        f"""
        [services.never]
        command = {command}
        depends_on = ["router"]
        ready = {{ liveliness = "alive/dummy/n" }}
        ready_timeout_s = 1.5
        [services.after]
        command = {dummy("--id", "after")}
        depends_on = ["never"]
        """
    )
    started = time.monotonic()
    with pytest.raises(NotReadyError, match=match) as info:
        dep.up()
    assert time.monotonic() - started < 10.0
    assert log_line in info.value.log_tail and log_line in str(info.value)
    assert "last 20 lines of" in str(info.value)
    pids = spawned_pids(dep)
    assert len(pids) == 2  # router and never; "after" was never spawned
    assert not any(pid_running(pid) or group_members(pid) for pid in pids)
    assert {r.instance: r.status for r in dep.ps()}["after"] == "down"


@pytest.mark.time_limit(30)
def test_kill_then_restart_comes_back_ready(make_deployment: Callable[..., Deployment]) -> None:
    """A SIGKILLed instance shows exited(-9); restart() spawns a new pid and waits for its new token."""
    dep = make_deployment(
        f"""
        [services.worker]
        command = {dummy("--id", "w")}
        depends_on = ["router"]
        ready = {{ liveliness = "alive/dummy/w" }}
        """
    )
    dep.up()
    old = dep.pid("worker")
    assert dep.kill("worker", wait=True) == old
    assert {r.instance: r.status for r in dep.ps()}["worker"] == "exited(-9)"
    new = dep.restart("worker", timeout=10.0)
    assert new != old and not pid_running(old)
    assert token_times(dep, "worker")[-1] <= event(dep, "worker", "ready", 1).time  # ready on the new token
    row = {r.instance: r for r in dep.ps()}["worker"]
    assert (row.pid, row.status, row.restarts) == (new, "alive", 1)
    dep.wait_ready("worker", timeout=2.0)


@pytest.mark.time_limit(30)
def test_stop_and_cont_freeze_and_resume_the_group(make_deployment: Callable[..., Deployment]) -> None:
    """stop() SIGSTOPs the instance (ps: stopped), cont() resumes the same process (ps: alive)."""
    dep = make_deployment(
        f"""
        [services.worker]
        command = {dummy("--id", "w", "--spawn-child")}
        depends_on = ["router"]
        ready = {{ liveliness = "alive/dummy/w" }}
        """
    )
    dep.up()
    pid = dep.stop("worker")
    child = int(re.search(r"child pid=(\d+)", dep.logs("worker")).group(1))  # type: ignore[union-attr]

    def state(p: int) -> str:
        return open(f"/proc/{p}/stat").read().rsplit(")", 1)[1].split()[0]

    assert state(pid) == "T"  # stop() returns once the leader is stopped
    wait_for(lambda: state(child) == "T", 2.0, what="the child in the same group to stop too")
    assert {r.instance: r.status for r in dep.ps()}["worker"] == "stopped"
    assert dep.cont("worker") == pid
    assert {r.instance: (r.pid, r.status) for r in dep.ps()}["worker"] == (pid, "alive")
    dep.wait_ready("worker", timeout=2.0)


@pytest.mark.time_limit(30)
def test_down_leaves_no_process_even_stubborn_stopped_or_forked(make_deployment: Callable[..., Deployment]) -> None:
    """down() ends stopped instances gracefully, SIGKILLs a SIGTERM-ignoring one and its child."""
    dep = make_deployment(
        f"""
        [services.stubborn]
        command = {dummy("--id", "s", "--ignore-sigterm", "--spawn-child")}
        depends_on = ["router"]
        ready = {{ liveliness = "alive/dummy/s" }}
        [services.frozen]
        command = {dummy("--id", "f")}
        depends_on = ["router"]
        ready = {{ liveliness = "alive/dummy/f" }}
        """
    )
    dep.up()
    dep.stop("frozen")
    child = int(re.search(r"child pid=(\d+)", dep.logs("stubborn")).group(1))  # type: ignore[union-attr]
    pids = spawned_pids(dep)
    started = time.monotonic()
    dep.down(timeout=1.0)
    elapsed = time.monotonic() - started
    assert elapsed < 5.0
    for pid in [*pids, child]:
        assert not pid_running(pid), f"pid {pid} survived down"
    assert not any(group_members(pid) for pid in pids)
    rows = {r.instance: r.status for r in dep.ps()}
    assert rows == {"router": "exited(0)", "stubborn": "exited(-9)", "frozen": "exited(0)"}
    assert "stopping" in dep.logs("frozen")  # SIGTERM reached it after SIGCONT: a graceful exit
    assert not list(dep.run_dir.glob("*.pid"))
    assert json.loads(dep.state_path.read_text())["phase"] == "down"


# ==================================================================================================
# CLI from separate processes
# ==================================================================================================


def cli(*args: str, timeout: float = 25.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [PYTHON, "-m", "deploy", *args], cwd=REPO_ROOT, capture_output=True, text=True, timeout=timeout, check=False
    )


def state_pids(state_path: Path) -> list[int]:
    state = json.loads(state_path.read_text())
    pids = [rec["pid"] for rec in state["instances"].values() if rec.get("pid")]
    if state.get("supervisor"):
        pids.append(state["supervisor"]["pid"])
    return pids


@pytest.mark.time_limit(30)
def test_cli_detached_up_then_ps_kill_logs_down(tmp_path: Path, router_endpoint: str, reaper: ProcessReaper) -> None:
    """`up -d` leaves a supervisor; separate `ps`, `kill`, `logs`, `down` work through the state file."""
    path = tmp_path / "deploy.toml"
    run_dir = tmp_path / "run"
    path.write_text(
        deploy_text(
            run_dir,
            router_endpoint,
            f"""
            [services.worker]
            command = {dummy("--id", "w")}
            depends_on = ["router"]
            ready = {{ liveliness = "alive/dummy/w" }}
            restart = "on-failure"
            backoff_s = 0
            """,
        )
    )
    reaper.on_cleanup(lambda: (reaper.add_many(state_pids(run_dir / "state.json")), cli("down", str(path))))
    up = cli("up", str(path), "-d")
    assert up.returncode == 0, up.stderr
    assert re.search(r"^worker\s+\d+\s+alive", up.stdout, re.MULTILINE), up.stdout
    state = json.loads((run_dir / "state.json").read_text())
    supervisor = state["supervisor"]["pid"]
    old = state["instances"]["worker"]["pid"]
    reaper.add_many(state_pids(run_dir / "state.json"))
    assert pid_running(supervisor) and pid_running(old)

    ps = cli("ps", str(path), "--json")
    rows = {r["instance"]: r for r in json.loads(ps.stdout)}
    assert rows["worker"]["status"] == "alive" and rows["worker"]["pid"] == old

    killed = cli("kill", str(path), "worker")
    assert killed.returncode == 0 and f"SIGKILL to group {old}" in killed.stdout

    def restarted() -> dict[str, Any] | None:
        row = {r["instance"]: r for r in json.loads(cli("ps", str(path), "--json").stdout)}["worker"]
        ready_again = (run_dir / "worker.log").read_text().count("MTD-READY") == 2
        return row if row["restarts"] == 1 and row["status"] == "alive" and ready_again else None

    second = wait_for(restarted, 15.0, interval=0.2, what="the supervisor to restart worker")["pid"]
    assert second != old and not pid_running(old)
    reaper.add(second)
    logs = cli("logs", str(path), "worker")
    assert logs.stdout.count("MTD-READY") == 2 and "exited with code -9 (SIGKILL)" in logs.stdout

    # restart goes through the supervisor, which stays the parent of the new process
    restart = cli("restart", str(path), "worker")
    assert restart.returncode == 0, restart.stderr
    third = int(re.search(r"restarted pid (\d+)", restart.stdout).group(1))  # type: ignore[union-attr]
    reaper.add(third)
    row = {r["instance"]: r for r in json.loads(cli("ps", str(path), "--json").stdout)}["worker"]
    assert (row["pid"], row["status"], row["restarts"]) == (third, "alive", 2)
    assert Path(f"/proc/{third}/stat").read_text().rsplit(")", 1)[1].split()[1] == str(supervisor)  # its ppid

    down = cli("down", str(path), "--timeout", "3")
    assert down.returncode == 0, down.stderr
    for pid in (supervisor, old, second, third, state["instances"]["router"]["pid"]):
        assert not pid_running(pid), f"pid {pid} survived down"
    assert "supervisor: none" in down.stdout


@pytest.mark.time_limit(30)
def test_cli_up_failure_exits_nonzero_with_log_tail(tmp_path: Path, router_endpoint: str, reaper: ProcessReaper) -> None:
    """`up -d` of a never-ready service exits 1, prints its last log lines and leaves no process."""
    path = tmp_path / "deploy.toml"
    run_dir = tmp_path / "run"
    path.write_text(
        deploy_text(
            run_dir,
            router_endpoint,
            f"""
            [services.never]
            command = {dummy("--id", "n", "--never-ready")}
            depends_on = ["router"]
            ready = {{ liveliness = "alive/dummy/n" }}
            ready_timeout_s = 1.5
            """,
        )
    )
    reaper.on_cleanup(lambda: reaper.add_many(state_pids(run_dir / "state.json")))
    up = cli("up", str(path), "-d")
    assert up.returncode == 1
    assert "'never' was not ready within 1.5 s" in up.stderr and "never ready: waiting until stopped" in up.stderr
    for pid in state_pids(run_dir / "state.json"):
        wait_for(lambda pid=pid: not pid_running(pid), 5.0, what=f"pid {pid} to end")


@pytest.mark.time_limit(30)
def test_cli_foreground_up_multiplexes_logs_and_ctrl_c_downs(
    tmp_path: Path, router_endpoint: str, reaper: ProcessReaper
) -> None:
    """Foreground `up` prints prefixed logs, and SIGINT (Ctrl-C) takes everything down, exit 0."""
    path = tmp_path / "deploy.toml"
    run_dir = tmp_path / "run"
    path.write_text(deploy_text(run_dir, router_endpoint, f'[services.worker]\ncommand = {dummy("--id", "w")}\n'))
    proc = reaper.spawn([PYTHON, "-m", "deploy", "up", str(path)], cwd=REPO_ROOT, stdout=subprocess.PIPE,
                        stderr=subprocess.PIPE, text=True)
    state_path = run_dir / "state.json"
    wait_for(lambda: state_path.exists() and json.loads(state_path.read_text())["phase"] == "up", 15.0,
             what="foreground up to be up")
    pids = state_pids(state_path)
    reaper.add_many(pids)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=15.0)
    assert proc.returncode == 0, err
    assert re.search(r"^worker +\| MTD-READY$", out, re.MULTILINE) and re.search(r"^router +\| MTD-READY$", out, re.MULTILINE)
    assert not any(pid_running(pid) for pid in pids)
