"""Scheduler: publishes each epoch's sealed switching command ahead of time and answers queries.

    python -m services.scheduler --model model.npz --keys keys/ --lead 2 [--id scheduler-b]

Node id ``scheduler`` (a standby uses the same key file; ``--id`` only changes its liveliness id). The
mode of epoch e is ``Schedule(schedule_secret, ...).mode_of_epoch(e)`` and the command is
``mtd.seal.seal_switch(...)``: sealed, deterministic bytes, so receivers drop a standby's copies as
duplicates.

- publishes ``sched/switch`` for epochs 0..lead at start, then up to ``current + lead`` where
  ``current`` is the epoch of the highest step on a ``plant/input`` message whose header verifies
  with the input stream's MAC key (this node cannot open the input itself), and republishes epochs
  ``current .. current + lead`` every ``--republish-s`` seconds for late joiners;
- a queryable ``sched/epoch/*`` answers the command of any epoch ``0 <= e <= current + lead`` to a
  query that carries a fresh ``query`` envelope for epoch e sealed with the asking node's query key
  (plant, sensors, fusion); anything else is refused and counted. The plant's queries also move
  ``current`` to ``e``: a plant halted because the commands ran out sends no inputs, only queries,
  and a restarted scheduler must learn where the run is from them.

So only the plant can move the scheduler's clock: forged headers and queries are rejected and
counted (``scheduler.stopping`` logs the counts), and commands are never announced more than
``lead`` epochs ahead of the plant.
"""

from __future__ import annotations

from services.common import pin_blas

pin_blas()

import argparse  # noqa: E402
import logging  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

import zenoh  # noqa: E402

from mtd.keys import load_node_keys  # noqa: E402
from mtd.model import load_model  # noqa: E402
from mtd.schedule import Schedule  # noqa: E402
from mtd.seal import seal_switch  # noqa: E402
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
from services.protocol import Keychain, Receiver, Topics  # noqa: E402

NODE = "scheduler"
POLL_S = 0.01      # main loop period: plant/input batches, queries, republishing
INPUT_RING = 256   # plant/input samples kept between two polls (about 2.5 s at 100 Hz, 0.8 s in lockstep)


@dataclass(frozen=True)
class SchedulerConfig:
    model: Path
    keys: Path
    lead: int
    republish_s: float
    startup_listen_s: float
    node_id: str
    deployment: str
    log_level: str

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> SchedulerConfig:
        if args.lead < 1:
            raise SystemExit("--lead must be >= 1")
        return cls(Path(args.model), Path(args.keys), args.lead, args.republish_s, args.startup_listen_s, args.id,
                   args.deployment, args.log_level)


