"""services.common.GcPauseLog: a collection over the threshold is logged, a faster one is not."""

from __future__ import annotations

import gc
import logging

from services.common import GcPauseLog


def _collect_with(watch: GcPauseLog) -> None:
    watch.install()
    watch.install()  # idempotent: registered once
    try:
        assert gc.callbacks.count(watch) == 1
        garbage = []
        for _ in range(2000):  # cycles, so the collection has something to find
            a: list = []
            a.append(a)
            garbage.append(a)
        del garbage, a
        gc.collect()
    finally:
        gc.callbacks.remove(watch)


def test_a_collection_over_the_threshold_is_logged_with_its_generation_and_finds(caplog):
    logger = logging.getLogger("mtd.test-gc")
    watch = GcPauseLog(logger, threshold_s=0.0)
    with caplog.at_level(logging.WARNING, logger="mtd.test-gc"):
        _collect_with(watch)
    records = [r for r in caplog.records if r.getMessage() == "gc.slow"]
    assert watch.slow >= 1 and len(records) == watch.slow
    last = records[-1].fields
    assert last["generation"] == 2 and last["collected"] >= 2000 and last["ms"] >= 0


def test_a_collection_under_the_threshold_is_not_logged(caplog):
    logger = logging.getLogger("mtd.test-gc")
    watch = GcPauseLog(logger, threshold_s=60.0)
    with caplog.at_level(logging.WARNING, logger="mtd.test-gc"):
        _collect_with(watch)
    assert watch.slow == 0
    assert not [r for r in caplog.records if r.getMessage() == "gc.slow"]
