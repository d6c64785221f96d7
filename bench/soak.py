"""Soak: the paper deployment in real time at 100 Hz for a long run, its processes watched from outside.

    python -m bench.soak                      # 30 minutes at 100 Hz (about 33 minutes in all)
    python -m bench.soak --minutes 2          # a short look
    python -m bench.soak --minutes 30 --rate 100 --out runs/bench/soak.json

What it runs: ``deploy/paper.toml`` as users run it (router, scheduler, fusion with exclusion and
feedback, two sensor processes, the guessing attacker on 5-9 at kappa 2, the plant), rewritten into
``--work`` with the plant at ``--rate`` for ``--minutes``, fusion's deadline at half the period, a
free router port and its own run folder. Two services of the paper file are left out, on purpose:
the eavesdropper keeps every message it sees until it is taken down (its memory grows with the run
by design) and the console is a web server for a person; neither is on the data path.
The deployment is started with the launcher (``python -m deploy up FILE -d``) and taken down with it.

What it measures, from outside the services:

- per-process RSS (``/proc/<pid>/status`` VmRSS) and CPU (``/proc/<pid>/stat`` utime + stime) every
  ``--sample-s`` seconds, for every instance of the launcher's state file (a restarted instance is
  followed under its new pid and counted);
- RSS growth after warm-up (the first ``--warmup-min`` minutes dropped): the least-squares slope of
  RSS over time, as a share of the mean RSS per 10 minutes; target under 1 % for every process;
- deadline misses from fusion's recording, each **explained** when the stall probe
  (``bench.stall_probe``, a sleeping process) saw a stall inside that step's window
  (``bench.distributed.stall_figures``: first reading seen - 1 ms .. + deadline), else
  **unexplained**; the first reading of each step is stamped by a keyless observer here (header only);
- the audit log's and the recordings' sizes over time.

Results: a table on stdout, ``--out`` (JSON, default ``runs/bench/soak.json``) and a figure beside it
(``soak.png``: RSS and CPU share per process over time). Every service runs with BLAS pinned to one
thread (the deploy file's ``[env]``); this process too. Only 127.0.0.1 is used. On SIGINT or SIGTERM the
deployment is taken down before exiting.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"  # before numpy: many small matrices, several processes on two cores

import argparse
import json
import math
import re
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any

import numpy as np
import zenoh

from bench.distributed import free_port, stall_figures
from services.common import zenoh_config
from services.protocol import raw_header
from services.recording import read_jsonl

REPO_ROOT = Path(__file__).resolve().parent.parent
PYTHON = sys.executable
PAPER = REPO_ROOT / "deploy" / "paper.toml"
#: services of deploy/paper.toml the soak leaves out (see the module docstring)
LEFT_OUT = ("eavesdropper", "console")
RSS_GROWTH_TARGET = 0.01        # share of mean RSS per 10 minutes
CLK_TCK = os.sysconf("SC_CLK_TCK")


class SoakError(RuntimeError):
    """The soak could not be set up or run (the message says what to do)."""


# ---- the deploy file ------------------------------------------------------------------------------


def _replace_once(text: str, old: str, new: str, what: str) -> str:
    if text.count(old) != 1:
        raise SoakError(f"deploy/paper.toml changed: expected exactly one {old!r} ({what}); update bench/soak.py")
    return text.replace(old, new)


def _drop_service(text: str, name: str) -> str:
    """The deploy file without the section ``[services.<name>]`` (up to the next section)."""
    pattern = re.compile(rf"^\[services\.{re.escape(name)}\]\n(?:(?!^\[).*\n)*", re.MULTILINE)
    text, n = pattern.subn("", text)
    if n != 1:
        raise SoakError(f"deploy/paper.toml has no single [services.{name}] section; update bench/soak.py")
    return text


def soak_deploy_file(paper: str, *, run_dir: Path, port: int, rate: float, steps: int) -> str:
    """``deploy/paper.toml`` rewritten for the soak (name, run folder, router port, rate, steps, deadline)."""
    text = _replace_once(paper, 'name = "paper"', 'name = "soak"', "deployment name")
    text = _replace_once(text, 'run_dir = "runs/paper"', f'run_dir = "{run_dir}"', "run folder")
    text = _replace_once(text, 'router = "tcp/127.0.0.1:7447"', f'router = "tcp/127.0.0.1:{port}"', "router")
    text = _replace_once(text, '"--rate", "25", "--steps", "1200"', f'"--rate", "{rate:g}", "--steps", "{steps}"',
                         "plant rate and steps")
    text = _replace_once(text, '"--deadline-ms", "25"', f'"--deadline-ms", "{500.0 / rate:g}"', "fusion deadline")
    for name in LEFT_OUT:
        text = _drop_service(text, name)
        text = text.replace(f', "{name}"', "").replace(f'"{name}", ', "")
    if any(f'"{name}"' in text for name in LEFT_OUT):
        raise SoakError("could not remove every reference to " + ", ".join(LEFT_OUT) + " from the plant's depends_on")
    return text


# ---- watching processes ---------------------------------------------------------------------------


def rss_kib(pid: int) -> int | None:
    try:
        with open(f"/proc/{pid}/status") as handle:
            for line in handle:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        return None
    return None


def cpu_s(pid: int) -> float | None:
    try:
        with open(f"/proc/{pid}/stat") as handle:
            fields = handle.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / CLK_TCK
    except (OSError, ValueError, IndexError):
        return None


def instance_pids(state_file: Path) -> dict[str, int]:
    """Instance name -> pid of every instance the launcher's state file says is running."""
    try:
        state = json.loads(state_file.read_text())
    except (OSError, ValueError):
        return {}
    return {name: rec["pid"] for name, rec in state.get("instances", {}).items()
            if isinstance(rec, dict) and rec.get("pid") and rec.get("exited_at") is None}


