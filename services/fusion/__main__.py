"""Fusion: collects the sensors' local estimates of each step, detects, quarantines, fuses, controls.

    python -m services.fusion --model model.npz --keys keys/ --mode lockstep|realtime \\
        [--deadline-ms 200] [--feedback|--no-feedback] [--window 5 --alpha 6.9e-8 ...] \\
        [--record fused.jsonl] [--audit audit.sqlite]

Node id ``fusion``. For step k it collects ``sensor/<s>/estimate`` from all m sensors and
``plant/input`` of step k (u_{k-1} as applied), until all arrived (lockstep) or ``--deadline-ms``
after the first message of step k (realtime; a deadline miss is counted and the missing sensors are
passed to the defender as absent, which keeps the covariance bookkeeping equal to an in-process run fed
the same delivered data). Then ``Defender.step`` and:

- ``fusion/control`` (type ``control``, read by the plant only): ``has_u``/``u``, u_k when feedback
  is on. Lockstep BLOCK (the plant waits for it), realtime DROP (the plant holds its previous input);
- ``fusion/estimate`` (type ``fused``, read by observers): x, P (``P_finite`` False and zeros where it
  is undefined), x_kf, used, quarantined, degraded, stats, thresholds, central_alarm; same
  congestion control;
- ``fusion/event`` (type ``event``) per quarantine/readmission event and per centralized alarm, with
  statistic and threshold, BLOCK (rare and must arrive); the same rows go to the SQLite audit log;
- one JSONL record per step (``--record``), and at exit one record ``{"final": true, ...}`` with the
  totals (deadline misses, late messages, rejections by reason).

``admin/readmit`` with an envelope of type ``admin`` signed by ``operator`` (body ``{"sensor": i}``)
readmits sensor i before the next step (``Defender.readmit``) and is audited; anything else on
``admin/**`` is rejected and counted.

Faults (docs/services.md): ``Defender.step`` gets the ``updated`` mask (from each estimate's
``updated`` flag and ``skipped`` ranges; a missing sensor is assumed updated), and a rolling ledger
journal (``journal.py``) replays the ledger when a sensor later reports a skip fusion did not assume.
With ``--checkpoint`` the whole defender state is checkpointed after every step, before its events
are audited; a restarted fusion resumes from it, and the audit log keeps each event exactly once.
"""

from __future__ import annotations

from services.common import pin_blas

pin_blas()

import argparse  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402
import zenoh  # noqa: E402

from mtd import wire  # noqa: E402
from mtd.defender import Defender, DefenderConfig  # noqa: E402
from mtd.exclusion import ExclusionConfig  # noqa: E402
from mtd.resilient import ResilientConfig  # noqa: E402
from mtd.filters import reduce_all  # noqa: E402
from mtd.keys import load_node_keys  # noqa: E402
from mtd.grid import unit_candidates, units_of  # noqa: E402
from mtd.model import load_metadata, load_model  # noqa: E402
from mtd.seal import seal  # noqa: E402
from services import checkpoint  # noqa: E402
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
    SWITCH_INTERVAL_S,
    Inbox,
    Keychain,
    ModeBook,
    Receiver,
    SeqSource,
    Topics,
    finite_or_zero,
    input_body,
    parse_input,
    parse_skipped,
    query_inputs,
)
from mtd.journal import LedgerJournal  # noqa: E402
from services.recording import AuditLog, JsonlRecorder  # noqa: E402

NODE = "fusion"


def _num(x: float) -> float | None:
    """A finite float, or None (the wire refuses NaN/Inf; an operator readmission has no statistic)."""
    x = float(x)
    return x if np.isfinite(x) else None


