"""The injectors build the exact actions a fault needs, checked with recording executors (no process)."""

from __future__ import annotations

import signal

import pytest

from deploy import faults as F
from deploy.netns import NetnsLink
from deploy.toxiproxy import Toxiproxy

pytestmark = pytest.mark.faults


class Recorder:
    def __init__(self) -> None:
        self.actions: list[F.Action] = []

    def __call__(self, action: F.Action) -> None:
        self.actions.append(action)


def test_fault_validates_its_kind_and_times():
    """An unknown kind or a negative time is refused, naming what was wrong."""
    with pytest.raises(ValueError, match="fault kind"):
        F.Fault("explode", "victim")
    with pytest.raises(ValueError, match="times must be >= 0"):
        F.Fault("kill", "victim", at_s=-1)
    assert F.Fault("latency", "victim", 1, 2, {"latency_ms": 5}).label == "latency(victim, latency_ms=5) 2s"


def test_process_injector_kills_then_starts_and_stops_then_continues():
    """kill -> SIGKILL then start; stop -> SIGSTOP then SIGCONT."""
    rec = Recorder()
    inj = F.ProcessInjector(executor=rec)
    inj.apply(F.Fault("kill", "victim"))
    inj.heal(F.Fault("kill", "victim"))
    inj.apply(F.Fault("stop", "fusion"))
    inj.heal(F.Fault("stop", "fusion"))
    assert rec.actions == [F.Action("kill", ("victim", int(signal.SIGKILL))), F.Action("start", ("victim",)),
                           F.Action("stop", ("fusion",)), F.Action("cont", ("fusion",))]


def test_link_injector_adds_and_removes_toxics_on_both_directions():
    """A partition is a timeout-0 toxic each way; latency carries latency and jitter; heal deletes them."""
    rec = Recorder()
    inj = F.LinkInjector(Toxiproxy(rec))
    inj.apply(F.Fault("partition", "victim"))
    inj.heal(F.Fault("partition", "victim"))
    inj.apply(F.Fault("latency", "s3", params={"latency_ms": 40, "jitter_ms": 7}))
    a = rec.actions
    assert a[0] == F.Action("http", ("POST", "/proxies/victim/toxics", {
        "name": "partition_downstream", "type": "timeout", "stream": "downstream", "toxicity": 1.0,
        "attributes": {"timeout": 0}}))
    assert a[1].args[2]["stream"] == "upstream"
    assert a[2:4] == [F.Action("http", ("DELETE", "/proxies/victim/toxics/partition_downstream", None)),
                      F.Action("http", ("DELETE", "/proxies/victim/toxics/partition_upstream", None))]
    assert a[4].args[2]["attributes"] == {"latency": 40, "jitter": 7}


def test_netns_commands():
    """A namespace link is an ip netns + veth pair; the partition toggles the host end."""
    rec = Recorder()
    link = NetnsLink("mtdv", 2, executor=rec)
    cmds = [a.args[0] for a in link.setup_actions()]
    assert cmds[0] == ["ip", "netns", "add", "mtdv"]
    assert ["ip", "link", "add", "mtdv-h", "type", "veth", "peer", "name", "mtdv-n"] in cmds
    assert link.wrap(["python", "-V"]) == ["ip", "netns", "exec", "mtdv", "python", "-V"]
    inj = F.NetnsInjector(link.host_veth, executor=rec)
    inj.apply(F.Fault("netns", "victim"))
    inj.heal(F.Fault("netns", "victim"))
    assert [a.args[0] for a in rec.actions] == [["ip", "link", "set", "mtdv-h", "down"],
                                                ["ip", "link", "set", "mtdv-h", "up"]]


def test_timeline_applies_and_heals_in_order_with_wall_times():
    """run_timeline applies at at_s, heals at at_s + duration_s, and records both times and actions."""
    rec = Recorder()
    now = [0.0]
    inj = F.ProcessInjector(executor=rec)
    h = F.History()
    F.run_timeline([F.Fault("stop", "a", at_s=1.0, duration_s=2.0), F.Fault("kill", "b", at_s=2.0, duration_s=0.5)],
                   {"stop": inj, "kill": inj}, h, clock=lambda: now[0],
                   sleep=lambda s: now.__setitem__(0, now[0] + s), wall=lambda: 1000 + now[0])
    assert [a.verb for a in rec.actions] == ["stop", "kill", "start", "cont"]
    assert h.faults[0]["injected"] == 1001.0 and h.faults[0]["healed"] == 1003.0
    assert h.faults[1]["actions"] == [["kill", ["b", int(signal.SIGKILL)]], ["start", ["b"]]]


def _hist(fusion, plant, audit=(), attacked=(5,)):
    h = F.History(attacked=attacked, epoch_length=3)
    h.fusion, h.plant, h.audit = list(fusion), list(plant), list(audit)
    return h


def test_checkers_judge_a_recorded_history():
    """Honest quarantine, duplicate audit rows, mode disagreement and slow recovery are each caught."""
    plant = [{"k": k, "t": float(k), "mode": 0, "x": []} for k in range(10)]
    all_used = list(range(10))
    fusion = [{"k": k, "t": k + 0.1, "mode": 0, "used": all_used if k != 4 else [1], "quarantined": [5],
               "events": [], "missing": [], "degraded": False} for k in range(10)]
    h = _hist(fusion, plant, [{"step": 1, "sensor": 5, "action": "quarantine", "reason": "chi2"}])
    assert F.check_no_honest_quarantine(h).ok
    assert F.check_audit_exactly_once(h).ok
    assert F.check_modes_agree(h).ok
    rec = F.check_recovery(h, 4.0)
    assert rec.ok and rec.figures["recovery_steps"] == 1
    fusion[6]["quarantined"] = [5, 2]
    fusion[7]["mode"] = 3
    h = _hist(fusion, plant, [{"step": 1, "sensor": 5, "action": "quarantine", "reason": "chi2"}] * 2)
    assert not F.check_no_honest_quarantine(h).ok
    assert not F.check_audit_exactly_once(h).ok
    assert F.check_modes_agree(h).figures["mode_disagreements"] == 1
    for r in fusion[4:]:
        r["used"] = [1]
    assert not F.check_recovery(_hist(fusion, plant), 4.0).ok
