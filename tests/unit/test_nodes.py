"""Role nodes without I/O: what they return for what they are given (mtd/nodes/)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from mtd import wire
from mtd.defender import DefenderConfig
from mtd.dst.run import ROOT, small_model
from mtd.filters import reduce_all
from mtd.keys import default_nodes, node_keys
from mtd.nodes.actions import Audit, Checkpoint, Log, Message, Publish, Query, Record
from mtd.nodes.fusion import FusionNode, FusionSettings
from mtd.nodes.protocol import Keychain, Topics, input_body
from mtd.nodes.sensor import SensorHost, SensorSettings
from mtd.seal import seal, seal_switch

TOPICS = Topics("t")


@pytest.fixture(scope="module")
def setup():
    model = small_model()
    nodes = default_nodes(model.m)
    keys = {n: Keychain(node_keys(ROOT, n, nodes)) for n in nodes}
    return model, reduce_all(model), keys


def _seq():
    return itertools.count(1).__next__


def _switch(keys, model, epoch: int, mode: int) -> bytes:
    return seal_switch(epoch=epoch, mode=mode, start_step=epoch * model.epoch_length,
                       epoch_length=model.epoch_length, key=keys["scheduler"].key("switch", "write"))


def _input(keys, step: int, p: int) -> bytes:
    env = wire.Envelope("input", "plant", 10 + step, step, 0, input_body(None, p))
    return seal(env, keys["plant"].key("input", "write"))


def _estimate(keys, model, reduced, s: int, step: int) -> bytes:
    body = {"zeta": np.zeros(reduced[s].dim), "z": 0.1, "y": 0.2, "updated": True, "skipped": [], "since": 0}
    env = wire.Envelope("estimate", f"sensor-{s}", 100 + step, step, 0, body)
    return seal(env, keys[f"sensor-{s}"].key(f"estimate/{s}", "write"))


def _fusion(setup, *, checkpoint: bool = False) -> FusionNode:
    model, reduced, keys = setup
    settings = FusionSettings(defender=DefenderConfig(feedback=True), checkpoint=checkpoint)
    return FusionNode(model, reduced, keys["fusion"], TOPICS, settings, _seq())


def _deliver_step0(node: FusionNode, setup) -> None:
    model, reduced, keys = setup
    node.on_message(Message("input", TOPICS.input, _input(keys, 0, model.p)), 0.0)
    for s, name in enumerate(model.sensor_names):
        node.on_message(Message("estimate", TOPICS.estimate(name), _estimate(keys, model, reduced, s, 0)), 0.0)


def test_a_missing_mode_is_a_query_and_the_step_waits_for_its_reply(setup):
    """Step 0 complete but its epoch unknown: fusion asks sched/epoch/0, publishes nothing, and asks
    again only after the retry period; the reply lets the step go through."""
    model, _, keys = setup
    node = _fusion(setup)
    _deliver_step0(node, setup)
    first = node.due(1.0)
    queries = [a for a in first if isinstance(a, Query)]
    assert [q.key for q in queries] == [TOPICS.epoch(0)] and queries[0].tag == "epoch:0"
    assert not any(isinstance(a, Publish) for a in first) and node.next_k == 0
    assert not any(isinstance(a, Query) for a in node.due(1.2))          # asked 0.2 s ago: waits
    assert any(isinstance(a, Query) for a in node.due(1.6))              # 0.6 s: asks again
    node.on_message(Message("reply:epoch:0", TOPICS.epoch(0), _switch(keys, model, 0, 1)), 1.7)
    done = node.due(1.7)
    assert node.next_k == 1
    assert [a.key for a in done if isinstance(a, Publish)][:2] == [TOPICS.control, TOPICS.fused]
    assert any(isinstance(a, Record) and a.fields["k"] == 0 and a.fields["mode"] == 1 for a in done)


def test_a_reply_for_another_epoch_is_rejected_and_fills_nothing(setup):
    """A reply must be for the epoch asked: anything else is counted and the step keeps waiting."""
    model, _, keys = setup
    node = _fusion(setup)
    _deliver_step0(node, setup)
    node.due(1.0)
    out = node.on_message(Message("reply:epoch:0", TOPICS.epoch(0), _switch(keys, model, 1, 1)), 1.1)
    assert [a.fields["reason"] for a in out if isinstance(a, Log)] == ["epoch_old"]
    assert node.book.mode(0) is None and node.next_k == 0


def test_fusion_checkpoints_before_it_audits_or_publishes_a_step(setup):
    """With checkpoints on, a step's actions start with the Checkpoint, then audit rows, then puts."""
    model, _, keys = setup
    node = _fusion(setup, checkpoint=True)
    node.on_message(Message("switch", TOPICS.switch, _switch(keys, model, 0, 0)), 0.0)
    _deliver_step0(node, setup)
    kinds = [type(a).__name__ for a in node.due(0.1) if isinstance(a, (Checkpoint, Audit, Publish, Record))]
    assert kinds[0] == "Checkpoint" and kinds[-1] == "Record"
    assert kinds.index("Publish") > max([i for i, k in enumerate(kinds) if k in ("Checkpoint", "Audit")])


def test_a_forged_estimate_is_rejected_and_never_collected(setup):
    """An estimate tagged with another sensor's key is refused (counted, logged) and not collected."""
    model, reduced, keys = setup
    node = _fusion(setup)
    forged = _estimate(keys, model, reduced, 1, 0)                      # sensor 1's bytes on sensor 0's key
    out = node.on_message(Message("estimate", TOPICS.estimate(model.sensor_names[0]), forged), 0.0)
    assert [a.fields["stream"] for a in out if isinstance(a, Log)] == [f"sensor/{model.sensor_names[0]}"]
    assert node.estimates == {} and node.receiver.rejects.total == 1


