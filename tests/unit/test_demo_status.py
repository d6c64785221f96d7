"""The demo's live status reads growing recordings: a half-written line must not be lost."""

import json

import numpy as np
import pytest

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
        f.writelines(json.dumps({"k": k, "x_fused": [float(k), 0.0], "quarantined": [], "degraded": False,
                                "missing": [], "deadline_miss": k == 1}) + "\n" for k in range(3))
    with open(plant, "w") as f:
        f.writelines(json.dumps({"k": k, "x": [float(k), 3.0]}) + "\n" for k in range(2))
    status = Status(tmp_path)
    status.update()
    assert status.last["k"] == 2 and status.err_step == 1 and np.isclose(status.err, 3.0)
    assert status.misses == 1
    assert "step     2" in status.line() and "deadline misses 1" in status.line()
    status.close()


def _recording(tmp_path, attacked, quarantine_at):
    """A synthetic run folder: plant truth, fusion records with quarantine events, run.json."""
    m = 4
    with open(tmp_path / "plant.jsonl", "w") as f:
        f.writelines(json.dumps({"k": k, "x": [float(k), 1.0]}) + "\n" for k in range(6))
    with open(tmp_path / "fusion.jsonl", "w") as f:
        f.write(json.dumps({"header": True}) + "\n")
        q: list[int] = []
        for k in range(6):
            events = []
            for s, (when, reason) in quarantine_at.items():
                if when == k:
                    q.append(s)
                    events.append([k, s, "quarantine", reason])
            f.write(json.dumps({"k": k, "x_fused": [float(k) + (3.0 if k < 3 and attacked else 0.5), 1.0],
                                "x_kf": [float(k), 1.0], "quarantined": sorted(q), "degraded": False,
                                "stats": [1.0, None, 2.0, 1.0], "thresholds": [41.7] * m,
                                "central_alarm": bool(attacked) and k == 0, "events": events,
                                "rejected": {}}) + "\n")
    (tmp_path / "run.json").write_text(json.dumps({"attacked": list(attacked), "model_seed": 0}))



@pytest.mark.parametrize("scenario", ["paper", "oracle", "clean"])
def test_every_scenario_prints_its_summary(tmp_path, scenario):
    """The end-of-run lines print for every scenario the README offers, with nulls shown as '-'
    (a clean run identifies nothing), and summary.json carries the peak / median fields."""
    import io

    from deploy.demo import SCENARIOS, print_summary
    from mtd.report import load_run, summarize

    attacked = SCENARIOS[scenario]
    quarantine_at = {} if scenario != "paper" else {s: (2, "exclusion" if s < 8 else "chi2") for s in attacked}
    _recording(tmp_path, attacked, quarantine_at)
    summary = summarize(load_run(tmp_path))
    json.dumps(summary)                                  # what report_run writes
    out = io.StringIO()
    print_summary(summary, out)
    text = out.getvalue()
    assert "peak fused error" in text and "Traceback" not in text
    assert summary["peak_state_norm"] == pytest.approx(np.hypot(5.0, 1.0))
    if scenario == "paper":
        assert summary["identified_by"] == {"5": "exclusion", "6": "exclusion", "7": "exclusion", "8": "chi2",
                                            "9": "chi2"}
        assert summary["peak_fused_error"] == pytest.approx(3.0)
        assert summary["median_fused_error_after_identification"] == pytest.approx(0.5)
    else:
        assert summary["identify_step"] is None and summary["median_fused_error_after_identification"] is None
        assert "after identification -" in text
