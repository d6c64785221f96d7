"""Deploy files across hosts: [hosts] tables, per-host placeholders, --host checks, per-host launcher
files, the plan of one host, and deploy/mesh.toml against the namespace layout (no process, no socket)."""

from __future__ import annotations

import subprocess
import sys
import textwrap
import tomllib
from pathlib import Path

import pytest

from deploy import netns
from deploy.launcher import DeployError, DeployFileError, Deployment, Observation, load_spec, parse_spec, plan_up
from deploy.launcher.errors import UnknownHostError
from services.router.__main__ import split_endpoints

REPO = Path(__file__).resolve().parents[2]
MESH = REPO / "deploy" / "mesh.toml"

TEXT = textwrap.dedent(
    """
    [deployment]
    name = "t"
    [hosts.a]
    router = "tcp/127.0.0.1:7447"
    listen = ["tcp/127.0.0.1:7447", "tcp/10.0.0.1:7447"]
    peers = ["tcp/10.0.0.2:7447"]
    netns = "nsa"
    [hosts.b]
    router = "tcp/127.0.0.1:7448"
    [services.router_a]
    host = "a"
    command = ["{python}", "-m", "services.router", "--id", "{host}", "--listen", "{listen}", "--peers", "{peers}"]
    [services.router_b]
    host = "b"
    command = ["{python}", "-m", "services.router", "--listen", "{listen}", "--peers", "{peers}"]
    [services.scheduler]
    host = "a"
    command = ["{python}", "-m", "services.scheduler", "--connect", "{router}"]
    depends_on = ["router_a"]
    ready = { liveliness = "alive/scheduler/scheduler" }
    [services.sensor]
    host = "b"
    command = ["{python}", "-m", "services.sensor", "--connect", "{router}"]
    depends_on = ["router_b", "scheduler"]
    ready = { liveliness = "alive/sensor/s" }
    [services.plant]
    host = "a"
    command = ["{python}", "-m", "services.plant", "--connect", "{router}"]
    depends_on = ["sensor"]
    """
)


def _spec(tmp_path: Path, text: str = TEXT, **overrides):
    data = tomllib.loads(text)
    for key, value in overrides.items():
        data[key] = value
    return parse_spec(data, source="t.toml", base_dir=tmp_path, run_dir=tmp_path / "run", python="/py")


def actions(plan) -> list[list[tuple[str, str]]]:
    return [[(s.action, s.instance.name) for s in level] for level in plan.levels]


def test_placeholders_are_those_of_the_instance_host(tmp_path) -> None:
    """{router} is the service's own host's router; {listen}/{peers} its router's endpoints, comma-joined;
    {host} the host name."""
    spec = _spec(tmp_path)
    assert spec.instance("router_a").argv == ("/py", "-m", "services.router", "--id", "a", "--listen",
                                              "tcp/127.0.0.1:7447,tcp/10.0.0.1:7447", "--peers", "tcp/10.0.0.2:7447")
    assert spec.instance("router_b").argv[-4:] == ("--listen", "tcp/127.0.0.1:7448", "--peers", "")
    assert spec.instance("sensor").argv[-1] == "tcp/127.0.0.1:7448"
    assert spec.instance("scheduler").argv[-1] == "tcp/127.0.0.1:7447"
    assert spec.hosts["a"].netns == "nsa" and spec.hosts["b"].netns is None
    assert spec.router_of("b") == "tcp/127.0.0.1:7448"


def test_every_problem_of_a_hosts_file_is_named(tmp_path) -> None:
    """Unknown host of a service, a service without host, a bad router, a peer that is a listen endpoint,
    an unknown host field and two hosts on one namespace are all reported at once."""
    text = TEXT.replace('host = "b"\ncommand = ["{python}", "-m", "services.sensor"',
                        'host = "c"\ncommand = ["{python}", "-m", "services.sensor"')
    text = text.replace('[services.plant]\nhost = "a"\n', '[services.plant]\n')
    text = text.replace('router = "tcp/127.0.0.1:7448"', 'router = "nowhere"\nnetns = "nsa"\npeer = []')
    text = text.replace('peers = ["tcp/10.0.0.2:7447"]', 'peers = ["tcp/10.0.0.1:7447"]')
    with pytest.raises(DeployFileError) as err:
        _spec(tmp_path, text)
    problems = "\n".join(err.value.problems)
    assert "services.sensor.host: unknown host 'c' (hosts: a, b)" in problems
    assert "services.plant.host: unknown host 'local' (hosts: a, b)" in problems
    assert "hosts.b.router: expected the endpoint of this host's router" in problems
    assert "hosts.b.peer: unknown field (did you mean 'peers'?)" in problems
    assert "hosts.a.peers: ['tcp/10.0.0.1:7447'] is this host's own listen endpoint" in problems
    assert "hosts: namespace 'nsa' is given to several hosts" in problems


