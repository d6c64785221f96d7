"""Console: the operator's live view in a browser, and the operator's readmit command.

    python -m services.console --model model.npz --keys keys/ --port 8765 \\
        [--record runs/demo/fusion.jsonl] [--truth runs/demo/plant.jsonl] [--audit runs/demo/audit.sqlite]

Node id ``console``; reads ``console.key`` only, which grants ``fused`` read, ``event`` read and
``admin`` write (docs/security.md): it opens what fusion publishes like any authorised observer and
seals the operator's ``admin/readmit`` command; it is never a plaintext tap and the page never sees
a key. It serves one page on ``127.0.0.1:PORT`` (``services.console.server``: token, loopback
address and Host header checked on every request, refusals counted) and prints, on a line of its
own as soon as the page serves, ``console: http://127.0.0.1:PORT/?token=...``.

Threads: Zenoh's network thread only drops samples into a Rust-side ring (``fusion/estimate``, a
state stream: the oldest go when the console is behind) or the :class:`Inbox` (``fusion/event``,
rare, none lost); the main thread opens them, tails the local files, polls the audit log, seals the
operator's commands and, at most ``--max-hz`` times a second (:class:`Downsampler`), hands a
snapshot to the HTTP threads (:class:`Hub`), which never touch Zenoh. Fusion publishes its estimate
with congestion control DROP in real time, so a slow, stopped or gone console costs fusion nothing.
"""

from __future__ import annotations

import argparse
import queue
import threading
import time
from dataclasses import dataclass
from http import HTTPStatus
from pathlib import Path
from typing import Any

import zenoh

from mtd import wire
from mtd.keys import load_node_keys
from mtd.model import load_model
from services.common import (
    Shutdown,
    add_common_args,
    announce_ready,
    config_from_args,
    liveliness_key,
    log_event,
    run_service,
    setup_logging,
)
from services.console.files import AuditReader, JsonlTail
from services.console.server import ConsoleServer, Hub, make_readmit_validator
from services.console.state import ConsoleState, Downsampler, frame_since
from services.protocol import Inbox, Keychain, Receiver, SeqSource, Topics

NODE = "console"
FUSED_RING = 1024        # about 10 s of estimates at 100 Hz; older ones are dropped when behind
FILE_POLL_S = 0.1
AUDIT_POLL_S = 0.5
COMMAND_WAIT_S = 5.0


@dataclass(frozen=True)
class ConsoleConfig:
    model: Path
    keys: Path
    port: int
    record: Path | None
    truth: Path | None
    audit: Path | None
    max_hz: float
    window: int
    node_id: str
    deployment: str
    log_level: str

    @classmethod
    def from_args(cls, a: argparse.Namespace) -> ConsoleConfig:
        if not 0 <= a.port <= 65535:
            raise SystemExit("--port must be in 0..65535 (0: any free port)")
        if not 0.5 <= a.max_hz <= 60:
            raise SystemExit("--max-hz must be in [0.5, 60]")
        if not 10 <= a.window <= 20000:
            raise SystemExit("--window must be in [10, 20000] steps")
        opt = (lambda v: Path(v) if v else None)
        return cls(Path(a.model), Path(a.keys), a.port, opt(a.record), opt(a.truth), opt(a.audit), a.max_hz,
                   a.window, a.id, a.deployment, a.log_level)


@dataclass
class _Command:
    sensor: int
    operator: str
    done: threading.Event
    result: tuple[int, dict[str, Any]] | None = None


