"""The simulated AZD-KD behaves as the device does where clients depend on it: HOME-END after
ZHOME and P-PRESET (cleared by the next move, never after a stopped ZHOME), the present command
position during a move, negative triggers that update the running operation instead of
re-running the block, STOP decelerating at the stop rate, and an overtravel stop exactly at the
stroke end (so a later move to exactly that end is no overtravel)."""

from __future__ import annotations

import asyncio
import math

import pytest
from azd_helpers import move_block as block
from conftest import ManualClock

from firmware_shims.drive.azd_kd import registers as R
from firmware_shims.drive.azd_kd.sim import ALARM_OVERTRAVEL, SimAxis, SimAzdKd
from firmware_shims.drive.azd_kd.units import Trapezoid

BITS = R.BitTable()
K = 1000 / 6.0  # steps per mm, the default axis


def make(stroke_mm: tuple[float, float] = (-math.inf, math.inf)) -> tuple[SimAzdKd, ManualClock]:
    clock = ManualClock()
    return SimAzdKd(SimAxis(1, start_mu=0.0, stroke_mu=stroke_mm), clock), clock


def write_block(dev: SimAzdKd, words: list[int]) -> None:
    """An FC16 of the whole direct-data block, as the server hands it to the driver."""
    registers = [0] * R.DIRECT_COUNT
    values = list(words)
    asyncio.run(
        dev._action(R.FC_WRITE_MULTIPLE, R.DIRECT_BLOCK, R.DIRECT_BLOCK, 16, registers, values)
    )


def status(dev: SimAzdKd, t: float, clock: ManualClock) -> dict[str, bool]:
    clock.t = t
    dev.update(t)
    return BITS.status(dev.status_word())


def test_home_end_after_zhome_and_preset_and_cleared_by_the_next_move() -> None:
    dev, clock = make()
    assert not status(dev, 0.0, clock)["home_end"]
    write_block(dev, block(600))
    assert not status(dev, 5.0, clock)["move"]
    dev._inputs(1 << BITS.zhome)
    assert status(dev, 5.01, clock)["move"] and not status(dev, 5.01, clock)["home_end"]
    done = status(dev, 10.0, clock)
    assert done["home_end"] and done["in_pos"] and dev.feedback_steps == 0
    dev._inputs(0)
    clock.t = 10.1
    write_block(dev, block(300))
    assert not status(dev, 10.1, clock)["home_end"]
    assert not status(dev, 20.0, clock)["home_end"]  # a plain move never sets it
    dev.preset()
    assert status(dev, 20.0, clock)["home_end"]


def test_a_stopped_zhome_leaves_home_end_off() -> None:
    dev, clock = make()
    write_block(dev, block(3000))
    status(dev, 10.0, clock)
    dev._inputs(1 << BITS.zhome)
    clock.t = 10.1
    dev._inputs(1 << BITS.stop)
    after = status(dev, 20.0, clock)
    assert not after["move"] and not after["home_end"] and dev.feedback_steps != 0


def test_command_position_during_a_move_is_the_present_command() -> None:
    dev, clock = make()
    write_block(dev, block(1000, speed_hz=1000, rate=10000))
    profile = Trapezoid(1000.0, 1000.0, 10000.0, 10000.0)
    clock.t = 0.5
    assert dev.present_command_steps(0.5) == round(profile.travelled(0.5))
    assert 0 < dev.present_command_steps(0.5) < 1000
    status(dev, 2.0, clock)
    assert dev.present_command_steps(2.0) == 1000


def test_negative_trigger_updates_the_running_speed_and_never_reruns_the_block() -> None:
    dev, clock = make()
    write_block(dev, block(600, trigger=-4))  # at rest: the speed is reflected, nothing starts
    assert not status(dev, 1.0, clock)["move"] and dev.moves_n == 0
    clock.t = 1.0
    write_block(dev, block(2000, speed_hz=1000))
    slow_end = 1.0 + Trapezoid(2000, 1000, 10000, 10000).duration
    clock.t = 1.2
    write_block(dev, block(600, speed_hz=4000, trigger=-4))  # position 600 must be ignored
    assert dev.command_steps == 2000 and dev.moves_n == 2
    assert status(dev, 1.25, clock)["move"]  # carries on towards 2000, not back to 600
    status(dev, slow_end - 0.1, clock)
    assert dev.move is None and dev.feedback_steps == 2000  # faster than the first speed


def test_stop_decelerates_at_the_stop_rate() -> None:
    dev, clock = make()
    write_block(dev, block(100_000, speed_hz=1000, rate=2000))
    status(dev, 2.0, clock)  # cruising at 1000 Hz since 0.5 s
    at_stop = dev.feedback_steps
    dev._inputs(1 << BITS.stop)
    assert status(dev, 2.25, clock)["move"]  # 0.5 s to rest at 2000 Hz/s
    assert not status(dev, 2.51, clock)["move"]
    assert dev.feedback_steps - at_stop == pytest.approx(1000**2 / (2 * 2000), abs=1)
    assert dev.present_command_steps(2.51) == dev.feedback_steps


def test_overtravel_stops_exactly_at_the_stroke_end_and_a_move_to_that_end_is_fine() -> None:
    dev, clock = make(stroke_mm=(0.0, 150.0))
    end_steps = round(150.0 * K)
    write_block(dev, block(end_steps + 500, speed_hz=7000, rate=30000))
    status(dev, 20.0, clock)
    assert dev.alarm_code == ALARM_OVERTRAVEL and dev.carriage_mu == 150.0
    dev.reset_alarm()
    clock.t = 20.0
    write_block(dev, block(round(140.0 * K), speed_hz=7000, rate=30000))
    status(dev, 30.0, clock)
    clock.t = 30.0
    write_block(dev, block(end_steps, speed_hz=7000, rate=30000))
    status(dev, 40.0, clock)
    assert dev.alarm_code == 0 and dev.feedback_steps == end_steps
    write_block(dev, block(-1, speed_hz=7000, rate=30000))  # and the other end
    status(dev, 80.0, clock)
    assert dev.alarm_code == ALARM_OVERTRAVEL and dev.carriage_mu == 0.0