def test_host_must_be_one_of_the_file(tmp_path) -> None:
    """With [hosts], a launcher must say which host it is, and a name not in the file is refused with the
    list of hosts; without [hosts], a label no service carries is refused too."""
    spec = _spec(tmp_path)
    with pytest.raises(UnknownHostError, match=r"places its services on hosts a, b: say which one .* --host a"):
        Deployment(spec)
    with pytest.raises(UnknownHostError, match=r"unknown host 'c'; its hosts are a, b"):
        Deployment(spec, local_host="c")
    plain = parse_spec({"services": {"x": {"command": ["true"], "host": "hostB"}}}, base_dir=tmp_path,
                       run_dir=tmp_path / "run")
    with pytest.raises(UnknownHostError, match=r"no service is placed on host 'hostC'; .* labels are hostB"):
        Deployment(plain, local_host="hostC")
    assert Deployment(plain, local_host="hostB").router == plain.router


def test_each_host_keeps_its_own_launcher_files(tmp_path) -> None:
    """Hosts that share a run folder do not share a state file, supervisor socket or supervisor log, and
    each launcher probes readiness through its own host's router."""
    spec = _spec(tmp_path)
    a, b = Deployment(spec, local_host="a"), Deployment(spec, local_host="b")
    assert (a.state_path.name, a.socket_path.name, a.supervisor_log.name) == (
        "state.a.json", "supervisor.a.sock", "supervisor.a.log")
    assert b.state_path.name == "state.b.json" and b.socket_path != a.socket_path
    assert (a.router, b.router) == ("tcp/127.0.0.1:7447", "tcp/127.0.0.1:7448")
    assert (a.netns, b.netns) == ("nsa", None)


def test_a_host_waits_only_for_remote_services_its_own_depend_on(tmp_path) -> None:
    """Host a's scheduler depends on nothing remote, so host a can come up first: it does not wait for
    b's sensor although a's plant (started later) does. Host b waits for a's scheduler."""
    spec = _spec(tmp_path)
    plan_a = plan_up(spec, Observation(), ["router_a", "scheduler"], local_host="a")
    assert actions(plan_a) == [[("spawn", "router_a")], [("spawn", "scheduler")], [], []]
    full_a = plan_up(spec, Observation(), local_host="a")
    assert ("wait-remote", "sensor") in actions(full_a)[2]
    plan_b = plan_up(spec, Observation(), local_host="b")
    assert actions(plan_b)[0] == [("skip", "router_a"), ("spawn", "router_b")]
    assert actions(plan_b)[1] == [("wait-remote", "scheduler")]
    assert actions(plan_b)[3] == [("skip", "plant")]


def test_router_endpoint_lists() -> None:
    """--listen/--peers values are comma-separated, may be empty, and keep their order once each."""
    assert split_endpoints(["tcp/a:1,tcp/b:2", "", "tcp/a:1", " tcp/c:3 "]) == ["tcp/a:1", "tcp/b:2", "tcp/c:3"]
    assert split_endpoints([""]) == []


def test_mesh_file_agrees_with_the_namespace_layout() -> None:
    """deploy/mesh.toml: three hosts, every service placed on one, every pair of hosts connected by one
    router, and every address the one `python -m deploy.netns up` gives that host (or loopback)."""
    spec = load_spec(MESH)
    mesh = netns.mesh_of(spec)
    assert netns.spec_problems(spec, mesh) == []
    assert list(spec.hosts) == ["plant", "sensors", "fusion"]
    placed = {name: svc.host for name, svc in spec.services.items()}
    assert placed == {"router_fusion": "fusion", "scheduler": "fusion", "fusion": "fusion",
                      "router_sensors": "sensors", "sensors_c1": "sensors", "sensors_c2": "sensors",
                      "router_plant": "plant", "attacker": "plant", "plant": "plant"}
    for inst in spec.instances():  # every service but the routers connects to its own host's router only
        if not inst.service.startswith("router_"):
            connect = [inst.argv[i + 1] for i, a in enumerate(inst.argv) if a == "--connect"]
            assert connect == [spec.hosts[inst.host].router]
    fusion_cmd = " ".join(spec.instance("fusion").argv)
    assert "--exclusion" in fusion_cmd
    attacker = spec.instance("attacker").argv
    assert attacker[attacker.index("--sensors") + 1] == "5-9" and attacker[attacker.index("--kappa") + 1] == "2"


