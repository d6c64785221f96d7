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
from mtd.wire.estimates import HostLayout, estimates_body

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


def _estimate(keys, model, reduced, s: int, step: int, *, updated: bool = True) -> bytes:
    """Host ``s`` (sensor s alone, the default layout) publishing its step's message."""
    entry = {"zeta": np.zeros(reduced[s].dim), "z": 0.1, "y": 0.2, "updated": updated, "skipped": [], "since": 0}
    body = estimates_body(HostLayout((s,), (reduced[s].dim,)), step, {s: entry})
    env = wire.Envelope("estimate", f"sensor-{s}", 100 + step, step, 0, body)
    return seal(env, keys[f"sensor-{s}"].key(f"estimates/{s}", "write"))


def _fusion(setup, *, checkpoint: bool = False) -> FusionNode:
    model, reduced, keys = setup
    settings = FusionSettings(defender=DefenderConfig(feedback=True), checkpoint=checkpoint)
    return FusionNode(model, reduced, keys["fusion"], TOPICS, settings, _seq())


def _deliver_step0(node: FusionNode, setup) -> None:
    model, reduced, keys = setup
    node.on_message(Message("input", TOPICS.input, _input(keys, 0, model.p)), 0.0)
    for s in range(model.m):
        node.on_message(Message("estimate", TOPICS.estimates_of(str(s)), _estimate(keys, model, reduced, s, 0)), 0.0)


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
    """An estimate tagged with another host's key is refused (counted, logged) and not collected."""
    model, reduced, keys = setup
    node = _fusion(setup)
    forged = _estimate(keys, model, reduced, 1, 0)                      # host 1's bytes on host 0's key expression
    out = node.on_message(Message("estimate", TOPICS.estimates_of("0"), forged), 0.0)
    assert [a.fields["stream"] for a in out if isinstance(a, Log)] == ["sensor/0"]
    assert node.estimates == {} and node.receiver.rejects.total == 1


HOSTS = {"ab": (0, 1), "c": (2,)}


@pytest.fixture(scope="module")
def hosted(setup):
    """The small model's sensors in two hosts, ab = {0, 1} and c = {2}, keys from one root."""
    model, _reduced, _ = setup
    nodes = default_nodes(model.m, hosts=HOSTS)
    return {n: Keychain(node_keys(ROOT, n, nodes, hosts=HOSTS)) for n in nodes}


def _host_ab(setup, hosted, **settings) -> SensorHost:
    model, reduced, _ = setup
    return SensorHost(model, reduced, hosted["sensor-ab"], TOPICS, SensorSettings(ids=(0, 1), host="ab", **settings),
                      _seq())


def _feed(host: SensorHost, keys, model, step: int, sensors=(0, 1), now: float = 0.0) -> None:
    if step == 0:
        host.on_message(Message("switch", TOPICS.switch, _switch(keys, model, 0, 0)), now)
    host.on_message(Message("input", TOPICS.input, _input(keys, step, model.p)), now)
    for s in sensors:
        env = wire.Envelope("reading", "plant", 20 + 10 * step + s, step, 0, {"y": 0.5 + s})
        host.on_message(Message(f"reading:{s}", TOPICS.reading(model.sensor_names[s]),
                                seal(env, keys["plant"].key(f"transducer/{s}", "write"))), now)


def test_a_sensor_host_checkpoints_then_publishes_one_message_for_all_its_sensors(setup, hosted):
    """One step of a two-sensor host: a Checkpoint, then ONE message on sensor/ab/estimates whose
    entries are both sensors' estimates, equal to the filters run directly."""
    from mtd.filters import ReducedFilter
    from mtd.seal import open_sealed
    from mtd.wire.estimates import parse_estimates

    model, reduced, keys = setup
    host = _host_ab(setup, hosted, checkpoint=True)
    _feed(host, keys, model, 0)
    out = [a for a in host.due(0.01) if isinstance(a, (Checkpoint, Publish))]
    assert isinstance(out[0], Checkpoint)
    assert [a.key for a in out[1:]] == [TOPICS.estimates_of("ab")]
    env = open_sealed(out[1].payload, hosted["fusion"].ring("estimates/ab", "sensor-ab"), expect_type="estimate")
    layout = HostLayout((0, 1), (reduced[0].dim, reduced[1].dim))
    entries, refused = parse_estimates(env.body, 0, layout)
    assert refused == [] and [e.sensor for e in entries] == [0, 1] and env.source == "sensor-ab"
    for e in entries:
        ref = ReducedFilter(reduced[e.sensor]).step(0.5 + e.sensor, 0, None, None)
        np.testing.assert_allclose(e.zeta, ref.zeta, rtol=0, atol=1e-12)
        assert e.z == pytest.approx(float(ref.z), abs=1e-12) and e.updated and e.skipped == []
    assert host.next_k == {0: 1, 1: 1}


