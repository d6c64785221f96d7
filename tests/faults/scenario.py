"""The attacked scenario under faults: start deploy/faults/attacked.toml, warm up, run a fault
timeline, take it down, load and judge the history (used by every test in tests/faults)."""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from deploy import faults as F
from deploy.demo import deploy_hosts, prepare
from deploy.launcher import Deployment
from services.recording import read_jsonl
from tests.integration.conftest import ProcessReaper, wait_for

REPO = Path(__file__).resolve().parents[2]
DEPLOY_FILE = REPO / "deploy" / "faults" / "attacked.toml"
ATTACKED = (5, 6, 7, 8, 9)
HISTORIES = REPO / "runs" / "faults" / "histories"
DEFAULT_SERVICES = ("router", "scheduler", "fusion", "victim", "honest", "attacked", "attacker", "plant")


class Scenario:
    """One run of the attacked scenario. ``overrides`` go to the launcher (e.g. the victim's command)."""

    def __init__(self, name: str, run_dir: Path, router: str, reaper: ProcessReaper,
                 overrides: dict[str, Any] | None = None) -> None:
        self.name = name
        self.run_dir = run_dir
        self.reaper = reaper
        prepare(run_dir, ATTACKED, 0, hosts=deploy_hosts(DEPLOY_FILE))
        self.dep = Deployment.from_file(DEPLOY_FILE, run_dir=run_dir,
                                        overrides={"deployment": {"router": router}, **(overrides or {})})
        self.history = F.History(attacked=ATTACKED, epoch_length=30)
        self._down = False
        reaper.on_cleanup(self.down)

    def command(self, service: str) -> list[str]:
        """The deploy file's command of ``service`` (placeholders not substituted)."""
        import tomllib

        return list(tomllib.loads(DEPLOY_FILE.read_text())["services"][service]["command"])

    def register(self) -> None:
        for row in self.dep.ps():
            if row.pid:
                self.reaper.add(row.pid)

    def up(self, services: Sequence[str] = DEFAULT_SERVICES) -> None:
        try:
            self.dep.up(list(services), timeout=90)
        finally:
            self.register()

    def records(self) -> list[dict[str, Any]]:
        path = self.run_dir / "fusion.jsonl"
        return [r for r in read_jsonl(path) if "k" in r] if path.exists() else []

    def wait_identified(self, timeout: float = 40.0) -> dict[str, Any]:
        """Until fusion has quarantined every attacked sensor (the attack is identified before the fault)."""

        def done() -> dict[str, Any] | None:
            recs = self.records()
            if recs and set(ATTACKED) <= set(recs[-1]["quarantined"]):
                return recs[-1]
            return None

        return wait_for(done, timeout, interval=0.2, what="attacked sensors identified")

    def wait_step(self, k: int, timeout: float = 30.0) -> None:
        wait_for(lambda: (r := self.records()) and r[-1]["k"] >= k, timeout, interval=0.1, what=f"fused step {k}")

    def injector(self) -> F.ProcessInjector:
        inj = F.ProcessInjector(self.dep)
        base = inj.executor

        def execute(action: F.Action) -> Any:
            out = base(action)
            if action.verb == "start":
                self.register()
            return out

        inj.executor = execute
        return inj

    def run(self, faults: Sequence[F.Fault], injectors: dict[str, Any], settle_s: float) -> F.History:
        return F.run_timeline(faults, injectors, self.history, settle_s=settle_s)

    def down(self) -> None:
        if not self._down:
            self._down = True
            self.dep.down(timeout=10)

    def finish(self) -> F.History:
        self.down()
        F.load_history(self.history, self.run_dir, self.dep.events)
        HISTORIES.mkdir(parents=True, exist_ok=True)
        (HISTORIES / f"{self.name}.json").write_text(json.dumps(self.history.to_json(), indent=1, default=str))
        return self.history

    def logs(self, service: str) -> str:
        return self.dep.logs(service)


def ready_time(history: F.History, instance: str, after: float) -> float | None:
    """Wall time the launcher saw ``instance`` ready after ``after`` (a restarted service)."""
    times = [e["time"] for e in history.launcher if e["instance"] == instance and e["kind"] == "ready"
             and e["time"] >= after]
    return min(times) if times else None


def report(fault_results: list, fault: str, checks: list[F.Check], figures: dict[str, Any], *,
           fail: bool = True) -> list[str]:
    """Add the row to the results table and fail the test if a check failed (``fail=False``: return
    the failed checks instead, so that a test judging several faults reports every row first)."""
    figs = dict(figures)
    for c in checks:
        figs.update({k: v for k, v in c.figures.items() if k not in figs or figs[k] is None})
    row = {"fault": fault, "ok": all(c.ok for c in checks), "figures": figs,
           "checks": [{"name": c.name, "ok": c.ok, "detail": c.detail} for c in checks], "time": time.time()}
    fault_results.append(row)
    failed = [f"{fault}: {c.name}: {c.detail}" for c in checks if not c.ok]
    assert not (fail and failed), "; ".join(failed)
    return failed
