"""The ``goals`` map of ``bench.distributed``: each goal judged from figures of the same run, never assumed."""

from __future__ import annotations

import math

from bench.distributed import goals


def _rt(p99: float, misses: int, with_stall: int, rate: float = 100.0) -> dict:
    return {"rate_hz": rate, "latency_ms": {"p50": 1.0, "p99": p99, "p99.9": p99 + 1, "max": p99 + 2},
            "deadline_misses": misses, "stalls": {"misses_with_stall": with_stall, "misses_checked": misses,
                                                  "max_ms": 7.5}}


def _full(**over) -> dict:
    r = {"realtime10": _rt(3.0, 4, 4),
         "lockstep10": {"compute_ms": 0.8}, "lockstep10_light": {"step_ms": 2.0},
         "skeleton10": {"step_ms": {"mean": 1.0}},
         "lockstep100": {"steps_per_s": 150.0}, "realtime100": [_rt(8.0, 0, 0)], "max_rate100_hz": 100.0}
    r.update(over)
    return r


def test_every_goal_present_with_value_target_met():
    g = goals(_full())
    assert set(g) == {"rt100_p99_ms", "rt100_unexplained_misses", "lockstep_vs_skeleton", "sensors100_rt_hz",
                      "sensors100_p99_ms"}
    for e in g.values():
        assert {"value", "target", "met"} <= set(e)
    assert all(e["met"] for e in g.values()), g
    # 2.0 against 1.0 + 1.5 x 0.8 = 2.2
    assert math.isclose(g["lockstep_vs_skeleton"]["value"], 2.0 / 2.2)
    assert g["rt100_unexplained_misses"] == {**g["rt100_unexplained_misses"], "value": 0, "misses": 4,
                                             "explained": 4}


def test_each_goal_fails_on_its_own_figure():
    assert not goals(_full(realtime10=_rt(5.0, 0, 0)))["rt100_p99_ms"]["met"]          # p99 must be < 5 ms
    u = goals(_full(realtime10=_rt(3.0, 9, 8)))["rt100_unexplained_misses"]
    assert (u["value"], u["met"]) == (1, False)
    assert not goals(_full(lockstep10_light={"step_ms": 2.3}))["lockstep_vs_skeleton"]["met"]
    g = goals(_full(realtime100=[_rt(12.0, 0, 0)], max_rate100_hz=None))
    assert not g["sensors100_rt_hz"]["met"] and not g["sensors100_p99_ms"]["met"]
    # 100 Hz p99 fine, but one miss the probe does not explain
    assert not goals(_full(realtime100=[_rt(8.0, 2, 1)]))["sensors100_p99_ms"]["met"]


def test_a_goal_not_measured_is_none_and_not_met():
    g = goals({"lockstep10": {"compute_ms": 0.8}, "lockstep10_light": {"step_ms": 2.0},
               "skeleton10": {"step_ms": {"mean": 1.0}}})                     # a --smoke run
    for name in ("rt100_p99_ms", "rt100_unexplained_misses", "sensors100_rt_hz", "sensors100_p99_ms"):
        assert g[name]["value"] is None and g[name]["met"] is False, name
    assert g["lockstep_vs_skeleton"]["met"]
    # lockstep 100 too slow to try 100 Hz: the slower rate that held is the value, the p99 goal is unmeasured
    g = goals(_full(realtime100=[_rt(30.0, 0, 0, rate=20.0)], max_rate100_hz=20.0))
    assert g["sensors100_rt_hz"]["value"] == 20.0 and not g["sensors100_rt_hz"]["met"]
    assert g["sensors100_p99_ms"]["value"] is None and "why" in g["sensors100_p99_ms"]
    nan = goals(_full(realtime10={**_rt(3.0, 0, 0), "latency_ms": {"p99": math.nan}}))["rt100_p99_ms"]
    assert nan["value"] is None and not nan["met"]
