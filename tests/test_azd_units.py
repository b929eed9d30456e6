"""Unit conversion for the AZD-KD: mm ↔ steps round trips, no drift over many small moves,
speeds and rates in the driver's units, the 32-bit register split, the motion profile."""

from __future__ import annotations

import itertools
import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from firmware_shims.drive.azd_kd import registers as R
from firmware_shims.drive.azd_kd.units import AxisUnits, StepCounter, Trapezoid, current_permille

EAS4 = AxisUnits(lead_mu=6.0, steps_per_rev=1000, gear=1.0)  # 6 µm a step
GEARED = AxisUnits(lead_mu=5.0, steps_per_rev=1000, gear=7.2)  # 1/1440 mm a step (irrational-ish)


@given(st.integers(min_value=-(1 << 24), max_value=1 << 24))
def test_steps_round_trip_exactly(steps: int) -> None:
    for units in (EAS4, GEARED):
        assert units.to_steps(units.to_mu(steps)) == steps


@given(st.floats(min_value=-200.0, max_value=200.0, allow_nan=False))
def test_position_error_is_at_most_half_a_step(position_mm: float) -> None:
    for units in (EAS4, GEARED):
        err = position_mm - units.to_mu(units.to_steps(position_mm))
        assert abs(err) <= units.mu_per_step / 2 + 1e-12


@pytest.mark.parametrize("units", [EAS4, GEARED])
@pytest.mark.parametrize("delta_mm", [0.001, 0.0045, 0.01, -0.0072])
def test_no_drift_over_10000_small_moves(units: AxisUnits, delta_mm: float) -> None:
    counter = StepCounter(units, start_mu=15.0)
    naive_steps = units.to_steps(15.0)
    for _ in range(10_000):
        counter.advance(delta_mm)
        naive_steps += round(delta_mm * units.steps_per_mu)  # what rounding each move does
    exact = 15.0 + 10_000 * delta_mm
    assert abs(units.to_mu(counter.steps) - exact) <= units.mu_per_step / 2 + 1e-9
    assert abs(counter.residue_mu) <= units.mu_per_step / 2 + 1e-9
    # the naive conversion does drift for these sizes (not a whole number of steps each)
    assert abs(units.to_mu(naive_steps) - exact) > 10 * units.mu_per_step


def test_one_step_moves_land_on_every_step() -> None:
    counter = StepCounter(EAS4)
    moved = [counter.advance(EAS4.mu_per_step) for _ in range(10_000)]
    assert moved == [1] * 10_000 and counter.steps == 10_000


def test_speed_and_rate_units() -> None:
    # 10 mm/s at 6 mm per 1000 steps = 1666.67 Hz; 200 mm/s² = 33333 Hz/s (1 = 0.001 kHz/s)
    assert EAS4.speed_hz(10.0) == 1667
    assert EAS4.speed_hz(-10.0) == 1667
    assert EAS4.speed_hz(1e-9) == 1  # never 0 Hz: the driver refuses it
    assert EAS4.rate_hz_s(200.0) == 33333
    assert current_permille(100.0) == 1000 and current_permille(55.5) == 555


@given(st.integers(min_value=-(1 << 31), max_value=(1 << 31) - 1))
def test_32_bit_values_upper_word_first(value: int) -> None:
    regs = R.to_registers(value)
    assert all(0 <= r <= 0xFFFF for r in regs)
    assert R.from_registers(regs) == value
    assert regs[0] == (value & 0xFFFFFFFF) >> 16


def test_32_bit_overflow_rejected() -> None:
    with pytest.raises(ValueError):
        R.to_registers(1 << 31)


def test_direct_block_layout() -> None:
    block = R.direct_block(
        op_type=1,
        position_steps=-5,
        speed_hz=1667,
        rate_hz_s=33333,
        stop_rate_hz_s=33333,
        current_permille=1000,
    )
    assert len(block) == R.DIRECT_COUNT == 16
    at = {
        addr: R.from_registers(block, addr - R.DIRECT_BLOCK)
        for addr in range(R.DIRECT_BLOCK, R.DIRECT_BLOCK + 16, 2)
    }
    assert at[R.DIRECT_TYPE] == 1 and at[R.DIRECT_POSITION] == -5
    assert at[R.DIRECT_SPEED] == 1667 and at[R.DIRECT_RATE] == 33333
    assert at[R.DIRECT_CURRENT] == 1000 and at[R.DIRECT_TRIGGER] == 1


def test_bit_table_is_configurable() -> None:
    default = R.BitTable()
    word = default.word(ready=True, in_pos=True)
    assert word == (1 << 5) | (1 << 14)
    assert default.status(word) == {
        "ready": True,
        "alm_a": False,
        "sys_bsy": False,
        "move": False,
        "in_pos": True,
        "home_end": False,
    }
    moved = R.BitTable(in_pos=3)
    assert moved.status(1 << 3)["in_pos"] and not default.status(1 << 3)["in_pos"]


@given(st.floats(0.0, 50.0), st.floats(0.5, 50.0), st.floats(10.0, 1000.0), st.floats(10.0, 1000.0))
def test_trapezoid_profile(distance: float, speed: float, accel: float, decel: float) -> None:
    p = Trapezoid(distance, speed, accel, decel)
    assert p.travelled(p.duration) == pytest.approx(distance)
    assert p.travelled(0.0) == 0.0
    if distance > 0:
        # never faster than the cruise speed, never shorter than cruising all the way
        assert p.duration >= distance / speed - 1e-12
        samples = [p.travelled(p.duration * i / 50) for i in range(51)]
        assert all(b >= a - 1e-9 for a, b in itertools.pairwise(samples))
        assert p.peak <= speed + 1e-9
    if distance == 0:
        assert p.duration == 0.0


def test_trapezoid_known_values() -> None:
    p = Trapezoid(10.0, 20.0, 200.0, 100.0)  # 0.1 s up (1 mm), 0.35 s cruise, 0.2 s down (2 mm)
    assert p.duration == pytest.approx(0.65)
    tri = Trapezoid(0.5, 20.0, 200.0, 200.0)  # peak 10 mm/s: never reaches 20
    assert tri.peak == pytest.approx(10.0) and tri.duration == pytest.approx(0.1)
    assert math.isclose(Trapezoid(-10.0, 20.0, 200.0, 100.0).travelled(1.0), -10.0)


@given(st.floats(0.01, 50.0), st.floats(0.0, 1.0))
def test_trapezoid_time_at_inverts_travelled(distance: float, frac: float) -> None:
    p = Trapezoid(-distance, 10.0, 100.0, 50.0)
    t = p.time_at(-frac * distance)
    assert p.travelled(t) == pytest.approx(-frac * distance, abs=1e-9)
