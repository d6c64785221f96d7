"""Secrecy of the schedule on the wire, judged by adversaries who hold no key.

Real processes on 127.0.0.1: the lockstep deployment of ``tests/integration/test_services.py``, with
two keyless listeners on ``mtd/<deployment>/**``: the third-party ``zenoh`` client of the
``zenoh-cli`` package (what any subscriber sees, base64 payloads), and ``python -m
services.eavesdropper`` (every inference of ``mtd.eavesdrop``, scored against the plant's ground
truth). Then a second run in which a sensor host's key file leaked (sensor-b.key): the attacker decrypts the switching
commands it overhears and is the oracle, and the eavesdropper with the same file reads every mode,
which shows that its scoring can fail. Both runs are judged against ``mtd.sim.simulate`` with the same
seeds. ``python -m deploy.secrecy_report`` prints the table and leaves ``runs/security/secrecy.json``.
"""

from __future__ import annotations

import base64
import json
import struct
import subprocess
from pathlib import Path

import msgpack
import numpy as np
import pytest

from services.protocol import INSECURE_PLAINTEXT_ENV
from services.recording import read_jsonl
from tests.integration.conftest import PYTHON, REPO_ROOT, wait_for
from tests.integration.test_services import ATTACKED, SEED, Deployment, compare, reference

STEPS = 1200          # every step is scored (cross-validated over epochs): at least 1,000
STEPS_LEAKED = 300    # the oracle's error grows without bound: keep it short
STEPS_PLAIN = 300     # the benchmark-only plaintext mode: enough to see it leak
REPORT = REPO_ROOT / "runs" / "security" / "secrecy.json"
ZENOH_CLI = str(Path(PYTHON).parent / "zenoh")


def _run(reaper, world, endpoint: str, case: str, steps: int) -> dict:
    """One lockstep run with the keyless listeners; returns the case's row of the report."""
    run_dir = world["dir"] / case
    run_dir.mkdir()
    w = {**world, "dir": run_dir}
    dep = Deployment(reaper, w, endpoint, deployment=f"sec{case.replace('_', '')}")
    m, k = str(world["model"]), str(world["keys"])
    record, truth = run_dir / "fused.jsonl", run_dir / "truth.jsonl"
    summary_path = run_dir / "eavesdropper.json"
    leaked = ["--leaked-keys", str(world["keys"] / "sensor-b.key")] if case == "leaked_key" else []
    dep.start("router", "router")
    capture = run_dir / "zenoh-cli.txt"
    cli = None
    if case == "no_key":
        with open(capture, "wb") as out:
            cli = reaper.spawn([ZENOH_CLI, "--mode", "client", "--connect", endpoint,
                                "--cfg", "scouting/multicast/enabled:false", "subscribe", "-k",
                                f"mtd/{dep.deployment}/**", "--decoder", "base64", "--line", "{key} {value}"],
                               stdout=out)
    dep.start("eavesdropper", "eavesdropper", "--model", m, "--truth", str(truth), "--summary", str(summary_path),
              *leaked)
    dep.start("scheduler", "scheduler", "--model", m, "--keys", k, "--lead", "2")
    dep.start("fusion", "fusion", "--model", m, "--keys", k, "--mode", "lockstep", "--feedback",
              "--record", str(record), "--audit", str(run_dir / "audit.sqlite"))
    dep.start("sensors-a", "sensor", "--model", m, "--keys", k, "--host", "a", "--ids", "0-4")
    dep.start("sensors-b", "sensor", "--model", m, "--keys", k, "--host", "b", "--ids", "5-9", "--tampered", "5-9")
    policy = "oracle" if leaked else "guess"
    plaintext = case == "plaintext"
    dep.start("attacker", "attacker", "--model", m, "--keys", k, "--policy", policy, "--sensors", "5-9",
              "--kappa", "2", "--seed", str(SEED), *leaked)
    dep.start("plant", "plant", "--model", m, "--keys", k, "--seed", str(SEED), "--steps", str(steps),
              "--mode", "lockstep", "--record", str(truth))
    plant = dep.procs["plant"]
    wait_for(lambda: plant.poll() is not None, 150, interval=0.2, what=f"plant finishing {steps} steps ({case})")
    assert plant.returncode == 0, dep.log("plant")[-3000:]
    wait_for(lambda: len(read_jsonl(record)) >= steps, 10, what="fusion recording all steps")
    if cli is not None:
        cli.terminate()  # its output is flushed line by line: nothing is lost if it must be killed
        try:
            cli.wait(timeout=5)
        except subprocess.TimeoutExpired:
            cli.kill()
            cli.wait(timeout=5)
    codes = dep.stop_all()
    assert codes == {name: 0 for name in codes}, codes

    records = [r for r in read_jsonl(record) if "k" in r]
    _model, modes, rec = reference(world, steps, policy)
    assert plaintext or all(r["rejected"] == {} for r in records[-1:]), records[-1]["rejected"]
    compare(records, rec, modes, steps)  # the distributed run is exactly the simulated policy
    summary = json.loads(summary_path.read_text())
    first_q: dict[int, int] = {}
    for r in records:
        for s in r["quarantined"]:
            first_q.setdefault(s, r["k"])
    row = {
        "case": case,
        "steps": steps,
        "messages_overheard": summary["messages"],
        "sealed": summary["sealed"],
        "plaintext": summary["plaintext"],
        "body_sizes": {kind: v["body_sizes"] for kind, v in summary["bytes_by_kind"].items()},
        "inference": summary["inference"],
        "quarantined": sorted(first_q),
        "honest_quarantined": sorted(set(first_q) - set(ATTACKED)),
        "first_quarantine_step": {str(s): k for s, k in sorted(first_q.items())},
    }
    if cli is not None:
        row["zenoh_cli"] = _judge_capture(capture, records, read_jsonl(truth))
    return row


