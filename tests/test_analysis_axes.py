"""The analysis per axis and four fixes: search ranges that follow the log's axis (a rotation
log in degrees analysed as it is), the cyclic error looked for at the carriage's position, a
fitted plant as `--baseline`, and one-sided heavy tails that leave clear effects in place."""

from __future__ import annotations

import gzip
from pathlib import Path

import numpy as np
import pytest

from firmware_shims.world.plant import PlantSpec, make_effect
from firmware_shims.world.plant.effects import AXIS_BOUNDS, check_axis_bounds, unit_name
from firmware_shims.world.plant.generate import MotionProfile, generate_steplog
from protocol.steplog import read_steplog
from tools.analysis.core import analyze
from tools.analysis.data import StepData
from tools.analysis.diagnostics import diagnose
from tools.analysis.model import DataRanges, Model

#: the rotation calibration's excitation (tools/calibrate/axis.py): 0.12–60° twists at
#: 6–180 °/s over two turns
EXCITATION = MotionProfile(step_mm=(0.12, 60.0), speed_mm_s=(6.0, 180.0), stroke_mm=(-360, 360))
#: a belt like the bench's belt-cyclic, in degrees
BELT = [
    make_effect("scale", ratio=0.03),
    make_effect("velocity_lag", knee_mm_s=90.0, slope_s=0.004),
    make_effect("backlash", gap_mm=1.0),
    make_effect("periodic", amplitude_mm=0.8, period_mm=360.0, phase_rad=0.4),
]


def rotation_data(effects: list, n_runs: int, steps: int, seed: int, sigma: float) -> StepData:
    spec = PlantSpec(sigma_mm=sigma, effects=effects)
    cols = generate_steplog(spec, n_runs, steps, seed=seed, motion=EXCITATION, axis="rotation")
    return StepData.from_columns(cols)


def test_the_rotation_s_search_ranges_keep_its_physical_bounds() -> None:
    data = rotation_data(BELT, 10, 40, seed=1, sigma=0.03)
    ranges = DataRanges.of(data)
    assert data.axis == "rotation" and ranges.u_hi > 50.0  # a 2u_hi gap would be > 100°
    model = Model.of(["stiction", "backlash", "periodic", "quantisation"], ranges)
    span = {(p.effect, p.name): (p.lo, p.hi) for p in model.defs}
    for (effect, param), (lo, hi) in AXIS_BOUNDS["rotation"].items():
        s_lo, s_hi = span[effect, param]
        assert hi == s_hi and (s_lo >= lo or s_lo == -hi), (unit_name(param, "deg"), s_lo)
    assert span["quantisation", "step_mm"][0] == pytest.approx(0.36)  # the drive's step
    # the translation's ranges are the log's, as they were
    cols = generate_steplog(PlantSpec(sigma_mm=0.02), 10, 40, seed=1)
    t_ranges = DataRanges.of(StepData.from_columns(cols))
    t_model = Model.of(["backlash", "quantisation"], t_ranges)
    t_span = {(p.effect, p.name): (p.lo, p.hi) for p in t_model.defs}
    assert t_span["backlash", "gap_mm"] == (0.0, 2.0 * t_ranges.u_hi)
    assert t_span["quantisation", "step_mm"][0] == 0.006


@pytest.mark.timeout(300)
def test_a_rotation_excitation_in_degrees_finds_the_belt() -> None:
    """2,000 steps of the calibration's excitation on a belt, analysed in degrees as they are:
    its play, ratio error, cyclic error and compliance found, each near its value."""
    data = rotation_data(BELT, 50, 40, seed=2, sigma=0.03)
    res = analyze(data, n_boot=4, seed=0)
    found = {e.name: e.params for e in res.effects}
    assert set(found) == {"scale", "velocity_lag", "backlash", "periodic"}, res.effects
    assert found["backlash"]["gap_mm"] == pytest.approx(1.0, abs=0.1)
    assert found["scale"]["ratio"] == pytest.approx(0.03, abs=0.002)
    assert found["periodic"]["amplitude_mm"] == pytest.approx(0.8, abs=0.08)
    assert found["periodic"]["period_mm"] == pytest.approx(360.0, rel=0.03)
    assert found["velocity_lag"]["knee_mm_s"] == pytest.approx(90.0, abs=10.0)
    assert found["velocity_lag"]["slope_s"] == pytest.approx(0.004, rel=0.3)
    assert not res.unexplained, res.details


#: the example belt's (`belt_rotation.json`) 2,000-step excitation of `rcs calibrate --axis
#: rotation`, recorded through a loopback slave (seed 0): the AZD-KD's 0.36° motor steps and
#: read-back, a take-up twist before each run
RECORDED = Path(__file__).parent / "data" / "rotation_excitation.csv.gz"


