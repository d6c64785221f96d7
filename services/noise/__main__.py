"""Noise attacker: publishes bad input on every key expression of a deployment, holding no key.

    python -m services.noise --model model.npz --deployment demo [--rate 200] [--count 4000 | --duration 30]
        [--seed 0] [--summary noise.json]

Threat model (DESIGN section 6): the attacker can read all traffic and publish anything, but holds
no key. This process does exactly that, to show that strict decoding, tags, replay windows and
epoch windows turn everything it sends into counted rejections and nothing else. It subscribes to
``mtd/<deployment>/**`` (keeping the last valid-looking messages of every key for replays) and, at
a bounded rate (``--rate`` messages per second, DROP congestion control, so it can never stall a
BLOCK stream of the run), publishes on every key the services use:

============== ====================================================================================
kind           what it sends (expected rejection reason at the receivers)
============== ====================================================================================
garbage        random bytes, truncated msgpack, a msgpack list or int (``malformed``)
noncanonical   a captured message re-encoded with its keys in another order (``malformed``)
version        a well-formed envelope with ``v = 2`` (``version``)
fields         wrong header types: ``seq`` a string, ``k`` a bool, missing ``e``, extra keys (``field``)
type           an envelope of the wrong type for the key (``type``)
source         an envelope from a source nobody knows (``unknown_source``)
shape          an array of the wrong shape, tagged with a random key (``tag``: tags are checked first)
nonfinite      NaN/Inf arrays (random key: ``tag``)
oversize       70 kB payloads (``oversize``)
bad_tag        a captured message with one tag bit flipped, or its body changed (``tag``)
replay         exact copies of captured messages, re-published 1 s or more later (``duplicate``,
               dropped silently, or ``replay``)
epoch_old      captured switching commands of past epochs (``epoch_old``)
epoch_forged   switching commands for the next and far-future epochs sealed with random keys
               (``tag``)
sealed         a captured sealed body with one ciphertext bit flipped and the tag recomputed with a
               random key (``tag``), or a plaintext body where a sealed one belongs (``tag``)
admin          a forged ``admin/readmit`` (``tag``) and commands under other ``admin/**`` keys
               (``admin_key``)
queries        one a second, without a sealed query envelope (refused and counted
               ``unauthenticated``, or with a random-key envelope, ``tag``): ``sched/epoch/0``,
               ``sched/epoch/<bad>``, ``plant/history/input/<bad>/<bad>``
============== ====================================================================================

Switching commands for ``epoch_old`` replays come from what it overhears on ``sched/switch``: the
scheduler answers only sealed queries.

Bounded: it stops publishing after ``--count`` messages or ``--duration`` seconds, whichever comes
first, then idles until SIGINT/SIGTERM (exit 0). ``--summary`` writes what it sent, by kind and key.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import msgpack
import numpy as np
import zenoh

from mtd import wire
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
from mtd.seal import SealKey, seal, seal_switch
from services.protocol import Topics, transducer_id

KINDS = ("garbage", "noncanonical", "version", "fields", "type", "source", "shape", "nonfinite", "oversize",
         "bad_tag", "sealed", "replay", "epoch_old", "epoch_forged", "admin")

#: Per key expression: the message type its receivers expect and the source they accept.
_STREAM_TYPES = {"reading": ("reading", "plant"), "input": ("input", "plant"), "estimate": ("estimate", None),
                 "tampered": ("tampered", None), "fused": ("fused", "fusion"), "switch": ("switch", "scheduler"),
                 "readmit": ("admin", "operator"), "admin_other": ("admin", "operator")}


@dataclass(frozen=True)
class NoiseConfig:
    model: Path
    rate: float
    count: int
    duration: float
    seed: int
    replay_delay: float
    summary: Path | None
    hosts: tuple[str, ...]
    node_id: str
    deployment: str
    log_level: str

    @classmethod
    def from_args(cls, a: argparse.Namespace) -> NoiseConfig:
        if not 0 < a.rate <= 5000:
            raise SystemExit(f"--rate must be in (0, 5000] messages per second, got {a.rate}")
        if a.count < 0 or a.duration <= 0:
            raise SystemExit("--count must be >= 0 and --duration > 0")
        hosts = tuple(h.strip() for h in (a.hosts or "").split(",") if h.strip())
        return cls(Path(a.model), a.rate, a.count, a.duration, a.seed, a.replay_delay,
                   Path(a.summary) if a.summary else None, hosts, a.id, a.deployment, a.log_level)


class Capture:
    """The last valid-looking messages seen per key, with their arrival time (filled by a callback)."""

    def __init__(self, per_key: int = 64) -> None:
        self._lock = threading.Lock()
        self._by_key: dict[str, collections.deque[tuple[float, bytes]]] = {}
        self._per_key = per_key
        self.seen = 0
        self._switch_by_epoch: dict[int, tuple[float, bytes]] = {}

    def callback(self, sample: zenoh.Sample) -> None:
        key, payload = str(sample.key_expr), sample.payload.to_bytes()
        if len(payload) > 65536:
            return
        with self._lock:
            self._by_key.setdefault(key, collections.deque(maxlen=self._per_key)).append((time.monotonic(), payload))
            self.seen += 1
            if key.endswith("/sched/switch") and len(self._switch_by_epoch) < 4096:
                doc = _parse(payload)
                if doc is not None and isinstance(doc.get("e"), int):
                    self._switch_by_epoch.setdefault(doc["e"], (time.monotonic(), payload))

    def add_switch(self, payload: bytes) -> None:
        """A valid-looking command obtained by querying ``sched/epoch/<e>``."""
        doc = _parse(payload)
        if doc is not None and isinstance(doc.get("e"), int):
            with self._lock:
                self._switch_by_epoch.setdefault(doc["e"], (time.monotonic(), payload))

    def oldest_switches(self, age: float, n: int = 3) -> list[bytes]:
        """The first-seen commands of the ``n`` lowest epochs seen at least ``age`` seconds ago."""
        now = time.monotonic()
        with self._lock:
            old = sorted((e, p) for e, (t, p) in self._switch_by_epoch.items() if now - t >= age)
        return [p for _, p in old[:n]]

    def older_than(self, key: str, age: float) -> list[bytes]:
        now = time.monotonic()
        with self._lock:
            return [p for t, p in self._by_key.get(key, ()) if now - t >= age]

    def keys(self) -> list[str]:
        with self._lock:
            return list(self._by_key)


def _header(t: str, src: str, seq: int, k: int, e: int, body: dict) -> dict:
    return {"v": 1, "t": t, "src": src, "seq": seq, "k": k, "e": e, "b": body}


def _pack(doc: object) -> bytes:
    return msgpack.packb(doc, use_bin_type=True)


def _parse(payload: bytes) -> dict | None:
    try:
        doc = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except Exception:  # noqa: BLE001 - a captured message we cannot parse is simply not used
        return None
    return doc if isinstance(doc, dict) and "tag" in doc else None


class Forger:
    """Builds one bad payload of a given kind for a given stream; ``rng`` is the only randomness."""

    def __init__(self, rng: np.random.Generator, model, capture: Capture, topics: Topics, replay_delay: float) -> None:
        self.rng = rng
        self.model = model
        self.capture = capture
        self.topics = topics
        self.replay_delay = replay_delay
        self.N = model.epoch_length

    def _key(self) -> bytes:
        return self.rng.bytes(32)

    def _step(self) -> int:
        return int(self.rng.integers(0, 10_000))

    def _body(self, stream: str) -> dict:
        n, p = self.model.n, self.model.p
        if stream == "estimate":
            m = self.model.m
            return {"ids": np.arange(m), "present": np.ones(m, dtype=bool), "updated": np.ones(m, dtype=bool),
                    "zeta": np.zeros((m, n)), "z": np.zeros(m), "y": np.zeros(m), "since": np.zeros(m, dtype=np.int64),
                    "skipped": np.zeros((m, 65), dtype=np.uint8), "skip_from": np.full(m, -1)}
        if stream == "input":
            return {"has_u": True, "u": np.zeros(p)}
        if stream == "fused":
            return {"x": np.zeros(n), "has_u": True, "u": np.zeros(p)}
        if stream == "readmit":
            return {"sensor": int(self.rng.integers(0, self.model.m))}
        return {"y": float(self.rng.normal())}

    def _envelope(self, stream: str, body: dict | None = None, *, src: str | None = None,
                  t: str | None = None, key: bytes | None = None, seq: int | None = None) -> bytes:
        typ, source = _STREAM_TYPES[stream]
        if src is None:
            src = source or ("sensor-0" if stream == "estimate" else transducer_id(self.model.sensor_names[0]))
        env = wire.Envelope(t or typ, src, int(self.rng.integers(0, 2**62)) if seq is None else seq, self._step(),
                            self._step() // self.N, self._body(stream) if body is None else body)
        return wire.encode(env, self._key() if key is None else key)

    def make(self, kind: str, stream: str, key_expr: str) -> bytes | None:
        """One payload of ``kind`` for ``stream`` (None: nothing captured yet to build it from)."""
        maker = self._MAKERS.get(kind)
        if maker is None:
            raise ValueError(f"unknown kind {kind!r}")
        return maker(self, stream, key_expr)

    # One method per kind; each draws from ``rng`` in a fixed order, so a seed replays the same run.

    def _garbage(self, stream: str, key_expr: str) -> bytes | None:
        rng = self.rng
        choice = int(rng.integers(0, 4))
        if choice == 0:
            return rng.bytes(int(rng.integers(0, 300)))
        if choice == 1:
            whole = self._envelope(stream)
            return whole[: int(rng.integers(1, len(whole)))]
        if choice == 2:
            return _pack([1, "reading", "plant", 1, 2, 3, {}, b"x" * 32])
        return _pack(int(rng.integers(-5, 5)))

    def _noncanonical(self, stream: str, key_expr: str) -> bytes | None:
        doc = _parse(self._envelope(stream))
        assert doc is not None
        return _pack(dict(reversed(list(doc.items()))))

    def _version(self, stream: str, key_expr: str) -> bytes | None:
        doc = _header(_STREAM_TYPES[stream][0], "plant", 1, 1, 0, {})
        doc["v"] = 2
        doc["tag"] = self.rng.bytes(32)
        return _pack(doc)

    def _fields(self, stream: str, key_expr: str) -> bytes | None:
        doc = _header(_STREAM_TYPES[stream][0], "plant", 1, 1, 0, {})
        choice = int(self.rng.integers(0, 4))
        if choice == 0:
            doc["seq"] = "one"
        elif choice == 1:
            doc["k"] = True
        elif choice == 2:
            del doc["e"]
        else:
            doc["extra"] = 1
        doc["tag"] = self.rng.bytes(32)
        return _pack(doc)

    def _type(self, stream: str, key_expr: str) -> bytes | None:
        wrong = "event" if stream != "fused" else "reading"
        return self._envelope(stream, {"y": 0.0}, t=wrong)

    def _source(self, stream: str, key_expr: str) -> bytes | None:
        return self._envelope(stream, src=f"intruder-{int(self.rng.integers(0, 100))}")

    def _shape(self, stream: str, key_expr: str) -> bytes | None:
        return self._envelope(stream, {**self._body(stream), "zeta": np.zeros(int(self.rng.integers(1, 50))),
                                       "u": np.zeros((2, 3)), "x": np.zeros(7)})

    def _nonfinite(self, stream: str, key_expr: str) -> bytes | None:
        arr = np.full(self.model.n, np.nan)
        arr[0] = np.inf
        return self._raw_with_array(stream, arr)

    def _oversize(self, stream: str, key_expr: str) -> bytes | None:
        return b"\x80" + self.rng.bytes(70_000)

    def _bad_tag(self, stream: str, key_expr: str) -> bytes | None:
        """A captured message with one bit of its tag flipped, its reading changed, or its step moved."""
        rng = self.rng
        captured = self.capture.older_than(key_expr, 0.0)
        if not captured:
            return None
        doc = _parse(captured[int(rng.integers(0, len(captured)))])
        if doc is None:
            return None
        if rng.random() < 0.5:
            tag = bytearray(doc["tag"])
            tag[int(rng.integers(0, len(tag)))] ^= 1 << int(rng.integers(0, 8))
            doc["tag"] = bytes(tag)
        elif isinstance(doc.get("b"), dict) and isinstance(doc["b"].get("y"), float):
            doc["b"]["y"] += 1.0
        else:
            doc["k"] = doc.get("k", 0) + 1 if isinstance(doc.get("k"), int) else 0
        return _pack(doc)

    def _replay(self, stream: str, key_expr: str) -> bytes | None:
        return self._pick(self.capture.older_than(key_expr, self.replay_delay))

    def _epoch_old(self, stream: str, key_expr: str) -> bytes | None:
        return self._pick(self.capture.oldest_switches(self.replay_delay))

    def _pick(self, captured: list[bytes]) -> bytes | None:
        if not captured:
            return None
        return captured[int(self.rng.integers(0, len(captured)))]

    def _epoch_forged(self, stream: str, key_expr: str) -> bytes | None:
        """A switch for a later epoch than any seen, sealed with a key of its own."""
        rng = self.rng
        newest = max((d.get("e", 0) for d in map(_parse, self.capture.older_than(self.topics.switch, 0.0))
                      if d is not None and isinstance(d.get("e"), int)), default=0)
        epoch = newest + int(rng.choice([1, 2, 1000, 10**9]))
        return seal_switch(epoch=epoch, mode=int(rng.integers(0, self.model.n_modes)), start_step=epoch * self.N,
                           epoch_length=self.N, key=SealKey(self._key(), self._key()))

    def _sealed(self, stream: str, key_expr: str) -> bytes | None:
        """A captured sealed body with one ciphertext bit flipped (retagged), or a plaintext body."""
        rng = self.rng
        captured = self.capture.older_than(key_expr, 0.0)
        doc = _parse(captured[int(rng.integers(0, len(captured)))]) if captured else None
        if doc is None or not isinstance(doc.get("b"), dict) or not isinstance(doc["b"].get("c"), bytes):
            return self._envelope(stream)  # a plaintext body where a sealed one belongs
        c = bytearray(doc["b"]["c"])
        c[int(rng.integers(0, len(c)))] ^= 1 << int(rng.integers(0, 8))
        doc["b"]["c"] = bytes(c)
        return self._retag_raw(_pack({k: v for k, v in doc.items() if k != "tag"}), self._key())

    def _admin(self, stream: str, key_expr: str) -> bytes | None:
        return self._envelope("readmit", key=self._key(), seq=time.time_ns())

    _MAKERS: ClassVar[dict[str, Callable[[Forger, str, str], bytes | None]]] = {
        "garbage": _garbage, "noncanonical": _noncanonical, "version": _version, "fields": _fields,
        "type": _type, "source": _source, "shape": _shape, "nonfinite": _nonfinite, "oversize": _oversize,
        "bad_tag": _bad_tag, "replay": _replay, "epoch_old": _epoch_old, "epoch_forged": _epoch_forged,
        "sealed": _sealed, "admin": _admin,
    }

    def _raw_with_array(self, stream: str, arr: np.ndarray) -> bytes:
        # wire.encode refuses NaN; build the map by hand with the array's wire form.
        field = {"estimate": "zeta", "input": "u", "fused": "x"}.get(stream, "y")
        body = {field: {"__nd__": 1, "data": arr.astype("<f8").tobytes(), "dtype": "<f8", "shape": list(arr.shape)}}
        typ, src = _STREAM_TYPES[stream]
        doc = _header(typ, src or "sensor-0", int(self.rng.integers(0, 2**62)), self._step(), 0, body)
        doc["tag"] = self.rng.bytes(32)
        return _pack(doc)

    @staticmethod
    def _retag_raw(untagged: bytes, key: bytes) -> bytes:
        import hashlib
        import hmac

        doc = msgpack.unpackb(untagged, raw=False)
        doc["tag"] = hmac.new(key, untagged, hashlib.sha256).digest()
        return _pack(doc)


def streams(topics: Topics, names: tuple[str, ...], hosts: tuple[str, ...] = ()) -> list[tuple[str, str]]:
    """``(stream, key expression)`` for every key the deployment's services listen on: ``hosts`` are
    the sensor hosts' names (default: one per sensor, named by its index, as ``mtd keys init`` makes
    them without ``--host``)."""
    out = [("input", topics.input), ("fused", topics.fused), ("switch", topics.switch),
           ("readmit", topics.readmit), ("admin_other", f"{topics.prefix}/admin/shutdown")]
    for name in names:
        out += [("reading", topics.reading(name)), ("tampered", topics.tampered(name))]
    for host in hosts or tuple(str(i) for i in range(len(names))):
        out.append(("estimate", topics.estimates_of(host)))
    out.append(("estimate", topics.estimates_of("nobody")))
    return out


def _kinds_for(stream: str) -> tuple[str, ...]:
    if stream == "switch":
        return KINDS
    return tuple(k for k in KINDS if k not in ("epoch_old", "epoch_forged"))


def _queries(topics: Topics) -> list[str]:
    # Unauthenticated: the scheduler and the plant must refuse every one of them.
    return [topics.epoch(0), f"{topics.prefix}/sched/epoch/-1", topics.epoch(1), f"{topics.prefix}/sched/epoch/abc",
            f"{topics.prefix}/sched/epoch/{2**63 + 5}", topics.input_history(5, 2),
            f"{topics.prefix}/plant/history/input/0/{2**70}", f"{topics.prefix}/plant/history/input/x/y"]


def run(cfg: NoiseConfig, zconf: zenoh.Config, shutdown: Shutdown) -> int:
    logger = setup_logging("noise", cfg.node_id, cfg.log_level)
    model = load_model(cfg.model)
    topics = Topics(cfg.deployment)
    rng = np.random.default_rng(cfg.seed)
    capture = Capture()
    forger = Forger(rng, model, capture, topics, cfg.replay_delay)
    plan = [(kind, stream, key) for stream, key in streams(topics, model.sensor_names, cfg.hosts)
            for kind in _kinds_for(stream)]
    sent: collections.Counter[str] = collections.Counter()
    by_key: collections.Counter[str] = collections.Counter()
    skipped = 0
    queries = 0
    with zenoh.open(zconf) as session:
        sub = session.declare_subscriber(f"{topics.prefix}/**", capture.callback)
        token = session.liveliness().declare_token(liveliness_key(cfg.deployment, "noise", cfg.node_id))
        log_event(logger, "noise.up", rate=cfg.rate, count=cfg.count, duration=cfg.duration, plan=len(plan))
        announce_ready()
        start = time.monotonic()
        period = 1.0 / cfg.rate
        next_query = start
        total = 0
        i = 0
        while not shutdown.is_set() and total < cfg.count and time.monotonic() - start < cfg.duration:
            kind, stream, key = plan[i % len(plan)]
            i += 1
            if kind == "oversize" and rng.random() < 0.8:
                continue  # keep the 70 kB messages to about a fifth of their turn
            payload = forger.make(kind, stream, key)
            if payload is None:
                skipped += 1
                if i % len(plan) == 0:
                    shutdown.wait(period)
                continue
            # DROP (the default): noise must never be able to stall the run's BLOCK streams.
            session.put(key, payload, congestion_control=zenoh.CongestionControl.DROP)
            sent[kind] += 1
            by_key[key.removeprefix(topics.prefix + "/")] += 1
            total += 1
            if time.monotonic() >= next_query:
                query = _queries(topics)[queries % len(_queries(topics))]
                # Every other query carries a query envelope sealed with a random key (``tag``).
                forged = None if queries % 2 == 0 else seal(
                    wire.Envelope("query", "plant", time.time_ns(), 0, 0, {}), SealKey(rng.bytes(32), rng.bytes(32)))
                for reply in session.get(query, timeout=0.2, payload=forged):
                    if reply.ok is not None and "/sched/epoch/" in query:
                        capture.add_switch(reply.ok.payload.to_bytes())
                queries += 1
                next_query = time.monotonic() + 0.5
            shutdown.wait(max(0.0, start + total * period - time.monotonic()))
        summary = {"sent": total, "by_kind": dict(sent), "by_key": dict(by_key), "not_yet_available": skipped,
                   "queries": queries, "captured": capture.seen, "seconds": round(time.monotonic() - start, 3)}
        log_event(logger, "noise.done", sent=total, queries=queries, captured=capture.seen,
                  by_kind=",".join(f"{k}:{v}" for k, v in sorted(sent.items())))
        if cfg.summary is not None:
            tmp = cfg.summary.with_name(cfg.summary.name + ".tmp")
            tmp.write_text(json.dumps(summary, indent=2, sort_keys=True))
            os.replace(tmp, cfg.summary)
        while not shutdown.wait(0.5):
            pass
        log_event(logger, "noise.stopping", sent=total)
        token.undeclare()
        sub.undeclare()
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m services.noise",
        description="Publish malformed, forged and replayed messages on every key of a deployment at a bounded "
                    "rate (holds no key); then idle until SIGINT/SIGTERM.",
    )
    p.add_argument("--model", required=True, help="model file (.npz): public knowledge (sensor names, shapes)")
    p.add_argument("--rate", type=float, default=200.0, help="messages per second (default 200)")
    p.add_argument("--count", type=int, default=4000, help="stop publishing after this many messages (default 4000)")
    p.add_argument("--duration", type=float, default=60.0, help="... or after this many seconds (default 60)")
    p.add_argument("--seed", type=int, default=0, help="seed of the noise generator (default 0)")
    p.add_argument("--replay-delay", type=float, default=1.0,
                   help="replay captured messages at least this many seconds after they were seen (default 1)")
    p.add_argument("--summary", help="write a JSON summary of what was sent to this file")
    p.add_argument("--hosts", default="", help="sensor host names, comma-separated (their estimates streams "
                   "sensor/<host>/estimates); default one host per sensor index, as mtd keys init makes them")
    p.add_argument("--id", default="noise", help="liveliness id (default noise)")
    add_common_args(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    cfg = NoiseConfig.from_args(args)
    shutdown = Shutdown()
    try:
        return run(cfg, config_from_args(args), shutdown)
    finally:
        shutdown.restore()


if __name__ == "__main__":
    run_service(main)
