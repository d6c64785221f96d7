"""Eavesdropping attacker: records all traffic of a deployment and feeds what it learns to its policy.

    python -m services.eavesdropper --model model.npz --sensors 5-9 --kappa 2 --seed S \\
        [--leaked-keys keys/sensor-0.key] [--summary eavesdropper.json] [--deployment demo]

Threat model (DESIGN section 6): the attacker reads every message on the network and owns the
transducer streams of the compromised sensors. This process subscribes to ``mtd/<deployment>/**``
and keeps, for every key, how many messages and bytes it saw; what it can *use* is:

- the switching commands on ``sched/switch``. Their timing (one command per epoch, published ahead)
  only tells it the epoch boundaries, which are public anyway (N is in the model). The mode inside is
  encrypted with ChaCha20-Poly1305: **without a key** it cannot open it, so its best policy is the
  guesser (``mtd.attacks.make_policy("guess", ...)``, with the same generator as
  ``services.attacker``, so the run reproduces ``mtd.sim.simulate(attack=AttackSpec("guess", ...))``);
- **with a leaked key file** (``--leaked-keys``: any node file holding the schedule AEAD key and the
  scheduler's MAC key, e.g. a sensor's, the plant's or the scheduler's), it verifies and decrypts every
  command it overhears (``mtd.wire.decode`` + ``mtd.wire.open_switch``) and becomes the oracle: the
  policy ``make_policy("oracle", leaked_schedule=<the decrypted modes>)``. It never uses the
  schedule secret even if the file holds one: everything comes from the traffic. An epoch it has not
  overheard yet is fetched with a query on ``sched/epoch/<e>`` (anyone may query; the answer is
  just as encrypted).

It tampers exactly like ``services.attacker``: per step, once it has the plant's readings of all
compromised sensors (``plant/reading/<s>``, read without verification), it calls
``Attacker(policy).tamper(k, y)`` and publishes ``tampered/<s>`` (zero-key envelope, BLOCK). With the
leaked key it waits, before step k, until it knows the mode of k's epoch (commands come ``lead``
epochs ahead, so in practice it never waits). ``--summary`` writes, at exit, what it saw and what it
learned: messages by key, epochs seen, modes decrypted, and the policy's mode sequence.
"""

from __future__ import annotations

from services.common import pin_blas

pin_blas()

import argparse  # noqa: E402
import collections  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import os  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import zenoh  # noqa: E402

from mtd import wire  # noqa: E402
from mtd.attacks import Attacker, make_policy  # noqa: E402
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
from services.protocol import ZERO_KEY, Inbox, SeqSource, Topics, parse_ids, raw_header, transducer_id  # noqa: E402


@dataclass(frozen=True)
class EavesdropperConfig:
    model: Path
    sensors: tuple[int, ...]
    kappa: float
    start: int
    seed: int
    leaked_keys: Path | None
    summary: Path | None
    node_id: str
    deployment: str
    log_level: str

    @classmethod
    def from_args(cls, a: argparse.Namespace) -> EavesdropperConfig:
        sensors = parse_ids(a.sensors)
        if not sensors:
            raise SystemExit("--sensors: at least one sensor index")
        return cls(Path(a.model), sensors, a.kappa, a.start, a.seed, Path(a.leaked_keys) if a.leaked_keys else None,
                   Path(a.summary) if a.summary else None, a.id, a.deployment, a.log_level)


