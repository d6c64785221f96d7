"""Sensor: one process hosting one or more sensors, each running its reduced-order Kalman filter.

    python -m services.sensor --model model.npz --keys keys/ --ids 0,1,2 [--tampered 5,6]

For each hosted sensor i (node id ``sensor-<i>``, key file ``keys/sensor-<i>.key``):

- subscribes ``plant/reading/<name_i>`` (sealed by the plant with sensor i's transducer key), or
  ``tampered/<name_i>`` when i is listed in ``--tampered`` (source ``transducer-<name_i>``, the same
  transducer key: the wire the attacker owns), plus ``plant/input`` and ``sched/switch``;
- buffers by step (any arrival order) and, when reading k and input k are both present and steps
  0..k-1 are done, runs ``ReducedFilter.step(y, mode_k, mode_{k-1}, u_{k-1})``;
- publishes ``sensor/<name_i>/estimate`` sealed with its estimate key (body ``zeta``, ``z``, ``y``,
  ``updated``, ``skipped``; header step k, epoch k // N; the gain is not sent: fusion computes it) with congestion control BLOCK (lockstep needs every
  estimate) or DROP with ``--realtime`` (a frozen fusion must not stall the sensor).

A reading that will never come (a later one arrived on the same key, or a later input has been here
for ``--skip-grace-ms``) is skipped: ``ReducedFilter.skip`` (predict only) and an estimate with
``updated: false``; every estimate carries the ranges of steps skipped recently (``skipped``), so
fusion's ledger learns them even when a message is lost. A lost input is fetched from the plant's
input history. With ``--checkpoint`` the filters are checkpointed before each publication and a
restarted process resumes from there, skipping the steps it missed (docs/services.md).
"""

from __future__ import annotations

from services.common import pin_blas

pin_blas()

import argparse  # noqa: E402
import logging  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import zenoh  # noqa: E402

from mtd import wire  # noqa: E402
from mtd.filters import ReducedFilter, reduce_all  # noqa: E402
from mtd.keys import NodeKeys, load_node_keys  # noqa: E402
from mtd.model import load_model  # noqa: E402
from mtd.seal import seal  # noqa: E402
from services import checkpoint  # noqa: E402
from services.checkpoint import SkipRanges  # noqa: E402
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
    parse_ids,
    parse_input,
    query_inputs,
    transducer_id,
)

#: Skipped steps reported in each estimate: ranges that end within this many steps before it. Fusion
#: keeps at least this much ledger history (mtd/journal.py) to replay from.
SKIP_REPORT_HORIZON = 512
#: A sensor without a checkpoint whose first reading is beyond this step joined a run under way: it
#: starts there from the prior (and fusion stops fusing it) instead of predicting through every step
#: it missed. Below it, it skips the few missed steps as it would any lost reading.
RESYNC_AFTER = 50


@dataclass(frozen=True)
class SensorConfig:
    model: Path
    keys: Path
    ids: tuple[int, ...]
    tampered: tuple[int, ...]
    lead: int
    realtime: bool
    skip_grace_ms: float
    checkpoint: Path | None
    node_id: str
    deployment: str
    log_level: str

    @classmethod
    def from_args(cls, a: argparse.Namespace) -> SensorConfig:
        ids = parse_ids(a.ids)
        tampered = parse_ids(a.tampered or "")
        if not ids:
            raise SystemExit("--ids: at least one sensor index")
        if not set(tampered) <= set(ids):
            raise SystemExit(f"--tampered {tampered} must be a subset of --ids {ids}")
        node_id = a.id or "sensors-" + "-".join(str(i) for i in ids)
        return cls(Path(a.model), Path(a.keys), ids, tampered, a.lead, a.realtime, a.skip_grace_ms,
                   Path(a.checkpoint) if a.checkpoint else None, node_id, a.deployment, a.log_level)


