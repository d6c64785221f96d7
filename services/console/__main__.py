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


class _LiveConsole:
    """The main thread's state and work: open what arrives, tail the files, send the operator's
    commands and hand snapshots to the HTTP threads. Zenoh objects come in as arguments."""

    def __init__(self, cfg: ConsoleConfig, logger: Any) -> None:
        self.cfg, self.logger = cfg, logger
        model = load_model(cfg.model)
        names = tuple(model.sensor_names) or tuple(f"s{i}" for i in range(model.m))
        self.chain = Keychain(load_node_keys(cfg.keys / f"{NODE}.key"))
        self.fused_keys, self.event_keys = self.chain.ring("fused", "fusion"), self.chain.ring("event", "fusion")
        if not self.chain.holds("admin", "write"):
            raise SystemExit(f"{cfg.keys / 'console.key'} grants no admin write: run mtd keys init again")
        self.receiver = Receiver(logger)
        self.state = ConsoleState(names, window=cfg.window, mode="live", deployment=cfg.deployment)
        self.hub = Hub()
        self.backend = LiveBackend(self.hub, model.m, names, cfg.deployment)
        try:
            self.server = ConsoleServer(self.backend, port=cfg.port)
        except OSError as exc:
            raise SystemExit(f"console: cannot listen on 127.0.0.1:{cfg.port}: {exc}") from exc
        self.record, self.truth = JsonlTail(cfg.record), JsonlTail(cfg.truth)
        self.audit = AuditReader(cfg.audit)
        self.sampler = Downsampler(cfg.max_hz)
        self.seq = SeqSource()
        self.epoch_length = model.epoch_length
        self.skipped = 0
        self.next_files = self.next_audit = 0.0
        self.last_rows: list[dict[str, Any]] = []

    def on_fused(self, payload: bytes) -> None:
        env = self.receiver.accept(payload, self.fused_keys, expect_type="fused", stream="fusion/estimate",
                                   source="fusion")
        if env is None:
            return
        if self.state.step is not None and env.step > self.state.step + 1:
            self.skipped += env.step - self.state.step - 1
        self.state.on_fused(env.step, env.body, time.time())
        self.sampler.mark()

    def on_event(self, payload: bytes) -> None:
        env = self.receiver.accept(payload, self.event_keys, expect_type="event", stream="fusion/event",
                                   source="fusion")
        if env is None:
            return
        self.state.on_event(env.body)
        log_event(self.logger, "console.event", step=env.body.get("step"), sensor=env.body.get("sensor"),
                  action=env.body.get("action"), reason=env.body.get("reason"))
        self.sampler.mark()

    def command(self, cmd: _Command, pub: Any) -> tuple[int, dict[str, Any]]:
        """Seal and send one readmit, if that sensor is quarantined; the HTTP answer either way."""
        s = self.state.sensors[cmd.sensor]
        if s.status != "quarantined":
            return HTTPStatus.CONFLICT, {"ok": False, "error": f"sensor {cmd.sensor} ({s.name}) is {s.status}, "
                                                               "not quarantined"}
        k = (self.state.step or 0) + 1
        env = wire.Envelope("admin", NODE, self.seq.next(), k, k // self.epoch_length,
                            {"sensor": cmd.sensor, "operator": cmd.operator})
        pub.put(self.chain.seal("admin", env))
        log_event(self.logger, "console.readmit", sensor=cmd.sensor, operator=cmd.operator, step=k)
        return HTTPStatus.ACCEPTED, {"ok": True, "sensor": cmd.sensor, "operator": cmd.operator, "step": k,
                                    "requested_by": f"{NODE}:{cmd.operator}"}

    def serve_commands(self, pub: Any) -> None:
        while True:
            try:
                cmd = self.backend.commands.get_nowait()
            except queue.Empty:
                return
            cmd.result = self.command(cmd, pub)
            cmd.done.set()
            self.next_audit = 0.0  # show the readmission as soon as fusion audits it

    def poll_files(self, now: float) -> None:
        """The recording and the truth every FILE_POLL_S, the audit log every AUDIT_POLL_S."""
        if now >= self.next_files:
            self.next_files = now + FILE_POLL_S
            for rec in self.record.read_new():
                self.state.on_record(rec)
            for rec in self.truth.read_new():
                self.state.on_truth(rec)
            self.sampler.mark()
        if now >= self.next_audit:
            self.next_audit = now + (AUDIT_POLL_S if self.cfg.audit else 3600.0)
            rows = self.audit.newest()
            if rows != self.last_rows:
                self.last_rows = rows
                self.state.set_audit(rows)
                self.sampler.mark()

    def publish_if_due(self, now: float) -> None:
        if self.sampler.due(now):
            self.state.console = {**self.server.counters(), "rejected": self.receiver.rejects.as_dict(),
                                  "pushes": self.sampler.pushed, "skipped_steps": self.skipped,
                                  "max_hz": self.cfg.max_hz}
            self.hub.publish(self.state.snapshot())

    def close(self) -> None:
        self.server.close()
        self.record.close()
        self.truth.close()
        self.audit.close()


def _loop(console: _LiveConsole, inbox: Inbox, fused_sub: Any, pub_admin: Any, shutdown: Shutdown) -> None:
    """Until shutdown: events (none lost), the newest estimates, commands, files, then a push if due."""
    while not shutdown.is_set():
        item = inbox.get(console.sampler.wait_s(time.monotonic(), 0.02))
        while item is not None:
            console.on_event(item[2])
            item = inbox.get_nowait()
        for _ in range(FUSED_RING):
            sample = fused_sub.try_recv()
            if sample is None:
                break
            console.on_fused(sample.payload.to_bytes())
        console.serve_commands(pub_admin)
        now = time.monotonic()
        console.poll_files(now)
        console.publish_if_due(now)


def run(cfg: ConsoleConfig, zconf: zenoh.Config, shutdown: Shutdown) -> int:
    logger = setup_logging("console", cfg.node_id, cfg.log_level)
    console = _LiveConsole(cfg, logger)
    topics = Topics(cfg.deployment)
    inbox = Inbox()
    with zenoh.open(zconf) as session:
        fused_sub = session.declare_subscriber(topics.fused, zenoh.handlers.RingChannel(FUSED_RING))
        event_sub = inbox.subscribe(session, topics.event, "event")
        # Commands are few and must arrive: BLOCK (the console's own put waits, nobody else does).
        pub_admin = session.declare_publisher(topics.readmit, congestion_control=zenoh.CongestionControl.BLOCK)
        token = session.liveliness().declare_token(liveliness_key(cfg.deployment, "console", cfg.node_id))
        console.server.start()
        log_event(logger, "console.up", port=console.server.port, record=str(cfg.record or "-"),
                  truth=str(cfg.truth or "-"), audit=str(cfg.audit or "-"), max_hz=cfg.max_hz)
        print(f"console: {console.server.url}", flush=True)
        announce_ready()
        try:
            _loop(console, inbox, fused_sub, pub_admin, shutdown)
        finally:
            console.close()
        log_event(logger, "console.stopping", received=console.state.fused_count, skipped_steps=console.skipped,
                  pushes=console.sampler.pushed, refused=dict(console.server.refused),
                  rejected=console.receiver.rejects.as_dict())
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
