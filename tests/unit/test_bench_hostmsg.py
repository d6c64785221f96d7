"""bench.hostmsg measures what it says: both layouts' messages are accepted by fusion, none refused."""

from __future__ import annotations

from bench.hostmsg import measure


def test_both_layouts_are_accepted_and_counted():
    """Ten single-sensor hosts send 10 messages a step, two hosts 2; fusion accepts every one (the bench
    asserts no rejection) and the timings are positive."""
    ten = measure({str(i): (i,) for i in range(10)}, 3, 1)
    two = measure({"c1": (0, 1, 2, 3, 4), "c2": (5, 6, 7, 8, 9)}, 3, 1)
    assert (ten["messages_per_step"], two["messages_per_step"]) == (10, 2)
    assert min(ten["seal_us"], ten["accept_us"], two["seal_us"], two["accept_us"]) > 0