def run(cfg: SchedulerConfig, zconf: zenoh.Config, shutdown: Shutdown) -> int:
    logger = setup_logging("scheduler", cfg.node_id, cfg.log_level)
    model = load_model(cfg.model)
    keys = load_node_keys(cfg.keys / f"{NODE}.key")
    if keys.schedule_secret is None:
        raise SystemExit(f"{cfg.keys / (NODE + '.key')} holds no schedule secret")
    schedule = Schedule(keys.schedule_secret, model.n_modes, model.epoch_length, model.n)
    chain = Keychain(keys)
    # The plant's step counter: the header of plant/input, verified (the body, the input, stays sealed:
    # this node holds the stream's MAC key only).
    plant_keys = chain.ring("input", "plant", "verify")
    switch_key = chain.key("switch", "write")
    receiver = Receiver(logger)
    N = model.epoch_length
    cache: dict[int, bytes] = {}

    def command(e: int) -> bytes:
        if e not in cache:
            cache[e] = seal_switch(epoch=e, mode=schedule.mode_of_epoch(e), start_step=e * N, epoch_length=N,
                                   key=switch_key)
        return cache[e]

    topics = Topics(cfg.deployment)
    current = 0
    published = -1

    def plant_epoch(payload: bytes) -> int | None:
        """Epoch of a plant/input message that verifies as the plant's; None (counted) otherwise."""
        env = receiver.accept(payload, plant_keys, expect_type="input", stream="plant/input", source="plant",
                              header_only=True)
        return None if env is None else env.step // N

    def query_source(query: zenoh.Query, e: int) -> tuple[str, bool] | None:
        """The node that sent a query for epoch ``e``, if the query carries its sealed ``query`` envelope
        for that epoch (fresh: a replayed query is refused); None (counted) otherwise."""
        if query.payload is None:
            receiver.reject("unauthenticated", "sched/epoch", "query without a sealed envelope")
            return None
        env = receiver.accept(query.payload.to_bytes(), chain.query_key, expect_type="query", stream="sched/epoch")
        if env is None:
            return None
        if env.epoch != e:
            receiver.reject("field", "sched/epoch", f"query envelope for epoch {env.epoch} on sched/epoch/{e}")
            return None
        return env.source, env.body.get("reached") is True

    with zenoh.open(zconf) as session:
        # Commands must arrive: BLOCK (they are few and small, so blocking costs nothing).
        pub = session.declare_publisher(topics.switch, congestion_control=zenoh.CongestionControl.BLOCK)
        # plant/input only moves a clock that matters at epoch granularity, so it is read in batches
        # every POLL_S from a Rust-side ring instead of waking this thread for every step: the
        # scheduler's CPU was ~0.2 ms per lockstep step, spent when the plant's input goes out, i.e.
        # exactly while the sensors compute. The ring drops the oldest when full; what counts is the
        # newest verified input, and a flood of forged ones only costs verifications (all counted).
        sub = session.declare_subscriber(topics.input, zenoh.handlers.RingChannel(INPUT_RING))
        queryable = session.declare_queryable(topics.epochs, zenoh.handlers.FifoChannel(256))
        token = session.liveliness().declare_token(liveliness_key(cfg.deployment, "scheduler", cfg.node_id))
        log_event(logger, "scheduler.up", epoch_length=N, modes=model.n_modes, lead=cfg.lead)

        def publish_up_to(last: int) -> int:
            nonlocal published
            for e in range(max(published + 1, last - cfg.lead), last + 1):
                pub.put(command(e))
            published = max(published, last)
            return published

        # A restarted or standby scheduler first listens briefly for the plant's step counter, so it
        # resumes at the current epoch instead of republishing epochs 0..lead (which every receiver
        # would count as replays of old commands).
        def drain_inputs() -> None:
            nonlocal current
            while (sample := sub.try_recv()) is not None:
                if (e := plant_epoch(sample.payload.to_bytes())) is not None:
                    current = max(current, e)

        listen_until = time.monotonic() + cfg.startup_listen_s
        while time.monotonic() < listen_until and not shutdown.is_set():
            shutdown.wait(POLL_S)
            drain_inputs()
        published = current - 1
        publish_up_to(current + cfg.lead)
        log_event(logger, "scheduler.resumed", current=current, published=published)
        announce_ready()
        next_republish = time.monotonic() + cfg.republish_s
        while not shutdown.is_set():
            drain_inputs()
            if current + cfg.lead > published:
                publish_up_to(current + cfg.lead)
                log_event(logger, "scheduler.published", level=logging.DEBUG, up_to=published)
            while (query := queryable.try_recv()) is not None:
                try:
                    e = int(str(query.key_expr).rsplit("/", 1)[-1])
                except ValueError:
                    e = -1
                # Only authenticated queries are answered; only the plant's move `current` (a stalled
                # plant sends no inputs, only queries); the others are answered within the window.
                asked = query_source(query, e) if e >= 0 else None
                source = asked[0] if asked is not None else None
                if asked == ("plant", True):  # the plant is at epoch e (not asking ahead)
                    current = max(current, e)
                if source is not None and 0 <= e <= current + cfg.lead:
                    query.reply(query.key_expr, command(e))
                else:
                    log_event(logger, "scheduler.query_refused", level=logging.WARNING, key=str(query.key_expr),
                              current=current, source=source or "-")
                query.drop()
            now = time.monotonic()
            if now >= next_republish:
                for e in range(current, published + 1):
                    pub.put(command(e))
                next_republish = now + cfg.republish_s
            shutdown.wait(POLL_S)
        log_event(logger, "scheduler.stopping", published=published, current=current,
                  rejected=receiver.rejects.as_dict())
        token.undeclare()
        queryable.undeclare()
        sub.undeclare()
        pub.undeclare()
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m services.scheduler",
        description="Publish sealed switching commands (sched/switch) 'lead' epochs ahead and answer "
                    "sched/epoch/<e> queries. Node id 'scheduler'; a standby with the same key file is safe.",
    )
    p.add_argument("--model", required=True, help="model file (.npz)")
    p.add_argument("--keys", required=True, help="key directory; only scheduler.key is read")
    p.add_argument("--lead", type=int, default=2, help="epochs announced ahead of the current one (default 2)")
    p.add_argument("--republish-s", type=float, default=0.5,
                   help="period of republishing epochs current..current+lead for late joiners (default 0.5)")
    p.add_argument("--startup-listen-s", type=float, default=0.3,
                   help="at start, listen this long for plant/input to resume at the current epoch (default 0.3)")
    p.add_argument("--id", default="scheduler", help="liveliness id (default scheduler; e.g. scheduler-b)")
    add_common_args(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    cfg = SchedulerConfig.from_args(args)
    shutdown = Shutdown()
    try:
        return run(cfg, config_from_args(args), shutdown)
    finally:
        shutdown.restore()


if __name__ == "__main__":
    run_service(main)
