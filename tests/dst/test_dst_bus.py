"""The in-memory bus runs the services' own nodes: with no faults it reproduces mtd.sim bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from mtd.dst.bus import Bus, key_matches
from mtd.dst.deployment import FUSION, PLANT, World, build
from mtd.dst.run import ROOT, small_model
from mtd.nodes.actions import Log, Message, Publish
from mtd.nodes.base import Node
from mtd.sim import AttackSpec, simulate


@pytest.mark.parametrize(("pattern", "key", "hit"), [
    ("mtd/d/sensor/*/estimate", "mtd/d/sensor/s3/estimate", True),
    ("mtd/d/sensor/*/estimate", "mtd/d/sensor/s3/x/estimate", False),
    ("mtd/d/admin/**", "mtd/d/admin/readmit", True),
    ("mtd/d/admin/**", "mtd/d/admin", True),
    ("mtd/d/admin/**", "mtd/d/adminx/readmit", False),
    ("mtd/d/plant/history/input/*/*", "mtd/d/plant/history/input/3/9", True),
    ("mtd/d/plant/input", "mtd/d/plant/input/3", False),
])
def test_key_expressions_match_as_zenoh_does(pattern, key, hit):
    """``*`` is exactly one chunk and ``**`` any number of them, as in Zenoh key expressions."""
    assert key_matches(pattern, key) is hit


def _run(world: World) -> Bus:
    bus = Bus()
    build(bus, world)
    bus.run(120.0, stop=lambda: bus.hosts[FUSION].finished is not None and bus.hosts[PLANT].finished is not None)
    assert bus.hosts[FUSION].finished == 0
    for host in bus.hosts.values():
        assert host.crashes == [], host.crashes
    return bus


def _compare(bus: Bus, world: World, rec) -> None:
    records = [r for r in bus.hosts[FUSION].records if "k" in r]
    assert [r["k"] for r in records] == list(range(world.steps))
    np.testing.assert_allclose(np.array([r["x_fused"] for r in records]), rec.x_fused, rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.array([r["x_kf"] for r in records]), rec.x_kf, rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.array([r["stats"] for r in records]), rec.stats, rtol=0, atol=1e-9)
    quarantined = np.zeros_like(rec.quarantined)
    for r in records:
        quarantined[r["k"], r["quarantined"]] = True
    np.testing.assert_array_equal(quarantined, rec.quarantined)
    assert [tuple(e) for r in records for e in r["events"]] == [(e.step, e.sensor, e.action, e.reason)
                                                                for e in rec.events]
    truth = [r for r in bus.hosts[PLANT].records if "x" in r]
    np.testing.assert_allclose(np.array([r["x"] for r in truth])[:world.steps], rec.x, rtol=0, atol=1e-9)


def test_lockstep_on_the_bus_equals_the_in_process_simulation_small_model():
    """No faults, lockstep, small model: estimates, statistics, quarantine and truth equal mtd.sim."""
    world = World(model=small_model(), root=ROOT, seed=5, steps=60, hosts=(("a", (0, 1)), ("b", (2,))))
    bus = _run(world)
    _compare(bus, world, simulate(world.model, world.modes(), seed=5, feedback=True))


def test_lockstep_on_the_bus_equals_the_in_process_simulation_under_attack(paper):
    """The paper model under the guessing attack (5-9 tampered through the attacker node): the bus
    run equals mtd.sim to 1e-9, including who is quarantined when."""
    attack = AttackSpec("guess", (5, 6, 7, 8, 9), 2.0, 0)
    world = World(model=paper, root=ROOT, seed=3, steps=70, attack=attack)
    bus = _run(world)
    rec = simulate(paper, world.modes(), seed=3, attack=attack, feedback=True)
    _compare(bus, world, rec)
    assert set(rec.attacked) & set(np.flatnonzero(rec.quarantined[-1]))   # the attack is seen at all


class _Echo(Node):
    role = "echo"

    def subscriptions(self):
        return [("t/in", "in")]

    def _handle(self, msg: Message, now: float) -> None:
        self._emit(Publish("t/out", msg.payload), Log("echo", fields={"at": now}))


class _Boom(Node):
    role = "boom"

    def subscriptions(self):
        return [("t/out", "out")]

    def _handle(self, msg: Message, now: float) -> None:
        raise RuntimeError("numbers it computed")


def test_a_node_that_raises_is_recorded_as_a_dead_process_not_an_error_of_the_bus():
    """An exception in a node ends that host (recorded with its traceback); the others go on."""
    bus = Bus()
    echo = bus.add("echo", _Echo)
    boom = bus.add("boom", _Boom)
    bus.at(0.5, lambda: bus._do(echo, Publish("t/in", b"x")))
    bus.run(1.0)
    assert [log.event for _, log in echo.logs] == ["echo"]
    assert echo.logs[0][1].fields["at"] == pytest.approx(0.501)
    assert not boom.alive and "numbers it computed" in boom.crashes[0]
    assert echo.alive