def _float_patterns(values: np.ndarray) -> set[bytes]:
    """The float64 encodings a plaintext number would have on the wire: msgpack's (big-endian) and an
    array's raw data (little-endian). Only values far from 0 and 1, which padding or flags never hit."""
    flat = np.asarray(values, dtype=float).ravel()
    flat = flat[np.isfinite(flat) & (np.abs(flat) > 1e-3) & (np.abs(np.abs(flat) - 1) > 1e-3)]
    return {struct.pack(">d", v) for v in flat} | {struct.pack("<d", v) for v in flat}


def _occurring(blob: bytes, patterns: set[bytes]) -> list[bytes]:
    """The 8-byte patterns that occur anywhere in ``blob`` (what ``p in blob`` says for each, without a
    scan of the capture per pattern: 31 s for 1,200 patterns on a 34 MB capture). At each of the eight
    byte offsets the blob is read as little-endian 64-bit words, which are looked up among the sorted
    patterns."""
    keys = np.sort(np.frombuffer(b"".join(sorted(patterns)), dtype="<u8"))
    hits: set[int] = set()
    for off in range(8):
        count = (len(blob) - off) // 8
        if count <= 0 or not keys.size:
            continue
        words = np.frombuffer(blob, dtype="<u8", count=count, offset=off)
        idx = np.minimum(np.searchsorted(keys, words), keys.size - 1)
        hits.update(words[keys[idx] == words].tolist())
    return sorted(p for p in patterns if int.from_bytes(p, "little") in hits)


def test_the_capture_search_finds_what_a_substring_search_finds():
    """_occurring against ``p in blob``, on random bytes with planted patterns at every offset."""
    rng = np.random.default_rng(3)
    blob = bytearray(rng.integers(0, 256, 20_011, dtype=np.uint8).tobytes())
    planted = [struct.pack("<d", v) for v in rng.standard_normal(9)]
    for i, pat in enumerate(planted):
        at = 1000 * i + i % 8
        blob[at:at + 8] = pat
    blob[-8:] = planted[0][::-1]                 # at the very end, and a pattern of its own
    patterns = set(planted) | {planted[0][::-1]} | {struct.pack(">d", v) for v in rng.standard_normal(50)}
    blob = bytes(blob)
    assert _occurring(blob, patterns) == sorted(p for p in patterns if p in blob)
    assert len(_occurring(blob, patterns)) >= 10


def _judge_capture(path, records: list[dict], truth: list[dict]) -> dict:
    """What the third-party client saw: every body sealed, and no number of the run in any payload."""
    lines = [line.split(b" ", 1) for line in path.read_bytes().splitlines() if b" " in line]
    payloads = [base64.b64decode(v) for _, v in lines]
    sealed = sum(1 for p in payloads if set(msgpack.unpackb(p, raw=False)["b"]) == {"c"})
    numbers = np.concatenate([np.ravel([r["x_fused"] for r in records]), np.ravel([r["u"] for r in records
                              if r.get("u") is not None]) if any(r.get("u") is not None for r in records)
                              else np.zeros(0), np.ravel([r["x"] for r in truth if "x" in r])])
    # 600 numbers spread over the run (each pattern is one scan of the capture, a few ms).
    numbers = numbers[np.linspace(0, len(numbers) - 1, min(600, len(numbers))).astype(int)]
    patterns = _float_patterns(numbers)
    blob = b"\n".join(payloads)
    found = [p.hex() for p in _occurring(blob, patterns)]
    return {"messages": len(payloads), "sealed": sealed, "numbers_checked": len(patterns) // 2,
            "plaintext_numbers_found": found[:10]}