def plant_exit(state_file: Path) -> int | None:
    """The plant's exit code once the launcher saw it exit, else None."""
    try:
        rec = json.loads(state_file.read_text()).get("instances", {}).get("plant", {})
    except (OSError, ValueError):
        return None
    return rec.get("returncode") if rec.get("exited_at") is not None else None


@dataclass
class Samples:
    t: list[float] = field(default_factory=list)                       # seconds since the plant's start
    rss: dict[str, list[float]] = field(default_factory=dict)           # instance -> MiB (nan if gone)
    cpu: dict[str, list[float]] = field(default_factory=dict)           # instance -> CPU seconds (cumulative)
    pids: dict[str, set[int]] = field(default_factory=dict)
    files: dict[str, list[int]] = field(default_factory=dict)           # file -> bytes


def sample(samples: Samples, t: float, pids: dict[str, int], files: dict[str, Path]) -> None:
    samples.t.append(t)
    n = len(samples.t)
    for name, pid in pids.items():
        samples.pids.setdefault(name, set()).add(pid)
        for series, value in ((samples.rss, rss_kib(pid)), (samples.cpu, cpu_s(pid))):
            column = series.setdefault(name, [math.nan] * (n - 1))
            column.append(math.nan if value is None else (value / 1024 if series is samples.rss else value))
    for series in (samples.rss, samples.cpu):
        for column in series.values():
            if len(column) < n:
                column.append(math.nan)
    for name, path in files.items():
        samples.files.setdefault(name, [0] * (n - 1)).append(path.stat().st_size if path.exists() else 0)


def growth_per_10min(t: np.ndarray, rss: np.ndarray, warmup_s: float) -> float | None:
    """Least-squares slope of RSS over time after warm-up, as a share of its mean per 600 s."""
    keep = (t >= warmup_s) & np.isfinite(rss)
    if keep.sum() < 3 or np.ptp(t[keep]) <= 0:
        return None
    slope = np.polyfit(t[keep], rss[keep], 1)[0]
    return float(slope * 600.0 / rss[keep].mean())


def plant_steps(path: Path) -> int:
    """Lines in the plant's recording so far (one per step)."""
    try:
        with open(path, "rb") as handle:
            return sum(chunk.count(b"\n") for chunk in iter(lambda: handle.read(1 << 20), b""))
    except OSError:
        return 0


def settle(path: Path, steps: int, *, quiet_s: float, limit_s: float) -> None:
    """Wait until ``path`` has ``steps`` lines, or has not grown for ``quiet_s``, or ``limit_s`` passed."""
    start = last_change = time.monotonic()
    size = -1
    while not _STOP.is_set() and time.monotonic() - start < limit_s:
        lines = plant_steps(path)
        if lines >= steps:
            return
        if lines != size:
            size, last_change = lines, time.monotonic()
        elif time.monotonic() - last_change > quiet_s:
            return
        time.sleep(1.0)


# ---- the first reading of each step ---------------------------------------------------------------


