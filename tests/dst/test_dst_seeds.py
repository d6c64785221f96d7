"""Deterministic simulation testing: seeds of faults over the whole deployment, judged after the run.

The default run covers ``MTD_DST_SEEDS`` seeds (the issue's 1,000 unless set) over ``MTD_DST_JOBS``
worker processes (default: every CPU); docs/faults.md "Deterministic simulation" gives what it costs
(measured, against the issue's 2 minutes). A longer soak is ``python -m mtd.dst --seeds 20000``. Mutants of the fusion node show that the checker fails when
the protocol is wrong, and a failing seed shrinks to a short fault schedule.
"""

from __future__ import annotations

import dataclasses
import os
import time
from typing import Any

import numpy as np
import pytest

from mtd.defender import DefenderConfig
from mtd.dst import deployment
from mtd.dst.bus import Bus
from mtd.dst.check import check
from mtd.dst.deployment import FUSION, PLANT, World, build
from mtd.dst.faults import Crash, Delay, Duplicate, FaultyLinks, Loss, Partition, install
from mtd.dst.run import (CHUNK, ROOT, _reduced, _run_world, base_world, chunks, default_jobs, faults_of, outcomes,
                         run_seed, run_world, shared_memo, shrink, small_model)
from mtd.memo import Memo
from mtd.nodes.fusion import FusionNode
from mtd.sim import AttackSpec

SEEDS = int(os.environ.get("MTD_DST_SEEDS", "1000"))


def test_every_seed_of_the_default_run_passes_the_checker():
    """Each seed's faults (loss, duplication, delay, partition, slow node, forged copies, crash and
    torn crash with restart, crash loops under the launcher's restart policy) leave every invariant
    of mtd.dst.check intact. Seeds run over ``MTD_DST_JOBS`` worker processes (default: the CPUs)."""
    jobs = default_jobs()
    t0 = time.perf_counter()
    failed = []
    compared = recovery_checked = reported = 0
    one_worker = 0.0
    for out in outcomes(range(SEEDS), jobs=jobs):
        compared += out.verdict.compared_steps
        recovery_checked += out.verdict.recovery_checked
        reported += out.verdict.reported
        one_worker += out.wall_s
        if not out.verdict.ok:
            failed.append((out.seed, out.verdict.violations[:2]))
    dt = time.perf_counter() - t0
    print(f"\n{SEEDS} seeds in {dt:.1f} s on {jobs} worker(s) ({dt / SEEDS * 1000:.0f} ms a seed; "
          f"{one_worker / SEEDS * 1000:.0f} ms a seed in one worker), {compared} fused steps compared, "
          f"{recovery_checked} steps judged after the recovery bound, {reported} crash loops reported")
    assert failed == [], failed[:5]
    assert compared > SEEDS * 5 and recovery_checked > SEEDS   # neither comparison is vacuous
    if SEEDS >= 100:
        assert reported > 0                                   # some crash loop ran to its report


def _records(bus: Bus) -> list[dict]:
    return [r for r in bus.hosts[FUSION].records if "k" in r]


@pytest.mark.parametrize("seed", [0, 17, 35])
def test_the_shared_memo_changes_no_number(seed):
    """A seed's history with the process's warm memo (mtd.memo: gains and opened messages), with a
    fresh one and with none at all is the same: every publication's bytes, every record and the verdict. (Seed 0: a
    torn fusion crash and its restore; 17: forged copies; 35: a torn sensor crash, a crash loop and
    an attack.)"""
    world = base_world(seed)
    faults = faults_of(seed, world)
    warm = shared_memo()
    with warm:
        for other in range(3):
            _run_world(base_world(other), faults_of(other, base_world(other)), other, None)
    runs = [run_world(world, faults, seed), run_world(world, faults, seed, memo=Memo()),
            _run_world(world, faults, seed, None)]
    assert warm.hits > 0
    (bus, verdict), others = runs[0], runs[1:]
    for b, v in others:
        assert b.trace == bus.trace
        assert repr(_records(b)) == repr(_records(bus))
        assert dataclasses.asdict(v) == dataclasses.asdict(verdict)


