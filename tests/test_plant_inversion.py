"""The plant inversion (`model` compensator, the oracle) at the noise floor for every pair and
triple of library effects, on one drive carrying its state from stroke to stroke (as the
loopback's drive does), against the floor of the very same noise draw."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from firmware_shims.world.plant import PlantSpec
from firmware_shims.world.profiles import VaryingProfile
from protocol.messages import Axis, StepMode
from slave_daemon.compensation import StepContext
from tools.evaluation.floor import maxima, noise_floor, oracle, simulate_session
from tools.inprocess import Stroke

SIGMA_MM = 0.005
#: each deterministic effect at a size a real drive train has (corrections within 2 mm)
EFFECTS = {
    "scale": {"name": "scale", "ratio": -0.03},
    "drift": {"name": "drift", "ratio_per_m": -0.1},
    "stiction": {"name": "stiction", "loss_mm": 0.1},
    "depth_friction": {"name": "depth_friction", "entry_mm": 15.0, "loss_mm_per_mm": 0.0008},
    "step_saturation": {"name": "step_saturation", "knee_mm": 2.0, "slope": 0.1},
    "velocity_lag": {"name": "velocity_lag", "knee_mm_s": 8.0, "slope_s": 0.01},
    "backlash": {"name": "backlash", "gap_mm": 0.2},
    "periodic": {"name": "periodic", "amplitude_mm": 0.03, "period_mm": 6.0},
    "carry_over": {"name": "carry_over", "fraction": 0.1},
    "quantisation": {"name": "quantisation", "step_mm": 0.006},
}
TOLERANCE = 1.3


def strokes(distance_mm: float = 60.0) -> list[Stroke]:
    """Forward then back (they chain on one drive), 3–5 mm steps at an operator's speed."""
    out = []
    for i, (sign, v) in enumerate(((1.0, 9.0), (-1.0, 14.0))):
        steps = VaryingProfile(distance_mm, (3.0, 5.0), seed=i).increments_mm
        out.append(
            Stroke(20.0, [sign * s for s in steps], [sign * v] * len(steps), StepMode.VARYING)
        )
    return out


def plant(names: tuple[str, ...]) -> PlantSpec:
    return PlantSpec.model_validate({"sigma_mm": SIGMA_MM, "effects": [EFFECTS[n] for n in names]})


@pytest.mark.parametrize("size", [2, 3])
def test_every_combination_is_inverted_to_the_noise_floor(size: int) -> None:
    st = strokes()
    floors: dict[bool, dict[str, float]] = {}
    misses = []
    for names in itertools.combinations(EFFECTS, size):
        p = plant(names)
        got = maxima(simulate_session(p, oracle(p, max_correction_mm=2.0), st, 3))
        grid = "quantisation" in names
        if grid not in floors:  # the floor keeps the drive's grid: two floors in all
            floors[grid] = noise_floor(p, st, seed=3, draws_n=1)
        fl = floors[grid]
        step_mm = EFFECTS["quantisation"]["step_mm"] if grid else 0.0
        ok_step = got["step_max_mm"] <= TOLERANCE * fl["step_max_mm"]
        ok_end = got["end_max_mm"] <= max(TOLERANCE * fl["end_max_mm"], fl["end_max_mm"] + step_mm)
        if not (ok_step and ok_end):
            misses.append((names, got, fl))
    assert not misses, misses


def test_the_floor_is_the_noise_alone() -> None:
    """The noise-only robot's floor scales with its σ and does not depend on the physics."""
    st = strokes()
    a = noise_floor(plant(("stiction", "periodic")), st, seed=1, draws_n=3)
    b = noise_floor(plant(()), st, seed=1, draws_n=3)
    double = noise_floor(
        PlantSpec.model_validate({"sigma_mm": 2 * SIGMA_MM}), st, seed=1, draws_n=3
    )
    assert a == b
    assert double["step_max_mm"] == pytest.approx(2 * b["step_max_mm"], rel=1e-9)


def test_stiction_and_a_cyclic_error_across_sessions_on_the_drive_grid() -> None:
    """The case that broke: lost motion moves the cyclic error's argument away from the
    command, stroke after stroke; with 4 strokes on a 0.006 mm grid it stays at the floor."""
    p = plant(("stiction", "periodic"))
    st = strokes(110.0) * 2
    got = maxima(simulate_session(p, oracle(p), st, 0, step_mm=0.006))
    fl = noise_floor(p, st, step_mm=0.006, seed=0, draws_n=1)
    assert got["step_max_mm"] <= TOLERANCE * fl["step_max_mm"]
    assert got["end_max_mm"] <= fl["end_max_mm"] + 0.006


def test_a_step_below_the_stiction_is_solved_by_bracketing() -> None:
    """A 0.05 mm step against 0.1 mm of lost motion: the prediction is flat (0) until the
    loss, where the secant iterations stall; the bracketing search finds 0.15 mm."""
    p = plant(("stiction",))
    comp = oracle(PlantSpec.model_validate({"effects": [EFFECTS["stiction"]]}), feedback=False)
    ctx = StepContext(Axis.TRANSLATION, 0.05, 50.05, 5.0, 50.0, 50.0)
    sent = comp.compensate(ctx)
    assert sent == pytest.approx(0.15, abs=1e-4)
    assert p.effects[0].loss_mm == 0.1
    back = StepContext(Axis.TRANSLATION, -0.05, 49.95, -5.0, 50.0, 50.0)
    assert comp.compensate(back) == pytest.approx(-0.15, abs=1e-4)
    assert np.isfinite(sent)
