"""Scenario tests through real processes: the clean scenario over 1,000 steps, and a launcher restart."""

from __future__ import annotations

import sqlite3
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


@pytest.mark.time_limit(240)
def test_fusion_restarted_without_checkpoint_in_the_paper_deployment_identifies_again(tmp_path, router_endpoint):
    """deploy/paper.toml as users run it (no checkpoint), fusion restarted after sensors 5-9 were
    quarantined (`mtd deploy restart deploy/paper.toml fusion`). It used to start again at step 0, fuse
    every missed step with no data and never quarantine the attackers again (their readings had grown
    past the precision guard). Now it joins at the plant's step, says so (log, audit row, event), and
    quarantines 5-9 again; no honest sensor is quarantined after the restart."""
    run_dir = tmp_path / "run"
    attacked = [5, 6, 7, 8, 9]
    prepare(run_dir, tuple(attacked), 0)
    dep = Launcher.from_file(REPO_ROOT / "deploy" / "paper.toml", run_dir=run_dir,
                             overrides={"deployment": {"router": router_endpoint}})
    rec = run_dir / "fusion.jsonl"

    def rows() -> list[dict]:
        return [r for r in read_jsonl(rec) if "k" in r] if rec.exists() else []

    try:
        dep.up()
        # quarantined, and far enough into the run that the new fusion must join (50 steps behind or more)
        wait_for(lambda: any(r["quarantined"] == attacked for r in rows()) and rows()[-1]["k"] >= 100, 90,
                 what="5-9 quarantined and 100 steps fused")
        dep.restart("fusion")
        wait_for(lambda: "fusion.joined" in (run_dir / "fusion.log").read_text(), 30, what="fusion.joined")
        before = len(rows())
        wait_for(lambda: any(r["quarantined"] == attacked for r in rows()[before:]), 60,
                 what="5-9 quarantined again after the restart")
        after = rows()
    finally:
        dep.down()
    ks = [r["k"] for r in after]
    restart = next(i for i in range(1, len(ks)) if ks[i] != ks[i - 1] + 1)
    assert ks[restart] >= 50 and 0 not in ks[restart:], ks[restart - 2:restart + 2]
    assert all(set(r["quarantined"]) <= set(attacked) for r in after[restart:])
    db = sqlite3.connect(run_dir / "audit.sqlite")
    try:
        resync = db.execute("SELECT step FROM audit WHERE action = 'resync' AND reason = 'no_checkpoint'").fetchall()
    finally:
        db.close()
    assert resync == [(ks[restart],)]
