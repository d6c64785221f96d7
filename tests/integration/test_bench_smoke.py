"""Smoke test of the distributed benchmark: its tiny mode runs end to end and writes sane figures."""

from __future__ import annotations

import json
import math
import os
import subprocess
from pathlib import Path

import pytest

from tests.integration.conftest import PYTHON, REPO_ROOT, pid_running, wait_for


def _positive_finite(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) and value > 0


@pytest.mark.time_limit(90)
def test_smoke_mode_writes_positive_finite_figures(reaper, tmp_path: Path):
    """`python -m bench.distributed --smoke` exits 0 and writes floor and lockstep figures that are positive and finite."""
    out, work = tmp_path / "distributed.json", tmp_path / "work"
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT)}
    with open(tmp_path / "bench.log", "wb") as log:
        proc = reaper.spawn([PYTHON, "-m", "bench.distributed", "--smoke", "--out", str(out), "--work", str(work)],
                            stdout=log, stderr=subprocess.STDOUT, cwd=REPO_ROOT, env=env)
        wait_for(lambda: proc.poll() is not None, 75, interval=0.2, what="the smoke benchmark finishing")
    text = (tmp_path / "bench.log").read_text(errors="replace")
    assert proc.returncode == 0, text[-3000:]
    result = json.loads(out.read_text())
    assert result["mode"] == "smoke"
    floor = result["floor"]
    for handler in ("channel", "inbox"):
        rtt = floor[handler]["rtt_ms"]
        assert rtt["n"] == 100
        assert all(_positive_finite(rtt[q]) for q in ("p50", "p99", "mean", "max")), rtt
        assert rtt["p50"] <= rtt["p99"] <= rtt["max"]
    assert _positive_finite(floor["hop_ms"])
    lock = result["lockstep10"]
    assert lock["steps"] == 50 and lock["measured_steps"] >= 30, lock
    for name in ("steps_per_s", "step_ms", "compute_ms", "goal_ms", "network_over_floor_hops",
                 "step_over_floor_hops_plus_compute"):
        assert _positive_finite(lock[name]), (name, lock[name])
    for hop, stats in lock["split_ms"].items():
        assert _positive_finite(stats["p50"]), (hop, stats)
    assert _positive_finite(lock["cpu_cores"]["fusion"]), lock["cpu_cores"]
    skel = result["skeleton10"]
    assert skel["steps"] == 40, skel  # 50 steps, the first 10 not timed
    assert all(_positive_finite(skel["step_ms"][q]) for q in ("mean", "p50", "p99")), skel
    assert math.isfinite(skel["work_on_path_ms"]), skel
    batched = result["skeleton10_batched"]
    assert batched["steps"] == 40 and _positive_finite(batched["step_ms"]["mean"]), batched
    g = result["goals"]
    assert set(g) == {"rt100_p99_ms", "rt100_unexplained_misses", "lockstep_vs_skeleton", "sensors100_rt_hz",
                      "sensors100_p99_ms"}, g
    assert g["rt100_p99_ms"] == {"value": None, "target": 5.0, "met": False}   # not run in smoke mode
    assert _positive_finite(g["lockstep_vs_skeleton"]["value"]), g
    assert "goal (issue 11)" in text
    # Every process the benchmark started is gone (it stops them by pid in a finally).
    for name in ("router", "pong-channel", "pong-inbox", "lock10.fusion", "lock10.plant", "skeleton.plant",
                 "skeleton.sensors-5-9", "skeleton-batched.fusion"):
        assert (work / f"{name}.out").exists(), name
    leftovers = [pid for pid in _processes_mentioning(str(work), result["router"]) if pid_running(pid)]
    assert leftovers == [], leftovers
    assert "floor RTT (channel)" in text


def _processes_mentioning(*needles: str) -> list[int]:
    """Pids whose command line contains one of ``needles`` (the benchmark's services name its work
    folder or its router endpoint)."""
    found = []
    for entry in os.scandir("/proc"):
        if not entry.name.isdigit():
            continue
        try:
            with open(f"/proc/{entry.name}/cmdline", "rb") as handle:
                cmdline = handle.read().replace(b"\0", b" ").decode("utf-8", "replace")
        except (FileNotFoundError, ProcessLookupError):
            continue
        if any(needle in cmdline for needle in needles):
            found.append(int(entry.name))
    return found


@pytest.mark.time_limit(300)
def test_soak_short_run_watches_every_process_and_leaves_none(reaper, tmp_path: Path):
    """`python -m bench.soak` for a few seconds: every service of the paper deployment (eavesdropper and
    console left out, as documented) is sampled, the RSS growth figure and the miss split are there
    and consistent, the figure is written, and nothing is left running."""
    out, work = tmp_path / "soak.json", tmp_path / "work"
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT)}
    with open(tmp_path / "soak.log", "wb") as log:
        proc = reaper.spawn([PYTHON, "-m", "bench.soak", "--minutes", "0.2", "--rate", "25", "--sample-s", "1",
                             "--out", str(out), "--work", str(work)],
                            stdout=log, stderr=subprocess.STDOUT, cwd=REPO_ROOT, env=env)
        wait_for(lambda: proc.poll() is not None, 280, interval=0.5, what="the short soak finishing")
    text = (tmp_path / "soak.log").read_text(errors="replace")
    assert proc.returncode == 0, text[-3000:]
    r = json.loads(out.read_text())
    assert r["steps"] == 300 and r["left_out"] == ["eavesdropper", "console"]
    assert set(r["processes"]) == {"router", "scheduler", "fusion", "sensors_c1", "sensors_c2", "attacker", "plant"}
    for name, p in r["processes"].items():
        assert _positive_finite(p["rss_mib_max"]) and p["rss_mib_first"] <= p["rss_mib_max"], (name, p)
        assert len(p["pids"]) >= 1
    assert r["fused_steps"] >= 250, r["fused_steps"]
    assert r["misses_explained"] + r["misses_unexplained"] == r["deadline_misses"]
    assert 0 <= r["misses_explained"] <= r["deadline_misses"]
    assert r["files"]["fusion.jsonl"]["bytes_last"] > 0
    assert out.with_suffix(".png").stat().st_size > 10_000
    assert "RSS growth under 1 % per 10 min" in text
    deploy_file = (work / "soak.toml").read_text()
    assert "eavesdropper" not in deploy_file and '"--rate", "25"' in deploy_file
    leftovers = [pid for pid in _processes_mentioning(str(work / "run")) if pid_running(pid)]
    assert leftovers == [], leftovers