class FirstReading:
    """Arrival time (perf_counter_ns) of the first reading seen of each step; keyless, header only."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self.first: dict[int, int] = {}
        self._lock = threading.Lock()
        self.sub = session.declare_subscriber(key, zenoh.handlers.Callback(self._on, indirect=False))

    def _on(self, sample: zenoh.Sample) -> None:
        t = time.perf_counter_ns()
        head = raw_header(sample.payload.to_bytes())
        if head is not None:
            with self._lock:
                self.first.setdefault(head[0], t)

    def close(self) -> None:
        self.sub.undeclare()


# ---- the run --------------------------------------------------------------------------------------


_STOP = threading.Event()


def _on_signal(signum: int, frame: FrameType | None) -> None:
    _STOP.set()


def _cli(*args: str, timeout: float = 180) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT)}
    return subprocess.run([PYTHON, *args], cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=timeout,
                          check=False)


def prepare(work: Path, rate: float, minutes: float) -> tuple[Path, Path, int, int]:
    """Model, keys and the soak's deploy file in ``work``; returns (deploy file, run dir, port, steps)."""
    run_dir = work / "run"
    run_dir.mkdir(parents=True, exist_ok=True)
    steps = max(1, round(rate * minutes * 60))
    port = free_port()
    for argv in (("-m", "cli", "model", "generate", "--paper", "--seed", "0", "--out", str(run_dir / "model.npz")),
                 ("-m", "cli", "keys", "init", str(run_dir / "keys"), "--host", "c1=0-4", "--host", "c2=5-9",
                  "--attacker", "5-9")):
        done = _cli(*argv)
        if done.returncode != 0:
            raise SoakError(f"{' '.join(argv[2:5])} failed: {done.stderr.strip()[-500:]}")
    deploy = work / "soak.toml"
    deploy.write_text(soak_deploy_file(PAPER.read_text(), run_dir=run_dir.resolve(), port=port, rate=rate,
                                       steps=steps))
    return deploy, run_dir, port, steps


def run(args: argparse.Namespace) -> dict[str, Any]:
    work = Path(args.work).resolve()
    if work.exists():
        subprocess.run(["rm", "-rf", str(work)], check=True)
    work.mkdir(parents=True)
    deploy, run_dir, port, steps = prepare(work, args.rate, args.minutes)
    period_s = 1.0 / args.rate
    deadline_ms = 500.0 / args.rate
    probe_out = work / "probe.json"
    probe = subprocess.Popen([PYTHON, "-m", "bench.stall_probe", "--out", str(probe_out)], cwd=REPO_ROOT,
                             env={**os.environ, "PYTHONPATH": str(REPO_ROOT)}, start_new_session=True)
    samples = Samples()
    files = {"fusion.jsonl": run_dir / "fusion.jsonl", "plant.jsonl": run_dir / "plant.jsonl",
             "audit.sqlite": run_dir / "audit.sqlite"}
    state_file = run_dir / "state.json"
    up_done = False
    first: dict[int, int] = {}
    result: dict[str, Any] = {"rate_hz": args.rate, "minutes": args.minutes, "steps": steps,
                              "deadline_ms": deadline_ms, "left_out": list(LEFT_OUT),
                              "machine": {"cores": os.cpu_count(), "blas_threads": 1,
                                          "load_at_start": os.getloadavg()}}
    try:
        # The deployment first: a client session opened before its router listens waits for it.
        up = _cli("-m", "deploy", "up", str(deploy), "-d", timeout=240)
        up_done = True
        if up.returncode != 0:
            raise SoakError(f"deploy up failed (exit {up.returncode}): {(up.stdout + up.stderr).strip()[-1500:]}")
        with zenoh.open(zenoh_config(connect=[f"tcp/127.0.0.1:{port}"])) as session:
            readings = FirstReading(session, "mtd/soak/plant/reading/*")
            t0 = time.monotonic()
            total_s = steps * period_s
            next_sample, last_print = t0, t0
            try:
                while not _STOP.is_set():
                    now = time.monotonic()
                    if now >= next_sample:
                        pids = instance_pids(state_file)
                        sample(samples, now - t0, pids, files)
                        next_sample += args.sample_s
                        exited = plant_exit(state_file)
                        if exited is not None:
                            result["plant_exit_code"] = exited
                            if exited != 0:
                                print(f"  {now - t0:6.0f} s: the plant exited with code {exited}; see "
                                      f"{run_dir / 'plant.log'}", flush=True)
                            break
                    done = plant_steps(files["plant.jsonl"]) if now - last_print >= 30 else None
                    if done is not None:
                        last_print = now
                        print(f"  {now - t0:6.0f} s: plant at step {done} of {steps}", flush=True)
                        if done >= steps:
                            break
                    if now - t0 > total_s * 1.5 + 120:
                        raise SoakError(f"the plant did not finish {steps} steps within {total_s * 1.5 + 120:.0f} s")
                    time.sleep(min(1.0, max(0.0, next_sample - time.monotonic())))
                # Fusion may trail the plant on a loaded machine: give it until its recording stops growing.
                settle(files["fusion.jsonl"], steps, quiet_s=10.0, limit_s=120.0)
            finally:
                readings.close()
                first = readings.first
            state = json.loads(state_file.read_text()) if state_file.exists() else {}
            result["restarts"] = {n: r.get("restarts", 0) for n, r in state.get("instances", {}).items()}
    finally:
        if up_done:
            _cli("-m", "deploy", "down", str(deploy), timeout=120)
        probe.send_signal(signal.SIGTERM)
        try:
            probe.wait(10)
        except subprocess.TimeoutExpired:
            probe.kill()
    result["plant_steps"] = plant_steps(files["plant.jsonl"])
    result.update(judge(samples, first, run_dir, probe_out, deadline_ms, args.warmup_min * 60.0))
    return result