def _plain(value: Any) -> Any:
    """A notice's detail as wire values: numpy scalars and arrays to Python, non-finite floats to None."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, np.ndarray)):
        return [_plain(v) for v in (value.tolist() if isinstance(value, np.ndarray) else value)]
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return _num(value)
    return value if value is None or isinstance(value, str) else str(value)


#: Accepted explanations sent in the fused estimate, at most (a fixed-size array, so that the body's
#: size does not follow how many are accepted).
ACCEPTED_SENT = 16


def _accepted_array(accepted: tuple[tuple[int, ...], ...], q: int) -> np.ndarray:
    """(ACCEPTED_SENT, q) int64: each accepted explanation's sensors, padded with -1."""
    out = np.full((ACCEPTED_SENT, max(q, 1)), -1, dtype=np.int64)
    for row, expl in enumerate(accepted[:ACCEPTED_SENT]):
        out[row, :len(expl)] = expl
    return out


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
    checkpoint: Path | None
    journal_horizon: int
    exclusion_units: bool
    node_id: str
    deployment: str
    log_level: str

    @classmethod
    def from_args(cls, a: argparse.Namespace) -> FusionConfig:
        if a.deadline_ms <= 0:
            raise SystemExit("--deadline-ms must be > 0")
        try:
            excl = (ExclusionConfig(q=a.exclusion_q, alpha=a.exclusion_alpha, glr_window=a.glr_window)
                    if a.exclusion else None)
            resilient = (None if a.resilient == "off" else
                         ResilientConfig(method=a.resilient, safe_policy=a.safe_policy, safe_radius=a.safe_radius))
            dcfg = DefenderConfig(window=a.window, alpha=a.alpha, central_window=a.central_window,
                                  central_alpha=a.central_alpha, strikes=a.strikes,
                                  readmit_after=a.readmit_after, feedback=a.feedback, exclusion=excl,
                                  resilient=resilient)
        except ValueError as exc:
            raise SystemExit(f"detector options: {exc}") from exc
        return cls(Path(a.model), Path(a.keys), a.mode, a.deadline_ms, dcfg,
                   Path(a.record) if a.record else None, Path(a.audit) if a.audit else None, a.steps, a.lead,
                   Path(a.checkpoint) if a.checkpoint else None, a.journal_horizon, a.exclusion_units, a.id,
                   a.deployment,
                   a.log_level)