@pytest.mark.timeout(300)
def test_a_recorded_rotation_excitation_makes_a_rotation_plant() -> None:
    """The recorded excitation analysed in degrees as it is: before, the translation's ranges
    (a play up to twice the largest step, 120°) fitted a 73° play, past the library's bound:
    no plant. Now the belt (play 1.5°, ratio −2 %, 0.3° per turn, compliance above 90 °/s)."""
    with gzip.open(RECORDED, "rt", encoding="utf-8") as f:
        data = StepData.from_columns(read_steplog(f, axis="rotation"))
    assert data.axis == "rotation"
    res = analyze(data, n_boot=4, seed=0)
    found = {e.name: e.params for e in res.effects}
    assert {"scale", "velocity_lag", "backlash", "periodic"} <= set(found), res.effects
    assert found["backlash"]["gap_mm"] == pytest.approx(1.5, abs=0.15)
    assert found["scale"]["ratio"] == pytest.approx(-0.02, abs=0.002)
    assert found["periodic"]["amplitude_mm"] == pytest.approx(0.3, abs=0.05)
    assert found["periodic"]["period_mm"] == pytest.approx(360.0, rel=0.03)
    assert found["velocity_lag"]["knee_mm_s"] == pytest.approx(90.0, abs=10.0)
    check_axis_bounds(res.extended_plant.effects, "rotation")  # a rotation section


def stiction_cycle(amplitude_mm: float, seed: int) -> StepData:
    """0.1 mm of stiction a step and a 6 mm cycle over 30-step strokes of 0.3–0.9 mm steps:
    the carriage falls 3 mm behind the commanded position in a stroke, half a cycle."""
    spec = PlantSpec(
        sigma_mm=0.02,
        effects=[
            make_effect("stiction", loss_mm=0.1),
            make_effect("periodic", amplitude_mm=amplitude_mm, period_mm=6.0, phase_rad=0.5),
        ],
    )
    motion = MotionProfile(step_mm=(0.3, 0.9))
    return StepData.from_columns(generate_steplog(spec, 40, 30, seed=seed, motion=motion))


def test_the_periodicity_test_looks_at_the_carriage_s_position() -> None:
    """After the stiction, a cycle of half the noise: the periodicity test sees it at the
    carriage's position (along the commanded one, p 0.93 on this log)."""
    data = stiction_cycle(0.01, seed=4)
    stiction = np.sign(data.u_mm) * np.maximum(0.0, np.abs(data.u_mm) - 0.1)
    before, after = data.carriage_mm
    assert np.allclose(after - before, data.d_mm)
    diag = diagnose(data.d_mm - stiction, data, 0)
    assert diag.periodic_p < diag.threshold and diag.period_mm == pytest.approx(6.0, rel=0.01)


@pytest.mark.timeout(300)
def test_stiction_with_a_cycle_over_short_strokes_is_found() -> None:
    res = analyze(stiction_cycle(0.03, seed=4), n_boot=0)
    found = {e.name: e.params for e in res.effects}
    assert set(found) == {"stiction", "periodic"}, res.effects
    assert found["periodic"]["period_mm"] == pytest.approx(6.0, rel=0.02)
    assert found["periodic"]["amplitude_mm"] == pytest.approx(0.03, rel=0.25)
    assert not res.unexplained, res.details


@pytest.mark.timeout(300)
def test_a_fitted_plant_is_a_baseline() -> None:
    """`analyze(data, baseline=<its own result>)` starts from the plant's effects: no effect
    is added, the baseline's are refined."""
    spec = PlantSpec(sigma_mm=0.02, effects=[make_effect("backlash", gap_mm=0.3)])
    data = StepData.from_columns(generate_steplog(spec, 12, 30, seed=1))
    first = analyze(data, n_boot=0)
    assert [e.name for e in first.effects] == ["backlash"]
    again = analyze(data, baseline=first.extended_plant, n_boot=0)
    assert [e.name for e in again.effects] == ["backlash"]
    assert again.effects[0].params["gap_mm"] == pytest.approx(0.3, abs=0.03)


@pytest.mark.timeout(300)
def test_one_sided_heavy_tails_leave_a_clear_effect_and_are_unexplained() -> None:
    """Rare missed steps (3 % of steps lose 0.3–0.8 mm) beside a 0.3 mm backlash at σ 0.02:
    the noise's df is pinned at its bound and the tails fall on one side, but the backlash
    (15 σ) is no pull of the tails on the typical step: it stays, and the tails make the log
    unexplained."""
    spec = PlantSpec(sigma_mm=0.02, effects=[make_effect("backlash", gap_mm=0.3)])
    cols = generate_steplog(spec, 30, 30, seed=4)
    rng = np.random.default_rng(5)
    before, u = cols["slave_before_mm"], cols["sent_mm"]
    d = cols["slave_after_mm"] - before
    d = d - (rng.random(d.size) < 0.03) * np.sign(u) * rng.uniform(0.3, 0.8, d.size)
    for r in np.unique(cols["run"]):
        i = np.flatnonzero(cols["run"] == r)
        before[i] = before[i[0]] + np.concatenate([[0.0], np.cumsum(d[i])[:-1]])
    cols["slave_after_mm"] = before + d
    res = analyze(StepData.from_columns(cols), n_boot=0)
    assert [e.name for e in res.effects] == ["backlash"], res.rejections
    assert res.effects[0].params["gap_mm"] == pytest.approx(0.3, abs=0.03)
    assert res.noise.df is not None and res.noise.df < 2.1
    assert res.unexplained and "tails" in res.unexplained_by
