"""Benchmark of the distributed deployment: Zenoh floor, lockstep, real time, 10 and 100 sensors.

Printed, not asserted (these machines are noisy): every figure comes from ONE run of this program,
so each ratio is against a baseline measured minutes earlier on the same loaded machine.

1. floor: ping/pong of a 64-byte payload between two client sessions through the Python router
   service (``bench.zenoh_floor``), p50/p99 round trip, bare (Zenoh FIFO channel) and through the
   services' receive path (``services.protocol.Inbox``: a direct callback on the Zenoh network
   thread -> ``queue.SimpleQueue`` -> main thread).
2. lockstep, paper topology (router, scheduler, fusion, 10 sensors in 2 processes, plant; no
   attacker): steps per second and the per-step time split by hop as seen by an observer session,
   against the in-process compute (``mtd.sim.simulate`` of the same steps) and the goal
   ``step <= 3 * floor_hop * hops + compute`` (floor_hop = RTT p50 / 2, hops = 3 sequential
   one-way hops per step: reading plant -> sensor, estimate sensor -> fusion, fused fusion -> plant).
3. real time, 10 sensors at 100 Hz: latency first reading published -> fused estimate published
   (observer arrival times, p50/p99), deadline misses (fusion's recording); then rates upward until
   one does not hold.
4. the same with 100 sensors (``paper_model(0, sensor_groups=20)``, 4 sensor processes of 25):
   lockstep throughput with per-process CPU (``/proc/<pid>/stat`` utime + stime), then the highest
   real-time rate that holds.

A rate *holds* when fusion reports no deadline miss, fused every step, the observer saw every fused
estimate, the p99 latency is below one period and the plant kept its rate (>= 95 %). Fusion's
deadline is ``--deadline-frac`` (0.5) of the period: the fused input must be out with half a period
left for the plant.

Latency is measured from outside (the services are not instrumented): an observer Zenoh session in
this process subscribes to the streams and stamps arrival with ``time.perf_counter_ns`` (one host,
one clock). It adds one router -> observer hop to every stamp, which cancels in differences. It is
itself a subscriber the router must serve: in lockstep it takes every reading and estimate (for the
hop split); in real time only the first reading of each step and the fused estimate (two messages
per step), to disturb the run as little as possible.

Every process runs with BLAS pinned to one thread (OMP/OPENBLAS/MKL_NUM_THREADS=1, set in this
process and passed to every child): many small matrices, several processes on two cores. Every
process listens or connects on 127.0.0.1 only, is started with ``start_new_session=True``, and is
stopped with SIGINT, then SIGKILL of its process group, in a ``finally`` (also on errors and
SIGTERM). Results: a table on stdout and ``runs/bench/distributed.json``.

Run: ``python -m bench.distributed`` (about 5 minutes), ``--quick`` (about 1.5 minutes),
``--smoke`` (floor with 100 round trips and 50 lockstep steps only; for the test suite).
"""

from __future__ import annotations

import os

_BLAS_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
for _var, _value in _BLAS_ENV.items():
    os.environ.setdefault(_var, _value)

import argparse
import json
import math
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any

import numpy as np
import zenoh

from bench import zenoh_floor
from mtd.defender import DefenderConfig
from mtd.keys import load_root, schedule_secret
from mtd.model import Model, paper_model, save_model
from mtd.schedule import Schedule
from mtd.sim import simulate
from services.common import READY_MARKER, zenoh_config
from services.protocol import Topics, raw_header
from services.recording import read_jsonl

REPO_ROOT = Path(__file__).resolve().parents[1]
PYTHON = sys.executable
CLK_TCK = os.sysconf("SC_CLK_TCK")
SEED = 1
PROFILED = {"services.plant", "services.sensor", "services.fusion"}
HOPS = 3  # sequential one-way hops per lockstep step: reading, estimate, fused


class BenchError(RuntimeError):
    """A service did not come up, or a run did not finish."""


