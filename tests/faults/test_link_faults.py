"""Link faults on the victim sensor's connection to the router, through Toxiproxy and through a
network namespace, on the attacked scenario in real time (see test_process_faults.py for the checks)."""

from __future__ import annotations

import pytest

from deploy import faults as F
from deploy import netns
from deploy.toxiproxy import ToxiproxyServer
from tests.faults.scenario import Scenario, report

pytestmark = pytest.mark.faults


def _victim_via(sc_command: list[str], endpoint: str, wrap=None) -> list[str]:
    cmd = list(sc_command)
    cmd[cmd.index("--connect") + 1] = endpoint
    return wrap(cmd) if wrap else cmd


def _host_port(endpoint: str) -> str:
    return endpoint.split("/", 1)[1]


@pytest.fixture
def toxiproxy(toxiproxy_binary, free_ports, reaper, tmp_path):
    """A Toxiproxy server on a free port with a proxy named 'victim'; returns (client, proxy endpoint)."""
    api_port, proxy_port = free_ports(2)
    server = ToxiproxyServer(api_port, binary=toxiproxy_binary, log=tmp_path / "toxiproxy.log")
    client = server.start()
    reaper.add(server.proc)
    reaper.on_cleanup(server.stop)
    return client, proxy_port


def _scenario_through_proxy(name, tmp_path, router_endpoint, reaper, toxiproxy):
    client, proxy_port = toxiproxy
    client.create_proxy("victim", f"127.0.0.1:{proxy_port}", _host_port(router_endpoint))
    probe = Scenario.__new__(Scenario)
    command = Scenario.command(probe, "victim")
    overrides = {"services": {"victim": {"command": _victim_via(command, f"tcp/127.0.0.1:{proxy_port}")}}}
    return Scenario(name, tmp_path / "run", router_endpoint, reaper, overrides=overrides), client


@pytest.mark.time_limit(180)
def test_latency_then_a_partition_on_one_sensor_link(tmp_path, router_endpoint, reaper, toxiproxy, fault_results):
    """Two faults on the victim's link through one deployment, each judged on its own window and
    reported as its own row (one start-up instead of two):

    1. 15 +- 5 ms each way for 5 s: nothing is lost (TCP turns it into delay), the estimate goes on,
       full strength within an epoch after the heal.
    2. Blackhole (timeout toxic, 0 = hold everything) for 3 s, three leases, then heal: the router drops
       the victim, the victim reconnects after the heal, skips what it missed and is fused again within
       an epoch.
    No honest quarantine, every audit row once, the modes agreeing over the whole run."""
    sc, client = _scenario_through_proxy("link_faults", tmp_path, router_endpoint, reaper, toxiproxy)
    sc.up()
    sc.wait_identified()
    link = F.LinkInjector(client)
    latency = F.Fault("latency", "victim", at_s=0.5, duration_s=5.0, params={"latency_ms": 15, "jitter_ms": 5})
    partition = F.Fault("partition", "victim", at_s=0.5, duration_s=3.0)
    sc.run([latency], {"latency": link}, settle_s=3.0)
    sc.run([partition], {"partition": link}, settle_s=4.0)
    h = sc.finish()
    f, g = h.faults
    whole = [F.check_no_honest_quarantine(h), F.check_audit_exactly_once(h), F.check_modes_agree(h)]
    figs = F.figures(h, f["injected"], g["injected"])
    during = [r for r in h.fusion if f["injected"] + 0.2 <= r["t"] <= f["healed"]]
    used = sum(1 for r in during if 0 in r["used"])
    figs["victim_used_during_fault"] = f"{used}/{len(during)}"
    lost = figs["estimates_lost"]
    failed = report(fault_results, latency.label, whole + [
        F.check_estimates_continue(h, f["injected"], f["healed"]), F.check_recovery(h, f["healed_done"]),
        F.Check("nothing lost", lost == 0, f"{lost} estimates never reached fusion; victim fused in "
                f"{used} of {len(during)} steps during the fault", {})], figs, fail=False)
    failed += report(fault_results, partition.label, whole + [
        F.check_estimates_continue(h, g["injected"], g["healed"]), F.check_recovery(h, g["healed_done"])],
        F.figures(h, g["injected"]), fail=False)
    assert not failed, "; ".join(failed)


@pytest.mark.time_limit(120)
def test_network_namespace_partition_and_heal(tmp_path, router_endpoint, reaper, fault_results):
    """The victim runs in its own network namespace behind a veth pair; the host end goes down for 3 s
    and up again: same outcome as the Toxiproxy partition."""
    ok, why = netns.available()
    if not ok:
        pytest.skip(f"network-namespace partition not possible here: {why}")
    link = netns.NetnsLink("mtdvictim", 1)
    link.setup()
    reaper.on_cleanup(link.teardown)
    port = router_endpoint.rsplit(":", 1)[1]
    inside = f"tcp/{link.host_ip}:{port}"
    probe = Scenario.__new__(Scenario)
    router_cmd = Scenario.command(probe, "router") + ["--listen", inside]
    victim_cmd = _victim_via(Scenario.command(probe, "victim"), inside, wrap=link.wrap)
    sc = Scenario("netns_partition", tmp_path / "run", router_endpoint, reaper,
                  overrides={"services": {"router": {"command": router_cmd}, "victim": {"command": victim_cmd}}})
    sc.up()
    sc.wait_identified()
    fault = F.Fault("netns", "victim", at_s=0.5, duration_s=3.0)
    sc.run([fault], {"netns": F.NetnsInjector(link.host_veth)}, settle_s=5.0)
    h = sc.finish()
    f = h.faults[0]
    checks = [F.check_no_honest_quarantine(h), F.check_audit_exactly_once(h), F.check_modes_agree(h),
              F.check_estimates_continue(h, f["injected"], f["healed"]), F.check_recovery(h, f["healed_done"])]
    report(fault_results, fault.label, checks, F.figures(h))
