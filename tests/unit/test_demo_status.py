"""The demo's live status reads growing recordings: a half-written line must not be lost."""

import json

import numpy as np

from deploy.demo import JsonlTail, Status


def test_tail_keeps_a_partial_line_for_the_next_read(tmp_path):
    path = tmp_path / "r.jsonl"
    tail = JsonlTail(path)
    assert tail.read_new() == []                      # not created yet
    line = json.dumps({"k": 1, "x": [1.0, 2.0]})
    with open(path, "w") as fh:
        fh.write(json.dumps({"k": 0}) + "\n" + line[:7])
        fh.flush()
        assert tail.read_new() == [{"k": 0}]
        fh.write(line[7:] + "\n")
        fh.flush()
        assert tail.read_new() == [{"k": 1, "x": [1.0, 2.0]}]
        assert tail.read_new() == []
    tail.close()


def test_status_reports_the_error_at_the_newest_step_both_recorded(tmp_path):
    fusion, plant = tmp_path / "fusion.jsonl", tmp_path / "plant.jsonl"
    with open(fusion, "w") as f:
        for k in range(3):
            f.write(json.dumps({"k": k, "x_fused": [float(k), 0.0], "quarantined": [], "degraded": False,
                                "missing": [], "deadline_miss": k == 1}) + "\n")
    with open(plant, "w") as f:
        for k in range(2):                           # the truth of the newest step is not written yet
            f.write(json.dumps({"k": k, "x": [float(k), 3.0]}) + "\n")
    status = Status(tmp_path)
    status.update()
    assert status.last["k"] == 2 and status.err_step == 1 and np.isclose(status.err, 3.0)
    assert status.misses == 1
    assert "step     2" in status.line() and "deadline misses 1" in status.line()
    status.close()