def judge(samples: Samples, first: dict[int, int], run_dir: Path, probe_out: Path, deadline_ms: float,
          warmup_s: float) -> dict[str, Any]:
    t = np.asarray(samples.t)
    procs: dict[str, Any] = {}
    for name, rss in samples.rss.items():
        r, c = np.asarray(rss), np.asarray(samples.cpu[name])
        alive = np.isfinite(r)
        span = np.ptp(t[np.isfinite(c)]) if np.isfinite(c).sum() > 1 else 0.0
        growth = growth_per_10min(t, r, warmup_s)
        procs[name] = {"rss_mib_first": float(r[alive][0]) if alive.any() else None,
                       "rss_mib_last": float(r[alive][-1]) if alive.any() else None,
                       "rss_mib_max": float(np.nanmax(r)) if alive.any() else None,
                       "rss_growth_per_10min": growth,
                       "rss_growth_ok": growth is not None and growth < RSS_GROWTH_TARGET,
                       "cpu_share": float((np.nanmax(c) - np.nanmin(c)) / span) if span > 0 else None,
                       "pids": sorted(samples.pids.get(name, ()))}
    records = [r for r in read_jsonl(run_dir / "fusion.jsonl") if "k" in r] if (run_dir / "fusion.jsonl").exists() else []
    miss_ks = [int(r["k"]) for r in records if r.get("deadline_miss")]
    probe = json.loads(probe_out.read_text()) if probe_out.exists() else {"gaps": []}
    readings = {k: [v] for k, v in first.items()}
    st = stall_figures(probe, miss_ks, readings, deadline_ms)
    unseen = [k for k in miss_ks if k not in readings]
    sizes = {name: {"bytes_last": series[-1] if series else 0,
                    "bytes_per_min": (float(np.polyfit(t, series, 1)[0] * 60) if len(series) > 2 else None)}
             for name, series in samples.files.items()}
    plant_path = run_dir / "plant.jsonl"
    truth = [r for r in read_jsonl(plant_path) if "k" in r] if plant_path.exists() else []
    ages = [r.get("u_age") for r in truth]
    stale = [a for a in ages if a is not None and a > 1]
    # where each applied input came from (mtd.nodes.plant: fused, plan, held, none)
    sources = {src: sum(1 for r in truth if r.get("u_source") == src) for src in ("fused", "plan", "held", "none")}
    inputs = {"steps": len(ages), "older_than_one_step": len(stale), "max_age": max(stale, default=None),
              "sources": sources}
    return {"processes": procs, "fused_steps": len(records), "deadline_misses": len(miss_ks),
            "stale_inputs": inputs,
            "misses_explained": int(st["misses_with_stall"]),
            "misses_unexplained": len(miss_ks) - int(st["misses_with_stall"]),
            "misses_without_reading_seen": len(unseen), "stalls": st, "files": sizes,
            "rss_growth_target_per_10min": RSS_GROWTH_TARGET,
            "rss_growth_met": bool(procs) and all(p["rss_growth_ok"] for p in procs.values()),
            "series": {"t_s": samples.t, "rss_mib": samples.rss, "cpu_s": samples.cpu, "files": samples.files}}


