"""Fusion: collects the sensors' local estimates of each step, detects, quarantines, fuses, controls.

    python -m services.fusion --model model.npz --keys keys/ --mode lockstep|realtime \\
        [--deadline-ms 200] [--feedback|--no-feedback] [--window 5 --alpha 6.9e-8 ...] \\
        [--record fused.jsonl] [--audit audit.sqlite]

Node id ``fusion``. For step k it collects ``sensor/<s>/estimate`` from all m sensors and
``plant/input`` of step k (u_{k-1} as applied), until all arrived (lockstep) or ``--deadline-ms``
after the first message of step k (realtime; a deadline miss is counted and the missing sensors are
passed to the defender as absent, which keeps the covariance bookkeeping equal to an in-process run fed
the same delivered data). Then ``Defender.step`` and:

- ``fusion/estimate`` (type ``fused``): x, P (``P_finite`` False and zeros where it is undefined),
  x_kf, used, quarantined, degraded, ``has_u``/``u`` (u_k for the plant when feedback is on), stats,
  thresholds, central_alarm. Lockstep BLOCK (the plant waits for it), realtime DROP (observers must not
  stall the loop; the plant holds its previous input);
- ``fusion/event`` (type ``event``) per quarantine/readmission event and per centralized alarm, with
  statistic and threshold, BLOCK (rare and must arrive); the same rows go to the SQLite audit log;
- one JSONL record per step (``--record``), and at exit one record ``{"final": true, ...}`` with the
  totals (deadline misses, late messages, rejections by reason).

``admin/readmit`` with an envelope of type ``admin`` signed by ``operator`` (body ``{"sensor": i}``)
readmits sensor i before the next step (``Defender.readmit``) and is audited; anything else on
``admin/**`` is rejected and counted.
"""

from __future__ import annotations

from services.common import pin_blas

pin_blas()

import argparse  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import zenoh  # noqa: E402

from mtd import wire  # noqa: E402
from mtd.defender import Defender, DefenderConfig  # noqa: E402
from mtd.filters import reduce_all  # noqa: E402
from mtd.keys import load_node_keys  # noqa: E402
from mtd.model import load_model  # noqa: E402
from services.common import (  # noqa: E402
    Shutdown,
    add_common_args,
    announce_ready,
    config_from_args,
    liveliness_key,
    log_event,
    run_service,
    setup_logging,
)
from services.protocol import (  # noqa: E402
    Inbox,
    ModeBook,
    Receiver,
    SeqSource,
    Topics,
    finite_or_zero,
    input_body,
    parse_input,
)
from services.recording import AuditLog, JsonlRecorder  # noqa: E402

NODE = "fusion"


def _num(x: float) -> float | None:
    """A finite float, or None (the wire refuses NaN/Inf; an operator readmission has no statistic)."""
    x = float(x)
    return x if np.isfinite(x) else None


@dataclass(frozen=True)
class FusionConfig:
    model: Path
    keys: Path
    mode: str
    deadline_ms: float
    defender: DefenderConfig
    record: Path | None
    audit: Path | None
    steps: int
    lead: int
    node_id: str
    deployment: str
    log_level: str

    @classmethod
    def from_args(cls, a: argparse.Namespace) -> FusionConfig:
        if a.deadline_ms <= 0:
            raise SystemExit("--deadline-ms must be > 0")
        try:
            dcfg = DefenderConfig(window=a.window, alpha=a.alpha, central_window=a.central_window,
                                  central_alpha=a.central_alpha, strikes=a.strikes,
                                  readmit_after=a.readmit_after, feedback=a.feedback)
        except ValueError as exc:
            raise SystemExit(f"detector options: {exc}") from exc
        return cls(Path(a.model), Path(a.keys), a.mode, a.deadline_ms, dcfg,
                   Path(a.record) if a.record else None, Path(a.audit) if a.audit else None, a.steps, a.lead,
                   a.id, a.deployment, a.log_level)


