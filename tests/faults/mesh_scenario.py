"""The paper scenario across three hosts (deploy/mesh.toml): network namespaces joined pairwise by veth
pairs, each host with its own router and started by its own ``python -m deploy up FILE --host NAME -d``
(which enters the host's namespace by itself). Used by tests/faults/test_mesh.py.

Cleanup, pass or fail: every launcher's supervisor and instances are registered with the reaper by pid
(read from ``state.<host>.json``), ``down`` runs per host, then the groups are SIGKILLed, then the
namespaces are deleted.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import time
import tomllib
from pathlib import Path
from typing import Any

from deploy import faults as F
from deploy import netns
from deploy.demo import prepare
from deploy.launcher import Deployment, load_spec
from services.recording import read_jsonl
from tests.integration.conftest import PYTHON, REPO_ROOT, ProcessReaper, wait_for

MESH_FILE = REPO_ROOT / "deploy" / "mesh.toml"
ATTACKED = (5, 6, 7, 8, 9)
HISTORIES = REPO_ROOT / "runs" / "faults" / "histories"
#: Bring-up order: each host waits (liveliness, through its own router) for what its services need.
HOST_ORDER = ("fusion", "sensors", "plant")


def state_pids(path: Path) -> list[int]:
    """Supervisor and instance pids recorded in one launcher's state file."""
    try:
        data = json.loads(path.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return []
    pids = [rec["pid"] for rec in data.get("instances", {}).values() if rec.get("pid")]
    sup = data.get("supervisor") or {}
    return pids + ([sup["pid"]] if sup.get("pid") else [])


def copy_prepared(source: Path, run_dir: Path) -> None:
    """The model and keys of ``source`` (a folder ``deploy.demo.prepare`` made) into a fresh ``run_dir``:
    runs that share them share the schedule secret, hence the mode sequence."""
    if run_dir.exists():
        shutil.rmtree(run_dir)
    run_dir.mkdir(parents=True)
    shutil.copy2(source / "model.npz", run_dir / "model.npz")
    shutil.copytree(source / "keys", run_dir / "keys")


def single_host_data(router: str) -> dict[str, Any]:
    """deploy/mesh.toml on one host: the same services and commands, no [hosts], one router (the
    fusion host's, listening on ``router`` with no peers) that every service connects to."""
    data = tomllib.loads(MESH_FILE.read_text())
    data.pop("hosts")
    data["deployment"]["router"] = router
    services = data["services"]
    del services["router_sensors"], services["router_plant"]
    services["router"] = services.pop("router_fusion")
    services["router"]["command"] = ["{python}", "-m", "services.router", "--listen", "{router}",
                                     "--deployment", "{deployment}"]
    for svc in services.values():
        svc.pop("host", None)
        deps = [("router" if d.startswith("router_") else d) for d in svc.get("depends_on", [])]
        svc["depends_on"] = list(dict.fromkeys(deps))
    return data


class MeshScenario:
    """One run of deploy/mesh.toml in three namespaces created for it."""

    def __init__(self, name: str, run_dir: Path, reaper: ProcessReaper, *, sets: tuple[str, ...] = (),
                 prepared: Path | None = None) -> None:
        self.name = name
        self.run_dir = run_dir
        self.reaper = reaper
        self.sets = sets
        spec = load_spec(MESH_FILE, run_dir=run_dir)
        self.mesh = netns.mesh_of(spec)
        problems = netns.spec_problems(spec, self.mesh)
        assert not problems, problems
        self.history = F.History(attacked=ATTACKED, epoch_length=30)
        self._down = False
        reaper.on_cleanup(self.mesh.teardown)   # runs last of the callbacks (they run in reverse)
        reaper.on_cleanup(self.down)
        self.mesh.setup()
        copy_prepared(prepared, run_dir) if prepared is not None else prepare(run_dir, ATTACKED, 0)
        self.outputs: dict[str, str] = {}

    def cli(self, verb: str, host: str, *extra: str, timeout: float = 90.0) -> subprocess.CompletedProcess[str]:
        argv = [PYTHON, "-m", "deploy", verb, str(MESH_FILE), "--host", host, "--run-dir", str(self.run_dir)]
        for text in self.sets:
            argv += ["--set", text]
        return subprocess.run([*argv, *extra], capture_output=True, text=True, timeout=timeout, cwd=REPO_ROOT,
                              check=False)

    def register(self) -> None:
        for host in HOST_ORDER:
            self.reaper.add_many(state_pids(self.run_dir / f"state.{host}.json"))

    def up(self) -> dict[str, float]:
        """Bring the hosts up one after the other; return how long each host's ``up -d`` took."""
        took: dict[str, float] = {}
        for host in HOST_ORDER:
            t0 = time.monotonic()
            try:
                proc = self.cli("up", host, "-d", "--timeout", "60")
            finally:
                self.register()
            took[host] = round(time.monotonic() - t0, 2)
            self.outputs[f"up {host}"] = proc.stdout + proc.stderr
            assert proc.returncode == 0, f"up --host {host} failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}"
        return took

    def deployment(self, host: str) -> Deployment:
        """The launcher API of one host, in this process (signals work from any namespace; ``start``
        and ``restart`` are handed to that host's supervisor, which runs in the namespace)."""
        return Deployment.from_file(MESH_FILE, run_dir=self.run_dir, local_host=host)

    def records(self) -> list[dict[str, Any]]:
        path = self.run_dir / "fusion.jsonl"
        return [r for r in read_jsonl(path) if "k" in r] if path.exists() else []

    def wait_identified(self, timeout: float = 60.0) -> dict[str, Any]:
        def done() -> dict[str, Any] | None:
            recs = self.records()
            return recs[-1] if recs and set(ATTACKED) <= set(recs[-1]["quarantined"]) else None

        return wait_for(done, timeout, interval=0.2, what="attacked sensors identified across hosts")

    def wait_steps(self, steps: int, timeout: float = 30.0) -> None:
        k0 = self.records()[-1]["k"]
        wait_for(lambda: (r := self.records()) and r[-1]["k"] >= k0 + steps, timeout, interval=0.1,
                 what=f"{steps} more fused steps")

    def require_keeping_up(self, max_lag_s: float = 1.0) -> None:
        """Fail (before any fault) if fusion's latest record is more than ``max_lag_s`` behind the plant
        step it belongs to (the suite's freshness budget): on a machine that cannot keep up, the figures
        that count fresh estimates (steps without a fused estimate) would count the machine, not the fault."""
        plant = self.run_dir / "plant.jsonl"
        t_plant = {r["k"]: r["t"] for r in read_jsonl(plant) if "x" in r} if plant.exists() else {}
        last = self.records()[-1]
        lag = last["t"] - t_plant.get(last["k"], last["t"])
        behind = max(t_plant, default=last["k"]) - last["k"]
        if lag > max_lag_s:
            load = os.getloadavg()[0]
            raise AssertionError(
                f"before any fault, fusion's step {last['k']} came {lag:.1f} s after the plant's and it is "
                f"{behind} steps behind (load average {load:.1f} on {os.cpu_count()} cores): this machine cannot "
                "run the scenario in real time now, so recovery cannot be judged")

    def down(self) -> None:
        if self._down:
            return
        self._down = True
        self.register()
        failures = []
        for host in reversed(HOST_ORDER):
            proc = self.cli("down", host, "--timeout", "5", timeout=60)
            if proc.returncode != 0:
                failures.append(f"down --host {host}: {proc.stderr.strip()}")
        assert not failures, failures

    def exit_codes(self) -> dict[str, int | None]:
        """Exit code of every instance each host's launcher started (0: it closed its session and ended
        on SIGTERM; a service that hung at exit would have been SIGKILLed by ``down``: -9)."""
        codes: dict[str, int | None] = {}
        for host in HOST_ORDER:
            try:
                data = json.loads((self.run_dir / f"state.{host}.json").read_text())
            except (FileNotFoundError, json.JSONDecodeError):
                continue
            for name, rec in data.get("instances", {}).items():
                if rec.get("pid"):
                    codes[name] = rec.get("returncode")
        return codes

    def finish(self) -> F.History:
        self.down()
        F.load_history(self.history, self.run_dir)
        self.history.notes["up"] = {k: v[-400:] for k, v in self.outputs.items()}
        HISTORIES.mkdir(parents=True, exist_ok=True)
        (HISTORIES / f"{self.name}.json").write_text(json.dumps(self.history.to_json(), indent=1, default=str))
        return self.history

    def log(self, instance: str) -> str:
        path = self.run_dir / f"{instance}.log"
        return path.read_text(errors="replace") if path.exists() else ""
