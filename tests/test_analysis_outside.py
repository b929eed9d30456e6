"""Physics outside the library is not given a confident wrong cause.

The generators (tests/analysis_helpers.py `outside_log`) are written from their own formulas,
not the library's. Required: an effect is reported as found only as an honest approximation
that improves every held-out gain metric, and the log is reported unexplained with the
diagnostic and the variable that show the structure, and the closest library effect."""

from __future__ import annotations

import pytest
from analysis_helpers import EXPECTED_VARIABLE, OUTSIDE_KINDS, outside_log

from tools.analysis.core import analyze
from tools.analysis.data import StepData


@pytest.mark.parametrize("kind", OUTSIDE_KINDS)
def test_outside_physics_is_unexplained_not_a_confident_wrong_cause(kind: str) -> None:
    i = OUTSIDE_KINDS.index(kind)
    res = analyze(StepData.from_columns(outside_log(kind, 50, 30, seed=300 + i)), n_boot=0, seed=i)
    assert res.unexplained, (kind, res.effects)
    variables = {u.variable for u in res.details}
    assert variables & EXPECTED_VARIABLE[kind], (kind, [u.diagnostic for u in res.details])
    for u in res.details:
        assert u.diagnostic and u.why_not
    if res.effects:  # only an honest approximation: better on every held-out gain metric
        b, e = res.baseline, res.extended
        assert e.nll_per_step < b.nll_per_step, (kind, res.effects, res.gain)
        # "worse" beyond the metric's noise (the same tolerance the analysis applies)
        assert e.wasserstein_mm <= 1.05 * b.wasserstein_mm, (kind, res.effects, res.gain)
        assert e.end_error_rmse_mm <= 1.05 * b.end_error_rmse_mm, (kind, res.effects, res.gain)


def test_a_candidate_at_its_bound_is_rejected_and_named() -> None:
    """A drive that clips every move at 2.5 mm: step saturation fits it only with its slope at
    the bound of its range (1). Not a confident cause: it is rejected with that
    reason, and the structure is reported unexplained with it named as the closest effect."""
    res = analyze(
        StepData.from_columns(outside_log("move_limit", 40, 30, seed=310)), n_boot=0, seed=1
    )
    assert "step_saturation" not in {e.name for e in res.effects}, res.effects
    (rej,) = [r for r in res.rejections if r.effect == "step_saturation"]
    assert "bound" in rej.reason and "slope" in rej.reason, rej
    assert res.unexplained
    assert {"step_mm"} & {u.variable for u in res.details}, res.details
    assert any(
        u.closest_effect == "step_saturation" and "bound" in u.why_not for u in res.details
    ), res.details


def test_spread_growing_with_step_is_flagged_by_a_spread_diagnostic() -> None:
    """Noise whose spread grows with step size, no effect on the mean: with `spread` left out
    of the candidates, no location test can see it, but the rank-based spread test does."""
    from firmware_shims.world.plant import PlantSpec, make_effect
    from firmware_shims.world.plant.generate import generate_steplog
    from tools.analysis.fit import CANDIDATES

    spec = PlantSpec(sigma_mm=0.005, effects=[make_effect("spread", step_ratio=0.012, speed_s=0.0)])
    data = StepData.from_columns(generate_steplog(spec, 40, 30, seed=77))
    res = analyze(data, n_boot=0, candidates=tuple(c for c in CANDIDATES if c != "spread"))
    assert res.unexplained
    assert "spread_step_mm" in res.unexplained_by, res.unexplained_by
    assert not any(k.startswith("kruskal_step") for k in res.unexplained_by)


def test_a_degenerate_interval_is_detected() -> None:
    from tools.analysis.core import _degenerate
    from tools.analysis.fit import Fit
    from tools.analysis.model import DataRanges, Model

    ranges = DataRanges(0.5, 8.0, 2.0, 50.0, 0.0, 120.0, 5.0, 0.05)
    model = Model.of(("step_saturation",), ranges)
    fit = Fit(
        model,
        model.join(
            {
                "step_saturation": {"knee_mm": 3.0, "slope": 1.0},
                "noise": {"log_sigma": -3.0, "log_df": 2.0},
            }
        ),
        0.0,
    )
    ci = {"step_saturation": {"knee_mm": (2.9, 3.1), "slope": (1.0, 1.0)}}
    assert _degenerate(fit, ci) == ["step_saturation.slope"]
    assert model.at_bound(fit.x) == [("step_saturation", "slope", 1.0, 1.0)]
