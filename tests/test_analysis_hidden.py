"""The hidden-effect set's generator (written from docs/analysis.md alone) against the plant,
and the set's cases the analysis once got wrong (the whole set: `rcs bench hidden`)."""

from __future__ import annotations

import numpy as np
import pytest

from firmware_shims.world.plant import RunLayout, deterministic_response, make_effect
from tools.analysis.hidden.cases import FAST, all_cases
from tools.analysis.hidden.generator import Motion, motion, response
from tools.analysis.hidden.run import analyse_case

PLANTS = [
    {
        "scale": {"ratio": 0.03},
        "backlash": {"gap_mm": 0.3},
        "periodic": {"amplitude_mm": 0.1, "period_mm": 7.0, "phase_rad": 1.0},
    },
    {
        "quantisation": {"step_mm": 0.08, "phase_mm": 0.03},
        "stiction": {"loss_mm": 0.1},
        "carry_over": {"fraction": 0.2},
    },
    {
        "drift": {"ratio_per_m": 0.01},
        "depth_friction": {"entry_mm": 20.0, "loss_mm_per_mm": 0.002},
        "step_saturation": {"knee_mm": 3.0, "slope": 0.2},
        "velocity_lag": {"knee_mm_s": 20.0, "slope_s": 0.02},
    },
]


@pytest.mark.parametrize("consecutive", [False, True])
@pytest.mark.parametrize("effects", PLANTS, ids=["+".join(p) for p in PLANTS])
def test_generator_matches_the_plant(effects: dict, consecutive: bool) -> None:
    """Two readings of the documented physics agree (independent and carried runs)."""
    log = motion(6, 40, np.random.default_rng(3), Motion(), consecutive)
    mine = response(log, effects)
    plant = [make_effect(k, **p) for k, p in effects.items()]
    theirs = deterministic_response(
        log.u, log.v, np.nan_to_num(log.start), plant, RunLayout.from_runs(log.run), log.carried
    )
    assert np.abs(theirs).max() > 1.0
    np.testing.assert_allclose(mine, theirs, atol=1e-9)


#: wrong before too: a chance noise correlation found as ar1 and a real one missed at z < 3
#: (Ljung–Box p 1e-11), an exact grid rejected by the W1 check's own simulation noise, a tip lag
#: named as backlash, a loss peaked at one step size named as a tiny stiction, a 0.2 mm grid
#: placed 0.0006 mm off (found only while the W1 check was too noisy to see it)
ALSO_ONCE_WRONG = (
    "floor-consecutive-ar1",
    "backlash-0.03+periodic-0.012",
    "grid-0.025-2.5sigma",
    "grid+stiction+periodic",
    "outside-tip_lag",
    "outside-step_resonance",
)


@pytest.mark.parametrize("name", FAST + ALSO_ONCE_WRONG)
def test_hidden_case_once_wrong_is_right(name: str) -> None:
    """Each of these was wrong before: the effect set exact, its parameters within the set's
    tolerances and nothing unexplained; or, outside the library, unexplained and no effect
    found that is not an honest approximation."""
    (case,) = [c for c in all_cases() if c.name == name]
    verdict = analyse_case(case, n_boot=8)
    assert verdict.right, verdict


#: a rotation case (degrees, rotation rows) in the suite; all six in `rcs bench hidden`
ROTATION_FAST = ("rotation-play-0.5",)


@pytest.mark.timeout(300)
@pytest.mark.parametrize("name", ROTATION_FAST)
def test_hidden_rotation_case_is_right(name: str) -> None:
    """A belt's physics in degrees, read back as the log's rotation rows: the effect set
    exact, its parameters within the set's tolerances (knees ×6), nothing unexplained."""
    (case,) = [c for c in all_cases() if c.name == name]
    assert case.axis == "rotation" and set(case.columns()["unit"]) == {"deg"}
    verdict = analyse_case(case, n_boot=8)
    assert verdict.right, verdict


def test_effects_one_step_size_cannot_separate_are_named_as_tied() -> None:
    """One step size and one speed (a loopback-like stroke): stiction, a scale error, step
    saturation and velocity lag all predict one constant loss. The report names the tie and
    the excitation that would separate it instead of a confident single cause."""
    from tools.analysis.core import analyze
    from tools.analysis.data import StepData
    from tools.analysis.hidden.generator import generate

    flat = Motion(fixed_step_mm=3.0, fixed_speed_mm_s=20.0, reversal_prob=0.0)
    effects = {
        "step_saturation": {"knee_mm": 2.0, "slope": 0.3},
        "velocity_lag": {"knee_mm_s": 10.0, "slope_s": 0.01},
    }
    cols = generate(effects, 0.01, 20, 30, 5, consecutive=True, mo=flat)
    res = analyze(StepData.from_columns(cols), n_boot=4)
    assert res.selection.ties, (res.effects, res.selection.trace)
    tie = res.selection.ties[0]
    assert len(tie["effects"]) >= 2 and "several step sizes" in tie["separate_by"], tie


def test_a_log_too_short_says_how_many_runs_to_record() -> None:
    from tools.analysis.data import StepData, Units
    from tools.analysis.hidden.generator import generate

    data = StepData.from_columns(generate({}, 0.01, 1, 24, 0))
    with pytest.raises(ValueError, match=r"rcs loopback --runs 4"):
        Units.of(data)
