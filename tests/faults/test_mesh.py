"""The paper scenario across three hosts on a Zenoh router mesh (deploy/mesh.toml, docs/deploy.md).

Each host is a network namespace this test creates (plant and attacker; sensors; fusion and scheduler),
joined to each other host by a veth pair; each has its own router, the routers are connected pairwise,
and every service connects to its own host's router only. Each host is started by its own
``python -m deploy up deploy/mesh.toml --host NAME -d``. Checked after the run, on the recorded history:
the same identification as the same services on one host, a partition between two hosts (their veth pair
down, then up), and one host's router killed and restarted. Skipped where namespaces cannot be made.

Recovery is judged in the plant's time (the first plant step after the heal that fusion fused, however
late fusion recorded it): that is the network's recovery. How far fusion lags behind the plant is a
figure (``fusion_lag_s``, ``fusion_lag_end_s``); each fault test first requires fusion to be within
1 s of the plant, and fails with the load average otherwise.
"""

from __future__ import annotations

from typing import Any

import pytest

from deploy import faults as F
from deploy import netns
from deploy.demo import prepare
from deploy.launcher import Deployment, parse_spec
from services.recording import read_jsonl
from tests.faults.mesh_scenario import ATTACKED, MESH_FILE, MeshScenario, copy_prepared, single_host_data
from tests.faults.scenario import report
from tests.integration.conftest import wait_for

pytestmark = pytest.mark.faults

EPOCH_S = 30 / 25  # an epoch of 30 steps at the plant's 25 Hz


@pytest.fixture
def need_netns() -> None:
    ok, why = netns.available()
    if not ok:
        pytest.skip(f"a deployment across network namespaces is not possible here: {why}")


def _identified_at(records: list[dict[str, Any]]) -> int | None:
    return next((r["k"] for r in records if set(ATTACKED) <= set(r["quarantined"])), None)


def _ever_quarantined(records: list[dict[str, Any]]) -> set[int]:
    return {s for r in records for s in r["quarantined"]}


def _one_host_run(tmp_path, router_endpoint, reaper, prepared) -> list[dict[str, Any]]:
    """The services of deploy/mesh.toml on one host with one router (same model, keys and seeds)."""
    run_dir = tmp_path / "one"
    copy_prepared(prepared, run_dir)
    spec = parse_spec(single_host_data(router_endpoint), source=f"{MESH_FILE} (one host)",
                      base_dir=MESH_FILE.parent, run_dir=run_dir)
    dep = Deployment(spec)
    reaper.on_cleanup(dep.down)
    try:
        dep.up(timeout=90)
    finally:
        reaper.add_many([row.pid for row in dep.ps() if row.pid])

    def records() -> list[dict[str, Any]]:
        path = run_dir / "fusion.jsonl"
        return [r for r in read_jsonl(path) if "k" in r] if path.exists() else []

    wait_for(lambda: (r := records()) and set(ATTACKED) <= set(r[-1]["quarantined"]), 60, interval=0.2,
             what="attacked sensors identified on one host")
    k0 = records()[-1]["k"]
    wait_for(lambda: records()[-1]["k"] >= k0 + 60, 30, interval=0.1, what="two more epochs on one host")
    dep.down(timeout=5)
    statuses = {row.instance: row.status for row in dep.ps()}
    assert set(statuses.values()) == {"exited(0)"}, f"one host: not every service ended cleanly: {statuses}"
    return records()


@pytest.mark.time_limit(170)
def test_paper_scenario_across_three_hosts_identifies_what_one_host_does(need_netns, tmp_path, router_endpoint,
                                                                        reaper):
    """Same model, keys (so the same secret schedule) and seeds, once on one host with one router and
    once on three namespaces with a router each: both identify exactly 5-9 and never quarantine an
    honest sensor; fused estimates of the three-host run keep using every honest sensor; every service
    of both runs ends with code 0 on down (its session closed, nothing hung)."""
    prepared = tmp_path / "prepared"
    prepare(prepared, ATTACKED, 0)
    one = _one_host_run(tmp_path, router_endpoint, reaper, prepared)

    sc = MeshScenario("mesh_paper", tmp_path / "mesh", reaper, prepared=prepared)
    took = sc.up()
    sc.wait_identified()
    sc.wait_steps(60)
    h = sc.finish()
    codes = sc.exit_codes()
    assert len(codes) == 9 and set(codes.values()) == {0}, f"three hosts: not every service ended cleanly: {codes}"

    for label, recs in (("one host", one), ("three hosts", h.fusion)):
        assert recs, f"{label}: no fused estimate recorded"
        assert set(recs[-1]["quarantined"]) == set(ATTACKED), f"{label}: identified {recs[-1]['quarantined']}"
        assert _ever_quarantined(recs) == set(ATTACKED), f"{label}: quarantined at some step {_ever_quarantined(recs)}"
    honest = set(range(10)) - set(ATTACKED)
    after = [r for r in h.fusion if r["k"] > _identified_at(h.fusion)]
    full = sum(1 for r in after if honest <= set(r["used"]))
    assert full >= 0.9 * len(after), f"three hosts: only {full} of {len(after)} steps after identification fused 0-4"
    assert F.check_modes_agree(h).ok and F.check_audit_exactly_once(h).ok
    h.notes["identified_at"] = {"one host": _identified_at(one), "three hosts": _identified_at(h.fusion)}
    h.notes["up_s"] = took
    print(f"identified at step {_identified_at(one)} on one host, {_identified_at(h.fusion)} on three hosts; "
          f"up -d per host took {took} s")