class LiveBackend:
    """What the HTTP threads may ask of the live console: frames from the hub, and readmit commands
    handed to the main thread (which alone touches Zenoh and the state)."""

    mode = "live"

    def __init__(self, hub: Hub, m: int, names: tuple[str, ...], deployment: str) -> None:
        self.hub = hub
        self.commands: queue.SimpleQueue[_Command] = queue.SimpleQueue()
        self._check = make_readmit_validator(m)
        self._info = {"mode": "live", "deployment": deployment, "m": m, "names": list(names)}

    def info(self) -> dict[str, Any]:
        return dict(self._info)

    def frame(self, k: int | None) -> dict[str, Any]:
        _, snap = self.hub.latest()
        if snap is None:
            return {"state": None, "series": {}, "reset": True}
        return frame_since(snap, None)

    def readmit(self, sensor: Any, operator: Any) -> tuple[int, dict[str, Any]]:
        bad = self._check(sensor, operator)
        if bad is not None:
            return bad[0], {"ok": False, "error": bad[1]}
        cmd = _Command(sensor, operator, threading.Event())
        self.commands.put(cmd)
        if not cmd.done.wait(COMMAND_WAIT_S) or cmd.result is None:
            return HTTPStatus.SERVICE_UNAVAILABLE, {"ok": False, "error": "the console did not send it in time"}
        return cmd.result