def test_spec_problems_names_a_wrong_address(tmp_path) -> None:
    """A listen address the host does not have, a peer that is not the other end of a link, and a pair of
    hosts no router connects are reported."""
    data = tomllib.loads(MESH.read_text())
    data["hosts"]["sensors"]["listen"][1] = "tcp/10.232.1.1:7447"  # plant's address on plant-fusion
    data["hosts"]["sensors"]["peers"] = ["tcp/10.232.1.2:7447"]    # fusion, but not on sensors' link
    spec = parse_spec(data, source="m.toml", base_dir=MESH.parent)
    problems = netns.spec_problems(spec, netns.mesh_of(spec))
    assert any(p.startswith("hosts.sensors.listen: tcp/10.232.1.1:7447 is not an address of sensors") for p in problems)
    assert any(p.startswith("hosts.sensors.peers: tcp/10.232.1.2:7447 is no other host's address") for p in problems)
    assert any(p.startswith("no router connects sensors and fusion") for p in problems)


def _cli(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "deploy", *args], capture_output=True, text=True, timeout=60,
                          cwd=REPO, check=False)


def test_cli_refuses_an_unknown_host_and_a_missing_namespace(tmp_path) -> None:
    """`up --host nope` exits 2 listing the hosts; `up` of a host whose namespace does not exist exits 1
    naming the command that creates it, and starts nothing."""
    path = tmp_path / "t.toml"
    path.write_text(TEXT.replace('netns = "nsa"', 'netns = "mtdnotthere"'))
    proc = _cli("up", str(path), "--host", "nope", "--run-dir", str(tmp_path / "run"), cwd=tmp_path)
    assert proc.returncode == 2 and "unknown host 'nope'; its hosts are a, b" in proc.stderr
    proc = _cli("up", str(path), "--run-dir", str(tmp_path / "run"), cwd=tmp_path)
    assert proc.returncode == 2 and "say which one this launcher is, with --host NAME" in proc.stderr
    proc = _cli("up", str(path), "--host", "a", "-d", "--run-dir", str(tmp_path / "run"), cwd=tmp_path)
    assert proc.returncode == 1
    assert "network namespace 'mtdnotthere', which does not exist" in proc.stderr
    assert f"python -m deploy.netns up {path}" in proc.stderr
    assert not (tmp_path / "run" / "state.a.json").exists()


def test_check_plans_every_host_of_the_mesh_file() -> None:
    """`check deploy/mesh.toml` without --host prints one plan per host, with its router and peers."""
    proc = _cli("check", str(MESH), cwd=REPO)
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    assert "deployment mesh: host plant (router tcp/127.0.0.1:7447, netns mtdplant)" in out
    assert "router mesh: plant connects to tcp/10.232.0.2:7447, tcp/10.232.1.2:7447" in out
    assert "deployment mesh: host fusion (router tcp/127.0.0.1:7447, netns mtdfusion)" in out
    assert "wait-remote scheduler: host fusion, not sensors; waiting for mtd/mesh/alive/scheduler/scheduler" in out


def test_api_refuses_to_start_a_namespaced_host_from_outside_it(tmp_path) -> None:
    """Deployment.up()/start() for a host with a netns this process is not in start nothing: they would
    run the services in the wrong network. Host b (no netns) plans as usual."""
    spec = _spec(tmp_path, TEXT.replace('netns = "nsa"', 'netns = "mtdnotthere"'))
    dep = Deployment(spec, local_host="a")
    with pytest.raises(DeployError, match="network namespace 'mtdnotthere', which does not exist"):
        dep.up()
    with pytest.raises(DeployError, match="which does not exist"):
        dep.start("router_a")
    assert not dep.state_path.exists() or all(r.pid is None for r in dep.ps())
    Deployment(spec, local_host="b").require_netns()