def run(cfg: SensorConfig, zconf: zenoh.Config, shutdown: Shutdown) -> int:
    logger = setup_logging("sensor", cfg.node_id, cfg.log_level)
    model = load_model(cfg.model)
    for i in cfg.ids:
        if not 0 <= i < model.m:
            raise SystemExit(f"sensor index {i} out of range 0..{model.m - 1}")
    reduced = reduce_all(model)
    keys: dict[int, NodeKeys] = {i: load_node_keys(cfg.keys / f"sensor-{i}.key") for i in cfg.ids}
    chain = Keychain(*keys.values())
    asker = f"sensor-{cfg.ids[0]}"      # queries go out under the first hosted sensor's query key
    query_seq = SeqSource()
    names = model.sensor_names
    topics = Topics(cfg.deployment)
    receiver = Receiver(logger)

    def sealed_query(step: int) -> bytes:
        return chain.sealed_query(asker, query_seq.next(), step, step // model.epoch_length)

    book = ModeBook(chain, receiver, epoch_length=model.epoch_length, lead=cfg.lead, n_modes=model.n_modes,
                    logger=logger, sign_query=lambda e, _reached: sealed_query(e * model.epoch_length))
    plant_keys = chain.ring("input", "plant")
    estimate_keys = {i: chain.key(f"estimate/{i}", "write") for i in cfg.ids}
    transducer_keys = {i: ({transducer_id(names[i]): chain.key(f"transducer/{i}")} if i in cfg.tampered
                           else chain.ring(f"transducer/{i}", "plant")) for i in cfg.ids}
    filters = {i: ReducedFilter(reduced[i]) for i in cfg.ids}
    next_k = {i: 0 for i in cfg.ids}
    skips = {i: SkipRanges() for i in cfg.ids}
    skipped_total = {i: 0 for i in cfg.ids}
    resumed_from: dict[int, int] = {}
    # since[i]: the step from which sensor i's filter has run from the model's prior. 0 normally; a
    # sensor that joins a run under way without a checkpoint, or whose filter diverged, restarts
    # from the prior at the current step, and says so: fusion then stops fusing it (its cross-
    # covariances with the others are unknown) instead of replaying hundreds of predict-only steps.
    since = {i: 0 for i in cfg.ids}
    if cfg.checkpoint is not None:
        state = checkpoint.load(cfg.checkpoint)
        if state is not None:
            for i in cfg.ids:
                st = state.get("sensors", {}).get(str(i))
                if st is None:
                    continue
                filters[i].restore(st["filter"])
                next_k[i] = int(st["next_k"])
                skips[i] = SkipRanges(st["skipped"])
                skipped_total[i] = int(st.get("skipped_total", 0))
                since[i] = int(st.get("since", 0))
                resumed_from[i] = next_k[i]
    fresh = set(cfg.ids) - set(resumed_from)   # filters that start from the prior in this process
    readings: dict[int, dict[int, float]] = {i: {} for i in cfg.ids}
    newest_reading = {i: -1 for i in cfg.ids}        # highest step of a reading seen, per sensor
    inputs: dict[int, np.ndarray | None] = {}
    input_seen: dict[int, float] = {}                # step -> monotonic time its input arrived
    newest_input = -1
    next_query = 0.0
    seq = {i: SeqSource() for i in cfg.ids}
    to_prepare: list[tuple[int, int]] = []           # (sensor, step) published since the last prepare
    inbox = Inbox()
    N, p = model.epoch_length, model.p
    grace = cfg.skip_grace_ms / 1000.0

    def handle(item: tuple[str, str, bytes]) -> None:
        nonlocal newest_input
        tag, _, payload = item
        if tag == "switch":
            book.offer(payload)
        elif tag == "input":
            env = receiver.accept(payload, plant_keys, expect_type="input", stream="plant/input",
                                  shapes={"u": (p,)}, source="plant")
            if env is not None:
                try:
                    inputs[env.step] = parse_input(env.body)
                except (wire.WireError, KeyError) as err:
                    receiver.reject("field", "plant/input", str(err))
                    return
                input_seen.setdefault(env.step, time.monotonic())
                newest_input = max(newest_input, env.step)
                book.advance(env.step)
        else:
            i = int(tag.split(":", 1)[1])
            if i in cfg.tampered:
                env = receiver.accept(payload, transducer_keys[i], expect_type="tampered",
                                      stream=f"tampered/{names[i]}", source=transducer_id(names[i]))
            else:
                env = receiver.accept(payload, transducer_keys[i], expect_type="reading",
                                      stream=f"plant/reading/{names[i]}", source="plant")
            if env is None:
                return
            y = env.body.get("y")
            if not isinstance(y, float):
                receiver.reject("field", f"reading/{names[i]}", "y must be a float")
                return
            newest_reading[i] = max(newest_reading[i], env.step)
            if i in fresh:
                fresh.discard(i)
                if env.step > RESYNC_AFTER:
                    next_k[i] = since[i] = env.step
                    log_event(logger, "sensor.resync", level=logging.WARNING, sensor=i, step=env.step,
                              why="joined a run under way without a checkpoint: starting from the prior")
            if env.step >= next_k[i]:
                readings[i][env.step] = y

    def pump(timeout: float) -> None:
        item = inbox.get(timeout)
        while item is not None:
            handle(item)
            item = inbox.get_nowait()

    def reading_lost(i: int, k: int) -> bool:
        """Reading k of sensor i will never come: one key keeps its order, so a reading of a later step
        means k was lost (or published before this process subscribed); or the input of a later step
        has been here for the grace period (the reading stream is silent, e.g. the attacker is down).
        Neither can happen in lockstep, where step k+1 starts only after every estimate of k."""
        if newest_reading[i] > k:
            return True
        later = [t for j, t in input_seen.items() if j > k]
        return bool(later) and time.monotonic() - min(later) >= grace

    def fetch_inputs(session: zenoh.Session, k: int) -> None:
        """Input k is missing but a later one arrived: it was lost; ask the plant's history (rate-limited)."""
        nonlocal next_query
        now = time.monotonic()
        if now < next_query:
            return
        next_query = now + 0.2
        wanted = [j for j in range(k, newest_input) if j not in inputs]
        if not wanted:
            return
        got = query_inputs(session, topics, wanted[0], wanted[-1], plant_keys, p, receiver,
                           query=sealed_query(wanted[0]))
        for j, u in got.items():
            inputs.setdefault(j, u)
        log_event(logger, "sensor.inputs_fetched", level=logging.INFO if got else logging.WARNING,
                  first=wanted[0], last=wanted[-1], got=len(got))

    def save_checkpoint() -> None:
        if cfg.checkpoint is None:
            return
        checkpoint.save(cfg.checkpoint, {"version": 1, "sensors": {
            str(i): {"next_k": next_k[i], "filter": filters[i].state(), "skipped": skips[i].ranges,
                     "skipped_total": skipped_total[i], "since": since[i]} for i in cfg.ids}})

    with zenoh.open(zconf) as session:
        subs = [inbox.subscribe(session, topics.switch, "switch"), inbox.subscribe(session, topics.input, "input")]
        for i in cfg.ids:
            key = topics.tampered(names[i]) if i in cfg.tampered else topics.reading(names[i])
            subs.append(inbox.subscribe(session, key, f"reading:{i}"))
        cc = zenoh.CongestionControl.DROP if cfg.realtime else zenoh.CongestionControl.BLOCK
        pubs = {i: session.declare_publisher(topics.estimate(names[i]), congestion_control=cc) for i in cfg.ids}
        token = session.liveliness().declare_token(liveliness_key(cfg.deployment, "sensor", cfg.node_id))
        log_event(logger, "sensor.up", ids=",".join(map(str, cfg.ids)),
                  tampered=",".join(map(str, cfg.tampered)) or "-",
                  dims=",".join(str(reduced[i].dim) for i in cfg.ids),
                  resumed=",".join(f"{i}@{k}" for i, k in resumed_from.items()) or "-")
        if missing_epochs := book.prime_blocking(session, topics, min(next_k.values())):  # the first commands, before the clock runs
            log_event(logger, "schedule.missing", level=logging.WARNING, epochs=missing_epochs, at="start")
        announce_ready()
        while not shutdown.is_set():
            pump(0.02)
            progress = True
            while progress and not shutdown.is_set():
                progress = False
                out: list[tuple[int, bytes]] = []
                for i in cfg.ids:
                    k = next_k[i]
                    have_reading = k in readings[i]
                    lost = not have_reading and reading_lost(i, k)
                    if not have_reading and not lost:
                        continue
                    if k not in inputs:
                        if newest_input > k:
                            fetch_inputs(session, k)
                        if k not in inputs:
                            continue
                    mode = book.wait_mode(k, session, topics, pump, shutdown.is_set)
                    prev = book.wait_mode(k - 1, session, topics, pump, shutdown.is_set) if k else None
                    if mode is None or (k and prev is None):
                        break
                    if have_reading:
                        est = filters[i].step(readings[i].pop(k), mode, prev, inputs[k])
                        # No gain: it depends on the modes only, and fusion computes it itself.
                        body = {"zeta": est.zeta, "z": float(est.z), "y": float(est.y), "updated": True}
                    else:
                        # Predict only (K = 0): fusion's ledger is told through updated/skipped below.
                        zeta = filters[i].skip(mode, prev, inputs[k])
                        skips[i].add(k)
                        skipped_total[i] += 1
                        body = {"zeta": zeta, "z": 0.0, "y": 0.0, "updated": False}
                        log_event(logger, "sensor.skip", level=logging.DEBUG, sensor=i, step=k)
                    if not (np.all(np.isfinite(body["zeta"])) and np.isfinite(body["z"]) and np.isfinite(body["y"])):
                        # The filter diverged (numbers past float64): restart it from the prior at
                        # the next step rather than die on the wire's refusal of NaN/Inf.
                        filters[i] = ReducedFilter(reduced[i])
                        next_k[i] = since[i] = k + 1
                        log_event(logger, "sensor.diverged", level=logging.ERROR, sensor=i, step=k,
                                  why="non-finite estimate: restarting from the prior")
                        progress = True
                        continue
                    body["skipped"] = skips[i].report(k, SKIP_REPORT_HORIZON)
                    body["since"] = since[i]
                    env = wire.Envelope("estimate", f"sensor-{i}", seq[i].next(), k, k // N, body)
                    next_k[i] = k + 1
                    progress = True
                    to_prepare.append((i, k))
                    out.append((i, seal(env, estimate_keys[i])))
                if out:
                    # Checkpoint first, then publish: a crash in between loses a message fusion never
                    # saw (it assumes "updated", which the checkpoint says too), never a state it used.
                    save_checkpoint()
                    # All of a round's estimates in one burst: each put that finds Zenoh's transmit
                    # thread asleep wakes it, and on two busy cores the waker then waits for it
                    # (measured 30-40 us per isolated put against 3-6 us per put in a burst).
                    for i, payload in out:
                        pubs[i].put(payload)
                done = min(next_k.values())
                for j in [j for j in inputs if j < done - 1]:
                    del inputs[j]
                    input_seen.pop(j, None)
                for i in cfg.ids:
                    for j in [j for j in readings[i] if j < next_k[i]]:
                        del readings[i][j]
            # Off the critical path (every estimate that could be computed is out): the next step's
            # gains, which need only the modes of k+1 and k.
            for i, k in to_prepare:
                mode_k, mode_next = book.mode(k), book.mode(k + 1)
                if next_k[i] == k + 1 and mode_k is not None and mode_next is not None:
                    filters[i].prepare(mode_next, mode_k)
            to_prepare.clear()
        log_event(logger, "sensor.stopping", next_step=",".join(str(next_k[i]) for i in cfg.ids),
                  skipped=",".join(f"{i}:{skipped_total[i]}" for i in cfg.ids), rejected=receiver.rejects.as_dict())
        token.undeclare()
        for sub in subs:
            sub.undeclare()
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m services.sensor",
        description="Host one or more sensors: per sensor, a reduced-order Kalman filter fed by its transducer "
                    "reading, publishing sensor/<name>/estimate for each step.",
    )
    p.add_argument("--model", required=True, help="model file (.npz)")
    p.add_argument("--keys", required=True, help="key directory; reads sensor-<i>.key for each hosted id")
    p.add_argument("--ids", required=True, help="sensor indices hosted here, e.g. 0,1,2 or 0-4")
    p.add_argument("--tampered", default="",
                   help="hosted indices whose transducer stream passes through the attacker (tampered/<name>)")
    p.add_argument("--lead", type=int, default=2, help="scheduler lead in epochs, for the replay window (default 2)")
    p.add_argument("--realtime", action="store_true",
                   help="publish estimates with congestion control DROP, so a frozen fusion never stalls the "
                        "sensor (default BLOCK, as lockstep needs)")
    p.add_argument("--skip-grace-ms", type=float, default=50.0,
                   help="skip step k (predict only) when its reading is missing this long after the input of a "
                        "later step arrived (default 50)")
    p.add_argument("--checkpoint", help="checkpoint file: written (atomically) every step, resumed from at start")
    p.add_argument("--id", default=None, help="liveliness id (default sensors-<ids>)")
    add_common_args(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    sys.setswitchinterval(SWITCH_INTERVAL_S)  # see services.protocol.SWITCH_INTERVAL_S
    cfg = SensorConfig.from_args(args)
    shutdown = Shutdown()
    try:
        return run(cfg, config_from_args(args), shutdown)
    finally:
        shutdown.restore()


if __name__ == "__main__":
    run_service(main)
