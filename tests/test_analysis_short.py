"""Short logs (1–3 runs) are analysed with cross-validation blocked within runs
and a block bootstrap; the report says which scheme was used."""

from __future__ import annotations

import numpy as np
import pytest
from analysis_helpers import param_errors

from firmware_shims.world.plant import PlantSpec, make_effect
from firmware_shims.world.plant.generate import generate_steplog
from tools.analysis.core import analyze
from tools.analysis.data import StepData

TRUTH = {
    1: make_effect("step_saturation", knee_mm=3.5, slope=0.25),
    2: make_effect("backlash", gap_mm=0.35),
    3: make_effect("stiction", loss_mm=0.15),
}


@pytest.mark.parametrize("n_runs", [1, 2, 3])
def test_short_log_single_effect_is_named_and_recovered(n_runs: int) -> None:
    truth = TRUTH[n_runs]
    cols = generate_steplog(
        PlantSpec(sigma_mm=0.03, effects=[truth]), n_runs, 200, seed=40 + n_runs
    )
    res = analyze(StepData.from_columns(cols), n_boot=12 if n_runs == 1 else 0, seed=n_runs)
    assert res.scheme.cv == "blocks_within_runs"
    assert res.scheme.n_units >= 8 and "blocks" in res.scheme.description
    assert res.scheme.interval_widening > 1.0  # fewer units: wider intervals, and said so
    (eff,) = res.effects
    assert eff.name == truth.name, res.effects
    assert max(param_errors(truth, eff.params).values()) <= 1.5, eff
    assert not res.unexplained, res.details
    if n_runs == 1:  # block-bootstrap intervals are real intervals that hold the estimate
        for k, (lo, hi) in eff.ci95.items():
            assert lo < eff.params[k] < hi, (k, lo, hi)


def test_many_runs_use_run_blocked_cv() -> None:
    cols = generate_steplog(PlantSpec(sigma_mm=0.03), 8, 30, seed=3)
    res = analyze(StepData.from_columns(cols), n_boot=0)
    assert res.scheme.cv == "runs" and res.scheme.n_units == 8
    assert res.effects == []
    assert np.isclose(res.scheme.interval_widening, 2.365 / 1.96, atol=0.01)  # t(7)
