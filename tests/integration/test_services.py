"""Integration tests of the services: real processes and a real Zenoh router on 127.0.0.1.

Each test spawns a model and keys into ``tmp_path`` with the ``mtd`` CLI, starts router, scheduler,
fusion, sensors (10 sensors in 2 processes), attacker and plant with ``start_new_session=True``, and
judges the run afterwards from the fusion's JSONL recording against ``mtd.sim.simulate``.
"""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from mtd import wire
from mtd.seal import SealKey, seal, seal_switch, verify_header
from mtd.defender import DefenderConfig
from mtd.keys import load_node_keys, load_root, schedule_secret
from mtd.model import load_model
from mtd.schedule import Schedule
from mtd.sim import AttackSpec, simulate
from services.common import READY_MARKER, zenoh_config
from services.protocol import Topics
from services.recording import read_jsonl
from tests.integration.conftest import PYTHON, REPO_ROOT, signal_state, wait_for


def stream_key(keys_dir: Path, node: str, stream: str, use: str = "read") -> SealKey:
    """The :class:`SealKey` that ``node``'s key file grants for ``stream``."""
    grant = load_node_keys(keys_dir / f"{node}.key").grant(stream, use)
    return SealKey(grant.mac, None if use == "verify" else grant.aead)


def switch_epoch(payload: bytes, keys_dir: Path) -> int:
    """Epoch of a switching command, its header verified with a reader's switch key."""
    return verify_header(payload, {"scheduler": stream_key(keys_dir, "fusion", "switch")}).epoch


def random_key() -> SealKey:
    return SealKey(os.urandom(32), os.urandom(32))

SEED = 3
ATTACKED = (5, 6, 7, 8, 9)


def _mtd(*args: str) -> None:
    subprocess.run([PYTHON, "-m", "cli", *args], check=True, cwd=REPO_ROOT, capture_output=True, timeout=60)


@pytest.fixture
def world(tmp_path: Path) -> dict:
    """Model (paper generator, seed 0) and keys for 10 sensors in tmp_path."""
    model_path = tmp_path / "model.npz"
    _mtd("model", "generate", "--paper", "--seed", "0", "--out", str(model_path))
    keys = tmp_path / "keys"
    _mtd("keys", "init", str(keys), "--host", "a=0-4", "--host", "b=5-9", "--attacker", "5-9")
    return {"model": model_path, "keys": keys, "dir": tmp_path}


class Deployment:
    """Starts services in dependency order, waits for READY_MARKER, stops them with SIGINT."""

    def __init__(self, reaper, world: dict, endpoint: str, deployment: str = "t") -> None:
        self.reaper, self.world, self.endpoint, self.deployment = reaper, world, endpoint, deployment
        self.procs: dict[str, subprocess.Popen] = {}
        self.logs: dict[str, Path] = {}

    def start(self, name: str, module: str, *args: str, ready: bool = True) -> subprocess.Popen:
        log = self.world["dir"] / f"{name}.log"
        out = self.world["dir"] / f"{name}.out"
        common = ["--deployment", self.deployment]
        common += ["--listen", self.endpoint] if module == "router" else ["--connect", self.endpoint]
        env = {**os.environ, "PYTHONPATH": str(REPO_ROOT)}
        with open(out, "wb") as fo, open(log, "wb") as fe:
            proc = self.reaper.spawn([PYTHON, "-m", f"services.{module}", *args, *common], stdout=fo, stderr=fe,
                                     cwd=REPO_ROOT, env=env)
        self.procs[name], self.logs[name] = proc, log
        if ready:
            wait_for(lambda: READY_MARKER in out.read_text() or proc.poll() is not None, 30, what=f"{name} ready")
            assert proc.poll() is None, f"{name} exited early:\n{log.read_text()[-3000:]}"
        return proc

    def stop(self, name: str, timeout: float = 10.0) -> int:
        proc = self.procs[name]
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGINT)
            try:
                proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                kernel = signal_state(proc.pid)  # before SIGUSR1 changes the pending masks
                os.killpg(proc.pid, signal.SIGUSR1)  # services dump every thread's stack to their log
                time.sleep(0.5)
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(timeout=5)
                pytest.fail(f"{name} did not exit on SIGINT within {timeout} s; its signals and threads:\n"
                            f"{kernel}\nits log ends:\n{self.logs[name].read_text()[-6000:]}")
        return proc.returncode

    def stop_all(self) -> dict[str, int]:
        return {name: self.stop(name) for name in reversed(list(self.procs))}

    def log(self, name: str) -> str:
        return self.logs[name].read_text()


