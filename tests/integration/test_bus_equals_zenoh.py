"""A lockstep run over Zenoh (real processes, real router) equals the in-memory bus run of the same nodes.

Same model, the same key files' root secret, the same seeds: the fused estimates, the centralized
baseline, the statistics and the decisions agree to 1e-9 (in practice bit for bit).
"""

from __future__ import annotations

import numpy as np
import pytest

from mtd.dst.bus import Bus
from mtd.dst.deployment import FUSION, PLANT, World, build
from mtd.keys import load_root
from mtd.model import load_model
from mtd.sim import AttackSpec
from services.recording import read_jsonl
from tests.integration.conftest import wait_for
from tests.integration.test_services import ATTACKED, SEED, Deployment, start_lockstep, world  # noqa: F401

STEPS = 120


@pytest.mark.time_limit(150)
def test_lockstep_zenoh_run_equals_the_in_memory_run(reaper, world, router_endpoint):  # noqa: F811
    """Every fused record of the distributed run equals the in-memory run's record of that step."""
    dep = Deployment(reaper, world, router_endpoint)
    record = start_lockstep(dep, STEPS)
    plant = dep.procs["plant"]
    wait_for(lambda: plant.poll() is not None, 110, interval=0.2, what="plant finishing")
    assert plant.returncode == 0, dep.log("plant")[-3000:]
    wait_for(lambda: len(read_jsonl(record)) >= STEPS, 10, what="fusion recording all steps")
    dep.stop_all()
    zenoh_records = [r for r in read_jsonl(record) if "k" in r]

    model = load_model(world["model"])
    sim = World(model=model, root=load_root(world["keys"] / "root.key"), seed=SEED, steps=STEPS,
                attack=AttackSpec("guess", ATTACKED, 2.0, 0),
                hosts=(("a", (0, 1, 2, 3, 4)), ("b", ATTACKED)))
    bus = Bus()
    build(bus, sim)
    bus.run(60.0, stop=lambda: bus.hosts[FUSION].finished is not None and bus.hosts[PLANT].finished is not None)
    bus_records = [r for r in bus.hosts[FUSION].records if "k" in r]

    assert [r["k"] for r in zenoh_records] == [r["k"] for r in bus_records] == list(range(STEPS))
    for field in ("x_fused", "x_kf", "stats", "u"):
        np.testing.assert_allclose(np.array([r[field] for r in zenoh_records], dtype=float),
                                   np.array([r[field] for r in bus_records], dtype=float), rtol=0, atol=1e-9)
    for field in ("mode", "used", "quarantined", "events", "central_alarm"):
        assert [r[field] for r in zenoh_records] == [r[field] for r in bus_records], field
