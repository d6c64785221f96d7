"""bench.soak's pure parts: the deploy file it derives from deploy/paper.toml, and the RSS growth fit."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest

from bench.soak import PAPER, SoakError, growth_per_10min, soak_deploy_file


def test_soak_deploy_file_is_the_paper_file_with_rate_steps_and_without_the_observers(tmp_path: Path):
    text = soak_deploy_file(PAPER.read_text(), run_dir=tmp_path / "run", port=17447, rate=100.0, steps=180_000)
    spec = tomllib.loads(text)
    paper = tomllib.loads(PAPER.read_text())
    assert spec["deployment"]["name"] == "soak" and spec["deployment"]["router"] == "tcp/127.0.0.1:17447"
    assert set(spec["services"]) == set(paper["services"]) - {"eavesdropper", "console"}
    plant = spec["services"]["plant"]
    cmd = plant["command"]
    assert cmd[cmd.index("--rate") + 1] == "100" and cmd[cmd.index("--steps") + 1] == "180000"
    assert set(plant["depends_on"]) == set(paper["services"]["plant"]["depends_on"]) - {"eavesdropper", "console"}
    fusion = spec["services"]["fusion"]["command"]
    assert fusion[fusion.index("--deadline-ms") + 1] == "5"
    # everything else as users run it: the attacker, exclusion and feedback
    assert "--exclusion" in fusion and "--feedback" in fusion
    assert spec["services"]["attacker"]["command"] == paper["services"]["attacker"]["command"]


def test_a_changed_paper_file_is_a_clear_error(tmp_path: Path):
    changed = PAPER.read_text().replace('"--rate", "25"', '"--rate", "30"')
    with pytest.raises(SoakError, match="plant rate and steps"):
        soak_deploy_file(changed, run_dir=tmp_path, port=1, rate=100.0, steps=10)


def test_growth_is_the_least_squares_slope_per_10_minutes_after_warmup():
    t = np.arange(0.0, 1800.0, 10.0)
    rss = np.where(t < 300, 50 + t / 10, 100 + 0.002 * (t - 300))   # fast warm-up, then 0.002 MiB/s
    g = growth_per_10min(t, rss, 300.0)
    keep = t >= 300
    assert g == pytest.approx(0.002 * 600 / rss[keep].mean(), rel=1e-9)
    assert growth_per_10min(t, np.full_like(t, 80.0), 300.0) == pytest.approx(0.0, abs=1e-12)
    assert growth_per_10min(t[:2], rss[:2], 0.0) is None          # too few samples to fit
    nan_tail = rss.copy()
    nan_tail[-5:] = np.nan                                          # a process gone at the end
    assert np.isfinite(growth_per_10min(t, nan_tail, 300.0))