def start_lockstep(dep: Deployment, steps: int, *, attacker: bool = True, policy: str = "guess",
                   fusion_args: tuple[str, ...] = ()) -> Path:
    w = dep.world
    m, k = str(w["model"]), str(w["keys"])
    record = w["dir"] / "fused.jsonl"
    dep.start("router", "router")
    dep.start("scheduler", "scheduler", "--model", m, "--keys", k, "--lead", "2")
    # A standby with the same key publishes byte-identical commands: receivers drop them as duplicates.
    dep.start("scheduler-b", "scheduler", "--model", m, "--keys", k, "--lead", "2", "--id", "scheduler-b")
    dep.start("fusion", "fusion", "--model", m, "--keys", k, "--mode", "lockstep", "--feedback",
              "--record", str(record), "--audit", str(w["dir"] / "audit.sqlite"), *fusion_args)
    tampered = ",".join(map(str, ATTACKED)) if attacker else ""
    dep.start("sensors-a", "sensor", "--model", m, "--keys", k, "--host", "a", "--ids", "0,1,2,3,4")
    dep.start("sensors-b", "sensor", "--model", m, "--keys", k, "--host", "b", "--ids", "5,6,7,8,9", "--tampered", tampered)
    if attacker:
        leaked = ["--leaked-keys", str(w["keys"] / "scheduler.key")] if policy == "oracle" else []
        dep.start("attacker", "attacker", "--model", m, "--keys", k, "--policy", policy, "--sensors", "5,6,7,8,9",
                  "--kappa", "2", "--start", "0", "--seed", str(SEED), *leaked)
    dep.start("plant", "plant", "--model", m, "--keys", k, "--seed", str(SEED), "--steps", str(steps),
              "--mode", "lockstep", "--record", str(w["dir"] / "truth.jsonl"))
    return record


def reference(world: dict, steps: int, policy: str = "guess", config: DefenderConfig | None = None):
    model = load_model(world["model"])
    secret = schedule_secret(load_root(world["keys"] / "root.key"))
    modes = Schedule(secret, model.n_modes, model.epoch_length, model.n).modes(steps)
    rec = simulate(model, modes, seed=SEED, attack=AttackSpec(policy, ATTACKED, 2.0, 0),
                   config=config or DefenderConfig(feedback=True), feedback=True)
    return model, modes, rec


def compare(records: list[dict], rec, modes: np.ndarray, steps: int) -> None:
    assert [r["k"] for r in records] == list(range(steps))
    assert [r["mode"] for r in records] == [int(x) for x in modes]
    x_fused = np.array([r["x_fused"] for r in records])
    x_kf = np.array([r["x_kf"] for r in records])
    np.testing.assert_allclose(x_fused, rec.x_fused, rtol=0, atol=1e-9)
    np.testing.assert_allclose(x_kf, rec.x_kf, rtol=0, atol=1e-9)
    quarantined = np.zeros((steps, rec.quarantined.shape[1]), bool)
    for r in records:
        quarantined[r["k"], r["quarantined"]] = True
    np.testing.assert_array_equal(quarantined, rec.quarantined)
    events = [tuple(e) for r in records for e in r["events"]]
    assert events == [(e.step, e.sensor, e.action, e.reason) for e in rec.events]