# ---- processes ------------------------------------------------------------------------------------


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def cpu_seconds(pid: int) -> float:
    """utime + stime of one process (all its threads), in seconds; NaN if it is gone."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as handle:
            raw = handle.read().decode("ascii", "replace")
    except (FileNotFoundError, ProcessLookupError):
        return math.nan
    fields = raw[raw.rfind(")") + 2:].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK  # fields 14 and 15 of stat(5)


@dataclass
class Proc:
    name: str
    popen: subprocess.Popen[bytes]
    out: Path
    err: Path

    def ready(self) -> bool:
        return self.out.exists() and READY_MARKER in self.out.read_text(errors="replace")

    def tail(self, chars: int = 2000) -> str:
        return self.err.read_text(errors="replace")[-chars:] if self.err.exists() else ""


@dataclass
class Cluster:
    """Processes of this benchmark: spawned in their own session, stopped by pid, SIGINT then SIGKILL."""

    work: Path
    switch_interval_s: float | None = None  # diagnostic: sys.setswitchinterval in every service
    profile_dir: Path | None = None          # diagnostic: plant, sensors, fusion under cProfile
    procs: list[Proc] = field(default_factory=list)

    def spawn(self, name: str, argv: Sequence[str]) -> Proc:
        if self.switch_interval_s is not None and argv[0] == "-m" and argv[1].startswith("services."):
            # Same service, same arguments, only the interpreter's GIL switch interval changed.
            code = (f"import runpy, sys; sys.setswitchinterval({self.switch_interval_s!r}); "
                    f"sys.argv = {[argv[1], *argv[2:]]!r}; runpy.run_module({argv[1]!r}, run_name='__main__')")
            argv = ["-c", code]
        elif self.profile_dir is not None and argv[0] == "-m" and argv[1] in PROFILED:
            self.profile_dir.mkdir(parents=True, exist_ok=True)
            argv = ["-m", "bench.profiled", str(self.profile_dir / f"{name}.prof"), *argv[1:]]
        out, err = self.work / f"{name}.out", self.work / f"{name}.log"
        env = {**os.environ, **_BLAS_ENV, "PYTHONPATH": str(REPO_ROOT)}
        with open(out, "wb") as fo, open(err, "wb") as fe:
            popen = subprocess.Popen([PYTHON, *argv], stdout=fo, stderr=fe, stdin=subprocess.DEVNULL,
                                     cwd=REPO_ROOT, env=env, start_new_session=True)
        proc = Proc(name, popen, out, err)
        self.procs.append(proc)
        return proc

    def wait_ready(self, procs: Sequence[Proc], timeout: float = 60.0) -> None:
        deadline = time.monotonic() + timeout
        pending = list(procs)
        while pending:
            for proc in list(pending):
                if proc.ready():
                    pending.remove(proc)
                elif proc.popen.poll() is not None:
                    raise BenchError(f"{proc.name} exited with {proc.popen.returncode}:\n{proc.tail()}")
            if pending and time.monotonic() > deadline:
                raise BenchError(f"not ready after {timeout:g} s: {[p.name for p in pending]}")
            if pending:
                time.sleep(0.05)

    def stop(self, proc: Proc, timeout: float = 10.0) -> int | None:
        if proc.popen.poll() is None:
            try:
                os.killpg(proc.popen.pid, signal.SIGINT)
                proc.popen.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                pass
            except ProcessLookupError:
                pass
        if proc.popen.poll() is None:
            try:
                os.killpg(proc.popen.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            proc.popen.wait(timeout=5.0)
        if proc in self.procs:
            self.procs.remove(proc)
        return proc.popen.returncode

    def stop_all(self) -> None:
        for proc in reversed(list(self.procs)):
            self.stop(proc)


def _sigterm(signum: int, frame: FrameType | None) -> None:
    raise SystemExit(128 + signum)  # unwinds through the finally blocks that stop the processes


# ---- statistics -----------------------------------------------------------------------------------


def pct(values: Sequence[float] | np.ndarray, q: float) -> float:
    arr = np.asarray(values, float)
    return float(np.percentile(arr, q)) if arr.size else math.nan


def summary_ms(values_ns: Sequence[float] | np.ndarray) -> dict[str, float]:
    arr = np.asarray(values_ns, float) / 1e6
    if not arr.size:
        return {"p50": math.nan, "p99": math.nan, "p99.9": math.nan, "mean": math.nan, "max": math.nan, "n": 0}
    return {"p50": pct(arr, 50), "p99": pct(arr, 99), "p99.9": pct(arr, 99.9), "mean": float(arr.mean()),
            "max": float(arr.max()), "n": int(arr.size)}


# ---- observer -------------------------------------------------------------------------------------


class Observer:
    """Stamps arrivals of chosen streams with ``perf_counter_ns`` (callback only appends)."""

    def __init__(self, session: zenoh.Session, streams: dict[str, str]) -> None:
        self.events: list[tuple[int, str, bytes]] = []
        self.counts: dict[str, int] = dict.fromkeys(streams, 0)
        # Direct callbacks (on the Zenoh network thread, no Python thread in between): the stamp is taken
        # when the sample arrives, and the observer costs the shared cores one thread wake-up less per sample.
        self.subs = [session.declare_subscriber(key, zenoh.handlers.Callback(self._callback(tag), indirect=False))
                     for tag, key in streams.items()]

    def _callback(self, tag: str) -> Callable[[zenoh.Sample], None]:
        events, counts = self.events, self.counts

        def on_sample(sample: zenoh.Sample) -> None:
            events.append((time.perf_counter_ns(), tag, sample.payload.to_bytes()))
            counts[tag] += 1

        return on_sample

    def close(self) -> None:
        for sub in self.subs:
            sub.undeclare()
        self.subs = []

    def by_step(self) -> dict[str, dict[int, list[int]]]:
        """tag -> step -> arrival times (ns), decoded after the run."""
        out: dict[str, dict[int, list[int]]] = {}
        for t, tag, payload in list(self.events):
            head = raw_header(payload)
            if head is not None:
                out.setdefault(tag, {}).setdefault(head[0], []).append(t)
        return out


# ---- deployments ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class World:
    model_path: Path
    keys: Path
    model: Model
    per_process: int        # sensors per sensor process: one host (one key file, one message per step) each


def hosts_of(m: int, per_process: int) -> list[tuple[str, int, int]]:
    """``(host, first, last)`` of the sensor processes: ``h<first>`` hosts sensors first..last."""
    return [(f"h{lo}", lo, min(m, lo + per_process) - 1) for lo in range(0, m, per_process)]


def make_world(work: Path, groups: int, per_process: int = 5) -> World:
    model = paper_model(0, sensor_groups=groups)
    work.mkdir(parents=True, exist_ok=True)
    path = work / f"model-{model.m}.npz"
    save_model(model, path)
    keys = work / f"keys-{model.m}-{per_process}"
    if not keys.exists():
        hosts = [arg for h, lo, hi in hosts_of(model.m, per_process) for arg in ("--host", f"{h}={lo}-{hi}")]
        subprocess.run([PYTHON, "-m", "cli", "keys", "init", str(keys), *hosts],
                       check=True, cwd=REPO_ROOT, capture_output=True, timeout=120,
                       env={**os.environ, "PYTHONPATH": str(REPO_ROOT)})
    return World(path, keys, model, per_process)


@dataclass
class RunResult:
    observed: dict[str, dict[int, list[int]]]
    records: list[dict[str, Any]]
    final: dict[str, Any]
    cpu: dict[str, float]       # process -> CPU seconds over the run
    wall_s: float
    plant_code: int | None
    probe: dict[str, Any] | None = None  # bench.stall_probe's result (real-time runs)


def run_topology(cluster: Cluster, session: zenoh.Session, endpoint: str, world: World, *, name: str,
                 mode: str, steps: int, per_process: int, rate: float = 0.0, deadline_ms: float = 0.0,
                 streams: str = "full", timeout_s: float = 600.0, probe: bool = False) -> RunResult:
    """Start scheduler, fusion, sensors and plant under deployment ``name``, run ``steps``, stop them.

    ``probe``: also run ``bench.stall_probe`` from just before the plant starts to after it stops, so
    the machine's own stalls during the run can be set against the deadline misses.
    """
    m, k = str(world.model_path), str(world.keys)
    run_dir = cluster.work / name
    if run_dir.exists():
        shutil.rmtree(run_dir)
    run_dir.mkdir(parents=True)
    record = run_dir / "fused.jsonl"
    common = ["--deployment", name, "--connect", endpoint]
    topics = Topics(name)
    names = world.model.sensor_names
    started: list[Proc] = []
    observer: Observer | None = None
    try:
        sched = cluster.spawn(f"{name}.scheduler", ["-m", "services.scheduler", "--model", m, "--keys", k,
                                                    "--lead", "2", *common])
        started.append(sched)
        cluster.wait_ready([sched])
        fusion_args = ["--mode", mode, "--feedback", "--record", str(record)]
        if mode == "realtime":
            fusion_args += ["--deadline-ms", f"{deadline_ms:g}"]
        fusion = cluster.spawn(f"{name}.fusion", ["-m", "services.fusion", "--model", m, "--keys", k,
                                                  *fusion_args, *common])
        if per_process != world.per_process:
            raise BenchError(f"the keys of this world are for hosts of {world.per_process} sensors, not {per_process}")
        sensors = []
        for host, lo, hi in hosts_of(world.model.m, per_process):
            sensors.append(cluster.spawn(f"{name}.sensors-{lo}-{hi}", ["-m", "services.sensor", "--model", m,
                                                                       "--keys", k, "--host", host,
                                                                       "--ids", f"{lo}-{hi}", *common]))
        started += [fusion, *sensors]
        cluster.wait_ready([fusion, *sensors])
        if streams == "full":
            wanted = {"reading": f"{topics.prefix}/plant/reading/*", "estimate": topics.estimates,
                      "fused": topics.fused}
        else:
            wanted = {"reading": topics.reading(names[0]), "fused": topics.fused}
        observer = Observer(session, wanted)
        plant_args = ["--seed", str(SEED), "--steps", str(steps), "--mode", mode]
        if mode == "realtime":
            plant_args += ["--rate", f"{rate:g}"]
        services = {"fusion": fusion, **{p.name.split(".", 1)[1]: p for p in sensors}, "scheduler": sched}
        probe_proc = (cluster.spawn(f"{name}.probe", ["-m", "bench.stall_probe", "--out", str(run_dir / "probe.json")])
                      if probe else None)
        if probe_proc is not None:
            started.append(probe_proc)
        plant = cluster.spawn(f"{name}.plant", ["-m", "services.plant", "--model", m, "--keys", k, *plant_args,
                                                *common, "--record", str(run_dir / "truth.jsonl")])
        started.append(plant)
        services["plant"] = plant

        def sample() -> dict[str, float]:
            cpu = {key: cpu_seconds(p.popen.pid) for key, p in services.items()}
            cpu["router"] = cpu_seconds(ROUTER_PID[0])
            cpu["observer"] = cpu_seconds(os.getpid())
            return cpu

        # CPU and wall time are counted from the first fused estimate seen (start-up excluded) to the
        # last sample before the plant exits (at most 50 ms before).
        cpu0: dict[str, float] | None = None
        cpu1: dict[str, float] = {}
        t0 = t1 = time.monotonic()
        deadline = time.monotonic() + timeout_s
        while plant.popen.poll() is None:
            if time.monotonic() > deadline:
                raise BenchError(f"{name}: plant still running after {timeout_s:g} s")
            if cpu0 is None and observer.counts.get("fused", 0) > 0:
                cpu0, t0 = sample(), time.monotonic()
            elif cpu0 is not None:
                snap = sample()
                if math.isfinite(snap["plant"]):
                    cpu1, t1 = snap, time.monotonic()
            time.sleep(0.05)
        wall = t1 - t0
        if plant.popen.returncode != 0:
            raise BenchError(f"{name}: plant exited with {plant.popen.returncode}:\n{plant.tail()}")
        wait_until = time.monotonic() + 30.0
        while time.monotonic() < wait_until:
            if record.exists() and sum(1 for r in read_jsonl(record) if "k" in r) >= steps:
                break
            time.sleep(0.1)
        time.sleep(0.2)  # the last fused estimate may still be on its way to the observer
        observer.close()
        for proc in reversed(started):
            cluster.stop(proc)
        probe_result = None
        if probe_proc is not None:
            try:
                probe_result = json.loads((run_dir / "probe.json").read_text())
            except (OSError, ValueError) as err:
                raise BenchError(f"{name}: stall probe wrote no result ({err}):\n{probe_proc.tail()}") from err
        lines = read_jsonl(record) if record.exists() else []
        records = [r for r in lines if "k" in r]
        final = next((r for r in reversed(lines) if r.get("final")), {})
        cpu = {key: cpu1[key] - cpu0[key] for key in cpu1} if cpu0 and cpu1 else {}
        return RunResult(observer.by_step(), records, final, cpu, wall, plant.popen.returncode, probe_result)
    finally:
        if observer is not None:
            observer.close()
        for proc in reversed(started):
            cluster.stop(proc)


ROUTER_PID = [0]


# ---- figures --------------------------------------------------------------------------------------


def floor_figures(cluster: Cluster, session: zenoh.Session, endpoint: str, rounds: int) -> dict[str, Any]:
    out: dict[str, Any] = {"rounds": rounds, "payload_bytes": 64}
    for handler in zenoh_floor.HANDLERS:
        prefix = f"bench/floor/{handler}"
        pong = cluster.spawn(f"pong-{handler}", ["-m", "bench.zenoh_floor", "--connect", endpoint, "--prefix", prefix,
                                                 "--handler", handler])
        try:
            cluster.wait_ready([pong])
            rtt = zenoh_floor.ping(session, prefix, handler, rounds)
            session.put(f"{prefix}/ping", zenoh_floor.STOP)
            pong.popen.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            pass
        finally:
            cluster.stop(pong)
        out[handler] = {"rtt_ms": summary_ms(rtt)}
    out["hop_ms"] = out["channel"]["rtt_ms"]["p50"] / 2
    out["hop_inbox_ms"] = out["inbox"]["rtt_ms"]["p50"] / 2
    return out


def skeleton_figures(cluster: Cluster, endpoint: str, steps: int, batch: bool = False) -> dict[str, Any]:
    """The lockstep message pattern of 10 sensors in 2 processes with no work (``bench.skeleton``).

    ``batch``: the what-if of one estimate message per sensors process instead of one per sensor.
    """
    tag = "skeleton-batched" if batch else "skeleton"
    prefix, out = f"bench/{tag}", cluster.work / f"{tag}.json"
    common = ["-m", "bench.skeleton", "--connect", endpoint, "--prefix", prefix, *(["--batch"] if batch else [])]
    procs = [cluster.spawn(f"{tag}.fusion", [*common, "--role", "fusion", "--sensors", "10"]),
             cluster.spawn(f"{tag}.sensors-0-4", [*common, "--role", "sensors", "--ids", "0-4"]),
             cluster.spawn(f"{tag}.sensors-5-9", [*common, "--role", "sensors", "--ids", "5-9"])]
    try:
        cluster.wait_ready(procs)
        skip = min(50, steps // 5)
        plant = cluster.spawn(f"{tag}.plant", [*common, "--role", "plant", "--sensors", "10", "--steps", str(steps),
                                               "--skip", str(skip), "--out", str(out)])
        procs.append(plant)
        try:
            code = plant.popen.wait(timeout=120 + steps * 0.05)
        except subprocess.TimeoutExpired as err:
            raise BenchError(f"skeleton plant still running:\n{plant.tail()}") from err
        if code != 0 or not out.exists():
            raise BenchError(f"skeleton plant exited with {code}:\n{plant.tail()}")
        return json.loads(out.read_text())
    finally:
        for proc in reversed(procs):
            cluster.stop(proc)


def in_process_compute(world: World, steps: int) -> float:
    """Seconds per step of ``mtd.sim.simulate`` (plant, all reduced filters, defender) for the same steps."""
    secret = schedule_secret(load_root(world.keys / "root.key"))
    model = world.model
    modes = Schedule(secret, model.n_modes, model.epoch_length, model.n).modes(steps)
    best = math.inf
    for _ in range(2):
        t0 = time.perf_counter()
        simulate(model, modes, seed=SEED, config=DefenderConfig(feedback=True), feedback=True)
        best = min(best, (time.perf_counter() - t0) / steps)
    return best


def cpu_share(res: RunResult) -> dict[str, float]:
    """CPU seconds per wall second (1.0 = one core busy) of each process over the run."""
    if res.wall_s <= 0:
        return {}
    return {key: round(value / res.wall_s, 3) for key, value in res.cpu.items()}


def lockstep_figures(res: RunResult, m: int, skip: int) -> dict[str, Any]:
    obs = res.observed
    fused = obs.get("fused", {})
    readings = obs.get("reading", {})
    ests = obs.get("estimate", {})
    light = not ests  # the observer took only the first sensor's reading and the fused estimate
    ks = sorted(k for k in fused if k >= skip and k + 1 in readings and (light or k in ests) and k in readings)
    split = {"publish_readings": [], "reading_to_first_estimate": [], "estimate_spread": [],
             "reading_to_last_estimate": [], "last_estimate_to_fused": [], "fused_to_next_reading": [], "step": []}
    for k in ks:
        if light:
            split["step"].append(min(readings[k + 1]) - min(readings[k]))
            split["fused_to_next_reading"].append(min(readings[k + 1]) - min(fused[k]))
            continue
        r0, r_last = min(readings[k]), max(readings[k])
        e_last, f = max(ests[k]), min(fused[k])
        split["publish_readings"].append(r_last - r0)
        split["reading_to_first_estimate"].append(min(ests[k]) - r0)
        split["estimate_spread"].append(e_last - min(ests[k]))
        split["reading_to_last_estimate"].append(e_last - r0)
        split["last_estimate_to_fused"].append(f - e_last)
        split["fused_to_next_reading"].append(min(readings[k + 1]) - f)
        split["step"].append(min(readings[k + 1]) - r0)
    first, last = min(fused[ks[0]]), min(fused[ks[-1]])
    steps_per_s = (len(ks) - 1) / ((last - first) / 1e9) if len(ks) > 1 else math.nan
    window_steps = res.wall_s * steps_per_s  # steps inside the CPU sampling window
    # Estimate messages per step as the observer counted them (one per sensor host since issue 11, one
    # per sensor before); a light observer does not take them, so it is None there.
    est_msgs = float(np.mean([len(ests[k]) for k in ks])) if ests and ks else None
    # input, m readings, the estimate messages, fused (+ the observer's copies)
    messages = m + (est_msgs if est_msgs is not None else math.nan) + 2
    return {"steps": len(res.records), "measured_steps": len(ks), "steps_per_s": steps_per_s,
            "estimate_messages_per_step": est_msgs,
            "step_ms": 1e3 / steps_per_s if steps_per_s else math.nan,
            "split_ms": {key: summary_ms(v) for key, v in split.items()},
            "cpu_cores": cpu_share(res), "wall_s": res.wall_s, "messages_per_step": messages,
            "router_us_per_message": 1e6 * res.cpu.get("router", math.nan) / (window_steps * messages)
            if window_steps > 0 else math.nan,
            "cpu_ms_per_step": {key: 1e3 * v / window_steps for key, v in res.cpu.items()} if window_steps > 0
            else {}}


def realtime_figures(res: RunResult, rate: float, steps: int, deadline_ms: float, skip: int) -> dict[str, Any]:
    obs = res.observed
    fused, readings = obs.get("fused", {}), obs.get("reading", {})
    ks = sorted(k for k in fused if k >= skip and k in readings)
    lat = [min(fused[k]) - min(readings[k]) for k in ks]
    r_ks = sorted(k for k in readings if k >= skip)
    achieved = ((len(r_ks) - 1) / ((min(readings[r_ks[-1]]) - min(readings[r_ks[0]])) / 1e9)
                if len(r_ks) > 1 else math.nan)
    misses = res.final.get("deadline_misses")
    if misses is None:
        misses = sum(1 for r in res.records if r.get("deadline_miss"))
    lat_ms = summary_ms(lat)
    period_ms = 1e3 / rate
    steps_done = int(res.final.get("steps_done", len(res.records)))
    fused_seen = sum(1 for k in fused if k < steps)
    holds = bool(misses == 0 and steps_done >= steps and fused_seen >= steps and lat_ms["p99"] < period_ms
                 and achieved >= 0.95 * rate)
    fig = {"rate_hz": rate, "steps": steps, "deadline_ms": deadline_ms, "latency_ms": lat_ms,
           "deadline_misses": int(misses), "steps_done": steps_done, "fused_seen": fused_seen,
           "achieved_rate_hz": achieved, "holds": holds, "cpu_cores": cpu_share(res), "wall_s": res.wall_s,
           "late": int(res.final.get("late", 0))}
    if res.probe is not None:
        miss_ks = [r["k"] for r in res.records if r.get("deadline_miss")]
        fig["stalls"] = stall_figures(res.probe, miss_ks, readings, deadline_ms)
    return fig


def stall_figures(probe: dict[str, Any], miss_ks: Sequence[int], readings: dict[int, list[int]],
                  deadline_ms: float) -> dict[str, Any]:
    """The stall probe's gaps, and how many deadline misses had one inside their step's window.

    A step's window is [first reading seen - 1 ms, first reading seen + deadline]; a gap [start,
    start + length] inside it means the machine left a sleeping process without CPU while that step
    was being computed. It only shows what the probe's own core saw (two cores here), so it is a
    lower bound on how many misses met a machine stall.
    """
    gaps = sorted((int(a), int(g)) for a, g in probe.get("gaps", []))
    lengths = np.array([g / 1e6 for _, g in gaps]) if gaps else np.zeros(0)
    starts = np.array([a for a, _ in gaps], dtype=np.int64)
    ends = np.array([a + g for a, g in gaps], dtype=np.int64)

    def stalled(k: int) -> bool:
        lo, hi = min(readings[k]) - 1_000_000, min(readings[k]) + int(deadline_ms * 1e6)
        # gaps sorted by start; those starting before hi, any of them ending after lo
        i = int(np.searchsorted(starts, hi))
        return bool(i and (ends[:i] > lo).any())

    checked = [k for k in miss_ks if k in readings]
    with_stall = sum(stalled(k) for k in checked)
    # The same test on every step is the chance of a stall falling into a window at random.
    every = list(readings)
    share = sum(stalled(k) for k in every) / len(every) if every and gaps else 0.0
    duration = float(probe.get("duration_s", 0.0))
    return {"probe_s": duration, "over_2ms": int((lengths > 2).sum()), "over_3ms": int((lengths > 3).sum()),
            "over_5ms": int((lengths > 5).sum()), "max_ms": float(lengths.max()) if len(lengths) else 0.0,
            "steal_ticks": int(probe.get("steal_ticks", -1)), "misses_with_stall": with_stall,
            "misses_checked": len(checked), "steps_with_stall_share": share}


# ---- main -----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Plan:
    floor_rounds: int
    lock_steps: int
    rt_steps: int | None          # 10 sensors at 100 Hz; None: skip real time
    sweep_rates: tuple[float, ...]       # tried upward if 100 Hz holds
    sweep_down_rates: tuple[float, ...]  # tried downward if it does not
    sweep_s: float
    lock100_steps: int | None     # None: skip 100 sensors
    rt100_rates: tuple[float, ...]
    rt100_s: float
    deadline_frac: float


def plan_from(args: argparse.Namespace) -> Plan:
    if args.smoke:
        return Plan(100, args.lock_steps or 50, None, (), (), 0, None, (), 0, args.deadline_frac)
    if args.quick:
        return Plan(2000, args.lock_steps or 300, args.rt_steps or 1000, (200, 400, 800), (50, 25, 10), 3.0, 40, (100, 50, 20, 10, 5, 2), 4.0,
                    args.deadline_frac)
    return Plan(2000, args.lock_steps or 1000, args.rt_steps or 10_000, (200, 400, 800), (50, 25, 10), 5.0, 100, (100, 50, 20, 10, 5, 2), 8.0,
                args.deadline_frac)


def realtime_run(cluster: Cluster, session: zenoh.Session, endpoint: str, world: World, name: str, rate: float,
                 steps: int, per_process: int, frac: float) -> dict[str, Any]:
    deadline_ms = round(frac * 1e3 / rate, 3)
    res = run_topology(cluster, session, endpoint, world, name=name, mode="realtime", steps=steps,
                       per_process=per_process, rate=rate, deadline_ms=deadline_ms, streams="light",
                       timeout_s=steps / rate * 3 + 60, probe=True)
    fig = realtime_figures(res, rate, steps, deadline_ms, skip=min(10, steps // 10))
    print(f"  {name}: {rate:g} Hz x {steps}: latency p50 {fig['latency_ms']['p50']:.2f} ms, "
          f"p99 {fig['latency_ms']['p99']:.2f} ms, misses {fig['deadline_misses']}, "
          f"achieved {fig['achieved_rate_hz']:.1f} Hz -> {'holds' if fig['holds'] else 'does not hold'}", flush=True)
    st = fig.get("stalls")
    if st:
        print(f"    machine stalls seen by a sleeping probe: {st['over_2ms']} > 2 ms, {st['over_3ms']} > 3 ms, "
              f"{st['over_5ms']} > 5 ms (max {st['max_ms']:.1f} ms), steal {st['steal_ticks']} ticks; "
              f"{st['misses_with_stall']} of {st['misses_checked']} misses had one in their window "
              f"(of all steps: {100 * st['steps_with_stall_share']:.1f} %)", flush=True)
    return fig


def run(args: argparse.Namespace) -> dict[str, Any]:
    plan = plan_from(args)
    work = Path(args.work)
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    interval = args.switch_interval_ms / 1e3 if args.switch_interval_ms else None
    cluster = Cluster(work, interval, Path(args.profile) if args.profile else None)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    result: dict[str, Any] = {"machine": {"cores": os.cpu_count(), "blas_threads": 1, "python": sys.version.split()[0],
                                          "zenoh": getattr(zenoh, "__version__", "?")},
                              "mode": "smoke" if args.smoke else "quick" if args.quick else "full",
                              "deadline_frac": plan.deadline_frac, "router": endpoint,
                              "switch_interval_ms": args.switch_interval_ms or None}
    try:
        router = cluster.spawn("router", ["-m", "services.router", "--listen", endpoint, "--deployment", "bench"])
        cluster.wait_ready([router])
        ROUTER_PID[0] = router.popen.pid
        with zenoh.open(zenoh_config(connect=[endpoint])) as session:
            print(f"floor: {plan.floor_rounds} round trips through the router at {endpoint}", flush=True)
            result["floor"] = floor_figures(cluster, session, endpoint, plan.floor_rounds)

            w10 = make_world(work, 2)
            print(f"lockstep, 10 sensors: {plan.lock_steps} steps", flush=True)
            res = run_topology(cluster, session, endpoint, w10, name="lock10", mode="lockstep",
                               steps=plan.lock_steps, per_process=5, timeout_s=600)
            lock = lockstep_figures(res, 10, skip=min(20, plan.lock_steps // 5))
            lock["compute_ms"] = 1e3 * in_process_compute(w10, plan.lock_steps)
            hop = result["floor"]["hop_ms"]
            lock["hops"] = HOPS
            lock["goal_ms"] = 3 * hop * HOPS + lock["compute_ms"]
            lock["network_share_ms"] = lock["step_ms"] - lock["compute_ms"]
            lock["network_over_floor_hops"] = lock["network_share_ms"] / (hop * HOPS)
            lock["step_over_floor_hops_plus_compute"] = lock["step_ms"] / (hop * HOPS + lock["compute_ms"])
            result["lockstep10"] = lock
            # The observer above takes 21 extra deliveries per step on the same two cores (to split the
            # step by hop); the same run with it taking only two streams is the figure for the goal.
            res = run_topology(cluster, session, endpoint, w10, name="lock10-light", mode="lockstep",
                               steps=plan.lock_steps, per_process=5, timeout_s=600, streams="light")
            light = lockstep_figures(res, 10, skip=min(20, plan.lock_steps // 5))
            light["goal_ms"] = lock["goal_ms"]
            light["step_over_floor_hops_plus_compute"] = light["step_ms"] / (hop * HOPS + lock["compute_ms"])
            light["network_over_floor_hops"] = (light["step_ms"] - lock["compute_ms"]) / (hop * HOPS)
            result["lockstep10_light"] = light
            # The same messages with no work in any process: what the design's messages alone cost.
            skel = skeleton_figures(cluster, endpoint, plan.lock_steps)
            skel["work_on_path_ms"] = light["step_ms"] - skel["step_ms"]["mean"]
            result["skeleton10"] = skel
            batched = skeleton_figures(cluster, endpoint, plan.lock_steps, batch=True)
            result["skeleton10_batched"] = batched
            print(f"  skeleton (same messages, no work): mean step {skel['step_ms']['mean']:.3f} ms; "
                  f"with one estimate message per sensors process: {batched['step_ms']['mean']:.3f} ms", flush=True)

            if plan.rt_steps:
                print(f"real time, 10 sensors: 100 Hz x {plan.rt_steps}", flush=True)
                result["realtime10"] = realtime_run(cluster, session, endpoint, w10, "rt10-100", 100.0,
                                                    plan.rt_steps, 5, plan.deadline_frac)
                sweep = []
                rates = plan.sweep_rates if result["realtime10"]["holds"] else plan.sweep_down_rates
                for rate in rates:
                    steps = max(50, int(rate * plan.sweep_s))
                    fig = realtime_run(cluster, session, endpoint, w10, f"rt10-{rate:g}", rate, steps, 5,
                                       plan.deadline_frac)
                    sweep.append(fig)
                    if fig["holds"] != result["realtime10"]["holds"]:
                        break  # upward: the first that fails; downward: the first that holds
                result["sweep10"] = sweep
                held = [f["rate_hz"] for f in [result["realtime10"], *sweep] if f["holds"]]
                result["max_rate10_hz"] = max(held) if held else None

            if plan.lock100_steps:
                w100 = make_world(work, 20, per_process=25)
                print(f"lockstep, 100 sensors (4 processes of 25): {plan.lock100_steps} steps", flush=True)
                res = run_topology(cluster, session, endpoint, w100, name="lock100", mode="lockstep",
                                   steps=plan.lock100_steps, per_process=25, timeout_s=900)
                lock100 = lockstep_figures(res, 100, skip=min(10, plan.lock100_steps // 5))
                lock100["compute_ms"] = 1e3 * in_process_compute(w100, min(plan.lock100_steps, 60))
                result["lockstep100"] = lock100
                print(f"  {lock100['steps_per_s']:.1f} steps/s, compute {lock100['compute_ms']:.1f} ms/step, "
                      f"CPU {lock100['cpu_cores']}", flush=True)
                tries = []
                for rate in plan.rt100_rates:
                    if rate > 0.9 * lock100["steps_per_s"]:
                        continue
                    steps = max(20, int(rate * plan.rt100_s))
                    fig = realtime_run(cluster, session, endpoint, w100, f"rt100-{rate:g}", rate, steps, 25,
                                       plan.deadline_frac)
                    tries.append(fig)
                    if fig["holds"]:
                        break
                result["realtime100"] = tries
                held = [f["rate_hz"] for f in tries if f["holds"]]
                result["max_rate100_hz"] = max(held) if held else None
    finally:
        cluster.stop_all()
    return result


# ---- goals (issue 11) --------------------------------------------------------------------------------

#: The goals of issue 11, each judged from figures measured in the same run.
RT10_P99_TARGET_MS = 5.0          # 10 sensors at 100 Hz: p99 first reading seen -> fused estimate seen
LOCKSTEP_COMPUTE_FACTOR = 1.5     # lockstep mean step <= skeleton mean step + 1.5 x in-process compute
SENSORS100_RATE_TARGET_HZ = 100.0
SENSORS100_P99_TARGET_MS = 10.0


def _goal(value: float | None, target: float, met: bool, **extra: Any) -> dict[str, Any]:
    if isinstance(value, float) and not math.isfinite(value):
        value = None
    return {"value": value, "target": target, "met": bool(met and value is not None), **extra}


def goals(r: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """The ``goals`` map: one entry per goal of issue 11, ``{"value", "target", "met"}``.

    A goal whose figure was not measured in this run (a ``--smoke`` run, or 100 sensors never tried at
    100 Hz because lockstep could not reach it) has value None and is not met: nothing is carried over
    from another run. Unexplained misses are the deadline misses with no stall of the sleeping probe
    inside their step's window (``stall_figures``).
    """
    out: dict[str, dict[str, Any]] = {}
    rt = r.get("realtime10")
    if rt is not None:
        p99 = rt["latency_ms"]["p99"]
        out["rt100_p99_ms"] = _goal(p99, RT10_P99_TARGET_MS, p99 < RT10_P99_TARGET_MS,
                                    p999=rt["latency_ms"].get("p99.9"), max=rt["latency_ms"].get("max"))
        st = rt.get("stalls") or {}
        misses = int(rt["deadline_misses"])
        explained = int(st.get("misses_with_stall", 0))
        # misses_checked excludes misses whose step has no reading seen; those count as unexplained
        unexplained = misses - explained
        out["rt100_unexplained_misses"] = _goal(unexplained, 0, unexplained == 0, misses=misses,
                                                explained=explained, probe_max_ms=st.get("max_ms"))
    else:
        out["rt100_p99_ms"] = _goal(None, RT10_P99_TARGET_MS, False)
        out["rt100_unexplained_misses"] = _goal(None, 0, False)
    light, lock, skel = r.get("lockstep10_light"), r.get("lockstep10"), r.get("skeleton10")
    if light and lock and skel:
        bound = skel["step_ms"]["mean"] + LOCKSTEP_COMPUTE_FACTOR * lock["compute_ms"]
        ratio = light["step_ms"] / bound
        out["lockstep_vs_skeleton"] = _goal(ratio, 1.0, ratio <= 1.0, step_ms=light["step_ms"], bound_ms=bound,
                                            skeleton_ms=skel["step_ms"]["mean"], compute_ms=lock["compute_ms"])
    else:
        out["lockstep_vs_skeleton"] = _goal(None, 1.0, False)
    tries = r.get("realtime100") or []
    best = r.get("max_rate100_hz")
    out["sensors100_rt_hz"] = _goal(best, SENSORS100_RATE_TARGET_HZ,
                                    best is not None and best >= SENSORS100_RATE_TARGET_HZ,
                                    lockstep_steps_per_s=(r.get("lockstep100") or {}).get("steps_per_s"))
    at100 = [f for f in tries if f["rate_hz"] == SENSORS100_RATE_TARGET_HZ]
    if at100:
        f = at100[0]
        p99 = f["latency_ms"]["p99"]
        st = f.get("stalls") or {}
        unexplained = int(f["deadline_misses"]) - int(st.get("misses_with_stall", 0))
        out["sensors100_p99_ms"] = _goal(p99, SENSORS100_P99_TARGET_MS,
                                         p99 < SENSORS100_P99_TARGET_MS and unexplained == 0,
                                         unexplained_misses=unexplained)
    else:
        out["sensors100_p99_ms"] = _goal(None, SENSORS100_P99_TARGET_MS, False,
                                         why="100 sensors not run at 100 Hz (lockstep slower than 90 Hz)"
                                         if r.get("lockstep100") else "100 sensors not run")
    return out


def print_goals(g: dict[str, dict[str, Any]]) -> None:
    print()
    print(f"{'goal (issue 11)':<30} {'value':>10} {'target':>10}  met")
    for name, e in g.items():
        v = e["value"]
        vs = "-" if v is None else (format(v, ".3g") if isinstance(v, float) else str(v))
        print(f"{name:<30} {vs:>10} {e['target']!s:>10}  {'yes' if e['met'] else 'NO'}")


def _f(x: Any, fmt: str = ".2f") -> str:
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, fmt)


def print_table(r: dict[str, Any]) -> None:
    fl = r["floor"]
    print()
    print(f"distributed benchmark ({r['mode']}), {r['machine']['cores']} cores, BLAS pinned to 1 thread per process")
    print(f"{'figure':<58} {'value':>12}")
    rows: list[tuple[str, str]] = []
    for h in zenoh_floor.HANDLERS:
        t = fl[h]["rtt_ms"]
        rows.append((f"floor RTT ({h}) p50 / p99 [ms]", f"{_f(t['p50'], '.3f')} / {_f(t['p99'], '.3f')}"))
    lock = r["lockstep10"]
    sp = lock["split_ms"]
    light = r.get("lockstep10_light")
    if light:
        rows += [
            ("lockstep 10 sensors (observer on 2 streams): steps/s", _f(light["steps_per_s"], ".0f")),
            ("  mean step / step p50 [ms]", f"{_f(light['step_ms'], '.3f')} / {_f(light['split_ms']['step']['p50'], '.3f')}"),
            ("  in-process compute per step [ms]", _f(lock["compute_ms"], ".3f")),
            (f"  goal 3 x hop x {HOPS} + compute [ms]", _f(light["goal_ms"], ".3f")),
            ("  goal (mean step <= goal)", "met" if light["step_ms"] <= light["goal_ms"] else "NOT met"),
            ("  (step - compute) / (hop x hops)  (goal <= 3)", _f(light["network_over_floor_hops"], ".1f")),
            ("  CPU cores: fusion / sensors / plant / router",
             " / ".join(_f(light["cpu_cores"].get(k), ".2f") for k in ("fusion", "sensors-0-4", "plant", "router"))),
        ]
    skel = r.get("skeleton10")
    if skel:
        rows += [
            ("  skeleton (same messages, no work): mean / p99 step [ms]",
             f"{_f(skel['step_ms']['mean'], '.3f')} / {_f(skel['step_ms']['p99'], '.3f')}"),
            ("  the services' work on the path (step - skeleton) [ms]", _f(skel["work_on_path_ms"], ".3f")),
        ]
        batched = r.get("skeleton10_batched")
        if batched:
            rows.append(("  what-if skeleton, one estimate message per process [ms]",
                         _f(batched["step_ms"]["mean"], ".3f")))
    rows += [
        ("lockstep 10 sensors (observer on all streams): steps/s", _f(lock["steps_per_s"], ".0f")),
        ("  step p50 [ms]", _f(sp["step"]["p50"], ".3f")),
        ("  first -> last reading published p50 [ms]", _f(sp["publish_readings"]["p50"], ".3f")),
        ("  reading -> first sensor estimate p50 [ms]", _f(sp["reading_to_first_estimate"]["p50"], ".3f")),
        ("  reading -> last sensor estimate p50 [ms]", _f(sp["reading_to_last_estimate"]["p50"], ".3f")),
        ("  last estimate -> fused p50 [ms]", _f(sp["last_estimate_to_fused"]["p50"], ".3f")),
        ("  fused -> next reading p50 [ms]", _f(sp["fused_to_next_reading"]["p50"], ".3f")),
        ("  CPU ms per step: fusion / sensors / plant / router",
         " / ".join(_f(lock["cpu_ms_per_step"].get(k), ".2f") for k in ("fusion", "sensors-0-4", "plant", "router"))),
        ("  messages per step: estimates (counted) / all", (f"{_f(lock.get('estimate_messages_per_step'), '.2f')} / "
                                                          f"{_f(lock.get('messages_per_step'), '.2f')}")),
    ]
    rt = r.get("realtime10")
    if rt:
        rows += [
            (f"real time 10 sensors @100 Hz x {rt['steps']}: p50 / p99 [ms]",
             f"{_f(rt['latency_ms']['p50'])} / {_f(rt['latency_ms']['p99'])}"),
            ("  deadline misses (deadline {:g} ms)".format(rt["deadline_ms"]), str(rt["deadline_misses"])),
            ("  goal p99 < 5 ms and no miss", "met" if rt["latency_ms"]["p99"] < 5 and rt["deadline_misses"] == 0
             else "NOT met"),
        ]
        st = rt.get("stalls")
        if st:
            rows += [
                ("  machine stalls (sleeping probe) > 2 / > 3 / > 5 ms, max [ms]",
                 f"{st['over_2ms']} / {st['over_3ms']} / {st['over_5ms']}, {_f(st['max_ms'], '.1f')}"),
                ("  misses with a probe stall in their window (all steps)",
                 f"{st['misses_with_stall']} of {st['misses_checked']} ({100 * st['steps_with_stall_share']:.1f} %)"),
            ]
        for f in r.get("sweep10", []):
            rows.append((f"  {f['rate_hz']:g} Hz x {f['steps']}: p99 [ms], misses, holds",
                         f"{_f(f['latency_ms']['p99'])}, {f['deadline_misses']}, {'yes' if f['holds'] else 'no'}"))
        rows.append(("  highest rate that holds [Hz]", _f(r.get("max_rate10_hz"), "g")))
    l100 = r.get("lockstep100")
    if l100:
        rows += [
            ("lockstep 100 sensors (4 x 25): steps/s", _f(l100["steps_per_s"], ".1f")),
            ("  in-process compute per step [ms]", _f(l100["compute_ms"], ".1f")),
            ("  fusion CPU per step [ms]", _f(l100["cpu_ms_per_step"].get("fusion"), ".1f")),
            ("  CPU cores: fusion / one sensor proc / router",
             " / ".join(_f(l100["cpu_cores"].get(k), ".2f") for k in ("fusion", "sensors-0-24", "router"))),
            ("  router CPU per message [us]", _f(l100["router_us_per_message"], ".1f")),
        ]
        for f in r.get("realtime100", []):
            rows.append((f"  real time {f['rate_hz']:g} Hz x {f['steps']}: p50/p99 [ms], misses",
                         (f"{_f(f['latency_ms']['p50'], '.1f')}/{_f(f['latency_ms']['p99'], '.1f')}, "
                          f"{f['deadline_misses']}")))
        rows.append(("  highest rate that holds [Hz]", _f(r.get("max_rate100_hz"), "g")))
    for label, value in rows:
        print(f"{label:<58} {value:>12}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.distributed", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    g = p.add_mutually_exclusive_group()
    g.add_argument("--quick", action="store_true", help="fewer steps (100 Hz for 1,000 steps; short sweeps)")
    g.add_argument("--smoke", action="store_true", help="floor (100 round trips) and 50 lockstep steps only")
    p.add_argument("--rt-steps", type=int, default=0, help="steps of the 100 Hz run (default 10,000; quick 1,000)")
    p.add_argument("--deadline-frac", type=float, default=0.5, help="fusion deadline as a fraction of the period")
    p.add_argument("--switch-interval-ms", type=float, default=0.0,
                   help="diagnostic: run every service with sys.setswitchinterval(this) (Python's default: 5 ms; plant, "
                        "sensor and fusion set 0.5 ms themselves, and this runs before their main, so it only changes "
                        "the others)")
    p.add_argument("--profile", default="",
                   help="diagnostic: run plant, sensors and fusion under cProfile (main thread) and write one "
                        "<process>.prof per run into this folder (slows them down; read with python -m pstats)")
    p.add_argument("--lock-steps", type=int, default=0, help="steps of the 10-sensor lockstep run (default 1,000; "
                   "quick 300, smoke 50)")
    p.add_argument("--out", default=str(REPO_ROOT / "runs" / "bench" / "distributed.json"))
    p.add_argument("--work", default=str(REPO_ROOT / "runs" / "bench" / "work"),
                   help="run folder for models, keys, logs and recordings (emptied first)")
    args = p.parse_args(argv)
    previous = signal.signal(signal.SIGTERM, _sigterm)
    try:
        result = run(args)
    finally:
        signal.signal(signal.SIGTERM, previous)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    result["goals"] = goals(result)
    out.write_text(json.dumps(result, indent=1, allow_nan=True) + "\n")
    print_table(result)
    print_goals(result["goals"])
    print(f"\nwritten: {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