def _reading(keys, model, s: int, step: int, y: float = 1.5) -> Message:
    env = wire.Envelope("reading", "plant", 200 + 10 * step + s, step, 0, {"y": y})
    return Message(f"reading:{s}", TOPICS.reading(model.sensor_names[s]),
                   seal(env, keys["plant"].key(f"transducer/{s}", "write")))


def _sensors_of(hosted, reduced, publishes, k: int = 0) -> list[list[int]]:
    from mtd.seal import open_sealed
    from mtd.wire.estimates import parse_estimates

    layout = HostLayout((0, 1), (reduced[0].dim, reduced[1].dim))
    ring = hosted["fusion"].ring("estimates/ab", "sensor-ab")
    return [[e.sensor for e in parse_estimates(open_sealed(a.payload, ring).body, k, layout)[0]] for a in publishes]


@pytest.mark.parametrize("realtime", [False, True])
def test_readings_that_arrive_one_by_one_still_give_one_message(setup, hosted, realtime):
    """The runtime calls due() after each reading; the host holds sensor 0's estimate until sensor 1's
    is there (within the batch wait in realtime) and sends one message with both."""
    model, reduced, keys = setup
    host = _host_ab(setup, hosted, realtime=realtime)
    _feed(host, keys, model, 0, sensors=(0,))
    assert not [a for a in host.due(0.0) if isinstance(a, Publish)]
    assert not realtime or host.wait_s(0.0) == pytest.approx(0.002)     # wakes up when the hold ends
    host.on_message(_reading(keys, model, 1, 0), 0.001)
    out = [a for a in host.due(0.001) if isinstance(a, Publish)]
    assert _sensors_of(hosted, reduced, out) == [[0, 1]]


def test_a_host_sends_a_late_sensor_in_a_second_message_of_the_step(setup, hosted):
    """Realtime: sensor 1's reading of step 0 comes after the batch wait; sensor 0's entry goes out
    alone when the wait ends, sensor 1's in a second step-0 message of the same size."""
    model, reduced, keys = setup
    host = _host_ab(setup, hosted, realtime=True, batch_wait_s=0.002)
    _feed(host, keys, model, 0, sensors=(0,))
    assert not [a for a in host.due(0.0) if isinstance(a, Publish)]
    first = [a for a in host.due(0.0025) if isinstance(a, Publish)]
    host.on_message(_reading(keys, model, 1, 0), 0.004)
    second = [a for a in host.due(0.004) if isinstance(a, Publish)]
    assert _sensors_of(hosted, reduced, first + second) == [[0], [1]]
    assert len(first[0].payload) == len(second[0].payload)      # the same size, whoever is present


def test_fusion_refuses_and_audits_an_entry_for_a_sensor_the_host_does_not_own(setup, hosted):
    """A validly sealed message of host c that carries an entry for sensor 0 (host ab's): that entry is
    refused (counted unknown_source, audited as refused/not_owned with the host), c's own entry stands."""
    model, reduced, _keys = setup
    node = FusionNode(model, reduced, hosted["fusion"], TOPICS, FusionSettings(defender=DefenderConfig(feedback=True)),
                      _seq())
    # Host c owns sensor 2 only; a compromised c sends a body of c's shape whose entry names sensor 0.
    entry = {"z": 0.1, "y": 0.2, "updated": True, "skipped": [], "since": 0}
    own = HostLayout((2,), (reduced[2].dim,))
    body = estimates_body(own, 0, {2: {**entry, "zeta": np.zeros(reduced[2].dim)}})
    body["ids"] = np.array([0])
    env = wire.Envelope("estimate", "sensor-c", 5, 0, 0, body)
    out = node.on_message(Message("estimate", TOPICS.estimates_of("c"),
                                  seal(env, hosted["sensor-c"].key("estimates/c", "write"))), 0.0)
    audits = [a.row for a in out if isinstance(a, Audit)]
    assert [(r_["sensor"], r_["action"], r_["reason"]) for r_ in audits] == [(0, "refused", "not_owned")]
    assert '"host":"c"' in audits[0]["detail"]
    assert node.receiver.rejects.as_dict() == {"unknown_source": 1} and node.estimates == {}
    # A well-formed message of c is taken.
    good = estimates_body(own, 0, {2: {**entry, "zeta": np.zeros(reduced[2].dim)}})
    env = wire.Envelope("estimate", "sensor-c", 6, 0, 0, good)
    node.on_message(Message("estimate", TOPICS.estimates_of("c"),
                            seal(env, hosted["sensor-c"].key("estimates/c", "write"))), 0.0)
    assert list(node.estimates[0]) == [2]


