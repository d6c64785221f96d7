"""Host crashes in the simulator: unsynced writes lost, restart from the virtual disk, tampering refused."""

from __future__ import annotations

import os

import pytest

import mtd.storage
from mtd.dst.deployment import FUSION, SCHEDULER
from mtd.dst.disk import HostCrash, draw_host_crash, run_durable
from mtd.dst.run import base_world, faults_of

SEEDS = int(os.environ.get("MTD_DST_DURABLE_SEEDS", "20"))


def _faults(seed: int, world):  # type: ignore[no-untyped-def]
    return faults_of(seed, world) + (draw_host_crash(seed, world),)


def test_seeds_with_a_host_crash_keep_every_invariant():
    """The default fault mix plus one host crash per seed: all invariants of check and check_durability."""
    failed = []
    for seed in range(SEEDS):
        world = base_world(seed)
        _, verdict, _ = run_durable(world, _faults(seed, world), seed)
        if not verdict.ok:
            failed.append((seed, verdict.violations[:2]))
    assert failed == []


def test_a_disk_that_ignores_fsync_is_caught():
    """The mutant that never syncs (what checkpoints did before): the checker finds lost state."""
    caught = []
    for seed in range(6):
        world = base_world(seed)
        _, verdict, _ = run_durable(world, _faults(seed, world), seed, honour_fsync=False)
        caught.append(any(v.startswith(("acknowledged_", "audit_once")) for v in verdict.violations))
    assert sum(caught) >= 4, caught


def test_a_replace_without_the_directory_sync_is_caught(monkeypatch):
    """durable_replace minus its fsync_dir: a host crash undoes the renames, the checker sees it."""
    def no_dir_sync(disk, name, data):  # type: ignore[no-untyped-def]
        disk.write(name + ".tmp", data)
        disk.fsync(name + ".tmp")
        disk.rename(name + ".tmp", name)

    monkeypatch.setattr(mtd.storage, "durable_replace", no_dir_sync)
    world = base_world(1)
    crash = HostCrash((FUSION, SCHEDULER), 0.4, 0.6)
    _, verdict, _ = run_durable(world, (crash,), 1)
    assert any(v.startswith("acknowledged_state: fusion") for v in verdict.violations), verdict.violations


def test_a_host_crash_between_the_checkpoint_and_the_audit_rows_loses_nothing_acknowledged():
    """Torn host crashes of fusion under attack: quarantine rows survive or are audited again."""
    for seed in (3, 7, 11):
        world = base_world(seed)
        assert world.attack is not None
        for torn in (1, 2, 3):
            crash = HostCrash((FUSION, SCHEDULER), 0.2 + 0.05 * torn, 0.5, torn=torn)
            _, verdict, storages = run_durable(world, (crash,), seed)
            assert verdict.ok, (seed, torn, verdict.violations)
            assert storages[FUSION].resumes[-1]


def test_a_sensor_checkpoint_changed_at_rest_is_refused_and_the_host_starts_fresh():
    world = base_world(0)
    crash = HostCrash(("sensors_a",), 0.3, 0.5, tamper="checkpoint")
    bus, verdict, storages = run_durable(world, (crash,), 0)
    refused = bus.hosts["sensors_a"].events("checkpoint.refused")
    assert len(refused) == 1 and "MAC does not verify" in refused[0][1].fields["why"]
    assert storages["sensors_a"].resumes == [False]
    assert not any(v.startswith(("tamper_refused", "no_raise")) for v in verdict.violations), verdict.violations


def test_an_audit_row_changed_at_rest_is_reported_and_not_kept():
    world = base_world(3)                           # attacked: fusion audits quarantines and alarms
    crash = HostCrash((FUSION, SCHEDULER), 0.6, 0.8, tamper="audit")
    bus, verdict, storages = run_durable(world, (crash,), 3)
    [(_, refused)] = bus.hosts[FUSION].events("audit.refused")
    scan = storages[FUSION].scan()
    assert refused.fields["rows"] == [p.index for p in scan.problems if p.kind != "torn"]
    assert len(scan.rows) == len(scan.macs) - len(refused.fields["rows"])
    assert not any(v.startswith(("tamper_refused", "no_raise", "acknowledged_state")) for v in verdict.violations)


@pytest.mark.parametrize("seed", [5, 21])
def test_a_host_crash_run_reproduces_bit_for_bit(seed):
    world = base_world(seed)
    runs = [run_durable(world, _faults(seed, world), seed) for _ in range(2)]
    disks = [{n: {f: i.data for f, i in s.disk.names.items()} for n, s in st.items()} for _, _, st in runs]
    assert disks[0] == disks[1]
    assert [r["k"] for r in runs[0][0].hosts[FUSION].records] == [r["k"] for r in runs[1][0].hosts[FUSION].records]


def test_a_fusion_checkpoint_changed_at_rest_is_refused_and_fusion_starts_fresh_without_raising():
    """Refused in one event, nothing restored (a fresh fusion then fuses again from step 0, as any
    fusion restarted without its checkpoint: docs/faults.md "Durability")."""
    world = base_world(3)
    crash = HostCrash((FUSION, SCHEDULER), 0.6, 0.8, tamper="checkpoint")
    bus, verdict, storages = run_durable(world, (crash,), 3)
    assert [log.event for _, log in bus.hosts[FUSION].logs if log.event.startswith("checkpoint.")] == \
        ["checkpoint.refused"]
    assert storages[FUSION].resumes == [False] and not bus.hosts[FUSION].events("fusion.resumed")
    assert not any(v.startswith(("no_raise", "tamper_refused")) for v in verdict.violations)
