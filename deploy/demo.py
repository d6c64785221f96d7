"""The distributed demo (``make demo``): the paper scenario as real processes over Zenoh, in real time.

1. prepares the run folder: the paper model (``mtd model generate --paper``) and the key files
   (``mtd keys init``; each service reads only its own);
2. starts ``deploy/paper.toml`` through the launcher (router, scheduler, fusion, ten sensors in two
   processes, a guessing attacker on the five C2 sensors, the plant at 25 Hz with feedback on);
3. prints the live console's address (``console: http://127.0.0.1:8765/?token=...``: open it in a
   browser on this host) and shows a live one-line status from the recordings (step, quarantined sensors, fused error,
   deadline misses) until the plant has run its steps;
4. takes everything down (no process left behind) and writes ``summary.json`` and the figures with
   ``mtd report``.

``--scenario grid14`` (docs/grid.md) runs ``deploy/grid14.toml`` instead: the IEEE 14-bus DC model with
D-FACTS modes (``mtd model grid case14``), one sensor process per bus (its substation's meters), the
stealthy ``fdi`` attacker built for the nominal H on buses 2-4, fusion with exclusion over unions of at
most 2 buses and no feedback, in lockstep. It also prints one line mapping the quarantined meters to
their buses, beside what the modes this run visited make identifiable at most (``mtd.fdi``).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from deploy.launcher import Deployment, DeployError
from mtd.keys import default_nodes, init_keys
from mtd.model import paper_model, save_model
from mtd.report import report_run

SCENARIOS = {"paper": (5, 6, 7, 8, 9), "oracle": (5, 6, 7, 8, 9), "clean": (), "grid14": None}
#: The sensor hosts of the paper-style deploy files (paper, clean, oracle, secure, mesh): two processes.
PAPER_HOSTS = {"c1": (0, 1, 2, 3, 4), "c2": (5, 6, 7, 8, 9)}
#: Grid scenarios: the case, and q of exclusion (units) that the deploy file's fusion runs with.
GRID = {"grid14": ("case14", 2)}


def deploy_hosts(path: Path) -> dict[str, tuple[int, ...]]:
    """The sensor hosts of a deploy file: ``--host`` -> ``--ids`` of each ``services.sensor`` command
    (a command without ``--host`` hosts its one sensor, named by its index), for the key files."""
    import tomllib

    from services.protocol import parse_ids

    hosts: dict[str, tuple[int, ...]] = {}
    for name, svc in tomllib.loads(Path(path).read_text())["services"].items():
        cmd = [str(x) for x in svc["command"]]
        if "services.sensor" not in cmd:
            continue
        flag = {f: cmd[cmd.index(f) + 1] for f in ("--host", "--ids") if f in cmd}
        ids = parse_ids(flag.get("--ids", ""))
        if not ids:
            raise ValueError(f"{path}: services.{name} must name its sensors with --ids")
        hosts[flag.get("--host", str(ids[0]))] = ids
    return hosts


def prepare(run_dir: Path, attacked: tuple[int, ...], model_seed: int,
            hosts: dict[str, tuple[int, ...]] | None = None) -> None:
    """Model and key files of a paper scenario; ``hosts``: the deploy file's sensor hosts (default
    :data:`PAPER_HOSTS`)."""
    if run_dir.exists():
        shutil.rmtree(run_dir)
    run_dir.mkdir(parents=True)
    save_model(paper_model(model_seed), run_dir / "model.npz")
    hosts = PAPER_HOSTS if hosts is None else hosts
    init_keys(run_dir / "keys", default_nodes(10, attacker=bool(attacked), hosts=hosts), attacked=attacked,
              hosts=hosts)
    (run_dir / "run.json").write_text(json.dumps({"attacked": list(attacked), "model_seed": model_seed}))


def prepare_grid(run_dir: Path, case: str, q: int) -> tuple[int, ...]:
    """Run folder of a grid scenario: the grid model with its metadata, keys for its meters, and run.json
    with the attack (the target of ``mtd experiment grid``: all meters of the units of the single-state
    attack exposed in every mode with the fewest exposed units). Returns the attacked meters."""
    from mtd.experiment_grid import choose_target
    from mtd.grid import build, units_of
    from mtd.model import save_model_atomic

    if run_dir.exists():
        shutil.rmtree(run_dir)
    run_dir.mkdir(parents=True)
    model, meta = build(case)
    units = units_of(meta, model.m)
    target = choose_target(model, meta, units)
    attacked = tuple(sorted(s for u in target["units"] for s in units[u]))
    save_model_atomic(model, run_dir / "model.npz", meta)
    # One sensor host per unit (bus b's RTU, named as the unit: deploy/grid14.toml's --host).
    hosts = {str(meta["units"][u]): tuple(ids) for u, ids in enumerate(units)}
    init_keys(run_dir / "keys", default_nodes(model.m, attacker=True, hosts=hosts), attacked=attacked, hosts=hosts)
    (run_dir / "run.json").write_text(json.dumps({
        "attacked": list(attacked), "grid": {
            "case": case, "q": q, "units": [str(u) for u in meta["units"]],
            "sensor_unit": [int(u) for u in meta["sensor_unit"]], "attacked_units": list(target["units"]),
            "state": int(target["state"]), "sensor_names": list(model.sensor_names)}}))
    return attacked


def grid_identifiable(run_dir: Path) -> list[int] | None:
    """Units the modes of this run (plant.jsonl) make identifiable at most against the run's attack
    (``mtd.fdi.exact_explanations`` at the deploy file's q; the attack's scale does not matter)."""
    from mtd.fdi import exact_explanations, identifiable_units
    from mtd.grid import units_of
    from mtd.model import load_metadata, load_model
    from mtd.report import read_jsonl

    info = json.loads((run_dir / "run.json").read_text()).get("grid")
    if info is None or not (run_dir / "plant.jsonl").exists():
        return None
    model, meta = load_model(run_dir / "model.npz"), load_metadata(run_dir / "model.npz")
    a = np.asarray(meta["grid_H_nominal"], float)[:, info["state"]]
    modes = sorted({int(r["mode"]) for r in read_jsonl(run_dir / "plant.jsonl") if "k" in r and "mode" in r})
    if not modes:
        return None
    return identifiable_units(exact_explanations(model, units_of(meta, model.m), [(j, a) for j in modes], info["q"]))


def bus_map_line(run_dir: Path, summary: dict) -> str | None:
    """One line: which buses' meters were quarantined (n of the bus's meters), which buses were attacked,
    and what the visited modes make identifiable at most."""
    info = json.loads((run_dir / "run.json").read_text()).get("grid")
    if info is None:
        return None
    su, names = info["sensor_unit"], info["units"]
    per_unit: dict[int, list[int]] = {}
    for s in summary.get("identified", []):
        per_unit.setdefault(su[int(s)], []).append(int(s))
    size = {u: su.count(u) for u in set(su)}
    att = set(info["attacked_units"])
    quarantined = ", ".join(f"{names[u]} ({len(ss)}/{size[u]} meters)" for u, ss in sorted(per_unit.items())) or "none"
    honest = [names[u] for u in sorted(per_unit) if u not in att]
    ident = grid_identifiable(run_dir)
    return (f"bus map: quarantined {quarantined}; attacked {', '.join(names[u] for u in sorted(att))}; "
            f"identifiable at most with the modes visited (q = {info['q']} buses): "
            f"{', '.join(names[u] for u in ident) if ident else 'none'}; honest buses quarantined: "
            f"{', '.join(honest) or 'none'}")


class JsonlTail:
    """The records appended to a JSON-lines file since the last call; a line still being written
    (no newline yet) is kept for the next call instead of being dropped as unparsable."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._fh = None
        self._partial = b""

    def read_new(self) -> list[dict]:
        if self._fh is None:
            try:
                self._fh = open(self.path, "rb")  # noqa: SIM115 - closed in close()
            except FileNotFoundError:
                return []
        data = self._partial + self._fh.read()
        *lines, self._partial = data.split(b"\n")
        out = []
        for line in lines:
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                continue  # not a record (the recorders write whole lines; nothing else is expected)
        return out

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None


