"""Process faults on the attacked scenario in real time: crash and restart, freeze and thaw.

Each test starts deploy/faults/attacked.toml through the launcher, waits until the guessing attacker
on sensors 5-9 is identified, applies its faults (data: deploy.faults.Fault), lets the run go on, takes
everything down and judges the recorded history: no honest sensor quarantined, the fused estimate
went on, full strength within one epoch after the service is back, the audit log holds every event
exactly once, fusion and plant agree on every mode.
"""

from __future__ import annotations

import pytest

from deploy import faults as F
from tests.faults.scenario import Scenario, ready_time, report

pytestmark = pytest.mark.faults


def _common(h: F.History) -> list[F.Check]:
    return [F.check_no_honest_quarantine(h), F.check_audit_exactly_once(h), F.check_modes_agree(h)]


@pytest.mark.time_limit(120)
def test_sensor_killed_and_restarted(tmp_path, router_endpoint, reaper, fault_results):
    """SIGKILL the honest victim sensor for 3 s, restart it: it resumes from its checkpoint, skips the
    steps it missed, and fusion uses it again within one epoch; nothing else is disturbed."""
    sc = Scenario("sensor_kill", tmp_path / "run", router_endpoint, reaper)
    sc.up()
    sc.wait_identified()
    fault = F.Fault("kill", "victim", at_s=0.5, duration_s=3.0)
    h = sc.run([fault], {"kill": sc.injector()}, settle_s=4.0)
    h = sc.finish()
    f = h.faults[0]
    back = ready_time(h, "victim", f["healed"]) or f["healed_done"]
    checks = _common(h) + [F.check_estimates_continue(h, f["injected"], back),
                           F.check_recovery(h, back)]
    report(fault_results, fault.label, checks, F.figures(h))
