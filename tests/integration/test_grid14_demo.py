"""``python -m deploy.demo --scenario grid14`` over real processes: the stealthy FDI on buses 2-4 of the
IEEE 14-bus grid is identified by exclusion over bus unions, exactly as far as the modes the run visited
allow, and no honest bus is quarantined (docs/grid.md, "Over Zenoh")."""

from __future__ import annotations

import json

import pytest

from deploy.demo import grid_identifiable
from tests.integration.conftest import PYTHON, REPO_ROOT, pid_running, wait_for


@pytest.mark.time_limit(420)
def test_grid14_demo_identifies_what_the_modes_expose(reaper, tmp_path, router_endpoint):
    run = tmp_path / "grid14"
    with open(tmp_path / "demo.out", "w") as out, open(tmp_path / "demo.err", "w") as err:
        demo = reaper.spawn([PYTHON, "-m", "deploy.demo", "--scenario", "grid14", "--run-dir", str(run),
                             "--router", router_endpoint, "--timeout", "300"], cwd=REPO_ROOT, stdout=out, stderr=err)
    try:
        wait_for(lambda: demo.poll() is not None, 400, interval=0.5, what="the grid14 demo finishing")
    finally:
        # The launcher starts every service in its own session: register each recorded PID so that
        # whatever is left of it is killed at teardown, even if the demo died before taking it down.
        state = run / "state.json"
        if state.exists():
            for inst in json.loads(state.read_text())["instances"].values():
                if inst.get("pid"):
                    reaper.add(int(inst["pid"]))
    out = (tmp_path / "demo.out").read_text()
    assert demo.returncode == 0, out[-2000:] + (tmp_path / "demo.err").read_text()[-3000:]
    pids = [int(i["pid"]) for i in json.loads((run / "state.json").read_text())["instances"].values() if i.get("pid")]
    assert len(pids) == 19 and not any(pid_running(p) for p in pids)

    summary = json.loads((run / "summary.json").read_text())
    info = json.loads((run / "run.json").read_text())["grid"]
    su, names = info["sensor_unit"], info["units"]
    assert summary["steps"] == 78 and summary["honest_quarantined"] == []
    attacked_units = set(info["attacked_units"])
    named = {su[int(s)] for s in summary["identified"]}
    by_exclusion = {su[int(s)] for s, why in summary["identified_by"].items() if why == "exclusion"}
    can = set(grid_identifiable(run))
    # bus3 in every mode; bus2 as well once a switch changed line 2-3's reactance
    assert names.index("bus3") in can and can <= attacked_units
    assert by_exclusion == can
    assert named <= attacked_units
    line = next(li for li in out.splitlines() if li.startswith("bus map:"))
    assert "honest buses quarantined: none" in line
    assert all(f"{names[u]} (" in line for u in named)
    for png in ("error.png", "chi2.png", "state.png"):
        assert (run / png).stat().st_size > 0