def test_a_seed_reproduces_bit_for_bit():
    """The same seed gives the same history: every publication's bytes and every fused estimate."""
    world = base_world(17)
    faults = faults_of(17, world)
    a, _ = run_world(world, faults, 17)
    b, _ = run_world(world, faults, 17)
    assert a.trace == b.trace
    assert [np.asarray(r["x_fused"]).tobytes() for r in _records(a)] == [
        np.asarray(r["x_fused"]).tobytes() for r in _records(b)]


class _NoReplayFusion(FusionNode):
    """Mutant: never replays the ledger when a sensor reports a skip fusion did not assume."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.journal.replay = lambda: 0


class _IgnoresSkipsFusion(FusionNode):
    """Mutant: takes every sensor as updated, whatever its ``updated`` flag and ``skipped`` ranges say."""

    def _mask(self, k, got):
        mask = super()._mask(k, got)
        mask[:] = True
        return mask

    def _learn_skips(self, s, k, updated, ranges):
        return None


LOSSY = (Loss("sensors_a", 0.3, 1.0, 0.6), Delay("*", 0.3, 1.0, 0.0, 0.04))


@pytest.mark.parametrize("mutant", [_NoReplayFusion, _IgnoresSkipsFusion])
def test_the_checker_fails_a_fusion_that_gets_the_update_mask_wrong(monkeypatch, mutant):
    """Reading and estimate loss make sensors skip; a fusion whose ledger ignores that is caught."""
    world = base_world(3)
    _, ok = run_world(world, LOSSY, 3)
    assert ok.ok, ok.violations
    monkeypatch.setattr(deployment, "FusionNode", mutant)
    _, bad = run_world(world, LOSSY, 3)
    assert not bad.ok
    assert any(v.startswith("fused_equals_reference") for v in bad.violations), bad.violations


def test_a_failing_schedule_shrinks_to_the_fault_that_matters(monkeypatch):
    """Shrinking drops the faults a failure does not need and halves the run while it still fails."""
    monkeypatch.setattr(deployment, "FusionNode", _IgnoresSkipsFusion)
    world = base_world(3, steps=40)
    noise = (Delay("plant", 1.2, 1.3, 0.001, 0.0), Duplicate("*", 1.4, 1.5, 0.5))
    assert not run_world(world, LOSSY + noise, 3)[1].ok
    small_world, faults = shrink(world, LOSSY + noise, 3)
    assert set(faults) <= set(LOSSY) and len(faults) < len(LOSSY + noise)
    assert small_world.steps <= world.steps
    assert not run_world(small_world, faults, 3)[1].ok
    for i in range(len(faults)):   # and each fault left is needed
        assert run_world(small_world, faults[:i] + faults[i + 1:], 3)[1].ok


def test_a_sensor_restarted_without_checkpoint_resyncs_and_fusion_stops_fusing_it():
    """A sensor host that loses its disk after step 50 restarts from the prior (since > 0), fusion
    marks it unsynced, and every estimate fusion still makes equals the reference."""
    world = dataclasses.replace(base_world(11, steps=90), checkpoint_sensors=True)
    faults = (Crash("sensors_b", 3.0, 3.2, wipe=True),)
    bus, verdict = run_world(world, faults, 11)
    assert verdict.ok, verdict.violations
    assert _records(bus)[-1]["unsynced"] == [2]
    assert [log.fields["sensor"] for _, log in bus.hosts["sensors_b"].events("sensor.resync")] == [2]


def test_nothing_left_to_fuse_does_not_end_fusion():
    """The paper-deploy kill, small: sensor 2 attacked and quarantined, the host of 0 and 1 restarted
    without checkpoint (resync) and held out longer than the run (it used to be for good). Fusion must
    keep running with nothing to fuse."""
    model = small_model()
    world = World(model=model, root=ROOT, seed=1, steps=420, attack=AttackSpec("bias", (2,), 8.0, 0),
                  lockstep=False, hosts=(("sensors_a", (0, 1)), ("sensors_b", (2,))), checkpoint_sensors=False,
                  resync_warmup=10_000)
    faults = (Crash("sensors_a", 3.0, 3.5, wipe=True),)
    bus = Bus(FaultyLinks(faults=faults, seed=1))
    build(bus, world, _reduced(model))
    install(bus, faults)
    bus.run(world.steps / world.rate + 5, stop=lambda: bus.hosts[FUSION].finished is not None
            and bus.hosts[PLANT].finished is not None)
    verdict = check(bus, world, faults, _reduced(model))
    assert _records(bus)[200]["used"] == []
    assert not any(v.startswith("no_raise") for v in verdict.violations), verdict.violations
    # it said why the baseline started again (the Cholesky that used to end fusion)
    notices = [e for r in _records(bus) for e in (r.get("notices") or []) if "central_restart" in str(e)]
    assert notices, "no central_restart notice"


def test_a_torn_crash_armed_while_nothing_happens_still_kills_and_restarts():
    """Seed 864 of the first 1,000-seed run: fusion partitioned, a torn crash armed in the partition
    never found an action list to cut, so the process was never restarted. It dies at the restart
    time and comes back, and the run passes."""
    world = base_world(864)
    faults = (Partition(("fusion",), 0.72, 1.0), Crash("fusion", 0.8, 0.92, torn=2))
    bus, verdict = run_world(world, faults, 864)
    assert bus.hosts[FUSION].incarnation == 2
    assert verdict.ok, verdict.violations


def test_seeds_are_cut_into_shrinking_chunks_that_cover_them_in_order():
    """Every seed once, in order; chunks of at most CHUNK, shrinking at the end (the last ones are
    single seeds, so neither worker waits long for the other)."""
    for n, jobs in [(1000, 2), (801, 2), (37, 3), (5, 2), (1, 4)]:
        cut = chunks(range(10, 10 + n), jobs)
        assert [s for c in cut for s in c] == list(range(10, 10 + n))
        sizes = [len(c) for c in cut]
        assert max(sizes) <= CHUNK and sizes == sorted(sizes, reverse=True) and sizes[-1] == 1
    assert len(chunks(range(1000), 2)) < 1000 // CHUNK + 40      # few round trips all the same


def test_seeds_give_the_same_outcomes_in_worker_processes(monkeypatch):
    """A seed's outcome does not depend on the process it ran in: two workers, several chunks, equal
    verdicts and schedules to running each seed here."""
    monkeypatch.setattr("mtd.dst.run.CHUNK", 2)
    seeds = range(20, 26)
    parallel = list(outcomes(seeds, jobs=2))
    assert [o.seed for o in parallel] == list(seeds)
    for out in parallel:
        here = run_seed(out.seed)
        assert out.faults == here.faults
        assert dataclasses.asdict(out.verdict) == dataclasses.asdict(here.verdict)
        assert out.virtual_s == here.virtual_s


def _joined_run(faults, *, steps=260, seed=4, start=0):
    """Open loop (the plant's path does not depend on fusion, so a run without fusion's faults is the
    reference), realtime, sensor 2 attacked by a schedule-guessing attacker (kappa 8) from step 0, no
    checkpoints at all."""
    model = small_model()
    world = World(model=model, root=ROOT, seed=seed, steps=steps, attack=AttackSpec("guess", (2,), 8.0, start),
                  lockstep=False, defender=DefenderConfig(feedback=False), hosts=(("sensors_a", (0, 1)),
                  ("sensors_b", (2,))), checkpoint_sensors=False, checkpoint_fusion=False)
    bus = Bus(FaultyLinks(faults=faults, seed=seed))
    build(bus, world, _reduced(model))
    install(bus, faults)
    bus.run(world.steps / world.rate + 5, stop=lambda: bus.hosts[FUSION].finished is not None
            and bus.hosts[PLANT].finished is not None)
    return bus, world


def test_fusion_restarted_without_checkpoint_joins_at_the_current_step_and_identifies_again():
    """Fusion loses its disk at about step 100. It used to start again at step 0, fuse a hundred steps
    with no data and publish their inputs late (in deploy/paper.toml it then never quarantined the
    attackers again). Now it joins at the plant's step: the ledger rebuilt from the modes (data
    independent), the attacked sensor quarantined again, no honest one; once the same sensors are
    fused, the estimates equal the run whose fusion never failed to 1e-9."""
    faults = (Crash(FUSION, 5.0, 5.3, wipe=True),)
    bus, world = _joined_run(faults)
    ref_bus, _ = _joined_run(())
    recs, ref = _records(bus), {r["k"]: r for r in _records(ref_bus)}
    ks = [r["k"] for r in recs]
    gap = next(i for i in range(1, len(ks)) if ks[i] != ks[i - 1] + 1)      # the second incarnation's first step
    join = ks[gap]
    assert 100 <= join <= 112 and ks[gap - 1] < join, ks[gap - 3:gap + 3]
    assert ks == sorted(set(ks)) and ks[-1] == world.steps - 1               # never from step 0 again
    [(_, log)] = bus.hosts[FUSION].events("fusion.joined")
    assert log.fields["step"] == join and log.fields["warmup"] == min(join, 256)
    assert log.fields["spread"] <= 1e-9
    after = recs[gap:]
    requarantined = next(r["k"] for r in after if r["quarantined"] == [2])
    assert requarantined - join <= 4 * world.model.epoch_length, (join, requarantined)
    assert all(r["quarantined"] in ([], [2]) for r in after)
    same = [r for r in after if r["quarantined"] == [2] and ref[r["k"]]["quarantined"] == [2]
            and r["used"] == ref[r["k"]]["used"]]
    assert len(same) >= 100
    for r in same:
        a, b = np.asarray(r["x_fused"]), np.asarray(ref[r["k"]]["x_fused"])
        assert np.abs(a - b).max() <= 1e-9 * max(1.0, np.abs(b).max()), r["k"]


def test_after_a_join_the_estimates_equal_the_run_without_the_crash_from_the_first_step():
    """The attack starts after the join: from the join step itself (where a ledger started from the
    prior instead of rebuilt would be far off) every fused estimate equals the reference's to 1e-9
    until the attack, and the attacked sensor is then identified as in the reference."""
    faults = (Crash(FUSION, 5.0, 5.3, wipe=True),)
    bus, world = _joined_run(faults, start=160)
    ref_bus, _ = _joined_run((), start=160)
    recs, ref = _records(bus), {r["k"]: r for r in _records(ref_bus)}
    ks = [r["k"] for r in recs]
    gap = next(i for i in range(1, len(ks)) if ks[i] != ks[i - 1] + 1)
    before_attack = [r for r in recs[gap:] if r["k"] < 160]
    assert len(before_attack) >= 40 and before_attack[0]["k"] == ks[gap]
    for r in before_attack:
        assert r["used"] == ref[r["k"]]["used"] == [0, 1, 2]
        a, b = np.asarray(r["x_fused"]), np.asarray(ref[r["k"]]["x_fused"])
        assert np.abs(a - b).max() <= 1e-9 * max(1.0, np.abs(b).max()), r["k"]
    first = {name: next(r["k"] for r in rs if 2 in r["quarantined"]) for name, rs in (("joined", recs[gap:]),
                                                                                       ("ref", list(ref.values())))}
    assert 160 <= first["joined"] <= first["ref"] + world.model.epoch_length, first


def test_fusion_restarted_without_checkpoint_early_in_the_run_starts_from_step_0():
    """Before RESYNC_AFTER (the plant's first input fusion sees is below 50) fusion replays the few
    missed steps from step 0 as before (with no data for them, as deadline misses): no join."""
    bus, _ = _joined_run((Crash(FUSION, 1.0, 1.2, wipe=True),), steps=120)
    assert not bus.hosts[FUSION].events("fusion.joined")
    ks = [r["k"] for r in _records(bus)]
    assert ks.count(0) == 2 and ks[-1] == 119


@pytest.mark.parametrize("warmup", [64, 3])
def test_a_resynchronized_sensor_is_fused_again_after_its_hold_out(warmup):
    """A sensor host loses its disk after step 50: its filter restarts from the prior (since > 0),
    fusion resets its ledger blocks at the next step (audited: action resync), holds it out for the
    warm-up and then fuses it again; every fused estimate equals the reference that applies the same
    resets, before, during and after the hold-out. (With the default hold-out the blocks forget the
    reset long before the sensor is fused again; a hold-out of 3 steps shows that fusion resets them.)"""
    world = dataclasses.replace(base_world(12, steps=260), checkpoint_sensors=True, resync_warmup=warmup)
    assert world.attack is None
    faults = (Crash("sensors_b", 3.0, 3.2, wipe=True),)
    bus, verdict = run_world(world, faults, 12)
    assert verdict.ok, verdict.violations
    assert verdict.compared_steps == world.steps
    recs = _records(bus)
    [reset_at] = [r["k"] for r in recs if r["resets"]]
    assert [r["resets"] for r in recs if r["resets"]] == [[2]]
    held = [r["k"] for r in recs if r["unsynced"] == [2]]
    assert held == list(range(reset_at, reset_at + warmup))
    assert all(2 in r["used"] for r in recs if r["k"] >= reset_at + warmup)
    resyncs = [key for key in bus.hosts[FUSION].audit if key[2] == "resync"]
    assert resyncs == [(reset_at, 2, "resync", "sensor_restarted")]


def test_a_replayed_old_input_does_not_make_a_fresh_fusion_start_in_the_past():
    """Replay windows start empty after a restart, so a network attacker can hand a fusion that has
    just lost its disk a genuine plant input of an old step (here step 2, below RESYNC_AFTER). Fusion
    comes back just after the plant published (at 5.302 s), so the replayed input is alone for almost a
    period: fusion starts from step 0 and fuses steps 0-2 with no data. It used to go on from there
    (fusing every missed step with no data); now, as soon as the live plant's next input shows it is
    RESYNC_AFTER steps or more behind with nothing fused from data, it joins at the plant's step."""
    faults = (Crash(FUSION, 5.0, 5.304, wipe=True),)
    model = small_model()
    world = World(model=model, root=ROOT, seed=4, steps=260, attack=AttackSpec("guess", (2,), 8.0, 0),
                  lockstep=False, defender=DefenderConfig(feedback=False), hosts=(("sensors_a", (0, 1)),
                  ("sensors_b", (2,))), checkpoint_sensors=False, checkpoint_fusion=False)
    bus = Bus(FaultyLinks(faults=faults, seed=4))
    build(bus, world, _reduced(model))
    install(bus, faults)
    inputs: list[tuple[float, Any]] = []
    deliver = bus._deliver

    def spy(dst, msg, delay):   # records what fusion is sent, as a sniffer would
        if dst.name == FUSION and msg.tag == "input":
            inputs.append((bus.now, msg))
        deliver(dst, msg, delay)

    bus._deliver = spy
    # Just after the restart (the live plant's next input is 49 ms away), the input of step 2.
    bus.at(5.304 + 1e-4, lambda: deliver(bus.hosts[FUSION], inputs[2][1], 0.0))
    bus.run(world.steps / world.rate + 5, stop=lambda: bus.hosts[FUSION].finished is not None
            and bus.hosts[PLANT].finished is not None)
    recs = _records(bus)
    ks = [r["k"] for r in recs]
    restart = next(i for i in range(1, len(ks)) if ks[i] != ks[i - 1] + 1)
    [(t_join, log)] = bus.hosts[FUSION].events("fusion.joined")
    joined = ks.index(log.fields["step"], restart)
    assert ks[restart:joined] == list(range(joined - restart)) and joined - restart <= 3, ks[restart:joined + 1]
    assert log.fields["step"] >= 100 and t_join < 5.304 + 1.0 / world.rate + 0.01
    assert ks[joined:] == list(range(ks[joined], world.steps))


FUSION_WIPE_SEEDS = int(os.environ.get("MTD_DST_FUSION_WIPE_SEEDS", "30"))


def test_seeds_where_fusion_loses_its_disk_keep_every_invariant():
    """The fault a hand-run found (fusion restarted without its checkpoint), over seeds: each default
    seed's faults plus a crash of fusion that loses its disk between 30 % and 50 % of the run, with
    fusion joining when 8 or more steps behind. The checker follows the join (a fresh reference
    defender with the ledger rebuilt the same way) and judges every other invariant as ever."""
    failed = []
    joined = 0
    for seed in range(FUSION_WIPE_SEEDS):
        world = dataclasses.replace(base_world(seed, steps=60), resync_after=8)
        rng = np.random.default_rng([seed, 11])
        horizon = world.steps / world.rate
        start = float(rng.uniform(0.3, 0.5) * horizon)
        faults = faults_of(seed, world) + (Crash(FUSION, start, start + float(rng.uniform(0.4, 0.8)), wipe=True),)
        bus, verdict = run_world(world, faults, seed)
        joined += len(bus.hosts[FUSION].events("fusion.joined"))
        if not verdict.ok:
            failed.append((seed, verdict.violations[:3]))
    assert not failed, failed
    assert joined >= FUSION_WIPE_SEEDS // 2, joined      # most seeds join (a wipe may come before step 8)