@pytest.mark.time_limit(150)
@pytest.mark.parametrize("policy", ["guess", "oracle", "adaptive"])
def test_lockstep_run_equals_in_process_simulation(reaper, world, router_endpoint, policy):
    """A lockstep distributed run under attack gives the simulation's estimates and quarantine decisions
    (the adaptive attacker too: it learns from the true readings it opens with its transducer keys)."""
    steps = 300
    dep = Deployment(reaper, world, router_endpoint)
    record = start_lockstep(dep, steps, policy=policy)
    plant = dep.procs["plant"]
    wait_for(lambda: plant.poll() is not None, 110, interval=0.2, what="plant finishing 300 steps")
    assert plant.returncode == 0, dep.log("plant")[-3000:]
    wait_for(lambda: len(read_jsonl(record)) >= steps, 10, what="fusion recording all steps")
    codes = dep.stop_all()
    assert all(code == 0 for code in codes.values()), codes
    lines = read_jsonl(record)
    records = [r for r in lines if "k" in r]
    assert lines[-1].get("final") and lines[-1]["rejected"] == {}
    _, modes, rec = reference(world, steps, policy)
    compare(records, rec, modes, steps)
    if policy == "guess":
        # The guessing attacker is identified, and no honest sensor is flagged.
        assert set(ATTACKED) <= set(records[-1]["quarantined"])
        assert rec.honest_quarantined() == []
    assert records[-1]["rejected"] == {}


@pytest.mark.time_limit(150)
def test_forged_and_replayed_switch_commands_are_rejected(reaper, world, router_endpoint):
    """A forged (wrong key) and a replayed old switching command are rejected, counted, and harmless."""
    import zenoh

    steps = 150
    model = load_model(world["model"])
    N = model.epoch_length
    dep = Deployment(reaper, world, router_endpoint)
    topics = Topics(dep.deployment)
    captured: list[bytes] = []
    conf = zenoh_config(connect=[router_endpoint])
    dep.start("router", "router")
    with zenoh.open(conf) as session:
        sub = session.declare_subscriber(topics.switch, lambda s: captured.append(s.payload.to_bytes()))
        record = world["dir"] / "fused.jsonl"
        m, k = str(world["model"]), str(world["keys"])
        dep.start("scheduler", "scheduler", "--model", m, "--keys", k, "--lead", "2")
        dep.start("fusion", "fusion", "--model", m, "--keys", k, "--mode", "lockstep", "--record", str(record))
        dep.start("sensors-a", "sensor", "--model", m, "--keys", k, "--host", "a", "--ids", "0-4")
        dep.start("sensors-b", "sensor", "--model", m, "--keys", k, "--host", "b", "--ids", "5-9", "--tampered", "5-9")
        dep.start("attacker", "attacker", "--model", m, "--keys", k, "--policy", "guess", "--sensors", "5-9", "--seed", str(SEED))
        wait_for(lambda: any(switch_epoch(c, world["keys"]) == 0 for c in list(captured)), 10,
                 what="epoch 0 command captured")
        epoch0 = next(c for c in list(captured) if switch_epoch(c, world["keys"]) == 0)
        dep.start("plant", "plant", "--model", m, "--keys", k, "--seed", str(SEED), "--steps", str(steps),
                  "--mode", "lockstep")
        # Wait until the run is in epoch 3, then inject: the replayed epoch-0 command and a command for
        # the next epoch sealed with a key that is not the scheduler's.
        wait_for(lambda: record.exists() and len(read_jsonl(record)) > 3 * N + 2, 60, what="epoch 3")
        pub = session.declare_publisher(topics.switch)
        pub.put(epoch0)
        forged = seal_switch(epoch=4, mode=0, start_step=4 * N, epoch_length=N, key=random_key())
        pub.put(forged)
        wait_for(lambda: dep.procs["plant"].poll() is not None, 90, interval=0.2, what="plant finishing")
        pub.undeclare()
        sub.undeclare()
    assert dep.procs["plant"].returncode == 0
    wait_for(lambda: len(read_jsonl(record)) >= steps, 10, what="fusion recording all steps")
    codes = dep.stop_all()
    assert all(code == 0 for code in codes.values()), codes
    lines = read_jsonl(record)
    records = [r for r in lines if "k" in r]
    assert lines[-1].get("final"), lines[-1]
    rejected = lines[-1]["rejected"]
    assert rejected.get("tag", 0) >= 1, rejected
    assert rejected.get("epoch_old", 0) >= 1, rejected
    for name in ("fusion", "sensors-a", "sensors-b"):
        text = dep.log(name)
        assert "reason=tag" in text and "reason=epoch_old" in text, (name, text[-2000:])
    _, modes, rec = reference(world, steps)
    compare(records, rec, modes, steps)