def _table(rows: list[dict]) -> str:
    head = ["case", "steps", "messages", "sealed", "inference", "steps scored", "accuracy", "chance", "3-sigma bound",
            "quarantined (first step)"]
    lines = [" | ".join(head), " | ".join("-" * len(h) for h in head)]
    for r in rows:
        q = ", ".join(f"{s}@{k}" for s, k in r["first_quarantine_step"].items()) or "none"
        for name, s in r["inference"].items():
            acc = "-" if not s["steps"] else f"{s['accuracy']:.3f}"
            bound = "-" if not s["steps"] else f"{s['bound']:.3f}"
            lines.append(" | ".join([r["case"], str(r["steps"]), str(r["messages_overheard"]), str(r["sealed"]), name,
                                     str(s["steps"]), acc, f"{s['chance']:.3f}", bound, q]))
    return "\n".join(lines)


@pytest.mark.time_limit(330)
def test_a_keyless_listener_learns_nothing_and_a_leaked_key_is_the_oracle(reaper, world, free_ports, monkeypatch):
    """Without a key: every body a third-party client sees is sealed and holds no number of the run, and
    no inference of the eavesdropper beats chance over 1,000 scored steps, while the guessing attacker
    is identified. With a leaked sensor key file: the attacker is the oracle and the eavesdropper reads
    every mode. With the benchmark-only plaintext mode: the eavesdropper reads the mode off the
    estimates and inputs. (Both scores far above chance: the measurement can fail.)"""
    ports = free_ports(3)
    rows = [_run(reaper, world, f"tcp/127.0.0.1:{ports[0]}", "no_key", STEPS),
            _run(reaper, world, f"tcp/127.0.0.1:{ports[1]}", "leaked_key", STEPS_LEAKED)]
    with monkeypatch.context() as patch:  # every service of this run sends its bodies in the clear
        patch.setenv(INSECURE_PLAINTEXT_ENV, "1")
        rows.append(_run(reaper, world, f"tcp/127.0.0.1:{ports[2]}", "plaintext", STEPS_PLAIN))
    REPORT.parent.mkdir(parents=True, exist_ok=True)
    REPORT.write_text(json.dumps({"seed": SEED, "attacked": list(ATTACKED), "runs": rows}, indent=2))
    print("\n" + _table(rows) + f"\n(written to {REPORT})")
    no_key, leaked, plain = rows
    cli = no_key["zenoh_cli"]
    assert cli["messages"] > 10 * STEPS and cli["sealed"] == cli["messages"], cli
    assert cli["plaintext_numbers_found"] == [] and cli["numbers_checked"] > 500, cli
    assert no_key["plaintext"] == 0 and no_key["sealed"] == no_key["messages_overheard"]
    assert no_key["inference"]["plaintext"]["steps"] == 0
    traffic, per_epoch = no_key["inference"]["traffic"], no_key["inference"]["traffic_epoch"]
    # The traffic verdict is the epoch-shuffle permutation test (the per-step 3-sigma bound assumes
    # independent steps; the steps of an epoch are not, and it failed CI once at 17.8 % against 17.3 %).
    # With 999 shuffles the smallest p is 0.001 < alpha: a leak fails this.
    assert traffic["steps"] >= 1000 and per_epoch["steps"] >= 30, (traffic, per_epoch)
    for r in (traffic, per_epoch):
        assert r["permutations"] >= 999 and 1 / (r["permutations"] + 1) < r["alpha"], r
        assert r["at_chance"] and r["p_value"] > r["alpha"], r
    for kind in ("reading", "tampered", "input", "estimate", "control", "switch"):  # fixed-shape bodies
        for key, sizes in no_key["body_sizes"][kind].items():
            assert len(sizes) == 1, (kind, key, sizes)
    assert no_key["quarantined"] == list(ATTACKED) and no_key["honest_quarantined"] == []
    assert leaked["inference"]["leaked_key"]["accuracy"] == 1.0 and not leaked["inference"]["leaked_key"]["at_chance"]
    assert leaked["quarantined"] == []  # the oracle: not identified by the per-sensor detectors
    assert plain["sealed"] == 0 and plain["inference"]["plaintext"]["accuracy"] > 0.95, plain["inference"]
