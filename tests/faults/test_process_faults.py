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


def _attacker_stays_out(h: F.History, f: dict, until: float) -> F.Check:
    """After the attacker's kill: 5-9 stay quarantined, and their sensors skipped steps for want of a
    transducer reading (learnt at the step, or as corrections when the skip came after the deadline)."""
    after = [r for r in h.fusion if f["injected"] <= r["t"] < until]
    kept = all({5, 6, 7, 8, 9} <= set(r["quarantined"]) for r in after)
    skipped = sum(1 for r in after for s in r["skipped"] if s in (5, 6, 7, 8, 9))
    skipped += sum(1 for r in after for _, s in r["corrections"] if s in (5, 6, 7, 8, 9))
    return F.Check("identified stay quarantined", kept and skipped > 0,
                   f"5-9 quarantined in all {len(after)} records after the kill; {skipped} sensor-steps "
                   "of 5-9 skipped for want of a transducer reading", {})


@pytest.mark.time_limit(240)
def test_crashes_and_freezes_one_after_the_other(tmp_path, router_endpoint, reaper, fault_results):
    """Five process faults on one deployment, each healed and settled (3-4 s: two epochs or more)
    before the next, each judged on its own window and reported as its own row of the fault table
    (one deployment instead of five saves four start-ups and identifications):

    1-2. SIGSTOP the victim sensor for less (0.5 s) and for more (3 s) than the 1 s lease, then SIGCONT:
         the estimate goes on, the victim is fused again within one epoch.
    3. SIGKILL the honest victim sensor for 3 s, restart it: it resumes from its checkpoint, skips the
       steps it missed, and fusion uses it again within one epoch.
    4. SIGKILL the attacker for 3 s: the compromised sensors' transducer streams go silent, so they skip
       those steps after the grace period (the input of a later step is there, the reading never
       comes); the identified sensors stay quarantined.
    5. SIGKILL fusion for 2 s and start it again: it resumes from its checkpoint (not a join) with the
       quarantine set intact, full strength within an epoch.
    Over the whole run: no honest quarantine, every alarm and quarantine in the audit log exactly once,
    fusion and plant agreeing on every mode."""
    sc = Scenario("process_faults", tmp_path / "run", router_endpoint, reaper)
    sc.up()
    sc.wait_identified()
    inj = {"stop": sc.injector(), "kill": sc.injector()}
    faults = [F.Fault("stop", "victim", at_s=0.5, duration_s=0.5), F.Fault("stop", "victim", at_s=0.5, duration_s=3.0),
              F.Fault("kill", "victim", at_s=0.5, duration_s=3.0), F.Fault("kill", "attacker", at_s=0.5, duration_s=3.0),
              F.Fault("kill", "fusion", at_s=0.5, duration_s=2.0)]
    for fault in faults:
        sc.run([fault], inj, settle_s=4.0)
    h = sc.finish()
    whole, figs = _common(h), F.figures(h)
    ends = [f["injected"] for f in h.faults[1:]] + [float("inf")]
    failed: list[str] = []
    for fault, f, end in zip(faults, h.faults, ends, strict=True):
        if fault.target == "victim" and fault.kind == "stop":
            own = [F.check_estimates_continue(h, f["injected"], f["healed_done"]), F.check_recovery(h, f["healed_done"])]
        elif fault.target == "victim":
            back = ready_time(h, "victim", f["healed"]) or f["healed_done"]
            own = [F.check_estimates_continue(h, f["injected"], back), F.check_recovery(h, back)]
        elif fault.target == "attacker":
            own = [F.check_estimates_continue(h, f["injected"], f["healed_done"]), _attacker_stays_out(h, f, end)]
        else:
            back = ready_time(h, "fusion", f["healed"]) or f["healed_done"]
            own = [F.check_quarantine_intact(h, f["healed"]), F.check_recovery(h, back)]
        failed += report(fault_results, fault.label, whole + own, figs, fail=False)
    assert "fusion.resumed" in sc.logs("fusion") and "fusion.joined" not in sc.logs("fusion")
    assert not failed, "; ".join(failed)