@pytest.mark.time_limit(120)
def test_realtime_run_identifies_the_attacker(reaper, world, router_endpoint):
    """At a fixed rate with a deadline, the run completes, identifies the attacked sensors and flags no honest one."""
    steps = 150
    dep = Deployment(reaper, world, router_endpoint)
    m, k = str(world["model"]), str(world["keys"])
    record = world["dir"] / "fused.jsonl"
    dep.start("router", "router")
    dep.start("scheduler", "scheduler", "--model", m, "--keys", k)
    dep.start("fusion", "fusion", "--model", m, "--keys", k, "--mode", "realtime", "--deadline-ms", "40",
              "--record", str(record), "--audit", str(world["dir"] / "audit.sqlite"))
    dep.start("sensors-a", "sensor", "--model", m, "--keys", k, "--host", "a", "--ids", "0-4")
    dep.start("sensors-b", "sensor", "--model", m, "--keys", k, "--host", "b", "--ids", "5-9", "--tampered", "5-9")
    dep.start("attacker", "attacker", "--model", m, "--keys", k, "--policy", "guess", "--sensors", "5-9", "--seed", str(SEED))
    dep.start("plant", "plant", "--model", m, "--keys", k, "--seed", str(SEED), "--steps", str(steps),
              "--mode", "realtime", "--rate", "40")
    plant = dep.procs["plant"]
    wait_for(lambda: plant.poll() is not None, 60, interval=0.2, what="plant finishing")
    assert plant.returncode == 0
    wait_for(lambda: len(read_jsonl(record)) >= steps, 10, what="fusion recording all steps")
    codes = dep.stop_all()
    assert all(code == 0 for code in codes.values()), codes
    records = [r for r in read_jsonl(record) if "k" in r]
    assert [r["k"] for r in records[:steps]] == list(range(steps))
    final_q = set(records[steps - 1]["quarantined"])
    assert set(ATTACKED) <= final_q
    assert not final_q - set(ATTACKED)
    import sqlite3

    with sqlite3.connect(world["dir"] / "audit.sqlite") as db:
        rows = db.execute("SELECT sensor FROM audit WHERE action = 'quarantine'").fetchall()
    assert {r[0] for r in rows} == set(ATTACKED)


@pytest.mark.time_limit(120)
def test_operator_readmission_is_authenticated_and_audited(reaper, world, router_endpoint):
    """A readmit signed by the operator readmits and is audited; unsigned or unknown admin commands are counted."""
    import sqlite3

    import zenoh

    steps = 60
    dep = Deployment(reaper, world, router_endpoint)
    start_lockstep(dep, steps)
    wait_for(lambda: dep.procs["plant"].poll() is not None, 60, interval=0.2, what="plant finishing")
    operator = stream_key(world["keys"], "operator", "admin", "write")
    topics = Topics(dep.deployment)
    with zenoh.open(zenoh_config(connect=[router_endpoint])) as session:
        good = seal(wire.Envelope("admin", "operator", time.time_ns(), steps, 0, {"sensor": 5}), operator)
        forged = seal(wire.Envelope("admin", "operator", time.time_ns(), steps, 0, {"sensor": 6}), random_key())
        other = seal(wire.Envelope("admin", "operator", time.time_ns(), steps, 0, {}), operator)
        # A put from a fresh session is dropped until the router has told it about fusion's
        # subscription: wait until each publisher has a match, then publish.
        pub_readmit = session.declare_publisher(topics.readmit)
        pub_other = session.declare_publisher(f"{topics.prefix}/admin/shutdown")
        wait_for(lambda: pub_readmit.matching_status.matching and pub_other.matching_status.matching, 10,
                 what="fusion's admin subscription reaching the test session")
        pub_readmit.put(forged)
        pub_readmit.put(good)
        pub_other.put(other)
        db_path = world["dir"] / "audit.sqlite"

        def readmitted() -> list:
            with sqlite3.connect(db_path) as db:
                return db.execute("SELECT sensor, reason FROM audit WHERE action = 'readmit'").fetchall()

        rows = wait_for(readmitted, 10, what="readmission in the audit log")
    assert rows == [(5, "operator")]
    dep.stop_all()
    final = read_jsonl(world["dir"] / "fused.jsonl")[-1]
    assert final["final"] and final["rejected"] == {"admin_key": 1, "tag": 1}, final


