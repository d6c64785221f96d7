"""Fusion service with identification by exclusion: same decisions as in process, audited with evidence."""

from __future__ import annotations

import json
import sqlite3

import numpy as np
import pytest

from mtd.defender import DefenderConfig
from mtd.exclusion import ExclusionConfig
from services.recording import read_jsonl
from tests.integration.conftest import wait_for
from tests.integration.test_services import ATTACKED, Deployment, compare, reference, start_lockstep, world  # noqa: F401


@pytest.mark.time_limit(150)
def test_fusion_with_exclusion_equals_in_process_and_audits_evidence(reaper, world, router_endpoint):  # noqa: F811
    """With --exclusion, a lockstep run gives the in-process estimates and quarantine decisions (the
    published resilient estimate and its on/off notices too), the attacked sensors are quarantined by
    exclusion, and the audit log holds the accepted explanations and the resilient window."""
    steps = 120
    dep = Deployment(reaper, world, router_endpoint)
    record = start_lockstep(dep, steps, fusion_args=("--exclusion",))
    plant = dep.procs["plant"]
    wait_for(lambda: plant.poll() is not None, 120, interval=0.2, what="plant finishing")
    wait_for(lambda: len([r for r in read_jsonl(record) if "k" in r]) >= steps, 10, what="fusion recording")
    dep.stop_all()
    records = [r for r in read_jsonl(record) if "k" in r]
    _, modes, rec = reference(world, steps, config=DefenderConfig(feedback=True, exclusion=ExclusionConfig()))
    compare(records, rec, modes, steps)
    np.testing.assert_allclose(np.array([r["x_resilient"] for r in records]), rec.x_resilient, rtol=0, atol=1e-9)
    assert [bool(r["resilient"]) for r in records] == [bool(b) for b in rec.resilient]
    assert [tuple(n) for r in records for n in r["notices"]] == [(nt.step, nt.kind) for nt in rec.notices]
    assert any(e.reason == "exclusion" for e in rec.events)
    assert any(nt.kind == "resilient_on" for nt in rec.notices), rec.notices
    with sqlite3.connect(world["dir"] / "audit.sqlite") as db:
        rows = db.execute("SELECT sensor, detail FROM audit WHERE reason = 'exclusion'").fetchall()
    assert rows and {s for s, _ in rows} <= set(ATTACKED)
    for _, detail in rows:
        ev = json.loads(detail)
        assert ev["n_accepted"] >= 1 and ev["accepted"]
    with sqlite3.connect(world["dir"] / "audit.sqlite") as db:
        window = db.execute("SELECT step, action FROM audit WHERE action LIKE 'resilient_%' ORDER BY step").fetchall()
    assert window and window[0][1] == "resilient_on", window
