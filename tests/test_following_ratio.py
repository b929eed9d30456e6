"""The rotation's following-error limit grows with the net travel since the slave's frame was
taken (`following_error_ratio`, 5 % by default on top of 10°): a belt 3 % off drifts 21.6° over
a 720° run uncompensated and is no fault, while a belt slipping far more than any ratio error,
the fixed limit alone (ratio 0) and a frame taken anew behave as before."""

from __future__ import annotations

from dataclasses import replace

import pytest
from pydantic import ValidationError

from firmware_shims.clamp.sim import SimClamp
from firmware_shims.daemon.clock import ScaledClock
from firmware_shims.drive.sim import SimDrive
from firmware_shims.world.plant import PlantSpec, belt_rotation_path, load_plant
from protocol.messages import AckReason, AckStatus, Axis, Step, StepMode
from slave_daemon.compensation import IdentityCompensator
from slave_daemon.config import SlaveConfig, rotation_limits
from slave_daemon.executor import AxisLimits, AxisRunner, StepExecutor

pytestmark = pytest.mark.timeout(60)


def belt(ratio: float) -> PlantSpec:
    """The example belt-and-pulley rotation (play 1.5°, cyclic error, compliance) with its
    ratio error set to `ratio`."""
    rotation = load_plant(belt_rotation_path()).axis("rotation")
    effects = [
        e.model_copy(update={"ratio": ratio}) if e.name == "scale" else e for e in rotation.effects
    ]
    return rotation.model_copy(update={"effects": effects})


async def executor(ratio: float, limits: AxisLimits | None = None) -> StepExecutor:
    clock = ScaledClock(200.0)
    drive = SimDrive(Axis.ROTATION, belt(ratio), clock=clock, seed=4, accel_mu_s2=3600.0)
    lim = limits or rotation_limits().limits()
    ex = StepExecutor(
        {Axis.ROTATION: AxisRunner(drive, lim, IdentityCompensator())}, SimClamp(clock)
    )
    await ex.start()
    ex.new_master_session()
    return ex


async def run(ex: StepExecutor, total_deg: float, step_deg: float = 45.0) -> list[AckStatus]:
    """`total_deg` in steps of `step_deg` at 180°/s, uncompensated (a calibration's excitation);
    stops at the first step not DONE."""
    runner = ex.axes[Axis.ROTATION]
    statuses = []
    for _ in range(round(abs(total_deg) / step_deg)):
        delta = step_deg if total_deg > 0 else -step_deg
        ack = await ex.execute_step(
            Step(
                axis=Axis.ROTATION,
                mode=StepMode.VARYING,
                delta_mu=delta,
                target_mu=runner.target_mu + delta,
                master_v_mu_s=180.0 if delta > 0 else -180.0,
            )
        )
        statuses.append(ack.status)
        if ack.status is not AckStatus.DONE:
            break
    return statuses


def drift(ex: StepExecutor) -> float:
    runner = ex.axes[Axis.ROTATION]
    return runner.position_mu - runner.target_mu


async def test_a_belt_3_percent_off_drifts_past_10_degrees_over_720_and_is_no_fault() -> None:
    ex = await executor(-0.03)
    assert await run(ex, 720.0) == [AckStatus.DONE] * 16
    assert ex.fault is None
    # past the fixed 10°: the belt's 3 % (21.6°), its play and its compliance at 180°/s
    assert -(10.0 + 0.05 * 720) < drift(ex) < -21.6
    runner = ex.axes[Axis.ROTATION]
    assert runner.following_error_limit_mu(runner.target_mu) == pytest.approx(10.0 + 0.05 * 720)
    # back to the start: the drift and the allowance shrink with the net travel
    assert await run(ex, -720.0) == [AckStatus.DONE] * 16 and ex.fault is None
    assert abs(drift(ex)) < 3.0
    assert runner.following_error_limit_mu(runner.target_mu) == pytest.approx(10.0, abs=0.01)
    assert runner.status()["limits"]["following_error_ratio"] == 0.05


async def test_the_fixed_limit_alone_latches_that_belt_where_its_drift_passes_10() -> None:
    fixed = replace(rotation_limits().limits(), following_error_ratio=0.0)
    ex = await executor(-0.03, fixed)
    statuses = await run(ex, 720.0)
    assert statuses[-1] is AckStatus.FAULT and 6 <= len(statuses) < 16, statuses
    assert ex.fault is not None and ex.fault.reason is AckReason.FOLLOWING_ERROR
    assert "(limit ±10)" in ex.fault.detail


async def test_a_belt_slipping_past_any_ratio_error_still_latches() -> None:
    ex = await executor(-0.12)  # 12 %: the limit's 10° + 5 % is passed after about 150°
    statuses = await run(ex, 720.0)
    assert statuses[-1] is AckStatus.FAULT and len(statuses) <= 6, statuses
    assert ex.fault is not None and ex.fault.reason is AckReason.FOLLOWING_ERROR
    runner = ex.axes[Axis.ROTATION]
    assert abs(drift(ex)) > runner.following_error_limit_mu(runner.target_mu)


async def test_a_new_frame_restarts_the_allowance() -> None:
    ex = await executor(-0.03)
    await run(ex, 360.0)
    runner = ex.axes[Axis.ROTATION]
    assert runner.following_error_limit_mu(runner.target_mu) == pytest.approx(28.0)
    ex.new_master_session()  # the next master starts from the measured position
    assert runner.target_mu == runner.anchor_mu == runner.position_mu
    assert runner.following_error_limit_mu(runner.target_mu) == 10.0
    # a step whose predicted end is 14° off near the new anchor (the limit there: 10° + 5 % of
    # the step's 45°) is refused: nothing sent
    runner.position_mu -= 14.0
    statuses = await run(ex, 45.0)
    assert statuses == [AckStatus.FAULT]
    assert ex.fault is not None and "nothing sent" in ex.fault.detail


def test_the_defaults_and_the_bounds_of_the_ratio() -> None:
    cfg = SlaveConfig()
    assert cfg.rotation.following_error_ratio == 0.05
    assert cfg.translation.following_error_ratio == 0.0  # the translation's limit is fixed
    assert SlaveConfig.model_validate(
        {"rotation": {"following_error_ratio": 0.1}}
    ).rotation.limits() == replace(rotation_limits().limits(), following_error_ratio=0.1)
    for bad in (-0.01, 0.6, float("nan")):
        with pytest.raises(ValidationError, match="following_error_ratio"):
            SlaveConfig.model_validate({"rotation": {"following_error_ratio": bad}})
    lim = AxisLimits(0, 10, 1, 1, 1, following_error_mu=2.0, following_error_ratio=0.1)
    assert lim.following_error_limit_mu(-30.0) == pytest.approx(5.0)
    assert lim.following_error_limit_mu(float("nan")) == 2.0  # before the first measurement