@pytest.mark.time_limit(60)
def test_only_the_plant_moves_the_schedulers_clock(reaper, world, router_endpoint):
    """Forged plant/input headers and forged or unauthenticated queries neither move the scheduler's clock
    nor get an answer; fusion's sealed query is answered within the window and moves nothing; the
    plant's verified input and its sealed query move it."""
    import zenoh

    model = load_model(world["model"])
    N = model.epoch_length
    keys_dir = world["keys"]
    input_key = stream_key(keys_dir, "plant", "input", "write")
    plant_query, fusion_query = (stream_key(keys_dir, n, f"query/{n}", "write") for n in ("plant", "fusion"))
    dep = Deployment(reaper, world, router_endpoint)
    topics = Topics(dep.deployment)
    dep.start("router", "router")
    announced: list[int] = []
    with zenoh.open(zenoh_config(connect=[router_endpoint])) as session:
        sub = session.declare_subscriber(topics.switch, lambda s: announced.append(switch_epoch(s.payload.to_bytes(),
                                                                                                 keys_dir)))
        dep.start("scheduler", "scheduler", "--model", str(world["model"]), "--keys", str(keys_dir),
                  "--lead", "2", "--republish-s", "0.2")

        def ask(e: int, payload: bytes | None = None) -> list[int]:
            return [switch_epoch(r.ok.payload.to_bytes(), keys_dir)
                    for r in session.get(topics.epoch(e), timeout=1.0, payload=payload) if r.ok is not None]

        def query(node: str, e: int, key: SealKey, reached: bool = True) -> bytes:
            return seal(wire.Envelope("query", node, time.time_ns(), e * N, e, {"reached": reached}), key)

        def plant_input(step: int, key: SealKey) -> bytes:
            body = {"has_u": False, "u": np.zeros(model.p)}
            return seal(wire.Envelope("input", "plant", time.time_ns(), step, step // N, body), key)

        wait_for(lambda: 2 in announced, 10, what="epochs 0..2 announced")
        pub = session.declare_publisher(topics.input)
        pub.put(plant_input(50 * N, random_key()))             # forged: not the input stream's key
        assert ask(1) == []                                     # no envelope: refused
        assert ask(40, query("plant", 40, random_key())) == []  # forged envelope: refused
        assert ask(1, query("fusion", 1, fusion_query)) == [1]  # fusion's sealed query: answered
        assert ask(40, query("fusion", 40, fusion_query)) == []  # ... within the window only
        time.sleep(0.5)
        assert max(announced) == 2, announced
        # The plant asking ahead (prime) is answered within the window and moves nothing.
        assert ask(2, query("plant", 2, plant_query, reached=False)) == [2]
        time.sleep(0.5)
        assert max(announced) == 2, announced
        # The plant's own sealed query for epoch 30, which it has reached, moves the clock to 30.
        assert ask(30, query("plant", 30, plant_query)) == [30]
        wait_for(lambda: 32 in announced, 5, what="epochs up to 30 + lead announced")
        # A verified input moves it too.
        pub.put(plant_input(60 * N, input_key))
        wait_for(lambda: 62 in announced, 5, what="epochs up to 60 + lead announced")
        assert max(announced) == 62 and ask(50, query("fusion", 50, fusion_query)) == [50]
        pub.undeclare()
        sub.undeclare()
    assert dep.stop_all() == {"scheduler": 0, "router": 0}
    log = dep.log("scheduler")
    assert "reason=tag" in log and "reason=unauthenticated" in log, log[-2000:]


@pytest.mark.time_limit(30)
def test_sigusr1_dumps_stacks_and_the_service_goes_on(reaper, world, router_endpoint):
    """The harnesses send SIGUSR1 before SIGKILL to a service that did not stop: it must leave every
    thread's stack in its log and keep running."""
    dep = Deployment(reaper, world, router_endpoint)
    proc = dep.start("router", "router")
    os.kill(proc.pid, signal.SIGUSR1)
    wait_for(lambda: "most recent call first" in dep.log("router"), 5, what="stack dump in the log")
    assert proc.poll() is None
    assert dep.stop_all() == {"router": 0}


@pytest.mark.time_limit(120)
def test_a_sensor_restarted_without_checkpoint_resyncs_and_is_fused_again(reaper, world, router_endpoint):
    """A sensor process killed mid-run and started again without a checkpoint starts from the prior at the
    step it joins (it used to predict through every step it missed until its numbers overflowed and it
    crash-looped); fusion resets those sensors' ledger blocks, holds them out for --resync-warmup steps
    (they used to be held out for good) and fuses them again."""
    dep = Deployment(reaper, world, router_endpoint)
    m, k = str(world["model"]), str(world["keys"])
    record = world["dir"] / "fused.jsonl"
    dep.start("router", "router")
    dep.start("scheduler", "scheduler", "--model", m, "--keys", k)
    dep.start("fusion", "fusion", "--model", m, "--keys", k, "--mode", "realtime", "--deadline-ms", "40",
              "--record", str(record), "--resync-warmup", "40")
    dep.start("sensors-a", "sensor", "--model", m, "--keys", k, "--host", "a", "--ids", "0-4", "--realtime")
    dep.start("sensors-b", "sensor", "--model", m, "--keys", k, "--host", "b", "--ids", "5-9", "--realtime")
    dep.start("plant", "plant", "--model", m, "--keys", k, "--seed", str(SEED), "--steps", "400",
              "--mode", "realtime", "--rate", "40")

    def steps() -> int:
        return len([r for r in read_jsonl(record) if "k" in r]) if record.exists() else 0

    wait_for(lambda: steps() > 80, 40, interval=0.2, what="80 steps")
    os.killpg(dep.procs["sensors-a"].pid, signal.SIGKILL)
    dep.procs["sensors-a"].wait(timeout=10)
    del dep.procs["sensors-a"]
    dep.start("sensors-a2", "sensor", "--model", m, "--keys", k, "--host", "a", "--ids", "0-4", "--realtime")
    joined = steps()
    wait_for(lambda: steps() > joined + 90, 40, interval=0.2, what="90 more steps after the restart")
    assert dep.procs["sensors-a2"].poll() is None and dep.procs["fusion"].poll() is None
    assert "msg=sensor.resync" in dep.log("sensors-a2") and "service crashed" not in dep.log("sensors-a2")
    codes = dep.stop_all()
    assert all(code == 0 for code in codes.values()), codes
    records = [r for r in read_jsonl(record) if "k" in r]
    [reset_at] = [r["k"] for r in records if r["resets"]]
    assert [r["resets"] for r in records if r["resets"]] == [[0, 1, 2, 3, 4]]
    held = [r for r in records if r["unsynced"]]
    assert [r["k"] for r in held] == list(range(reset_at, reset_at + 40))
    assert all(r["unsynced"] == [0, 1, 2, 3, 4] and set(r["used"]) <= {5, 6, 7, 8, 9} for r in held)
    after = [r for r in records if r["k"] >= reset_at + 40]
    assert after and all(r["unsynced"] == [] for r in after)
    # fused again: every complete step uses every sensor that updated (a reading skipped on the loaded
    # machine leaves its sensor out of that one step, as anywhere in a realtime run)
    again = [r for r in after if not r["deadline_miss"]]
    assert len(again) >= 20 and all(set(r["used"]) == set(range(10)) - set(r["skipped"]) for r in again), [
        (r["k"], r["used"], r["skipped"]) for r in again if set(r["used"]) != set(range(10)) - set(r["skipped"])][:5]
