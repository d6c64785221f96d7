"""Plant: the simulated physical world, and the clock of the deployment.

    python -m services.plant --model model.npz --keys keys/ --seed 0 --steps 300 \\
        --mode lockstep|realtime [--rate 20] [--record truth.jsonl]

Node id ``plant``. Per step k:

1. obtains mode_k from the scheduler's switching commands (``ModeBook``, query fallback);
2. publishes ``plant/input`` for step k: the input u_{k-1} it applied to reach x_k (``has_u`` False
   when none was applied: step 0, or no feedback), then one ``plant/reading/<sensor>`` per sensor
   (body ``{"y": float}``; the readings draw v_k);
Every body is sealed with its stream's key (``mtd.seal``): the readings with each sensor's
transducer key, the input with the input key; the plant reads only ``fusion/control``.

3. lockstep: waits for ``fusion/control`` of step k and advances with its ``u`` (``None`` if fusion
   sends none); realtime: at the next tick advances with the latest fused input it has received
   (for step k if it arrived, else the newest older one, else none) and says so in the next
   ``plant/input``;
4. records ground truth (k, mode, x_k, u_k applied, wall time t) to ``--record``: truth never goes on
   the network.

Real time uses congestion control DROP (a frozen consumer never delays the clock); the published
inputs stay available on the queryable ``plant/history/input/<first>/<last>`` for a sensor or fusion
that lost one (the query must carry its sealed ``query`` envelope).
When no switching command is known for the next step (the scheduler is down longer than its lead),
the plant halts, records ``schedule_exhausted`` and, once a command arrives, ``schedule_restored``.

Random draws: ``Plant(model, default_rng(SeedSequence(seed).spawn(2)[0]))``, exactly as
``mtd.sim.simulate``, so a lockstep run reproduces it. Exit 0 after ``--steps`` (0 = until signalled).
"""

from __future__ import annotations

from services.common import pin_blas

pin_blas()

import argparse  # noqa: E402
import logging  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from typing import Any  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import zenoh  # noqa: E402

from mtd import wire  # noqa: E402
from mtd.keys import load_node_keys  # noqa: E402
from mtd.model import load_model  # noqa: E402
from mtd.plant import Plant  # noqa: E402
from mtd.seal import seal  # noqa: E402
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
    input_body,
    parse_input,
)
from services.recording import JsonlRecorder  # noqa: E402

NODE = "plant"
HISTORY = 4096      # steps of published inputs kept for plant/history/input queries
STALL_S = 0.5       # waiting this long for a switching command is reported as schedule_exhausted
MATCH_WAIT_S = 3.0  # at start, wait at most this long for every stream to have a subscriber


@dataclass(frozen=True)
class PlantConfig:
    model: Path
    keys: Path
    seed: int
    steps: int
    mode: str
    rate: float
    record: Path | None
    lead: int
    wait_fusion_s: float
    node_id: str
    deployment: str
    log_level: str

    @classmethod
    def from_args(cls, a: argparse.Namespace) -> PlantConfig:
        if a.steps < 0 or a.rate <= 0:
            raise SystemExit("--steps must be >= 0 and --rate > 0")
        return cls(Path(a.model), Path(a.keys), a.seed, a.steps, a.mode, a.rate,
                   Path(a.record) if a.record else None, a.lead, a.wait_fusion_s, a.id, a.deployment, a.log_level)