def test_host_replay_windows_are_per_host(setup, hosted):
    """Host ab's message replayed is dropped; host c's own sequence numbers are judged on c's window."""
    model, reduced, _keys = setup
    node = FusionNode(model, reduced, hosted["fusion"], TOPICS, FusionSettings(defender=DefenderConfig(feedback=True)),
                      _seq())
    entry = {"z": 0.1, "y": 0.2, "updated": True, "skipped": [], "since": 0}

    def msg(h: str, ids, seq: int, step: int) -> Message:
        lay = HostLayout(ids, tuple(reduced[i].dim for i in ids))
        body = estimates_body(lay, step, {i: {**entry, "zeta": np.zeros(reduced[i].dim)} for i in ids})
        env = wire.Envelope("estimate", f"sensor-{h}", seq, step, 0, body)
        return Message("estimate", TOPICS.estimates_of(h), seal(env, hosted[f"sensor-{h}"].key(f"estimates/{h}", "write")))

    node.on_message(msg("ab", (0, 1), 50, 1), 0.0)
    node.on_message(msg("c", (2,), 10, 1), 0.0)          # lower seq than ab's: another host, another window
    node.on_message(msg("ab", (0, 1), 40, 2), 0.0)       # older than ab's last: a replay
    assert node.receiver.rejects.as_dict() == {"replay": 1}
    assert sorted(node.estimates[1]) == [0, 1, 2] and 2 not in node.estimates


def test_a_host_key_file_must_own_the_hosted_sensors(setup, hosted):
    """A host started with sensors its key file does not own is refused, naming the fix."""
    model, reduced, _ = setup
    with pytest.raises(ValueError, match="owns sensors \\[0, 1\\], not \\[0, 2\\].*mtd keys init --host ab=0,2"):
        SensorHost(model, reduced, hosted["sensor-ab"], TOPICS, SensorSettings(ids=(0, 2), host="ab"), _seq())
    with pytest.raises(ValueError, match="needs a host name"):
        SensorHost(model, reduced, hosted["sensor-ab"], TOPICS, SensorSettings(ids=(0, 1)), _seq())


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


def test_fusion_refuses_keys_that_do_not_give_every_sensor_one_host(setup):
    """A fusion key file whose hosts leave a sensor of the model without a host stops fusion with the fix."""
    from mtd.nodes.fusion import NodeConfigError

    model, reduced, _ = setup
    nodes = default_nodes(model.m - 1)
    short = Keychain(node_keys(ROOT, "fusion", nodes))
    with pytest.raises(NodeConfigError, match=f"no host for \\[{model.m - 1}\\].*mtd keys init"):
        FusionNode(model, reduced, short, TOPICS, FusionSettings(defender=DefenderConfig(feedback=True)), _seq())


def test_a_ledger_block_grown_past_its_bound_is_reset_before_it_can_overflow(setup):
    """A sensor silent for thousands of steps on unstable modes grows its ledger block like rho^2k; at
    infinity the dense step's 0 * inf would turn every block into NaN and fusion would fuse nothing
    again (found by the 30-minute soak). Past CrossCovarianceLedger.unbounded's bound fusion holds the
    sensor out (fusion.sensor_held_out, why ledger_unbounded) and resets its blocks at the next step:
    the record says so, the block is its prior's again and the estimate stays finite."""
    from mtd.filters import UNBOUNDED

    model, reduced, keys = setup
    node = _fusion(setup)
    node.on_message(Message("switch", TOPICS.switch, _switch(keys, model, 0, 0)), 0.0)
    _deliver_step0(node, setup)
    node.due(0.1)
    ledger = node.defender.ledger
    sl = ledger.slices[1]
    P = ledger.P.copy()
    P[sl, sl] *= 10 * UNBOUNDED / np.abs(np.diag(P)[sl]).max() * np.abs(np.diag(ledger.prior())[sl]).max()
    ledger.P = P
    assert ledger.unbounded() == [1]
    records, logs = [], []
    for k in (1, 2):
        node.on_message(Message("input", TOPICS.input, _input(keys, k, model.p)), 0.1 * k)
        for s in range(model.m):
            # sensor 1 has no reading (it predicts only), so its block keeps growing
            node.on_message(Message("estimate", TOPICS.estimates_of(str(s)),
                                    _estimate(keys, model, reduced, s, k, updated=s != 1)), 0.1 * k)
        out = node.due(0.1 * k + 0.05)
        records += [a.fields for a in out if isinstance(a, Record) and "k" in a.fields]
        logs += [(a.event, a.fields.get("why")) for a in out if isinstance(a, Log)]
    assert ("fusion.sensor_held_out", "ledger_unbounded") in logs
    by_k = {r["k"]: r for r in records}
    assert by_k[1]["resets"] == [] and by_k[2]["resets"] == [1], by_k
    assert 1 in by_k[2]["unsynced"] and 1 not in by_k[2]["used"]
    assert ledger.unbounded() == [] and np.isfinite(ledger.P).all()
    assert np.isfinite(by_k[2]["x_fused"]).all()