def run(cfg: FusionConfig, zconf: zenoh.Config, shutdown: Shutdown) -> int:
    logger = setup_logging("fusion", cfg.node_id, cfg.log_level)
    model = load_model(cfg.model)
    keys = load_node_keys(cfg.keys / f"{NODE}.key")
    ring = keys.keyring()
    reduced = reduce_all(model)
    defender = Defender(model, cfg.defender, reduced)
    log_event(logger, "fusion.detector", describe=defender.detectors.describe())
    log_event(logger, "fusion.detector", describe=defender.central_detector.describe(model.m))
    names = model.sensor_names
    index = {name: i for i, name in enumerate(names)}
    topics = Topics(cfg.deployment)
    receiver = Receiver(logger)
    book = ModeBook(keys, receiver, epoch_length=model.epoch_length, lead=cfg.lead, n_modes=model.n_modes,
                    logger=logger)
    sensor_keys = {i: {f"sensor-{i}": ring[f"sensor-{i}"]} for i in range(model.m) if f"sensor-{i}" in ring}
    missing_keys = [i for i in range(model.m) if i not in sensor_keys]
    if missing_keys:
        raise SystemExit(f"fusion.key holds no MAC key for sensors {missing_keys}")
    plant_keys = {"plant": ring["plant"]}
    operator_keys = {"operator": ring["operator"]} if "operator" in ring else {}
    shapes = {i: {"zeta": (reduced[i].dim,), "gain": (reduced[i].dim,)} for i in range(model.m)}
    N, p, m = model.epoch_length, model.p, model.m
    lockstep = cfg.mode == "lockstep"
    deadline = cfg.deadline_ms / 1000.0

    estimates: dict[int, dict[int, tuple[np.ndarray, float, float]]] = {}
    inputs: dict[int, np.ndarray | None] = {}
    first_seen: dict[int, float] = {}
    readmit_requests: list[tuple[int, int]] = []
    late = 0
    deadline_misses = 0
    next_k = 0
    last_u: np.ndarray | None = None
    inbox = Inbox()
    seq = SeqSource()
    audit = AuditLog(cfg.audit)
    recorder = JsonlRecorder(cfg.record)

    def seen(k: int) -> bool:
        nonlocal late
        if k < next_k:
            late += 1
            return False
        first_seen.setdefault(k, time.monotonic())
        return True

    def handle(item: tuple[str, str, bytes]) -> None:
        tag, key, payload = item
        if tag == "switch":
            book.offer(payload)
        elif tag == "input":
            env = receiver.accept(payload, plant_keys, expect_type="input", stream="plant/input",
                                  shapes={"u": (p,)}, source="plant")
            if env is None:
                return
            try:
                u = parse_input(env.body)
            except (wire.WireError, KeyError) as err:
                receiver.reject("field", "plant/input", str(err))
                return
            book.advance(env.step)
            if seen(env.step):
                inputs[env.step] = u
        elif tag == "estimate":
            parts = key.split("/")
            s = index.get(parts[-2]) if len(parts) >= 2 else None
            if s is None:
                receiver.reject("unknown_source", key, "estimate for an unknown sensor")
                return
            env = receiver.accept(payload, sensor_keys[s], expect_type="estimate", stream=f"sensor/{names[s]}",
                                  shapes=shapes[s], source=f"sensor-{s}")
            if env is None:
                return
            z, y = env.body.get("z"), env.body.get("y")
            if not isinstance(z, float) or not isinstance(y, float):
                receiver.reject("field", f"sensor/{names[s]}", "z and y must be floats")
                return
            if seen(env.step):
                estimates.setdefault(env.step, {})[s] = (np.array(env.body["zeta"]), z, y)
        elif tag == "admin":
            if key != topics.readmit:
                receiver.reject("admin_key", key, "unknown admin command")
                return
            env = receiver.accept(payload, operator_keys, expect_type="admin", stream="admin/readmit",
                                  source="operator")
            if env is None:
                return
            s = env.body.get("sensor")
            if not isinstance(s, int) or isinstance(s, bool) or not 0 <= s < m:
                receiver.reject("field", "admin/readmit", f"bad sensor {s!r}")
                return
            readmit_requests.append((env.step, s))

    def pump(timeout: float) -> None:
        item = inbox.get(timeout)
        while item is not None:
            handle(item)
            item = inbox.get_nowait()

    def ready(k: int) -> bool:
        if lockstep:
            return k in inputs and len(estimates.get(k, {})) == m
        if k in inputs and len(estimates.get(k, {})) == m:
            return True
        started = [t for j, t in first_seen.items() if j >= k]
        return bool(started) and time.monotonic() - min(started) >= deadline

    with zenoh.open(zconf) as session:
        subs = [
            inbox.subscribe(session, topics.switch, "switch"),
            inbox.subscribe(session, topics.input, "input"),
            inbox.subscribe(session, topics.estimates, "estimate"),
            inbox.subscribe(session, topics.admin, "admin"),
        ]
        cc_fused = zenoh.CongestionControl.BLOCK if lockstep else zenoh.CongestionControl.DROP
        pub_fused = session.declare_publisher(topics.fused, congestion_control=cc_fused)
        pub_event = session.declare_publisher(topics.event, congestion_control=zenoh.CongestionControl.BLOCK)
        token = session.liveliness().declare_token(liveliness_key(cfg.deployment, "fusion", cfg.node_id))
        log_event(logger, "fusion.up", mode=cfg.mode, deadline_ms=cfg.deadline_ms, feedback=cfg.defender.feedback,
                  sensors=m)
        announce_ready()

        def publish_event(k: int, body: dict) -> None:
            env = wire.Envelope("event", NODE, seq.next(), k, k // N, body)
            pub_event.put(wire.encode(env, keys.mac))
            audit.append(step=k, sensor=body.get("sensor"), action=body["action"], reason=body["reason"],
                         statistic=body.get("statistic"), threshold=body.get("threshold"))
            log_event(logger, "fusion.event", **body)

        while not shutdown.is_set() and (cfg.steps == 0 or next_k < cfg.steps):
            pump(0.01)
            for k_req, s in readmit_requests:
                for ev in defender.readmit(next_k, s):
                    publish_event(next_k, {"step": next_k, "sensor": ev.sensor, "sensor_name": names[ev.sensor],
                                           "action": ev.action, "reason": ev.reason,
                                           "statistic": _num(ev.statistic), "threshold": _num(ev.threshold),
                                           "requested_at": k_req})
            readmit_requests.clear()
            while not shutdown.is_set() and ready(next_k):
                k = next_k
                got = estimates.pop(k, {})
                complete = k in inputs and len(got) == m
                if not complete:
                    deadline_misses += 1
                input_missing = k not in inputs
                u_prev = inputs.pop(k) if not input_missing else last_u
                mode = book.wait_mode(k, session, topics, pump, shutdown.is_set)
                prev = book.wait_mode(k - 1, session, topics, pump, shutdown.is_set) if k else None
                if mode is None or (k and prev is None):
                    break
                est = {s: (got[s][0], got[s][1]) for s in sorted(got)}
                y = np.full(m, np.nan)
                for s in got:
                    y[s] = got[s][2]
                res = defender.step(k, mode, prev, u_prev, est, y)
                P, P_ok = finite_or_zero(res.P_fused)
                stats, _ = finite_or_zero(res.stats)
                thr, _ = finite_or_zero(res.thresholds)
                body = {"x": res.x_fused, "P": P, "P_finite": P_ok, "x_kf": res.x_kf,
                        "used": list(res.used), "quarantined": list(res.quarantined), "degraded": bool(res.degraded),
                        "stats": stats, "thresholds": thr, "central_alarm": bool(res.central_alarm),
                        **input_body(res.u, p)}
                pub_fused.put(wire.encode(wire.Envelope("fused", NODE, seq.next(), k, k // N, body), keys.mac))
                for ev in res.events:
                    publish_event(k, {"step": k, "sensor": ev.sensor, "sensor_name": names[ev.sensor],
                                      "action": ev.action, "reason": ev.reason, "statistic": _num(ev.statistic),
                                      "threshold": _num(ev.threshold)})
                if res.central_alarm:
                    publish_event(k, {"step": k, "sensor": None, "action": "alarm", "reason": "central",
                                      "statistic": float(res.central_stat),
                                      "threshold": float(res.central_threshold)})
                missing = sorted(set(range(m)) - set(got))
                recorder.write({
                    "k": k, "mode": mode, "x_fused": res.x_fused, "x_kf": res.x_kf, "used": list(res.used),
                    "quarantined": list(res.quarantined), "degraded": bool(res.degraded), "stats": res.stats,
                    "thresholds": res.thresholds, "central_stat": float(res.central_stat),
                    "central_alarm": bool(res.central_alarm), "u": res.u, "deadline_miss": not complete,
                    "missing": missing, "input_missing": input_missing,
                    "events": [[ev.step, ev.sensor, ev.action, ev.reason] for ev in res.events],
                    "rejected": receiver.rejects.as_dict(), "late": late,
                })
                last_u = res.u
                first_seen.pop(k, None)
                next_k = k + 1
        log_event(logger, "fusion.stopping", steps_done=next_k, deadline_misses=deadline_misses, late=late,
                  rejected=receiver.rejects.as_dict())
        recorder.write({"final": True, "steps_done": next_k, "deadline_misses": deadline_misses, "late": late,
                        "rejected": receiver.rejects.as_dict()})
        recorder.close()
        audit.close()
        token.undeclare()
        for sub in subs:
            sub.undeclare()
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m services.fusion",
        description="Fuse the sensors' local estimates (MVUB), run the per-sensor and centralized chi-square "
                    "detectors, quarantine, publish fusion/estimate and fusion/event, audit to SQLite.",
    )
    p.add_argument("--model", required=True, help="model file (.npz)")
    p.add_argument("--keys", required=True, help="key directory; only fusion.key is read")
    p.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep",
                   help="lockstep: wait for every sensor; realtime: deadline after the first arrival (default lockstep)")
    p.add_argument("--deadline-ms", type=float, default=200.0,
                   help="realtime: how long after the first message of a step to wait for the rest (default 200)")
    p.add_argument("--feedback", action=argparse.BooleanOptionalAction, default=True,
                   help="compute the stabilizing input u_k = -L x_hat_k for the plant (default on)")
    g = p.add_argument_group("detectors (thresholds are false-alarm probabilities)")
    g.add_argument("--window", type=int, default=5, help="per-sensor chi-square window T* (default 5)")
    g.add_argument("--alpha", type=float, default=6.9e-8, help="per-sensor false-alarm probability (default 6.9e-8)")
    g.add_argument("--central-window", type=int, default=3, help="centralized chi-square window (default 3)")
    g.add_argument("--central-alpha", type=float, default=4.2e-4,
                   help="centralized false-alarm probability (default 4.2e-4)")
    g.add_argument("--strikes", type=int, default=1, help="alarms in a row before quarantine (default 1)")
    g.add_argument("--readmit-after", type=int, default=None,
                   help="automatic readmission after this many clean steps (default off: operator only)")
    p.add_argument("--record", help="per-step JSONL record")
    p.add_argument("--audit", help="SQLite audit log (WAL, append-only)")
    p.add_argument("--steps", type=int, default=0, help="stop after this many steps, 0 = until signalled (default 0)")
    p.add_argument("--lead", type=int, default=2, help="scheduler lead in epochs, for the replay window (default 2)")
    p.add_argument("--id", default="fusion", help="liveliness id (default fusion)")
    add_common_args(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    cfg = FusionConfig.from_args(args)
    shutdown = Shutdown()
    try:
        return run(cfg, config_from_args(args), shutdown)
    finally:
        shutdown.restore()


if __name__ == "__main__":
    run_service(main)
