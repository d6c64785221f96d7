"""A process that crash-loops is reported, not restarted forever: the launcher's restart policy as the
virtual supervisor, a crash-loop fault, and the checker's invariants over them."""

from __future__ import annotations

import inspect
import itertools
import math

import pytest

from deploy.launcher.deployment import Deployment
from deploy.launcher.spec import DEFAULT_BACKOFF_S, DEFAULT_MAX_RESTARTS
from deploy.launcher.spec import RestartPolicy as LauncherPolicy
from mtd.dst.bus import Bus
from mtd.dst.deployment import FUSION
from mtd.dst.faults import CRASH_LOOP_EVERY, Crash, CrashLoop, draw_crash_loop
from mtd.dst.run import base_world, faults_of, run_world
from mtd.dst.supervisor import BACKOFF_S, MAX_RESTARTS, POLL_S, RestartPolicy, VirtualSupervisor, poll_after
from mtd.nodes.base import Node


class _Idle(Node):
    role = "idle"


def test_the_virtual_policy_is_the_launchers():
    """Same default count, backoff and poll interval as deploy/launcher, and the same decision for
    every mode, exit code and restart count."""
    assert (MAX_RESTARTS, BACKOFF_S) == (DEFAULT_MAX_RESTARTS, DEFAULT_BACKOFF_S)
    assert POLL_S == inspect.signature(Deployment.supervise).parameters["interval"].default
    for mode, cap, code, n in itertools.product(("no", "on-failure", "always"), (None, 0, 3),
                                                (None, 0, 1, -9), range(6)):
        ours = RestartPolicy(mode=mode, max_restarts=cap).should_restart(code, n)
        assert ours == LauncherPolicy(mode=mode, max_restarts=cap).should_restart(code, n), (mode, cap, code, n)


def test_poll_after_is_the_next_poll_of_a_0_1_s_loop():
    """A decision waits for the supervisor's next poll: never before ``t``, less than one poll after."""
    assert poll_after(0.6) == pytest.approx(0.6)          # 0.1 + 0.5 in float64 stays on its poll
    assert poll_after(0.61) == pytest.approx(0.7)
    for t in (0.0, 0.05, 0.123, 2.7, 3.0000001):
        assert t - 1e-9 <= poll_after(t) < t + POLL_S


def _supervisor_of(seed_world, faults, seed, cls=VirtualSupervisor, monkeypatch=None):
    created = []

    class Recording(cls):  # type: ignore[misc, valid-type]
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            created.append(self)

    monkeypatch.setattr("mtd.dst.run.VirtualSupervisor", Recording)
    bus, verdict = run_world(seed_world, faults, seed)
    return bus, verdict, created[0]


def test_a_crash_loop_for_good_is_restarted_five_times_then_reported(monkeypatch):
    """Sensor host b dies on every start from 0.3 s: restarted at each poll 0.5 s after an exit, five
    times, then one report and no further start; fusion goes on without sensor 2 to its last step."""
    world = base_world(0)
    bus, verdict, sup = _supervisor_of(world, (CrashLoop("sensors_b", 0.3),), 0, monkeypatch=monkeypatch)
    assert verdict.ok, verdict.violations
    host = bus.hosts["sensors_b"]
    assert not host.alive
    restarts = [e.t for e in sup.events if e.kind == "restart"]
    assert restarts == pytest.approx([0.8, 1.3, 1.8, 2.3, 2.8])
    assert [(e.kind, e.count, e.detail) for e in sup.reported("sensors_b")] == [
        ("skip", 5, "not restarted: 5 restarts used")]
    assert host.starts[1:] == pytest.approx(restarts)         # no start after the report
    assert bus.hosts[FUSION].finished == 0
    last = [r for r in bus.hosts[FUSION].records if "k" in r][-1]
    assert last["k"] == world.steps - 1 and 2 in last["missing"]
    assert verdict.recovery_checked > 0


def test_a_crash_loop_that_ends_before_the_first_restart_is_not_reported(monkeypatch):
    """One failed start, then the host runs again from its checkpoint and every step is complete
    within the recovery bound after that."""
    world = base_world(0)
    bus, verdict, sup = _supervisor_of(world, (CrashLoop("sensors_a", 0.2, 0.5),), 0, monkeypatch=monkeypatch)
    assert verdict.ok, verdict.violations
    assert bus.hosts["sensors_a"].alive and sup.reported("sensors_a") == []
    assert [e.t for e in sup.events] == pytest.approx([0.7])
    assert verdict.recovery_checked > 0


class _Forever(VirtualSupervisor):
    """Mutant: restarts every exit, whatever the count."""

    def _exited(self, host, code):
        self._pending += 1
        incarnation = host.incarnation
        self.bus.at(poll_after(self.bus.now + BACKOFF_S), lambda: self._restart(host, incarnation))


