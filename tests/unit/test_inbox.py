"""services.protocol.Inbox: nothing lost or reordered, timeouts honoured, and no hang under signals.

The signal test is the regression test of a real hang: with ``SimpleQueue.get(timeout=...)`` (CPython
3.11) a signal whose handler ends after the wait's deadline leaves the call blocked for good, and an
idle service never returned to check its shutdown flag. The old implementation fails it within a
second or two; a watchdog rescues the blocked call (by putting an item) so the test ends either way.
"""

from __future__ import annotations

import signal
import threading
import time

import pytest

from services.protocol import Inbox


def test_items_from_several_threads_arrive_all_and_in_order_per_thread():
    inbox = Inbox()
    producers, per = 4, 2000

    def produce(p: int) -> None:
        for i in range(per):
            inbox.put((f"p{p}", "key", i.to_bytes(4, "little")))

    threads = [threading.Thread(target=produce, args=(p,)) for p in range(producers)]
    for t in threads:
        t.start()
    got: dict[str, list[int]] = {f"p{p}": [] for p in range(producers)}
    deadline = time.monotonic() + 30
    while sum(map(len, got.values())) < producers * per and time.monotonic() < deadline:
        item = inbox.get(0.5)
        if item is not None:
            got[item[0]].append(int.from_bytes(item[2], "little"))
    for t in threads:
        t.join()
    assert all(values == list(range(per)) for values in got.values())
    assert inbox.get_nowait() is None and inbox.get(0.0) is None


def test_get_waits_its_timeout_when_nothing_comes_and_wakes_at_once_when_something_does():
    inbox = Inbox()
    t0 = time.monotonic()
    assert inbox.get(0.05) is None
    assert time.monotonic() - t0 >= 0.05
    threading.Timer(0.05, inbox.put, args=(("t", "k", b"x"),)).start()
    t0 = time.monotonic()
    assert inbox.get(5.0) == ("t", "k", b"x")
    assert time.monotonic() - t0 < 2.0


@pytest.mark.skipif(not hasattr(signal, "pthread_kill"), reason="needs pthread_kill")
def test_get_returns_although_signals_interrupt_it_past_its_deadline():
    """Signals aimed at the waiting (main) thread, each handled for longer than the wait's timeout."""
    assert threading.current_thread() is threading.main_thread()
    inbox = Inbox()
    main_id = threading.main_thread().ident
    handled = [0]
    rescued: list[float] = []
    stop = threading.Event()
    call_started = [time.monotonic()]
    in_call = threading.Event()

    busy = [False]

    def slow_handler(signum, frame):
        if busy[0]:  # a signal during the handler's own sleep would nest handlers without end
            return
        busy[0] = True
        handled[0] += 1
        time.sleep(0.004)  # longer than the 3 ms wait below
        busy[0] = False

    def pester() -> None:
        while not stop.wait(0.002):
            signal.pthread_kill(main_id, signal.SIGUSR2)

    def watchdog() -> None:
        while not stop.wait(0.1):
            if in_call.is_set() and time.monotonic() - call_started[0] > 2.0:
                rescued.append(time.monotonic() - call_started[0])
                inbox.put(("rescue", "k", b""))

    previous = signal.signal(signal.SIGUSR2, slow_handler)
    threads = [threading.Thread(target=pester, daemon=True), threading.Thread(target=watchdog, daemon=True)]
    for t in threads:
        t.start()
    longest = 0.0
    try:
        end = time.monotonic() + 3.0
        while time.monotonic() < end and not rescued:
            call_started[0] = time.monotonic()
            in_call.set()
            inbox.get(0.003)
            in_call.clear()
            longest = max(longest, time.monotonic() - call_started[0])
    finally:
        stop.set()
        for t in threads:
            t.join(timeout=2)
        signal.signal(signal.SIGUSR2, previous)
    assert handled[0] > 100, handled  # the signals did interrupt the waits
    assert not rescued, f"Inbox.get(0.003) blocked for {rescued[0]:.1f} s until the watchdog put an item"
    assert longest < 1.0, longest
