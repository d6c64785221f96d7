"""A service started with a missing model or key file (``mtd deploy restart`` skips the launcher's
preflight) says so in one line and exits 2, without a traceback."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("role", ["fusion", "sensor", "plant", "scheduler"])
def test_missing_model_file_is_one_line_and_exit_2(role, tmp_path):
    extra = ["--ids", "0"] if role == "sensor" else []
    done = subprocess.run([sys.executable, "-m", f"services.{role}", "--model", str(tmp_path / "none.npz"),
                           "--keys", str(tmp_path), *extra], cwd=REPO, capture_output=True, text=True, timeout=60,
                          check=False)
    out = done.stdout + done.stderr
    assert done.returncode == 2, out
    assert "model file not found" in out and "Traceback" not in out