def test_a_sensor_host_checkpoints_then_publishes_its_round(setup):
    """One round: a Checkpoint first, then one estimate per hosted sensor that could step."""
    model, _, keys = setup
    chain = Keychain(node_keys(ROOT, "sensor-0", default_nodes(model.m)),
                     node_keys(ROOT, "sensor-1", default_nodes(model.m)))
    host = SensorHost(model, reduce_all(model), chain, TOPICS, SensorSettings(ids=(0, 1), checkpoint=True), _seq())
    host.on_message(Message("switch", TOPICS.switch, _switch(keys, model, 0, 0)), 0.0)
    host.on_message(Message("input", TOPICS.input, _input(keys, 0, model.p)), 0.0)
    for s in (0, 1):
        env = wire.Envelope("reading", "plant", 20 + s, 0, 0, {"y": 0.5})
        host.on_message(Message(f"reading:{s}", TOPICS.reading(model.sensor_names[s]),
                                seal(env, keys["plant"].key(f"transducer/{s}", "write"))), 0.0)
    out = [a for a in host.due(0.01) if isinstance(a, (Checkpoint, Publish))]
    assert isinstance(out[0], Checkpoint)
    assert [a.key for a in out[1:]] == [TOPICS.estimate(model.sensor_names[s]) for s in (0, 1)]
    assert host.next_k == {0: 1, 1: 1}


def test_a_plant_whose_state_overflowed_says_so_and_stops_with_code_4(setup):
    """No traceback on the first reading float64 cannot carry: plant.diverged, a record, Stop(4)."""
    from mtd.nodes.actions import Stop
    from mtd.nodes.plant import PlantNode, PlantSettings
    from mtd.plant import Plant

    model, _, keys = setup
    plant = Plant(model, np.random.default_rng(0))
    node = PlantNode(model, plant, keys["plant"], TOPICS, PlantSettings(lockstep=True), _seq())
    node.on_message(Message("switch", TOPICS.switch, _switch(keys, model, 0, 0)), 0.0)
    plant.x = np.full(model.n, np.inf)
    out = node.due(0.0)
    logs = [a.event for a in out if isinstance(a, Log)]
    assert "plant.diverged" in logs
    assert [a.code for a in out if isinstance(a, Stop)] == [4]
    assert not [a for a in out if isinstance(a, Publish) and "reading" in a.key]
    assert [a.fields["event"] for a in out if isinstance(a, Record) and "event" in a.fields] == ["plant_diverged"]


def test_fusion_does_not_publish_or_stop_on_a_non_finite_estimate(setup):
    """A fused estimate that is not finite is not sent (no WireError, no exit), said once; the next
    finite step is published again with fusion.finite_again."""
    model, _, keys = setup
    node = _fusion(setup)
    node.on_message(Message("switch", TOPICS.switch, _switch(keys, model, 0, 0)), 0.0)
    _deliver_step0(node, setup)
    real_step = node.defender.step

    def overflowing(*a, **kw):
        res = real_step(*a, **kw)
        res.x_fused = np.full_like(res.x_fused, np.inf)
        return res

    node.defender.step = overflowing
    out = node.due(0.1)
    assert not [a for a in out if isinstance(a, Publish) and a.key in (TOPICS.fused, TOPICS.control)]
    assert [a.event for a in out if isinstance(a, Log)].count("fusion.nonfinite") == 1
    assert node.nonfinite_since == 0


def test_a_realtime_plant_says_when_it_holds_an_input_older_than_one_step(setup):
    """Each truth record carries the applied input's age; an input held past STALE_AGE steps is said
    once (plant.stale_input, with its age and step) and its end once (plant.input_fresh), and the stop
    log counts the steps per age."""
    from mtd.nodes.plant import STALE_AGE, PlantNode, PlantSettings
    from mtd.plant import Plant

    model, _, keys = setup
    node = PlantNode(model, Plant(model, np.random.default_rng(0)), keys["plant"], TOPICS,
                     PlantSettings(lockstep=False, rate=10.0), _seq())
    node.on_message(Message("switch", TOPICS.switch, _switch(keys, model, 0, 0)), 0.0)
    node.on_message(Message("switch", TOPICS.switch, _switch(keys, model, 1, 1)), 0.0)

    def control(step: int) -> bytes:
        body = {"has_u": True, "u": np.ones(model.p)}
        return seal(wire.Envelope("control", "fusion", 50 + step, step, 0, body),
                    keys["fusion"].key("control", "write"))

    fed = {0, 1, 6}  # fusion's input reaches the plant for steps 0, 1 and 6 only
    records, events, t = [], [], 0.0
    for k in range(8):
        if k in fed:
            node.on_message(Message("control", TOPICS.control, control(k)), t)
        out = node.due(t) + node.due(t + 0.1)
        records += [a.fields for a in out if isinstance(a, Record) and "k" in a.fields]
        events += [(a.event, a.fields) for a in out if isinstance(a, Log) and a.event.startswith("plant.")
                   and a.event in ("plant.stale_input", "plant.input_fresh")]
        t += 0.1
    ages = {r["k"]: r["u_age"] for r in records}
    assert [ages[k] for k in range(7)] == [0, 0, 1, 2, 3, 4, 0], ages
    assert events == [("plant.stale_input", {"step": 2 + STALE_AGE, "age": 2, "input_of": 1}),
                      ("plant.input_fresh", {"step": 6, "stale_steps": 3})]
    stop = next(a.fields for a in node.stop(t) if isinstance(a, Log) and a.event == "plant.stopping")
    assert stop["input_ages"]["older"] == 3 and stop["input_ages"]["0"] >= 3