class Status:
    """Live status from the two recordings: the newest fused step, and the fused error at the newest
    step that both fusion and the plant have recorded (the plant writes the truth of step k after
    step k+1's messages are out, one period after fusion's record of k)."""

    def __init__(self, run_dir: Path) -> None:
        self.fusion, self.plant = JsonlTail(run_dir / "fusion.jsonl"), JsonlTail(run_dir / "plant.jsonl")
        self.last: dict | None = None
        self._fused: dict[int, list] = {}
        self.err, self.err_step = float("nan"), None
        self.misses = 0

    def update(self) -> None:
        for rec in self.fusion.read_new():
            if "k" in rec:
                self.last = rec
                self.misses += bool(rec.get("deadline_miss"))
                self._fused[rec["k"]] = rec["x_fused"]
        for rec in self.plant.read_new():
            x_fused = self._fused.get(rec.get("k"))
            if x_fused is not None and "x" in rec:
                self.err = float(np.linalg.norm(np.subtract(rec["x"], x_fused)))
                self.err_step = rec["k"]
                for k in [k for k in self._fused if k <= rec["k"]]:
                    del self._fused[k]

    def line(self) -> str | None:
        rec = self.last
        if rec is None:
            return None
        at = f" (k={self.err_step})" if self.err_step is not None else ""
        return (f"\r  step {rec['k']:5d}  quarantined {rec['quarantined']!s:18s} "
                f"fused error {self.err:8.3f}{at:9s} degraded {rec['degraded']!s:5s} "
                f"missing {len(rec.get('missing', [])):2d}  deadline misses {self.misses}   ")

    def close(self) -> None:
        self.fusion.close()
        self.plant.close()


