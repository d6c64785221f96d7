"""The exclusion bank restarts, and says so, when its numbers fail; fusion does not die of it."""

from __future__ import annotations

import numpy as np

from mtd.defender import DefenderConfig
from mtd.exclusion import ExclusionBank, ExclusionConfig
from mtd.model import paper_model
from mtd.schedule import Schedule
from mtd.sim import simulate


def test_a_failing_candidate_covariance_restarts_the_bank_with_a_notice(monkeypatch) -> None:
    """A LinAlgError in the bank's covariance step (prepared or not) restarts the bank from the last
    fused estimate instead of propagating; the next step's notices carry exclusion_restart, and the
    run goes on with the bank held off (it decides nothing for two epochs)."""
    model = paper_model(0)
    modes = Schedule(b"\x05" * 32, model.n_modes, model.epoch_length, model.n).modes(40)
    cfg = DefenderConfig(feedback=True, exclusion=ExclusionConfig(q=2))
    reference = simulate(model, modes, seed=2, config=cfg)
    real = ExclusionBank.advance_covariance
    calls = {"n": 0}

    def failing_once(self, mode, prev_mode, k=None):
        calls["n"] += 1
        if calls["n"] == 20:  # once, in the middle of the run
            raise np.linalg.LinAlgError("not positive definite")
        return real(self, mode, prev_mode, k)

    monkeypatch.setattr(ExclusionBank, "advance_covariance", failing_once)
    rec = simulate(model, modes, seed=2, config=cfg)
    kinds = [(nt.step, nt.kind) for nt in rec.notices]
    assert any(kind == "exclusion_restart" for _, kind in kinds), kinds
    assert not any(kind == "exclusion_restart" for kind in (nt.kind for nt in reference.notices))
    assert np.all(np.isfinite(rec.x_fused))
    assert rec.honest_quarantined() == []
