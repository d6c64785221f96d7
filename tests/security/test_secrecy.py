"""Secrecy of the schedule: an eavesdropper without a key is identified like a guesser; with a leaked key
it becomes the oracle. Both runs in one report, ``runs/security/secrecy.json``, and a printed table.

Real processes on 127.0.0.1: the lockstep deployment of ``tests/integration/test_services.py`` with
``python -m services.eavesdropper`` (records all of ``mtd/<deployment>/**``) in place of the
transducer attacker. Each run is judged against ``mtd.sim.simulate`` with the same seeds: the
no-key run must equal the guessing attacker's simulation, the leaked-key run the oracle's, to 1e-9
with the same quarantine decisions. ``python -m pytest tests/security/test_secrecy.py -s`` prints the
table; ``STEPS`` is 300.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from services.recording import read_jsonl
from tests.integration.conftest import REPO_ROOT, wait_for
from tests.integration.test_services import ATTACKED, SEED, Deployment, compare, reference

STEPS = 300
REPORT = REPO_ROOT / "runs" / "security" / "secrecy.json"


def _run(reaper, world, endpoint: str, case: str) -> dict:
    """One lockstep run with the eavesdropper; returns the case's row of the report."""
    run_dir = world["dir"] / case
    run_dir.mkdir()
    w = {**world, "dir": run_dir}
    dep = Deployment(reaper, w, endpoint, deployment=f"sec{case.replace('_', '')}")
    m, k = str(world["model"]), str(world["keys"])
    record = run_dir / "fused.jsonl"
    summary_path = run_dir / "eavesdropper.json"
    dep.start("router", "router")
    dep.start("scheduler", "scheduler", "--model", m, "--keys", k, "--lead", "2")
    dep.start("fusion", "fusion", "--model", m, "--keys", k, "--mode", "lockstep", "--feedback",
              "--record", str(record), "--audit", str(run_dir / "audit.sqlite"))
    dep.start("sensors-a", "sensor", "--model", m, "--keys", k, "--ids", "0-4")
    dep.start("sensors-b", "sensor", "--model", m, "--keys", k, "--ids", "5-9", "--tampered", "5-9")
    # A sensor's key file leaked: it holds the schedule AEAD key (not the schedule secret).
    leaked = ["--leaked-keys", str(world["keys"] / "sensor-0.key")] if case == "leaked_key" else []
    dep.start("eavesdropper", "eavesdropper", "--model", m, "--sensors", "5-9", "--kappa", "2", "--seed", str(SEED),
              "--summary", str(summary_path), *leaked)
    dep.start("plant", "plant", "--model", m, "--keys", k, "--seed", str(SEED), "--steps", str(STEPS),
              "--mode", "lockstep", "--record", str(run_dir / "truth.jsonl"))
    plant = dep.procs["plant"]
    wait_for(lambda: plant.poll() is not None, 80, interval=0.2, what=f"plant finishing {STEPS} steps ({case})")
    assert plant.returncode == 0, dep.log("plant")[-3000:]
    wait_for(lambda: len(read_jsonl(record)) >= STEPS, 10, what="fusion recording all steps")
    codes = dep.stop_all()
    assert codes == {name: 0 for name in codes}, codes

    records = [r for r in read_jsonl(record) if "k" in r]
    policy = "oracle" if case == "leaked_key" else "guess"
    model, modes, rec = reference(world, STEPS, policy)
    compare(records, rec, modes, STEPS)  # the distributed run is exactly the simulated policy
    summary = json.loads(summary_path.read_text())
    truth = np.array([r["x"] for r in read_jsonl(run_dir / "truth.jsonl") if "k" in r][:STEPS])
    x_fused = np.array([r["x_fused"] for r in records])
    err = np.linalg.norm(x_fused - truth, axis=1)
    first_q: dict[int, int] = {}
    for r in records:
        for s in r["quarantined"]:
            first_q.setdefault(s, r["k"])
    policy_modes = {int(e): m for e, m in summary["policy_modes"].items()}
    true_modes = {e: int(modes[e * model.epoch_length]) for e in policy_modes if e * model.epoch_length < STEPS}
    right = sum(policy_modes[e] == true_modes[e] for e in true_modes)
    return {
        "case": case,
        "policy_learned": summary["policy"],
        "equals_simulation_of": policy,
        "messages_overheard": summary["messages"],
        "switch_commands_overheard": summary["messages_by_key"].get("sched/switch", 0),
        "modes_decrypted": len(summary["modes_decrypted"]),
        "epochs_mode_right": f"{right}/{len(true_modes)}",
        "quarantined": sorted(first_q),
        "attacked_quarantined": sorted(set(first_q) & set(ATTACKED)),
        "honest_quarantined": sorted(set(first_q) - set(ATTACKED)),
        "first_quarantine_step": {str(s): k for s, k in sorted(first_q.items())},
        "fused_error_rms_first_50": float(np.sqrt(np.mean(err[:50] ** 2))),
        "fused_error_rms_last_50": float(np.sqrt(np.mean(err[-50:] ** 2))),
        "fused_error_max": float(err.max()),
    }


def _table(rows: list[dict]) -> str:
    head = ["case", "policy", "decrypted", "modes right", "quarantined (first step)", "err rms 1-50", "err rms last 50"]
    lines = [" | ".join(head), " | ".join("-" * len(h) for h in head)]
    for r in rows:
        q = ", ".join(f"{s}@{k}" for s, k in r["first_quarantine_step"].items()) or "none"
        lines.append(" | ".join([r["case"], r["policy_learned"], str(r["modes_decrypted"]), r["epochs_mode_right"], q,
                                 f"{r['fused_error_rms_first_50']:.3g}", f"{r['fused_error_rms_last_50']:.3g}"]))
    return "\n".join(lines)


@pytest.mark.time_limit(200)
def test_eavesdropper_is_a_guesser_without_the_key_and_the_oracle_with_it(reaper, world, free_ports):
    """Without a key the eavesdropper cannot open the switching commands and is identified like the guesser;
    with a leaked key file it decrypts them and is the oracle, which the per-sensor detectors miss."""
    ports = free_ports(2)
    rows = [_run(reaper, world, f"tcp/127.0.0.1:{ports[0]}", "no_key"),
            _run(reaper, world, f"tcp/127.0.0.1:{ports[1]}", "leaked_key")]
    REPORT.parent.mkdir(parents=True, exist_ok=True)
    REPORT.write_text(json.dumps({"steps": STEPS, "seed": SEED, "attacked": list(ATTACKED), "runs": rows}, indent=2))
    print("\n" + _table(rows) + f"\n(written to {REPORT})")
    no_key, leaked = rows
    assert no_key["policy_learned"] == "guess" and no_key["modes_decrypted"] == 0
    assert no_key["switch_commands_overheard"] > 0
    assert no_key["attacked_quarantined"] == list(ATTACKED) and no_key["honest_quarantined"] == []
    assert leaked["policy_learned"] == "oracle"
    assert leaked["epochs_mode_right"].split("/")[0] == leaked["epochs_mode_right"].split("/")[1]
    assert leaked["attacked_quarantined"] == [], leaked  # not identified by the per-sensor detectors
    assert leaked["fused_error_rms_last_50"] > 3 * no_key["fused_error_rms_last_50"], rows