def run(scenario: str, run_dir: Path, timeout: float, model_seed: int, overrides: dict | None = None) -> int:
    deploy_file = Path(__file__).with_name(f"{scenario}.toml")
    if scenario in GRID:
        prepare_grid(run_dir, *GRID[scenario])
    else:
        prepare(run_dir, SCENARIOS[scenario], model_seed, hosts=deploy_hosts(deploy_file))
    dep = Deployment.from_file(deploy_file, run_dir=run_dir, overrides=overrides)
    print(f"starting {deploy_file} (run folder {run_dir}) ...", flush=True)
    status = Status(run_dir)
    try:
        dep.up()
        print_console_url(dep)
        pace = "in lockstep" if scenario in GRID else "in real time"
        print(f"all services ready; plant running {pace} (Ctrl-C stops early)", flush=True)
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            rows = {r.instance: r for r in dep.ps()}
            status.update()
            if (line := status.line()) is not None:
                sys.stdout.write(line)
                sys.stdout.flush()
            plant = rows.get("plant")
            if plant is not None and plant.status.startswith("exited"):
                break
            dead = [r.instance for r in rows.values() if r.status.startswith("exited") and r.instance != "plant"]
            if dead:
                print(f"\nservice(s) exited unexpectedly: {dead}", file=sys.stderr)
                for name in dead:
                    print(dep.logs(name, tail=20), file=sys.stderr)
                return 1
            time.sleep(0.2)
        print()
    except DeployError as exc:
        print(f"deploy failed: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("\ninterrupted; taking the deployment down", file=sys.stderr)
    finally:
        time.sleep(0.5)  # let fusion record the last step
        dep.down()
        status.close()
    paths = report_run(run_dir)
    print_summary(json.loads((run_dir / "summary.json").read_text()))
    print("wrote " + ", ".join(str(p) for p in paths))
    if (line := bus_map_line(run_dir, json.loads((run_dir / "summary.json").read_text()))) is not None:
        print(line)
    if "eavesdropper" in dep.spec.services:
        for line in eavesdropper_lines(run_dir):
            print(line)
    return 0


def console_url_line(log_text: str) -> str | None:
    """The console's ``console: http://127.0.0.1:PORT/?token=...`` line in its log, if it printed one."""
    for line in log_text.splitlines():
        if line.startswith("console: http://"):
            return line.strip()
    return None


def print_console_url(dep: Deployment) -> None:
    """Print the live console's address (with its token) on a line of its own, if the deploy file has one."""
    if "console" not in dep.spec.services:
        return
    line = console_url_line(dep.logs("console"))
    print(line or "console: no address in its log (see runs/<scenario>/console.log)", flush=True)


def eavesdropper_lines(run_dir: Path) -> list[str]:
    """The keyless eavesdropper's verdict per inference (runs/<scenario>/eavesdropper.json)."""
    path = run_dir / "eavesdropper.json"
    if not path.exists():
        return ["eavesdropper: no verdict (it did not write eavesdropper.json; see its log)"]
    doc = json.loads(path.read_text())
    out = [(f"eavesdropper (no key): {doc['messages']} messages overheard, {doc['sealed']} sealed, "
            f"{doc['plaintext']} readable")]
    for name, r in doc["inference"].items():
        if not r["steps"]:
            out.append(f"  {name}: nothing to infer from")
            continue
        verdict = "at chance" if r["at_chance"] else "ABOVE CHANCE: the schedule leaks"
        out.append(f"  {name}: mode right at {r['accuracy']:.1%} of {r['steps']} {r.get('unit', 'step')}s "
                   f"(chance {r['chance']:.1%}, 3-sigma bound {r['bound']:.1%}"
                   + (f", permutation p = {r['p_value']:.3f} of {r['permutations']} epoch shuffles"
                      if "p_value" in r else "") + f"): {verdict}")
    return out


def _num(v, spec: str = ".3f") -> str:
    """A number of the summary, or "-" where it is null (e.g. nothing identified in a clean run)."""
    return "-" if v is None else format(v, spec)


def print_summary(summary: dict, out=None) -> None:
    """The end-of-run lines of every scenario (a clean run has no identification: its fields are null)."""
    out = out if out is not None else sys.stdout
    g = summary.get
    print(f"attacked {g('attacked')}  identified {g('identified')}  honest quarantined "
          f"{g('honest_quarantined')}  identified by {g('identified_by', {})}", file=out)
    print(f"first alarm at step {_num(g('detect_step'), 'd')}, all attacked quarantined by step "
          f"{_num(g('identify_step'), 'd')}", file=out)
    print(f"MSE fusion {_num(g('mse_fusion'))} (after identification {_num(g('mse_fusion_after_identification'))})"
          f"  MSE KF {_num(g('mse_kf'))}  steps {g('steps')}  deadline misses {g('deadline_misses')}  "
          f"rejected {g('rejected_messages')}", file=out)
    print(f"peak fused error {_num(g('peak_fused_error'))} (median after identification "
          f"{_num(g('median_fused_error_after_identification'))})  peak state norm {_num(g('peak_state_norm'))}",
          file=out)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", choices=sorted(SCENARIOS), default="paper")
    p.add_argument("--run-dir", default="runs/demo")
    p.add_argument("--timeout", type=float, default=90.0, help="seconds before giving up (default 90)")
    p.add_argument("--model-seed", type=int, default=0)
    p.add_argument("--router", default=None,
                   help="router endpoint instead of the deploy file's (e.g. tcp/127.0.0.1:7450)")
    args = p.parse_args(argv)
    overrides = {"deployment": {"router": args.router}} if args.router else None
    return run(args.scenario, Path(args.run_dir), args.timeout, args.model_seed, overrides)


if __name__ == "__main__":
    raise SystemExit(main())