def _figures(h: F.History) -> dict[str, Any]:
    """The suite's figures, and how far fusion's last record was behind its plant step at the end."""
    figs = F.figures(h)
    t_plant = {r["k"]: r["t"] for r in h.plant}
    last = h.fusion[-1] if h.fusion else None
    figs["fusion_lag_end_s"] = round(last["t"] - t_plant[last["k"]], 3) if last and last["k"] in t_plant else None
    return figs


def _mesh_injector(sc: MeshScenario) -> F.ProcessInjector:
    """Kills and restarts through the host's launcher; a restarted instance is registered for cleanup."""
    inj = F.ProcessInjector(sc.deployment("sensors"))
    base = inj.executor

    def execute(action: F.Action) -> Any:
        out = base(action)
        sc.register()
        return out

    inj.executor = execute
    return inj


@pytest.mark.time_limit(150)
def test_partition_router_kill_and_cut_off_host_one_after_the_other(need_netns, tmp_path, reaper, fault_results):
    """Three faults on one mesh deployment, each healed and settled (4 s, more than three epochs) before
    the next, each judged on its own window (the checks look at the first steps after its heal), and
    reported as its own row of the fault table. One deployment instead of three saves two start-ups
    and identifications (about 25 s of the default run).

    1. The veth pair between the sensors host and the fusion host goes down for 4 s (four leases), then
       up. The estimates' direct path is gone; the routers find the path through the plant host's
       router. Fusion must be at full strength again before the heal and stay so.
    2. The sensors host's router gets SIGKILL and is started again 2 s later by its host's launcher.
       Its sensors lose their only router; the other routers lose a peer. Once it is back, the sensors
       reconnect by themselves, the other hosts' routers join it again, and fusion fuses within one epoch.
    3. Both links of the sensors host go down for 3 s (no path is left, unlike one link), then up. The
       routers drop each other after the lease; after the heal the routers that connect to the sensors
       host's router (plant's) and that it connects to (fusion's) reconnect by themselves, the sensors
       skip what they missed, and fusion fuses within one epoch.
    No honest quarantine, every audit row once and the modes agreeing over the whole run."""
    sc = MeshScenario("mesh_faults", tmp_path / "mesh", reaper)
    sc.up()
    sc.wait_identified()
    sc.wait_steps(30)
    sc.require_keeping_up()
    mesh = {"mesh": F.MeshInjector(sc.mesh)}
    F.run_timeline([F.Fault("mesh", "sensors:fusion", at_s=0.5, duration_s=4.0)], mesh, sc.history, settle_s=4.0)
    F.run_timeline([F.Fault("kill", "router_sensors", at_s=0.5, duration_s=2.0)], {"kill": _mesh_injector(sc)},
                   sc.history, settle_s=4.0)
    F.run_timeline([F.Fault("mesh", "sensors:fusion", at_s=0.5, duration_s=3.0),
                    F.Fault("mesh", "plant:sensors", at_s=0.5, duration_s=3.0)], mesh, sc.history, settle_s=4.0)
    h = sc.finish()
    part, kill, cut = h.faults[0], h.faults[1], h.faults[2:]
    whole = [F.check_no_honest_quarantine(h), F.check_audit_exactly_once(h), F.check_modes_agree(h)]
    figs = _figures(h)
    failed = report(fault_results, "mesh: partition sensors|fusion 4 s", whole + [
        F.check_rerouted(h, part["injected"], part["healed"]),
        F.check_fused_again(h, part["healed_done"], within_s=EPOCH_S),
        F.check_recovery(h, part["healed_done"], plant_time=True)], figs, fail=False)
    failed += report(fault_results, "mesh: kill router of host sensors 2 s", whole + [
        F.check_fused_again(h, kill["healed_done"], within_s=EPOCH_S),
        F.check_recovery(h, kill["healed_done"], plant_time=True)], figs, fail=False)
    t_back = max(f["healed_done"] for f in cut)
    failed += report(fault_results, "mesh: host sensors cut off 3 s", whole + [
        F.check_fused_again(h, t_back, within_s=EPOCH_S), F.check_recovery(h, t_back, plant_time=True)], figs,
        fail=False)
    assert not failed, "; ".join(failed)
