"""Fixtures of the fault-injection suite: the integration fixtures, Toxiproxy, the results table.

Every test here is marked ``faults``. ``fault_results`` collects one row per fault test (fault, what was
checked, result, figures); at the end of the session the rows are printed as a table and written to
``runs/faults/results.json`` (``make faults``).
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path
from typing import Any

import pytest

from deploy.toxiproxy import BINARY, INSTALL_SCRIPT
from tests.integration.conftest import _time_limit, free_ports, reaper, router_endpoint  # noqa: F401

REPO = Path(__file__).resolve().parents[2]
RESULTS = REPO / "runs" / "faults" / "results.json"
_ROWS = pytest.StashKey[list]()


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    here = Path(__file__).parent
    for item in items:
        if here in Path(str(item.fspath)).parents:
            item.add_marker(pytest.mark.faults)


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "time_limit(seconds): fail the test after this many seconds (SIGALRM)")
    config.stash[_ROWS] = []


@pytest.fixture(scope="session")
def fault_results(pytestconfig: pytest.Config) -> list[dict[str, Any]]:
    """Rows of the results table: append ``{"fault", "checks": [{name, ok, detail}], "figures", "ok"}``."""
    return pytestconfig.stash[_ROWS]


@pytest.fixture(scope="session")
def toxiproxy_binary() -> Path:
    """The Toxiproxy server, built by tools/install_toxiproxy.sh if missing; skip (with the reason) if it
    cannot be built here."""
    if not BINARY.exists():
        try:
            proc = subprocess.run(["sh", str(INSTALL_SCRIPT)], capture_output=True, text=True, timeout=600,
                                  check=False)
        except (OSError, subprocess.TimeoutExpired) as exc:
            pytest.skip(f"cannot build Toxiproxy ({exc}); link-fault tests need it")
        if proc.returncode != 0 or not BINARY.exists():
            pytest.skip("cannot build Toxiproxy with tools/install_toxiproxy.sh (needs Go and the Go module "
                        f"proxy): {(proc.stderr or proc.stdout).strip()[-300:]}")
    return BINARY


def _fmt(value: Any) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.2f}"
    return str(value)


def pytest_terminal_summary(terminalreporter: Any, exitstatus: int, config: pytest.Config) -> None:
    rows = config.stash.get(_ROWS, [])
    if not rows:
        return
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps({"results": rows}, indent=2, default=str))
    cols = ["fault", "result", "recovery_s", "recovery_steps", "steps_without_fused_estimate", "estimates_lost",
            "readings_skipped", "honest_quarantines"]
    heads = ["fault", "result", "recovery s", "rec. steps", "no fused est.", "est. lost", "skipped", "honest q."]
    table = []
    for r in rows:
        fig = r.get("figures", {})
        table.append([r["fault"], "PASS" if r["ok"] else "FAIL"] + [_fmt(fig.get(c)) for c in cols[2:]])
    widths = [max(len(h), *(len(t[i]) for t in table)) for i, h in enumerate(heads)]
    tr = terminalreporter
    tr.section("fault-injection results")
    tr.write_line("  ".join(h.ljust(w) for h, w in zip(heads, widths, strict=True)))
    for t in table:
        tr.write_line("  ".join(c.ljust(w) for c, w in zip(t, widths, strict=True)))
    tr.write_line("")
    tr.write_line("checked per fault:")
    for r in rows:
        checks = "; ".join(f"{'ok' if c['ok'] else 'FAILED'} {c['name']} ({c['detail']})" for c in r["checks"])
        tr.write_line(f"  {r['fault']}: {checks}")
    tr.write_line(f"written to {RESULTS}")