def figure(result: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = result["series"]
    t = np.asarray(s["t_s"]) / 60
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(8, 6.5), sharex=True)
    for name, rss in sorted(s["rss_mib"].items()):
        ax1.plot(t, rss, label=name)
        c = np.asarray(s["cpu_s"][name], float)
        dt = np.diff(np.asarray(s["t_s"]))
        with np.errstate(invalid="ignore", divide="ignore"):
            ax2.plot(t[1:], np.diff(c) / dt, label=name)
    ax1.set_ylabel("RSS [MiB]")
    ax1.set_title(f"soak: paper deployment at {result['rate_hz']:g} Hz for {result['minutes']:g} min "
                  f"(misses {result['deadline_misses']}, unexplained {result['misses_unexplained']})")
    ax1.legend(fontsize=7, ncol=3)
    ax2.set_ylabel("CPU share [cores]")
    ax2.set_xlabel("minutes since the deployment came up")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def print_table(r: dict[str, Any]) -> None:
    print()
    print(f"soak: paper deployment at {r['rate_hz']:g} Hz for {r['minutes']:g} min ({r['steps']} steps), "
          f"{r['machine']['cores']} cores, BLAS 1 thread; left out: {', '.join(r['left_out'])}")
    print(f"{'process':<14} {'RSS first':>10} {'last':>8} {'max':>8} {'growth/10min':>13} {'CPU':>6}  pids")
    for name, p in sorted(r["processes"].items()):
        g = p["rss_growth_per_10min"]
        print(f"{name:<14} {p['rss_mib_first'] or math.nan:>10.1f} {p['rss_mib_last'] or math.nan:>8.1f} "
              f"{p['rss_mib_max'] or math.nan:>8.1f} {'-' if g is None else f'{100 * g:+.2f} %':>13} "
              f"{p['cpu_share'] if p['cpu_share'] is not None else math.nan:>6.2f}  {len(p['pids'])}")
    print(f"RSS growth under {100 * r['rss_growth_target_per_10min']:g} % per 10 min after warm-up, every process: "
          f"{'met' if r['rss_growth_met'] else 'NOT met'}")
    st = r["stalls"]
    print(f"fused steps {r['fused_steps']}, deadline misses {r['deadline_misses']} "
          f"(deadline {r['deadline_ms']:g} ms): explained by a probe stall {r['misses_explained']}, "
          f"unexplained {r['misses_unexplained']}; probe max stall {st['max_ms']:.1f} ms")
    si = r.get("stale_inputs", {})
    if si.get("steps"):
        print(f"plant inputs older than one step: {si['older_than_one_step']} of {si['steps']} steps"
              + (f" (oldest {si['max_age']} steps)" if si["max_age"] is not None else ""))
        src = si.get("sources", {})
        print("applied inputs by source: " + ", ".join(f"{k} {v}" for k, v in src.items()))
    for name, f in r["files"].items():
        rate = f["bytes_per_min"]
        print(f"{name:<14} {f['bytes_last'] / 2**20:8.1f} MiB at the end, "
              f"{'-' if rate is None else f'{rate / 2**20:.2f} MiB/min'}")
    if r.get("plant_exit_code"):
        print(f"THE PLANT EXITED with code {r['plant_exit_code']} after {r['plant_steps']} of {r['steps']} steps")
    if any(r.get("restarts", {}).values()):
        print("restarts:", {k: v for k, v in r["restarts"].items() if v})


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.soak", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--minutes", type=float, default=30.0, help="length of the plant's run (default 30)")
    p.add_argument("--rate", type=float, default=100.0, help="plant steps per second (default 100)")
    p.add_argument("--sample-s", type=float, default=10.0, help="seconds between RSS/CPU samples (default 10)")
    p.add_argument("--warmup-min", type=float, default=5.0,
                   help="minutes dropped before the RSS growth fit (default 5; at most half the run is dropped)")
    p.add_argument("--out", default=str(REPO_ROOT / "runs" / "bench" / "soak.json"))
    p.add_argument("--work", default=str(REPO_ROOT / "runs" / "bench" / "soak"),
                   help="model, keys, deploy file, logs and recordings (emptied first)")
    args = p.parse_args(argv)
    if args.minutes <= 0 or args.rate <= 0 or args.sample_s <= 0:
        p.error("--minutes, --rate and --sample-s must be positive")
    args.warmup_min = min(args.warmup_min, args.minutes / 2)
    previous = {s: signal.signal(s, _on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        result = run(args)
    except SoakError as exc:
        print(f"soak: {exc}", file=sys.stderr)
        return 1
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1, allow_nan=True) + "\n")
    figure(result, out.with_suffix(".png"))
    print_table(result)
    print(f"\nwritten: {out} and {out.with_suffix('.png')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
