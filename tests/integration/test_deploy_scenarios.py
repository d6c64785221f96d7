"""Scenario tests through real processes: the clean scenario over 1,000 steps, and a launcher restart."""

from __future__ import annotations

import time

import pytest

from deploy.demo import prepare
from deploy.launcher import Deployment as Launcher
from services.recording import read_jsonl
from tests.integration.conftest import REPO_ROOT, wait_for
from tests.integration.test_services import Deployment, start_lockstep, world  # noqa: F401 (fixture)


@pytest.mark.time_limit(240)
def test_clean_scenario_quarantines_nothing_over_1000_steps(reaper, world, router_endpoint):  # noqa: F811
    """Without attacker, 1,000 lockstep steps over Zenoh quarantine no sensor and raise no event (the
    simulated deployment runs far longer clean histories: tests/dst)."""
    steps = 1000
    dep = Deployment(reaper, world, router_endpoint)
    record = start_lockstep(dep, steps, attacker=False)
    plant = dep.procs["plant"]
    wait_for(lambda: plant.poll() is not None, 220, interval=0.5, what="plant finishing 1,000 steps")
    assert plant.returncode == 0, dep.log("plant")[-3000:]
    wait_for(lambda: len([r for r in read_jsonl(record) if "k" in r]) >= steps, 15, what="fusion recording")
    dep.stop_all()
    records = [r for r in read_jsonl(record) if "k" in r]
    assert [r["k"] for r in records] == list(range(steps))
    assert all(r["quarantined"] == [] for r in records)
    assert all(r["events"] == [] for r in records)
    assert not any(r["degraded"] for r in records)


@pytest.mark.time_limit(120)
def test_killed_service_is_restarted_by_the_launcher(tmp_path, router_endpoint):
    """A sensor process killed with SIGKILL is restarted by its restart policy and becomes ready again."""
    run_dir = tmp_path / "run"
    prepare(run_dir, (), 0)
    dep = Launcher.from_file(REPO_ROOT / "deploy" / "clean.toml", run_dir=run_dir,
                             overrides={"deployment": {"router": router_endpoint}})
    try:
        dep.up()
        wait_for(lambda: (run_dir / "fusion.jsonl").exists() and len(read_jsonl(run_dir / "fusion.jsonl")) > 5,
                 30, what="fusion producing estimates")
        old = dep.pid("sensors_c1")
        dep.kill("sensors_c1", wait=True)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            dep.supervise_once()
            row = {r.instance: r for r in dep.ps()}["sensors_c1"]
            if row.status == "alive" and row.pid != old and row.restarts >= 1:
                break
            time.sleep(0.2)
        row = {r.instance: r for r in dep.ps()}["sensors_c1"]
        assert row.status == "alive" and row.pid != old and row.restarts == 1
        dep.wait_ready("sensors_c1", timeout=30)
        assert {r.instance: r.status for r in dep.ps()}["fusion"] == "alive"
    finally:
        dep.down()
    assert all(not r.status.startswith("alive") for r in dep.ps())