def run(cfg: ConsoleConfig, zconf: zenoh.Config, shutdown: Shutdown) -> int:
    logger = setup_logging("console", cfg.node_id, cfg.log_level)
    model = load_model(cfg.model)
    names = tuple(model.sensor_names) or tuple(f"s{i}" for i in range(model.m))
    chain = Keychain(load_node_keys(cfg.keys / f"{NODE}.key"))
    fused_keys, event_keys = chain.ring("fused", "fusion"), chain.ring("event", "fusion")
    if not chain.holds("admin", "write"):
        raise SystemExit(f"{cfg.keys / 'console.key'} grants no admin write: run mtd keys init again")
    topics = Topics(cfg.deployment)
    receiver = Receiver(logger)
    state = ConsoleState(names, window=cfg.window, mode="live", deployment=cfg.deployment)
    hub = Hub()
    backend = LiveBackend(hub, model.m, names, cfg.deployment)
    try:
        server = ConsoleServer(backend, port=cfg.port)
    except OSError as exc:
        raise SystemExit(f"console: cannot listen on 127.0.0.1:{cfg.port}: {exc}") from exc
    record, truth, audit = JsonlTail(cfg.record), JsonlTail(cfg.truth), AuditReader(cfg.audit)
    sampler = Downsampler(cfg.max_hz)
    seq = SeqSource()
    inbox = Inbox()
    N = model.epoch_length
    skipped = 0

    def on_fused(payload: bytes) -> None:
        nonlocal skipped
        env = receiver.accept(payload, fused_keys, expect_type="fused", stream="fusion/estimate", source="fusion")
        if env is None:
            return
        if state.step is not None and env.step > state.step + 1:
            skipped += env.step - state.step - 1
        state.on_fused(env.step, env.body, time.time())
        sampler.mark()

    def on_event(payload: bytes) -> None:
        env = receiver.accept(payload, event_keys, expect_type="event", stream="fusion/event", source="fusion")
        if env is None:
            return
        state.on_event(env.body)
        log_event(logger, "console.event", step=env.body.get("step"), sensor=env.body.get("sensor"),
                  action=env.body.get("action"), reason=env.body.get("reason"))
        sampler.mark()

    def command(cmd: _Command, pub: Any) -> tuple[int, dict[str, Any]]:
        s = state.sensors[cmd.sensor]
        if s.status != "quarantined":
            return HTTPStatus.CONFLICT, {"ok": False, "error": f"sensor {cmd.sensor} ({s.name}) is {s.status}, "
                                                               "not quarantined"}
        k = (state.step or 0) + 1
        env = wire.Envelope("admin", NODE, seq.next(), k, k // N, {"sensor": cmd.sensor, "operator": cmd.operator})
        pub.put(chain.seal("admin", env))
        log_event(logger, "console.readmit", sensor=cmd.sensor, operator=cmd.operator, step=k)
        return HTTPStatus.ACCEPTED, {"ok": True, "sensor": cmd.sensor, "operator": cmd.operator, "step": k,
                                    "requested_by": f"{NODE}:{cmd.operator}"}

    with zenoh.open(zconf) as session:
        fused_sub = session.declare_subscriber(topics.fused, zenoh.handlers.RingChannel(FUSED_RING))
        event_sub = inbox.subscribe(session, topics.event, "event")
        # Commands are few and must arrive: BLOCK (the console's own put waits, nobody else does).
        pub_admin = session.declare_publisher(topics.readmit, congestion_control=zenoh.CongestionControl.BLOCK)
        token = session.liveliness().declare_token(liveliness_key(cfg.deployment, "console", cfg.node_id))
        server.start()
        log_event(logger, "console.up", port=server.port, record=str(cfg.record or "-"),
                  truth=str(cfg.truth or "-"), audit=str(cfg.audit or "-"), max_hz=cfg.max_hz)
        print(f"console: {server.url}", flush=True)
        announce_ready()
        next_files = next_audit = 0.0
        last_rows: list[dict[str, Any]] = []
        try:
            while not shutdown.is_set():
                item = inbox.get(sampler.wait_s(time.monotonic(), 0.02))
                while item is not None:
                    on_event(item[2])
                    item = inbox.get_nowait()
                for _ in range(FUSED_RING):
                    sample = fused_sub.try_recv()
                    if sample is None:
                        break
                    on_fused(sample.payload.to_bytes())
                while True:
                    try:
                        cmd = backend.commands.get_nowait()
                    except queue.Empty:
                        break
                    cmd.result = command(cmd, pub_admin)
                    cmd.done.set()
                    next_audit = 0.0  # show the readmission as soon as fusion audits it
                now = time.monotonic()
                if now >= next_files:
                    next_files = now + FILE_POLL_S
                    for rec in record.read_new():
                        state.on_record(rec)
                    for rec in truth.read_new():
                        state.on_truth(rec)
                    sampler.mark()
                if now >= next_audit:
                    next_audit = now + (AUDIT_POLL_S if cfg.audit else 3600.0)
                    rows = audit.newest()
                    if rows != last_rows:
                        last_rows = rows
                        state.set_audit(rows)
                        sampler.mark()
                if sampler.due(now):
                    state.console = {**server.counters(), "rejected": receiver.rejects.as_dict(),
                                     "pushes": sampler.pushed, "skipped_steps": skipped, "max_hz": cfg.max_hz}
                    hub.publish(state.snapshot())
        finally:
            server.close()
            record.close()
            truth.close()
            audit.close()
        log_event(logger, "console.stopping", received=state.fused_count, skipped_steps=skipped,
                  pushes=sampler.pushed, refused=dict(server.refused), rejected=receiver.rejects.as_dict())
        token.undeclare()
        event_sub.undeclare()
        fused_sub.undeclare()
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m services.console",
        description="The operator's live console: opens fusion's estimates and events with console.key, serves "
                    "one page on 127.0.0.1 (token printed at start), and seals the operator's readmit command.",
    )
    p.add_argument("--model", required=True, help="model file (.npz): sensor names and epoch length")
    p.add_argument("--keys", required=True, help="key directory; only console.key is read")
    p.add_argument("--port", type=int, default=8765, help="TCP port on 127.0.0.1 (0: any free port; default 8765)")
    p.add_argument("--record", help="fusion's JSONL recording, tailed: deadline misses, rejected messages, "
                                    "the centralized statistic")
    p.add_argument("--truth", help="the plant's ground truth (JSONL), tailed: fused and centralized error")
    p.add_argument("--audit", help="fusion's SQLite audit log, opened read-only")
    p.add_argument("--max-hz", type=float, default=10.0, help="pushes to the page per second at most (default 10)")
    p.add_argument("--window", type=int, default=600, help="steps shown in the charts (default 600)")
    p.add_argument("--id", default="console", help="liveliness id (default console)")
    add_common_args(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    cfg = ConsoleConfig.from_args(args)
    shutdown = Shutdown()
    try:
        return run(cfg, config_from_args(args), shutdown)
    finally:
        shutdown.restore()


if __name__ == "__main__":
    run_service(main)