@pytest.mark.time_limit(150)
def test_scheduler_killed_longer_than_its_lead(tmp_path, router_endpoint, reaper, fault_results):
    """With no standby, the scheduler down for 7 s (its lead is 2 epochs = 3 s): the commands run out,
    the plant halts and raises schedule_exhausted, then schedule_restored once the scheduler is back;
    no node ever uses another mode than the plant, and the run goes on at full strength."""
    sc = Scenario("scheduler_kill_no_standby", tmp_path / "run", router_endpoint, reaper)
    sc.up()
    sc.wait_identified()
    fault = F.Fault("kill", "scheduler", at_s=0.5, duration_s=7.0)
    sc.run([fault], {"kill": sc.injector()}, settle_s=4.0)
    h = sc.finish()
    f = h.faults[0]
    back = ready_time(h, "scheduler", f["healed"]) or f["healed_done"]
    checks = _common(h) + [F.check_schedule_events(h, expect_exhausted=True), F.check_recovery(h, back)]
    report(fault_results, fault.label + " no standby", checks, F.figures(h))


@pytest.mark.time_limit(150)
def test_scheduler_killed_with_a_standby(tmp_path, router_endpoint, reaper, fault_results):
    """With a standby scheduler, killing the primary for 7 s changes nothing: commands never run out,
    the clock never halts, modes agree everywhere."""
    sc = Scenario("scheduler_kill_standby", tmp_path / "run", router_endpoint, reaper)
    sc.up([*("router", "scheduler", "scheduler_b", "fusion", "victim", "honest", "attacked", "attacker", "plant")])
    sc.wait_identified()
    fault = F.Fault("kill", "scheduler", at_s=0.5, duration_s=7.0)
    sc.run([fault], {"kill": sc.injector()}, settle_s=2.0)
    h = sc.finish()
    f = h.faults[0]
    checks = _common(h) + [F.check_schedule_events(h, expect_exhausted=False),
                           F.check_clock_not_stalled(h, f["injected"], f["healed_done"]),
                           F.check_estimates_continue(h, f["injected"], f["healed_done"])]
    report(fault_results, fault.label + " with standby", checks, F.figures(h))


@pytest.mark.time_limit(150)
def test_router_killed_and_restarted(tmp_path, router_endpoint, reaper, fault_results):
    """SIGKILL the router for 2 s and start it again: every service reconnects by itself, the run goes on
    (sensors skip what they missed, fusion fetches the inputs it missed), full strength within an epoch."""
    sc = Scenario("router_kill", tmp_path / "run", router_endpoint, reaper)
    sc.up()
    sc.wait_identified()
    fault = F.Fault("kill", "router", at_s=0.5, duration_s=2.0)
    sc.run([fault], {"kill": sc.injector()}, settle_s=5.0)
    h = sc.finish()
    f = h.faults[0]
    back = ready_time(h, "router", f["healed"]) or f["healed_done"]
    checks = _common(h) + [F.check_recovery(h, back)]
    report(fault_results, fault.label, checks, F.figures(h))


@pytest.mark.time_limit(120)
def test_slow_fusion_consumer(tmp_path, router_endpoint, reaper, fault_results):
    """SIGSTOP fusion for 3 s (a consumer that stops reading): the plant's clock and the sensors are not
    stalled (everything to fusion is DROP in real time); after SIGCONT fusion is at full strength within
    an epoch and nothing is misjudged."""
    sc = Scenario("fusion_stop", tmp_path / "run", router_endpoint, reaper)
    sc.up()
    sc.wait_identified()
    fault = F.Fault("stop", "fusion", at_s=0.5, duration_s=3.0)
    sc.run([fault], {"stop": sc.injector()}, settle_s=4.0)
    h = sc.finish()
    f = h.faults[0]
    checks = _common(h) + [F.check_clock_not_stalled(h, f["injected"], f["healed_done"]),
                           F.check_recovery(h, f["healed_done"])]
    report(fault_results, fault.label + " (slow consumer)", checks, F.figures(h))


