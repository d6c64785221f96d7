"""The floor of the distributed benchmark: a bare Zenoh round trip through the Python router service.

Two client sessions in two processes, both connected to one ``python -m services.router`` on
127.0.0.1: the *ping* side (inside the benchmark process, :func:`ping`) puts a small payload on
``<prefix>/ping``; the *pong* process (``python -m bench.zenoh_floor``) puts it back on
``<prefix>/pong``. One round trip is therefore two one-way hops client -> router -> client, the same
kind of hop as plant -> sensor, sensor -> fusion and fusion -> plant in a deployment.

Two receive paths, measured separately:

- ``channel``: Zenoh's default FIFO channel, ``subscriber.recv()`` in the main thread (the bare floor);
- ``inbox``: what every service does (``services.protocol.Inbox``): a Python callback appends to a
  ``queue.SimpleQueue`` and rings a doorbell lock, the main thread takes it out: the floor plus one
  thread hand-off on each side.

Both publishers use congestion control BLOCK, as the services' lockstep streams do. Shared memory is
off (the services keep it off). The pong process stops on a ``stop`` payload or on SIGINT/SIGTERM.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import struct
import threading
import time

import zenoh

from services.common import READY_MARKER, Shutdown, zenoh_config
from services.protocol import Inbox

HANDLERS = ("channel", "inbox")
STOP = b"stop"
UNBLOCK = b"unblock"


class FloorError(RuntimeError):
    """The round trip could not be measured (no pong, or a reply lost)."""


def keys(prefix: str) -> tuple[str, str]:
    return f"{prefix}/ping", f"{prefix}/pong"


def pong(connect: str, prefix: str, handler: str, shutdown: Shutdown) -> int:
    """Echo every ``<prefix>/ping`` payload on ``<prefix>/pong`` until ``stop`` or a signal."""
    ping_key, pong_key = keys(prefix)
    with zenoh.open(zenoh_config(connect=[connect])) as session:
        pub = session.declare_publisher(pong_key, congestion_control=zenoh.CongestionControl.BLOCK)
        if handler == "channel":
            sub = session.declare_subscriber(ping_key)
            print(READY_MARKER, flush=True)
            while not shutdown.is_set():
                payload = sub.recv().payload.to_bytes()
                if payload == STOP:
                    break
                pub.put(payload)
        else:
            inbox = Inbox()
            sub = inbox.subscribe(session, ping_key, "ping")
            print(READY_MARKER, flush=True)
            while not shutdown.is_set():
                item = inbox.get(0.1)
                if item is None:
                    continue
                if item[2] == STOP:
                    break
                pub.put(item[2])
        sub.undeclare()
        pub.undeclare()
    return 0


def ping(session: zenoh.Session, prefix: str, handler: str, rounds: int, *, payload_bytes: int = 64,
         warmup: int = 100, stall_s: float = 5.0) -> list[int]:
    """Round-trip times in ns of ``rounds`` ping/pong exchanges (after ``warmup`` unmeasured ones).

    The pong process must be ready. The first exchange is retried until the subscriptions have
    propagated through the router (10 s at most). A reply that does not come within ``stall_s``
    raises ``FloorError`` (a watchdog puts an ``unblock`` payload on the pong key to end the wait).
    """
    if handler not in HANDLERS:
        raise ValueError(f"handler must be one of {HANDLERS}, got {handler!r}")
    ping_key, pong_key = keys(prefix)
    pad = bytes(max(0, payload_bytes - 8))
    pub = session.declare_publisher(ping_key, congestion_control=zenoh.CongestionControl.BLOCK)
    inbox = Inbox()
    sub = session.declare_subscriber(pong_key) if handler == "channel" else inbox.subscribe(session, pong_key, "pong")

    def try_take() -> bytes | None:
        if handler == "channel":
            sample = sub.try_recv()
            return None if sample is None else sample.payload.to_bytes()
        item = inbox.get_nowait()
        return None if item is None else item[2]

    def take() -> bytes:
        if handler == "channel":
            return sub.recv().payload.to_bytes()
        item = inbox.get(stall_s + 1.0)
        if item is None:
            raise FloorError(f"no pong within {stall_s + 1.0:g} s")
        return item[2]

    progress = [0]
    done = threading.Event()

    def watchdog() -> None:
        last = -1
        while not done.wait(stall_s):
            if progress[0] == last:
                session.put(pong_key, UNBLOCK)
            last = progress[0]

    times: list[int] = []
    guard = threading.Thread(target=watchdog, name="floor-watchdog", daemon=True)
    try:
        # Handshake: retry until the first pong is back (subscriptions propagate asynchronously).
        deadline = time.monotonic() + 10.0
        hello = struct.pack("<q", -1) + pad
        while True:
            pub.put(hello)
            t_sent = time.monotonic()
            got = None
            while got is None and time.monotonic() - t_sent < 0.2:
                got = try_take()
                if got is None:
                    time.sleep(0.005)
            if got == hello:
                break
            if time.monotonic() > deadline:
                raise FloorError("pong never answered")
        time.sleep(0.3)  # let late duplicates of the handshake arrive, then drop them
        while try_take() is not None:
            pass
        guard.start()
        for i in range(warmup + rounds):
            message = struct.pack("<q", i) + pad
            t0 = time.perf_counter_ns()
            pub.put(message)
            reply = take()
            t1 = time.perf_counter_ns()
            if reply != message:
                raise FloorError(f"round trip {i}: got {reply[:16]!r}, expected sequence {i}")
            progress[0] = i
            if i >= warmup:
                times.append(t1 - t0)
    finally:
        done.set()
        if guard.is_alive():
            guard.join()
        sub.undeclare()
        pub.undeclare()
    return times


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.zenoh_floor", description="The pong side of the Zenoh floor.")
    p.add_argument("--connect", required=True, help="router endpoint, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--prefix", default="bench/floor", help="key prefix (default bench/floor)")
    p.add_argument("--handler", choices=HANDLERS, default="channel")
    args = p.parse_args(argv)
    shutdown = Shutdown()
    try:
        return pong(args.connect, args.prefix, args.handler, shutdown)
    finally:
        shutdown.restore()


if __name__ == "__main__":
    raise SystemExit(main())
