"""Secrecy-of-the-schedule report: ``python -m deploy.secrecy_report``.

Runs ``tests/security/test_secrecy.py`` (two 300-step lockstep runs on loopback with the
eavesdropping attacker: without a key, and with a leaked sensor key file), prints the table and
leaves ``runs/security/secrecy.json``. Exit code: pytest's (0 when both cases behave as claimed).
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

TEST = Path(__file__).resolve().parents[1] / "tests" / "security" / "test_secrecy.py"


def main(argv: list[str] | None = None) -> int:
    return int(pytest.main([str(TEST), "-q", "-s", "-p", "no:cacheprovider", *(argv or [])]))


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