def run(cfg: PlantConfig, zconf: zenoh.Config, shutdown: Shutdown) -> int:
    logger = setup_logging("plant", cfg.node_id, cfg.log_level)
    model = load_model(cfg.model)
    keys = load_node_keys(cfg.keys / f"{NODE}.key")
    plant_ss, _ = np.random.SeedSequence(cfg.seed).spawn(2)
    plant = Plant(model, np.random.default_rng(plant_ss))
    topics = Topics(cfg.deployment)
    receiver = Receiver(logger)
    seq = SeqSource()
    N = model.epoch_length

    chain = Keychain(keys)

    def sign_query(e: int, reached: bool) -> bytes:
        # The plant's queries for a missing epoch are sealed with its query key: they are how a
        # restarted scheduler learns the epoch of a plant that halted because the commands ran out.
        return chain.sealed_query(NODE, seq.next(), e * N, e, reached=reached)

    book = ModeBook(chain, receiver, epoch_length=model.epoch_length, lead=cfg.lead, n_modes=model.n_modes,
                    logger=logger, sign_query=sign_query)
    control_keys = chain.ring("control", "fusion")
    input_key = chain.key("input", "write")
    reading_keys = [chain.key(f"transducer/{s}", "write") for s in range(model.m)]
    fused_u: dict[int, np.ndarray | None] = {}
    inbox = Inbox()
    p = model.p
    lockstep = cfg.mode == "lockstep"
    # Lockstep: BLOCK, nothing may be lost (the run must equal the in-process one). Realtime: DROP, so
    # a stalled consumer (a frozen fusion or sensor) never delays the physical clock; a sensor whose
    # reading is lost skips that step (predict only) and a lost input is fetched from the history below.
    cc = zenoh.CongestionControl.BLOCK if lockstep else zenoh.CongestionControl.DROP
    history: dict[int, bytes] = {}      # step -> the plant/input payload published for it

    def handle(item: tuple[str, str, bytes]) -> None:
        tag, _, payload = item
        if tag == "switch":
            book.offer(payload)
        elif tag == "control":
            env = receiver.accept(payload, control_keys, expect_type="control", stream="fusion/control",
                                  shapes={"u": (p,)}, source="fusion")
            if env is not None:
                try:
                    fused_u[env.step] = parse_input(env.body)
                except (wire.WireError, KeyError) as err:
                    receiver.reject("field", "fusion/control", str(err))

    def pump(timeout: float) -> None:
        item = inbox.get(timeout)
        while item is not None:
            handle(item)
            item = inbox.get_nowait()

    recorder = JsonlRecorder(cfg.record)
    # The truth record of step k is written after step k+1's messages are out (off the critical path
    # fusion -> plant -> sensors); anything else written to the record flushes it first, so the file
    # keeps its order.
    truth_pending: list[dict[str, Any]] = []

    def write_truth() -> None:
        for rec in truth_pending:
            recorder.write(rec)
        truth_pending.clear()

    def answer_queries(queryable: Any) -> None:
        # plant/history/input/<first>/<last>: the input messages as published (sealed, byte-identical),
        # only to a query sealed by a node that reads the input (a sensor or fusion).
        while (query := queryable.try_recv()) is not None:
            try:
                first, last = (int(x) for x in str(query.key_expr).rsplit("/", 2)[-2:])
            except ValueError:
                first, last = 0, -1
            asker = None
            if query.payload is None:
                receiver.reject("unauthenticated", "plant/history", "query without a sealed envelope")
            else:
                asker = receiver.accept(query.payload.to_bytes(), chain.query_key, expect_type="query",
                                        stream="plant/history")
            if asker is None:
                first, last = 0, -1
            for j in range(max(first, 0), min(last, first + HISTORY) + 1):
                if j in history:
                    query.reply(query.key_expr, history[j])
            query.drop()

    with zenoh.open(zconf) as session:
        subs = [inbox.subscribe(session, topics.switch, "switch"), inbox.subscribe(session, topics.control, "control")]
        queryable = session.declare_queryable(topics.input_histories, zenoh.handlers.FifoChannel(256))
        inner_pump = pump

        def pump(timeout: float) -> None:  # noqa: F811 - the same pump, also answering history queries
            inner_pump(timeout)
            answer_queries(queryable)

        stall: dict[str, float] = {}

        def stop_or_note_stall() -> bool:
            # Called while wait_mode waits for a switching command: after STALL_S the commands have run
            # out (scheduler down longer than its lead); say so once, as a log event and in the record.
            now = time.monotonic()
            start = stall.setdefault("since", now)
            if now - start >= STALL_S and "noted" not in stall:
                stall["noted"] = 1.0
                log_event(logger, "plant.schedule_exhausted", level=logging.ERROR, step=k, epoch=k // N,
                          waited_s=round(now - start, 3))
                write_truth()
                recorder.write({"event": "schedule_exhausted", "k": k, "epoch": k // N, "t": time.time()})
            return shutdown.is_set()
        pub_input = session.declare_publisher(topics.input, congestion_control=cc)
        pub_reading = [session.declare_publisher(topics.reading(name), congestion_control=cc)
                       for name in model.sensor_names]
        token = session.liveliness().declare_token(liveliness_key(cfg.deployment, "plant", cfg.node_id))
        log_event(logger, "plant.up", mode=cfg.mode, steps=cfg.steps, seed=cfg.seed, n=model.n, m=model.m)
        if missing_epochs := book.prime_blocking(session, topics, 0):  # the first commands, before the clock runs
            log_event(logger, "schedule.missing", level=logging.WARNING, epochs=missing_epochs, at="start")
        # A put from a fresh session is dropped until the router has told it of the subscribers: wait
        # (at most MATCH_WAIT_S) until the input and every reading have one, or step 0 may be lost,
        # which stalls a lockstep run for good (seen: a run whose attacker never got step 0).
        waited = time.monotonic()
        while (not shutdown.is_set() and time.monotonic() - waited < MATCH_WAIT_S
               and not all(pub.matching_status.matching for pub in (pub_input, *pub_reading))):
            pump(0.02)
        if not all(pub.matching_status.matching for pub in (pub_input, *pub_reading)):
            log_event(logger, "plant.unmatched", level=logging.WARNING, waited_s=MATCH_WAIT_S,
                      readings=[name for pub, name in zip(pub_reading, model.sensor_names)
                                if not pub.matching_status.matching])
        announce_ready()
        u_prev: np.ndarray | None = None
        k = 0
        period = 1.0 / cfg.rate
        next_tick = time.monotonic()
        code = 0
        while not shutdown.is_set() and (cfg.steps == 0 or k < cfg.steps):
            stall.clear()
            mode = book.wait_mode(k, session, topics, pump, stop_or_note_stall)
            if mode is None:
                break
            if "noted" in stall:
                waited = time.monotonic() - stall["since"]
                log_event(logger, "plant.schedule_restored", level=logging.WARNING, step=k, waited_s=round(waited, 3))
                write_truth()
                recorder.write({"event": "schedule_restored", "k": k, "epoch": k // N, "waited_s": waited,
                                "t": time.time()})
                next_tick = time.monotonic()  # the clock halted: do not rush through the missed ticks
            y = plant.read(mode)
            x_k = plant.x.copy()
            e = k // N
            payload = seal(wire.Envelope("input", NODE, seq.next(), k, e, input_body(u_prev, p)), input_key)
            history[k] = payload
            history.pop(k - HISTORY, None)
            # Encode the whole step first, then put it in one burst: the first put wakes Zenoh's
            # transmit thread, and the puts right behind it are cheap while it is awake (measured in
            # the sensors: 30-40 us of wall time for an isolated put under load, 3-6 us in a burst).
            readings = [seal(wire.Envelope("reading", NODE, seq.next(), k, e, {"y": float(y[s])}), reading_keys[s])
                        for s in range(len(pub_reading))]
            pub_input.put(payload)
            for pub, reading in zip(pub_reading, readings):
                pub.put(reading)
            write_truth()
            if lockstep:
                waited = time.monotonic()
                while k not in fused_u and not shutdown.is_set():
                    pump(0.05)
                    if cfg.wait_fusion_s and time.monotonic() - waited > cfg.wait_fusion_s:
                        log_event(logger, "plant.fusion_timeout", level=logging.ERROR, step=k)
                        code = 3
                        break
                if k not in fused_u:
                    break
                u = fused_u.pop(k)
            else:
                next_tick += period
                if time.monotonic() - next_tick > 5 * period:
                    next_tick = time.monotonic()  # the process was frozen or starved: slip, do not burst
                while not shutdown.is_set():
                    remaining = next_tick - time.monotonic()
                    if remaining <= 0:
                        break
                    pump(min(remaining, 0.05))
                ready = [j for j in fused_u if j <= k]
                if ready:
                    newest = max(ready)
                    u = fused_u[newest]
                    if newest != k:
                        log_event(logger, "plant.late_input", level=logging.DEBUG, step=k, applied_from=newest)
                    for j in ready:
                        del fused_u[j]
                else:
                    u = u_prev  # nothing new from fusion: hold the previous input
                    log_event(logger, "plant.late_input", level=logging.DEBUG, step=k, applied_from="held")
            plant.advance(mode, u)
            truth_pending.append({"k": k, "mode": mode, "x": x_k, "u": u, "t": time.time()})
            u_prev = u
            k += 1
        log_event(logger, "plant.stopping", steps_done=k, rejected=receiver.rejects.as_dict())
        write_truth()
        recorder.close()
        token.undeclare()
        queryable.undeclare()
        for sub in subs:
            sub.undeclare()
    return code


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m services.plant",
        description="Simulated plant: applies the scheduled mode and the fused input, publishes readings "
                    "(plant/reading/<sensor>) and the applied input (plant/input); records ground truth.",
    )
    p.add_argument("--model", required=True, help="model file (.npz)")
    p.add_argument("--keys", required=True, help="key directory; only plant.key is read")
    p.add_argument("--seed", type=int, default=0, help="run seed, as mtd.sim.simulate(seed=...) (default 0)")
    p.add_argument("--steps", type=int, default=0, help="steps to run, 0 = until signalled (default 0)")
    p.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep",
                   help="lockstep: wait for fusion's estimate of each step; realtime: fixed rate (default lockstep)")
    p.add_argument("--rate", type=float, default=20.0, help="steps per second in realtime mode (default 20)")
    p.add_argument("--record", help="ground-truth JSONL file (k, mode, x, u)")
    p.add_argument("--lead", type=int, default=2, help="scheduler lead in epochs, for the replay window (default 2)")
    p.add_argument("--wait-fusion-s", type=float, default=0.0,
                   help="lockstep: give up (exit 3) if fusion is silent this long; 0 = wait forever (default)")
    p.add_argument("--id", default="plant", help="liveliness id (default plant)")
    add_common_args(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    sys.setswitchinterval(SWITCH_INTERVAL_S)  # see services.protocol.SWITCH_INTERVAL_S
    cfg = PlantConfig.from_args(args)
    shutdown = Shutdown()
    try:
        return run(cfg, config_from_args(args), shutdown)
    finally:
        shutdown.restore()


if __name__ == "__main__":
    run_service(main)
