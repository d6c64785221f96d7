"""bench.stall_probe writes its gaps on SIGINT; bench.distributed.stall_figures sets them against misses."""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bench.distributed import stall_figures

REPO = Path(__file__).resolve().parents[2]
MS = 1_000_000  # ns


def test_misses_are_matched_to_gaps_that_overlap_their_window():
    # Steps every 10 ms from t = 100 ms; deadline 5 ms, so step k's window is [t_k - 1, t_k + 5] ms.
    readings = {k: [100 * MS + 10 * MS * k, 100 * MS + 10 * MS * k + 50_000] for k in range(100)}
    probe = {"duration_s": 1.0, "steal_ticks": 2, "gaps": [
        [100 * MS + 10 * MS * 3 + 2 * MS, 3 * MS],    # inside step 3's window
        [100 * MS + 10 * MS * 7 - 4 * MS, int(2.5 * MS)],  # between step 6's window and step 7's: none
        [100 * MS + 10 * MS * 50 - 2 * MS, 6 * MS],   # spans the start of step 50
    ]}
    fig = stall_figures(probe, [3, 7, 50, 99, 1000], readings, deadline_ms=5.0)
    assert fig["misses_checked"] == 4  # step 1000 has no reading: not judged
    assert fig["misses_with_stall"] == 2  # 3 and 50; 7's gap ended before its window opened
    assert (fig["over_2ms"], fig["over_3ms"], fig["over_5ms"]) == (3, 1, 1)
    assert fig["max_ms"] == pytest.approx(6.0)
    assert fig["steal_ticks"] == 2
    # Windows hit by some gap, among all 100 steps: 3 and 50 only.
    assert fig["steps_with_stall_share"] == pytest.approx(2 / 100)


def test_no_gaps_no_stalls():
    readings = {k: [k * 10 * MS] for k in range(10)}
    fig = stall_figures({"gaps": [], "duration_s": 0.1}, [1, 2], readings, deadline_ms=5.0)
    assert fig["misses_with_stall"] == 0 and fig["steps_with_stall_share"] == 0.0 and fig["max_ms"] == 0.0


def test_probe_writes_its_result_on_sigint(tmp_path):
    out = tmp_path / "probe.json"
    proc = subprocess.Popen([sys.executable, "-m", "bench.stall_probe", "--out", str(out), "--threshold-ms", "1.5"],
                            cwd=REPO, stdout=subprocess.PIPE, env={**os.environ, "PYTHONPATH": str(REPO)},
                            start_new_session=True)
    try:
        assert proc.stdout is not None
        readable, _, _ = select.select([proc.stdout], [], [], 20.0)  # bounded wait for its handlers
        assert readable and b"probe ready" in proc.stdout.readline()
        time.sleep(0.3)
        os.killpg(proc.pid, signal.SIGINT)
        assert proc.wait(timeout=10) == 0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=5)
    result = json.loads(out.read_text())
    assert result["threshold_ms"] == 1.5 and result["period_ms"] == 1.0
    assert result["wakeups"] > 50 and 0.2 < result["duration_s"] < 10
    assert all(gap > 1.5 * 1e6 for _, gap in result["gaps"])


def test_probe_refuses_a_threshold_below_its_period(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "bench.stall_probe", "--out", str(tmp_path / "x.json"),
                           "--period-ms", "2", "--threshold-ms", "1"], cwd=REPO, capture_output=True, timeout=30,
                          env={**os.environ, "PYTHONPATH": str(REPO)}, check=False)
    assert proc.returncode == 2 and b"--threshold-ms" in proc.stderr
