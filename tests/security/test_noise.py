"""A noise attacker on every key expression changes nothing: same estimates, no crash, rejections counted.

Real processes on 127.0.0.1: the lockstep deployment of ``tests/integration/test_services.py``
(router, primary and standby scheduler, fusion, 10 sensors in 2 processes, guessing attacker, plant)
plus ``python -m services.noise``, which holds no key and publishes malformed, forged and replayed
messages on every key the services use while the run goes on.
"""

from __future__ import annotations

import json
import re

import pytest

from services.recording import read_jsonl
from tests.integration.conftest import wait_for
from tests.integration.test_services import Deployment, compare, reference, start_lockstep

STEPS = 1500  # lockstep runs ~250 steps/s now: long enough to be under noise for several seconds

#: Reasons that the noise must provoke at fusion (every kind it sends reaches fusion's streams).
FUSION_REASONS = {"malformed", "version", "field", "type", "unknown_source", "tag", "oversize", "epoch_old",
                  "admin_key"}


def _log_reasons(text: str) -> dict[str, int]:
    counts: dict[str, int] = {}
    for reason in re.findall(r"msg=message\.rejected reason=(\w+)", text):
        counts[reason] = counts.get(reason, 0) + 1
    return counts


@pytest.mark.time_limit(120)
def test_noise_attacker_changes_nothing(reaper, world, router_endpoint):
    """Under noise on every key, a lockstep run equals the simulation, every service exits 0, and rejections
    are counted by reason at fusion, the sensors and the plant."""
    dep = Deployment(reaper, world, router_endpoint)
    summary_path = world["dir"] / "noise.json"

    original_start = dep.start

    def start(name, module, *args, ready=True):
        if name == "plant":  # noise runs from before the first step to after the last
            original_start("noise", "noise", "--model", str(world["model"]), "--rate", "300", "--count", "6000",
                           "--duration", "40", "--seed", "7", "--summary", str(summary_path), "--hosts", "a,b")
        return original_start(name, module, *args, ready=ready)

    dep.start = start  # type: ignore[method-assign]
    record = start_lockstep(dep, STEPS)
    plant = dep.procs["plant"]
    wait_for(lambda: plant.poll() is not None, 90, interval=0.2, what=f"plant finishing {STEPS} steps")
    assert plant.returncode == 0, dep.log("plant")[-3000:]
    wait_for(lambda: len(read_jsonl(record)) >= STEPS, 10, what="fusion recording all steps")
    wait_for(summary_path.exists, 45, interval=0.2, what="noise done")
    # 20 s each, not 10: under the noise's load a service may need longer to drain and close.
    codes = {name: dep.stop(name, timeout=20.0) for name in reversed(list(dep.procs))}
    assert codes == {name: 0 for name in codes}, codes

    lines = read_jsonl(record)
    records = [r for r in lines if "k" in r]
    _, modes, rec = reference(world, STEPS)
    compare(records, rec, modes, STEPS)  # estimates to 1e-9, modes, quarantines, events

    final = lines[-1]
    assert final.get("final")
    rejected = final["rejected"]
    missing = FUSION_REASONS - set(rejected)
    assert not missing, (missing, rejected)
    # Per-step records carry the running counts; they only grow.
    totals = [sum(r["rejected"].values()) for r in records]
    assert totals == sorted(totals) and totals[-1] > 0

    for name in ("sensors-a", "sensors-b", "plant", "fusion"):
        reasons = _log_reasons(dep.log(name))
        assert {"malformed", "tag"} <= set(reasons), (name, reasons)
    # The noise's queries carry no envelope or one sealed with a random key: refused and counted.
    for name in ("scheduler", "plant"):
        assert {"unauthenticated", "tag"} <= set(_log_reasons(dep.log(name))), (name, _log_reasons(dep.log(name)))
    summary = json.loads(summary_path.read_text())
    assert summary["sent"] >= 1000, summary
    assert {"replay", "epoch_old", "epoch_forged", "bad_tag", "sealed", "oversize"} <= set(summary["by_kind"]), summary