def run(cfg: FusionConfig, zconf: zenoh.Config, shutdown: Shutdown) -> int:
    logger = setup_logging("fusion", cfg.node_id, cfg.log_level)
    model = load_model(cfg.model)
    keys = load_node_keys(cfg.keys / f"{NODE}.key")
    chain = Keychain(keys)
    reduced = reduce_all(model)
    candidates = None
    if cfg.exclusion_units:   # grid models: candidates are unions of <= q trust units (docs/grid.md)
        meta = load_metadata(cfg.model)
        if "sensor_unit" not in meta or cfg.defender.exclusion is None:
            raise SystemExit("--exclusion-units needs --exclusion and a model file with trust units (meta_sensor_unit, "
                             "written by mtd model grid)")
        candidates = unit_candidates(units_of(meta, model.m), cfg.defender.exclusion.q)
    defender = Defender(model, cfg.defender, reduced, candidates=candidates)
    # width of the accepted-explanations array: the largest candidate set (q sensors, or q units' meters)
    excl_q = max(map(len, defender.exclusion.candidates)) if defender.exclusion is not None else 0
    log_event(logger, "fusion.detector", describe=defender.detectors.describe())
    log_event(logger, "fusion.detector", describe=defender.central_detector.describe(model.m))
    names = model.sensor_names
    index = {name: i for i, name in enumerate(names)}
    topics = Topics(cfg.deployment)
    receiver = Receiver(logger)

    def sealed_query(step: int) -> bytes:
        return chain.sealed_query(NODE, seq.next(), step, step // model.epoch_length)

    book = ModeBook(chain, receiver, epoch_length=model.epoch_length, lead=cfg.lead, n_modes=model.n_modes,
                    logger=logger, sign_query=lambda e, _reached: sealed_query(e * model.epoch_length))
    missing_keys = [i for i in range(model.m) if not chain.holds(f"estimate/{i}")]
    if missing_keys:
        raise SystemExit(f"fusion.key holds no key for the estimates of sensors {missing_keys}: run mtd keys init "
                         f"for a deployment of {model.m} sensors")
    sensor_keys = {i: chain.ring(f"estimate/{i}", f"sensor-{i}") for i in range(model.m)}
    plant_keys = chain.ring("input", "plant")
    # The operator's commands come from the operator's tool or from the console acting on its behalf.
    operator_keys = {who: chain.key("admin") for who in ("operator", "console")}
    fused_key, control_key, event_key = (chain.key(s, "write") for s in ("fused", "control", "event"))
    shapes = {i: {"zeta": (reduced[i].dim,)} for i in range(model.m)}
    N, p, m = model.epoch_length, model.p, model.m
    lockstep = cfg.mode == "lockstep"
    deadline = cfg.deadline_ms / 1000.0

    estimates: dict[int, dict[int, tuple[np.ndarray, float, float, bool]]] = {}
    inputs: dict[int, np.ndarray | None] = {}
    first_seen: dict[int, float] = {}
    readmit_requests: list[tuple[int, int, str]] = []
    late = 0
    deadline_misses = 0
    next_k = 0
    last_u: np.ndarray | None = None
    newest_input = -1
    next_input_query = 0.0
    journal = LedgerJournal(defender.ledger, m, horizon=cfg.journal_horizon)
    applied_through = [-1] * m            # skip ranges of sensor s applied up to this step
    future_skips: list[set[int]] = [set() for _ in range(m)]   # steps >= next_k that s reported skipped
    unsynced: set[int] = set()            # sensors whose skip report reaches beyond the journal
    late_from: list[list[int]] = []       # (step, sensor) of estimates that came after their step was done
    corrections: list[list[int]] = []     # (step, sensor) whose mask was corrected to "skipped"
    pending_events: list[dict] = []       # events of the step being checkpointed (re-audited on resume)
    resumed = False
    inbox = Inbox()
    seq = SeqSource()
    audit = AuditLog(cfg.audit)
    recorder = JsonlRecorder(cfg.record)

    if cfg.checkpoint is not None:
        state = checkpoint.load(cfg.checkpoint)
        if state is not None:
            defender.restore(state["defender"])
            journal.restore(state["journal"], state["defender"]["ledger"])
            next_k = int(state["next_k"])
            last_u = state["last_u"]
            applied_through = [int(x) for x in state["applied_through"]]
            future_skips = [set(int(j) for j in js) for js in state["future_skips"]]
            unsynced = set(int(x) for x in state["unsynced"])
            late, deadline_misses = int(state["late"]), int(state["deadline_misses"])
            again = sum(audit.append(**ev) for ev in state["pending_events"])
            resumed = True
            log_event(logger, "fusion.resumed", next_step=next_k, quarantined=list(defender.quarantine.state()[
                "quarantined"].nonzero()[0].tolist()), reaudited=again, journal_from=journal.oldest)

    def save_checkpoint() -> None:
        if cfg.checkpoint is None:
            return
        checkpoint.save(cfg.checkpoint, {
            "version": 1, "next_k": next_k, "last_u": last_u, "defender": defender.checkpoint(),
            "journal": journal.state(), "applied_through": applied_through,
            "future_skips": [sorted(j for j in js if j >= next_k) for js in future_skips],
            "unsynced": sorted(unsynced), "late": late, "deadline_misses": deadline_misses,
            "pending_events": pending_events})

    def seen(k: int) -> bool:
        nonlocal late
        if k < next_k:
            late += 1
            return False
        first_seen.setdefault(k, time.monotonic())
        return True

    def learn_skips(s: int, k: int, updated: bool, ranges: list[tuple[int, int]]) -> None:
        """What sensor s says it did: at step k (``updated``) and in the ``skipped`` ranges."""
        steps = [(k, updated)] if k < next_k else []
        for a, b in ranges:
            if b <= applied_through[s]:
                continue
            for j in range(max(a, applied_through[s] + 1), b + 1):
                steps.append((j, False))
            applied_through[s] = b
        for j, upd in steps:
            if j >= next_k:
                if not upd:
                    future_skips[s].add(j)
                continue
            result = journal.correct(j, s, upd)
            if result == "changed" and not upd:
                corrections.append([j, s])
            elif result == "too_old" and s not in unsynced:
                unsynced.add(s)
                log_event(logger, "fusion.unsynced", level=logging.ERROR, sensor=s, step=j, journal_from=journal.oldest)

    def handle(item: tuple[str, str, bytes]) -> None:
        nonlocal newest_input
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
            newest_input = max(newest_input, env.step)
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
            updated = env.body.get("updated", True)
            since = env.body.get("since", 0)
            if not isinstance(since, int) or isinstance(since, bool) or since < 0:
                receiver.reject("field", f"sensor/{names[s]}", "since must be an int >= 0")
                return
            if since > 0 and s not in unsynced:
                # The sensor's filter restarted from the prior (a restart without checkpoint, or it
                # diverged): its cross-covariances with the others are unknown, so it is not fused again.
                unsynced.add(s)
                log_event(logger, "fusion.unsynced", level=logging.ERROR, sensor=s, step=env.step, since=since,
                          why="the sensor restarted from its prior")
            try:
                if not isinstance(z, float) or not isinstance(y, float) or not isinstance(updated, bool):
                    raise wire.WireError("field", "z and y must be floats, updated a bool")
                ranges = parse_skipped(env.body.get("skipped", []))
            except wire.WireError as err:
                receiver.reject("field", f"sensor/{names[s]}", str(err))
                return
            learn_skips(s, env.step, updated, ranges)
            if seen(env.step):
                estimates.setdefault(env.step, {})[s] = (np.array(env.body["zeta"]), z, y, updated)
            else:
                late_from.append([env.step, s])
        elif tag == "admin":
            if key != topics.readmit:
                receiver.reject("admin_key", key, "unknown admin command")
                return
            env = receiver.accept(payload, operator_keys, expect_type="admin", stream="admin/readmit")
            if env is None:
                return
            s, who = env.body.get("sensor"), env.body.get("operator", "")
            if not isinstance(s, int) or isinstance(s, bool) or not 0 <= s < m:
                receiver.reject("field", "admin/readmit", f"bad sensor {s!r}")
                return
            if not isinstance(who, str) or len(who) > 64:
                receiver.reject("field", "admin/readmit", "operator must be a str of at most 64 characters")
                return
            # Who asked: the sending node (operator tool or console) and the person it names, if any.
            readmit_requests.append((env.step, s, f"{env.source}:{who}" if who else env.source))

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

    def wait_s() -> float:
        """How long the main loop may wait for a message: 10 ms, or less when a realtime deadline of a
        pending step comes sooner (the step is fused at its deadline, not at the next 10 ms poll)."""
        if lockstep:
            return 0.01
        started = [t for j, t in first_seen.items() if j >= next_k]
        if not started:
            return 0.01
        return min(0.01, max(0.0, min(started) + deadline - time.monotonic()))

    with zenoh.open(zconf) as session:
        subs = [
            inbox.subscribe(session, topics.switch, "switch"),
            inbox.subscribe(session, topics.input, "input"),
            inbox.subscribe(session, topics.estimates, "estimate"),
            inbox.subscribe(session, topics.admin, "admin"),
        ]
        cc_fused = zenoh.CongestionControl.BLOCK if lockstep else zenoh.CongestionControl.DROP
        pub_fused = session.declare_publisher(topics.fused, congestion_control=cc_fused)
        pub_control = session.declare_publisher(topics.control, congestion_control=cc_fused)
        pub_event = session.declare_publisher(topics.event, congestion_control=zenoh.CongestionControl.BLOCK)
        token = session.liveliness().declare_token(liveliness_key(cfg.deployment, "fusion", cfg.node_id))
        log_event(logger, "fusion.up", mode=cfg.mode, deadline_ms=cfg.deadline_ms, feedback=cfg.defender.feedback,
                  sensors=m, resumed_at=next_k if resumed else "-")
        if missing_epochs := book.prime(session, topics, next_k):  # the first commands, before the clock runs
            log_event(logger, "schedule.missing", level=logging.WARNING, epochs=missing_epochs, at="start")
        announce_ready()

        def publish_event(k: int, body: dict) -> None:
            env = wire.Envelope("event", NODE, seq.next(), k, k // N, body)
            pub_event.put(seal(env, event_key))
            log_event(logger, "fusion.event", **body)

        def audit_row(k: int, body: dict) -> dict:
            row = {"step": k, "sensor": body.get("sensor"), "action": body["action"], "reason": body["reason"],
                   "statistic": body.get("statistic"), "threshold": body.get("threshold")}
            if body.get("evidence"):
                row["detail"] = json.dumps(body["evidence"], separators=(",", ":"))
            elif body.get("requested_by"):
                row["detail"] = json.dumps({"requested_by": body["requested_by"], "requested_at": body.get("requested_at")},
                                           separators=(",", ":"))
            return row

        def fetch_inputs(k: int) -> None:
            nonlocal next_input_query
            now = time.monotonic()
            if lockstep or now < next_input_query or newest_input <= k:
                return
            next_input_query = now + 0.2
            got = query_inputs(session, topics, k, newest_input - 1, plant_keys, p, receiver,
                               query=sealed_query(k), timeout=0.2)
            for j, u in got.items():
                if j >= next_k:
                    inputs.setdefault(j, u)

        while not shutdown.is_set() and (cfg.steps == 0 or next_k < cfg.steps):
            pump(wait_s())
            readmitted = [{"step": next_k, "sensor": ev.sensor, "sensor_name": names[ev.sensor],
                           "action": ev.action, "reason": ev.reason, "statistic": _num(ev.statistic),
                           "threshold": _num(ev.threshold), "requested_at": k_req, "requested_by": who}
                          for k_req, s, who in readmit_requests for ev in defender.readmit(next_k, s)]
            readmit_requests.clear()
            if readmitted:
                pending_events[:] = [audit_row(next_k, body) for body in readmitted]
                save_checkpoint()
                for body in readmitted:
                    audit.append(**audit_row(next_k, body))
                    publish_event(next_k, body)
            while not shutdown.is_set() and ready(next_k):
                k = next_k
                if k not in inputs:
                    fetch_inputs(k)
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
                # Which sensors updated at k: a message says so; for a missing one, what it reported in
                # its skipped ranges so far, else "updated" (a lost or late message); corrected later.
                mask = np.ones(m, dtype=bool)
                for s in range(m):
                    if s in got:
                        mask[s] = got[s][3]
                    else:
                        mask[s] = k not in future_skips[s]
                    future_skips[s].discard(k)
                replayed = journal.replay()
                journal.record(k, mode, prev, mask)
                use = {s: v for s, v in got.items() if v[3] and s not in unsynced}
                est = {s: (use[s][0], use[s][1]) for s in sorted(use)}
                y = np.full(m, np.nan)
                for s in use:
                    y[s] = use[s][2]
                res = defender.step(k, mode, prev, u_prev, est, y, updated=mask)
                P, P_ok = finite_or_zero(res.P_fused)
                stats, _ = finite_or_zero(res.stats)
                thr, _ = finite_or_zero(res.thresholds)
                x_pub = res.x_resilient if res.x_resilient is not None else res.x_fused
                body = {"x": res.x_fused, "P": P, "P_finite": P_ok, "x_kf": res.x_kf,
                        "used": list(res.used), "quarantined": list(res.quarantined), "degraded": bool(res.degraded),
                        "stats": stats, "thresholds": thr, "central_alarm": bool(res.central_alarm),
                        "central_stat": _num(res.central_stat), "central_threshold": _num(res.central_threshold),
                        # The estimate the attacked set cannot drive (docs/identification.md), what the
                        # feedback acts on: x itself outside the window between alarm and identification.
                        "x_resilient": finite_or_zero(x_pub)[0], "resilient": bool(res.resilient),
                        "resilient_source": res.resilient_source, "resilient_radius": _num(res.resilient_radius),
                        "n_accepted": int(res.n_accepted), "accepted": _accepted_array(res.accepted, excl_q),
                        "safe": res.safe or "", "precision_lost": bool(res.precision_lost)}
                events = [{"step": k, "sensor": ev.sensor, "sensor_name": names[ev.sensor], "action": ev.action,
                           "reason": ev.reason, "statistic": _num(ev.statistic), "threshold": _num(ev.threshold),
                           **({"evidence": ev.evidence} if ev.evidence else {})}
                          for ev in res.events]
                if res.central_alarm:
                    events.append({"step": k, "sensor": None, "action": "alarm", "reason": "central",
                                   "statistic": float(res.central_stat), "threshold": float(res.central_threshold)})
                # The defender's own mode changes: resilient estimate on/off (with the accepted
                # explanations), safe control on/off, float64 precision lost/back.
                events += [{"step": nt.step, "sensor": None, "action": nt.kind, "reason": "defender",
                            "statistic": None, "threshold": None, "evidence": _plain(nt.detail)}
                           for nt in res.notices]
                last_u = res.u
                first_seen.pop(k, None)
                next_k = k + 1
                # Checkpoint (with this step's events) before auditing: a crash in between re-audits them
                # on resume, and the audit log's unique index keeps each event exactly once.
                pending_events[:] = [audit_row(k, ev) for ev in events]
                save_checkpoint()
                for ev in events:
                    audit.append(**audit_row(k, ev))
                # The plant's input first (lockstep waits on it), then the estimate for observers.
                pub_control.put(seal(wire.Envelope("control", NODE, seq.next(), k, k // N, input_body(res.u, p)),
                                     control_key))
                pub_fused.put(seal(wire.Envelope("fused", NODE, seq.next(), k, k // N, body), fused_key))
                for ev in events:
                    publish_event(k, ev)
                # Off the critical path: the next step's data-independent part (ledger, fusion and
                # centralized gains, exclusion covariances), assuming every sensor delivers.
                if (next_mode := book.mode(k + 1)) is not None:
                    defender.prepare(next_mode, mode)
                missing = sorted(set(range(m)) - set(got))
                recorder.write({
                    "k": k, "t": time.time(), "mode": mode, "x_fused": res.x_fused, "x_kf": res.x_kf,
                    "used": list(res.used), "quarantined": list(res.quarantined), "degraded": bool(res.degraded),
                    "stats": res.stats, "thresholds": res.thresholds, "central_stat": float(res.central_stat),
                    "central_alarm": bool(res.central_alarm), "u": res.u, "deadline_miss": not complete,
                    "x_resilient": x_pub, "resilient": bool(res.resilient), "resilient_source": res.resilient_source,
                    "resilient_radius": _num(res.resilient_radius), "n_accepted": int(res.n_accepted),
                    "safe": res.safe, "precision_lost": bool(res.precision_lost),
                    "notices": [[nt.step, nt.kind] for nt in res.notices],
                    "missing": missing, "input_missing": input_missing,
                    "skipped": [int(s) for s in np.flatnonzero(~mask)], "unsynced": sorted(unsynced),
                    "late_from": list(late_from), "corrections": list(corrections), "replayed": replayed,
                    "resumed": resumed,
                    "events": [[ev.step, ev.sensor, ev.action, ev.reason] for ev in res.events],
                    "rejected": receiver.rejects.as_dict(), "late": late,
                })
                late_from.clear()
                corrections.clear()
                resumed = False
        log_event(logger, "fusion.stopping", steps_done=next_k, deadline_misses=deadline_misses, late=late,
                  rejected=receiver.rejects.as_dict(), ledger_replays=journal.replays)
        recorder.write({"final": True, "steps_done": next_k, "deadline_misses": deadline_misses, "late": late,
                        "rejected": receiver.rejects.as_dict(), "ledger_replays": journal.replays})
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
    g = p.add_argument_group("identification by exclusion (docs/identification.md)")
    g.add_argument("--exclusion", action="store_true",
                   help="also identify by exclusion: candidate attacked sets |K'| <= q tested on their retained sensors")
    g.add_argument("--exclusion-q", type=int, default=5, help="bound on the number of compromised sensors (default 5)")
    g.add_argument("--exclusion-alpha", type=float, default=1e-6,
                   help="per-step false-rejection budget = system-wide false-flag bound per step (default 1e-6)")
    g.add_argument("--glr-window", type=int, default=30,
                   help="window of the sequential GLR test beside the windowed chi-square (0: off; default 30)")
    g.add_argument("--exclusion-units", action="store_true",
                   help="candidates are unions of at most --exclusion-q trust units (meta_sensor_unit of a grid "
                        "model: a bus's meters), not of single sensors")
    g.add_argument("--resilient", choices=("likely", "centre", "lasso", "median", "off"), default="likely",
                   help="with --exclusion: the estimate published and fed back between alarm and identification "
                        "(default likely; docs/identification.md)")
    g.add_argument("--safe-policy", choices=("none", "limit", "zero", "agreed"), default="none",
                   help="control when the accepted explanations disagree by more than --safe-radius (default none)")
    g.add_argument("--safe-radius", type=float, default=None,
                   help="radius of that disagreement, state units (default 3 sqrt(tr P) of the fused estimate)")
    p.add_argument("--record", help="per-step JSONL record")
    p.add_argument("--audit", help="SQLite audit log (WAL, append-only)")
    p.add_argument("--steps", type=int, default=0, help="stop after this many steps, 0 = until signalled (default 0)")
    p.add_argument("--lead", type=int, default=2, help="scheduler lead in epochs, for the replay window (default 2)")
    p.add_argument("--checkpoint", help="checkpoint file: written atomically after every step, resumed from at start")
    p.add_argument("--journal-horizon", type=int, default=1024,
                   help="steps of update masks kept to replay the ledger when a sensor reports a skip (default 1024)")
    p.add_argument("--id", default="fusion", help="liveliness id (default fusion)")
    add_common_args(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    sys.setswitchinterval(SWITCH_INTERVAL_S)  # see services.protocol.SWITCH_INTERVAL_S
    cfg = FusionConfig.from_args(args)
    shutdown = Shutdown()
    try:
        return run(cfg, config_from_args(args), shutdown)
    finally:
        shutdown.restore()


if __name__ == "__main__":
    run_service(main)
