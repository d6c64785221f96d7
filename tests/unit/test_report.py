import json

import numpy as np

from mtd.report import report_run


def _write(path, rows):
    path.write_text("".join(json.dumps(r) + "\n" for r in rows) + '{"torn": ')


def test_report_from_recorded_histories(tmp_path):
    """Summary and figures come from the recorded plant truth and fusion history alone."""
    truth, fused = [], []
    for k in range(20):
        x = np.full(2, float(k))
        truth.append({"k": k, "mode": 0, "x": x.tolist(), "u": None})
        q = [1] if k >= 7 else []
        fused.append({"k": k, "x_fused": (x + 0.1).tolist(), "x_kf": (x - 0.2).tolist(), "used": [0, 2],
                      "quarantined": q, "degraded": False, "stats": [1.0, 50.0 if k == 7 else 1.0, 1.0],
                      "thresholds": [41.7] * 3, "central_alarm": k == 3, "deadline_miss": k == 5,
                      "rejected": {"tag": 2}})
    truth.append({"k": 20, "mode": 0, "x": [0.0, 0.0], "u": None})
    _write(tmp_path / "plant.jsonl", truth)
    _write(tmp_path / "fusion.jsonl", fused)
    (tmp_path / "run.json").write_text(json.dumps({"attacked": [1]}))
    paths = report_run(tmp_path)
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["identified"] == [1] and s["honest_quarantined"] == [] and s["identify_step"] == 7
    assert s["detect_step"] == 3 and s["deadline_misses"] == 1 and s["steps_without_fused_estimate"] == 1
    assert abs(s["mse_fusion"] - 0.02) < 1e-12 and abs(s["mse_kf"] - 0.08) < 1e-12
    assert s["rejected_messages"] == {"tag": 2}
    assert all(p.exists() for p in paths)