class OverheardSchedule:
    """Modes decrypted from overheard switching commands (only with a leaked AEAD key)."""

    def __init__(self, keyring: dict[str, bytes] | None, aead_key: bytes | None, epoch_length: int) -> None:
        self._keyring = keyring
        self._aead = aead_key
        self.N = epoch_length
        self.modes: dict[int, int] = {}
        self.epochs_seen: set[int] = set()
        self.undecryptable = 0

    @property
    def can_decrypt(self) -> bool:
        return self._aead is not None

    def overhear(self, payload: bytes) -> None:
        header = raw_header(payload)
        if header is not None:
            self.epochs_seen.add(header[0] // self.N)  # timing: the epoch boundaries, public anyway
        if self._aead is None or self._keyring is None:
            self.undecryptable += 1
            return
        try:
            env = wire.decode(payload, self._keyring, expect_type="switch")
            self.modes.setdefault(env.epoch, wire.open_switch(env, self._aead))
        except wire.WireError:
            self.undecryptable += 1  # forged or noise: nothing to learn

    def __call__(self, epoch: int) -> int:
        return self.modes[epoch]


def run(cfg: EavesdropperConfig, zconf: zenoh.Config, shutdown: Shutdown) -> int:
    logger = setup_logging("eavesdropper", cfg.node_id, cfg.log_level)
    model = load_model(cfg.model)
    names = model.sensor_names
    N = model.epoch_length
    for s in cfg.sensors:
        if not 0 <= s < model.m:
            raise SystemExit(f"sensor index {s} out of range 0..{model.m - 1}")
    keyring = aead = None
    if cfg.leaked_keys is not None:
        leaked = load_node_keys(cfg.leaked_keys)
        if leaked.schedule_aead is None or "scheduler" not in leaked.keyring():
            raise SystemExit(f"{cfg.leaked_keys} holds no schedule AEAD key or no scheduler MAC key")
        keyring, aead = {"scheduler": leaked.keyring()["scheduler"]}, leaked.schedule_aead
    book = OverheardSchedule(keyring, aead, N)
    _, attack_ss = np.random.SeedSequence(cfg.seed).spawn(2)
    topics = Topics(cfg.deployment)
    inbox = Inbox()
    seq = SeqSource()
    seen_msgs: collections.Counter[str] = collections.Counter()
    seen_bytes: collections.Counter[str] = collections.Counter()
    pending: dict[int, dict[int, float]] = {}
    reading_keys = {topics.reading(names[s]): s for s in cfg.sensors}
    attacker: Attacker | None = None
    next_k = 0
    queries = 0

    def make_attacker() -> Attacker:
        rng = np.random.default_rng(attack_ss)
        if book.can_decrypt:
            policy = make_policy("oracle", model, cfg.sensors, kappa=cfg.kappa, start=cfg.start, rng=rng,
                                 leaked_schedule=book)
        else:
            policy = make_policy("guess", model, cfg.sensors, kappa=cfg.kappa, start=cfg.start, rng=rng)
        return Attacker(policy)

    with zenoh.open(zconf) as session:
        sub = inbox.subscribe(session, f"{topics.prefix}/**", "all")
        pubs = {s: session.declare_publisher(topics.tampered(names[s]), congestion_control=zenoh.CongestionControl.BLOCK)
                for s in cfg.sensors}
        token = session.liveliness().declare_token(liveliness_key(cfg.deployment, "eavesdropper", cfg.node_id))
        log_event(logger, "eavesdropper.up", sensors=",".join(map(str, cfg.sensors)), kappa=cfg.kappa,
                  leaked=cfg.leaked_keys is not None)
        announce_ready()

        def missing_epoch(k: int) -> int | None:
            """With a key: the first epoch whose mode step k needs and that is still unknown."""
            if not book.can_decrypt:
                return None
            missing = sorted(e for e in {cfg.start // N, k // N} if e not in book.modes)
            return missing[0] if missing else None

        while not shutdown.is_set():
            item = inbox.get(0.05)
            while item is not None:
                _, key, payload = item
                stream = key.removeprefix(topics.prefix + "/")
                seen_msgs[stream] += 1
                seen_bytes[stream] += len(payload)
                if key == topics.switch:
                    book.overhear(payload)
                elif key in reading_keys:
                    header = raw_header(payload)
                    y = header[1].get("y") if header else None
                    if header is not None and isinstance(y, float) and header[0] >= next_k:
                        pending.setdefault(header[0], {})[reading_keys[key]] = y
                item = inbox.get_nowait()
            while next_k in pending and len(pending[next_k]) == len(cfg.sensors):
                k = next_k
                e = missing_epoch(k)
                if e is not None:
                    for reply in session.get(topics.epoch(e), timeout=0.5):
                        if reply.ok is not None:
                            book.overhear(reply.ok.payload.to_bytes())
                    queries += 1
                    break
                if attacker is None:
                    attacker = make_attacker()
                got = pending.pop(k)
                tampered = attacker.tamper(k, np.array([got[s] for s in cfg.sensors]))
                for s, value in zip(cfg.sensors, tampered):
                    env = wire.Envelope("tampered", transducer_id(names[s]), seq.next(), k, k // N, {"y": float(value)})
                    pubs[s].put(wire.encode(env, ZERO_KEY))
                log_event(logger, "eavesdropper.step", level=logging.DEBUG, step=k)
                next_k = k + 1
        policy_modes = dict(getattr(attacker.policy, "guesses", {})) if attacker is not None else {}
        summary = {
            "leaked_key": cfg.leaked_keys is not None,
            "policy": "oracle" if book.can_decrypt else "guess",
            "messages_by_key": dict(seen_msgs),
            "bytes_by_key": dict(seen_bytes),
            "messages": sum(seen_msgs.values()),
            "epochs_seen": sorted(book.epochs_seen),
            "modes_decrypted": {str(e): m for e, m in sorted(book.modes.items())},
            "switch_undecryptable": book.undecryptable,
            "policy_modes": {str(e): m for e, m in sorted(policy_modes.items())},
            "steps_tampered": next_k,
            "queries": queries,
        }
        log_event(logger, "eavesdropper.stopping", next_step=next_k, messages=summary["messages"],
                  decrypted=len(book.modes), policy=summary["policy"])
        if cfg.summary is not None:
            tmp = cfg.summary.with_name(cfg.summary.name + ".tmp")
            tmp.write_text(json.dumps(summary, indent=2, sort_keys=True))
            os.replace(tmp, cfg.summary)
        token.undeclare()
        sub.undeclare()
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m services.eavesdropper",
        description="Record all traffic on mtd/<deployment>/** and tamper the compromised sensors' transducer "
                    "streams with the best policy that traffic allows: guess without a key, oracle with "
                    "--leaked-keys (decrypts the switching commands).",
    )
    p.add_argument("--model", required=True, help="model file (.npz): public knowledge Gamma")
    p.add_argument("--sensors", required=True, help="compromised sensor indices, e.g. 5-9")
    p.add_argument("--kappa", type=float, default=2.0, help="attack size in innovation std devs (default 2)")
    p.add_argument("--start", type=int, default=0, help="first attacked step (default 0)")
    p.add_argument("--seed", type=int, default=0, help="run seed, as mtd.sim.simulate(seed=...) (default 0)")
    p.add_argument("--leaked-keys", help="a leaked node key file holding the schedule AEAD key")
    p.add_argument("--summary", help="write what was seen and learned to this JSON file at exit")
    p.add_argument("--id", default="eavesdropper", help="liveliness id (default eavesdropper)")
    add_common_args(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    cfg = EavesdropperConfig.from_args(args)
    shutdown = Shutdown()
    try:
        return run(cfg, config_from_args(args), shutdown)
    finally:
        shutdown.restore()


if __name__ == "__main__":
    run_service(main)