class _Silent(VirtualSupervisor):
    """Mutant: gives up as the policy says but reports nothing."""

    def _give_up(self, host, policy):
        self._pending -= 1
        self.supervised.discard(host.name)


class _Eager(VirtualSupervisor):
    """Mutant: restarts at once, without the backoff."""

    def _exited(self, host, code):
        if self.policies[host.name].should_restart(code, self.restarts[host.name]):
            self._pending += 1
            incarnation = host.incarnation
            self.bus.at(self.bus.now + 0.01, lambda: self._restart(host, incarnation))
        else:
            super()._exited(host, code)


@pytest.mark.parametrize("mutant", [_Forever, _Silent, _Eager])
def test_the_checker_fails_a_supervisor_that_does_not_follow_the_policy(monkeypatch, mutant):
    """Restarting forever, giving up without a report, or skipping the backoff: each is a violation."""
    world = base_world(0)
    _, verdict, _ = _supervisor_of(world, (CrashLoop("sensors_b", 0.3),), 0, cls=mutant, monkeypatch=monkeypatch)
    assert not verdict.ok
    assert any(v.startswith(("supervised", "crash_loop_reported")) for v in verdict.violations), verdict.violations


def test_a_restart_by_hand_inside_the_backoff_is_left_alone():
    """As the launcher, which finds the process running at its poll: no automatic restart then."""
    bus = Bus()
    host = bus.add("echo", _Idle)
    sup = VirtualSupervisor(bus, {"echo": RestartPolicy()})
    bus.at(0.1, lambda: bus.exit("echo", 1, "test"))
    bus.at(0.3, lambda: bus.start("echo"))                   # by hand, before 0.1 + 0.5
    bus.run(2.0)
    assert host.alive and sup.events == [] and sup.settled()


def test_mode_no_is_not_restarted_and_not_reported():
    """restart = "no" (the deploy files' fusion and plant): down after its exit, no report."""
    bus = Bus()
    host = bus.add("echo", _Idle)
    sup = VirtualSupervisor(bus, {"echo": RestartPolicy(mode="no")})
    bus.at(0.1, lambda: bus.exit("echo", 1, "test"))
    bus.run(2.0)
    assert not host.alive and sup.events == [] and sup.settled() and "echo" not in sup.supervised


def test_bad_policies_are_refused():
    with pytest.raises(ValueError, match="restart mode"):
        RestartPolicy(mode="sometimes")
    with pytest.raises(ValueError, match="max_restarts"):
        RestartPolicy(max_restarts=-1)
    with pytest.raises(ValueError, match="poll_s"):
        VirtualSupervisor(Bus(), {}, poll_s=0.0)


def test_one_seed_in_ten_draws_a_crash_loop_half_of_them_for_good():
    """The default seeds' crash loops: only on sensor hosts, half for good, the others ending before
    their first restart; the seed's other faults are the same as without it."""
    loops = [draw_crash_loop(s, sensor_hosts=["a", "b"], horizon=2.0, backoff_s=BACKOFF_S) for s in range(400)]
    drawn = [f for fs in loops for f in fs]
    assert len(drawn) == 400 // CRASH_LOOP_EVERY
    forever = [f for f in drawn if math.isinf(f.end)]
    assert 0.3 < len(forever) / len(drawn) < 0.7
    for f in drawn:
        assert f.host in ("a", "b") and 0.1 <= f.start <= 0.8
        assert math.isinf(f.end) or f.end - f.start < BACKOFF_S
    seed = next(s for s in range(400) if loops[s])
    others = [f for f in faults_of(seed, base_world(seed)) if not isinstance(f, CrashLoop)]
    assert others and all(not isinstance(f, CrashLoop) for f in others)
    assert any(isinstance(f, CrashLoop) for f in faults_of(seed, base_world(seed)))


def test_a_crash_by_hand_during_a_crash_loop(monkeypatch):
    """A kill and restart by hand of a host in a crash loop for good: the hand restart fails too and
    the supervisor still gives up after five automatic restarts."""
    world = base_world(0)
    faults = (CrashLoop("sensors_b", 0.2), Crash("sensors_b", 0.25, 0.4))
    _, verdict, sup = _supervisor_of(world, faults, 0, monkeypatch=monkeypatch)
    assert verdict.ok, verdict.violations
    assert sup.restarts["sensors_b"] == 5 and len(sup.reported("sensors_b")) == 1


def test_an_exit_drops_a_torn_crash_armed_for_the_process():
    """A torn crash armed, then the process exits by itself: its next incarnation is not cut."""
    bus = Bus()
    host = bus.add("idle", _Idle)
    bus.crash_torn("idle", 1)
    bus.exit("idle", 1, "test")
    assert host.torn is None and not host.alive and host.exits == [(0.0, 1, "test")]
