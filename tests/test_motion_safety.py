"""The carriage never ends where nobody commanded it: the motion attacks of tools/chaos/motion.py
through a real slave server on 127.0.0.1, and the faults they must latch."""

from __future__ import annotations

import asyncio
import math
import subprocess
import sys

import pytest
from pydantic import ValidationError

from firmware_shims.drive import MoveResult
from firmware_shims.drive.sim import SimDrive
from protocol.messages import AckReason, AckStatus, Axis, DriveAction, DriveCommandAck
from slave_daemon.compensation import IdentityCompensator
from slave_daemon.config import SlaveConfig, translation_limits
from tools.chaos import motion

LIMITS = translation_limits().limits()


def test_a_hostile_model_is_stopped_by_the_following_error_limit() -> None:
    """Every correction at its bound walked the carriage 1 mm a step away from the command;
    now the step that would pass the limit is not sent and FOLLOWING_ERROR latches."""
    fig = asyncio.run(motion.hostile_model())
    assert fig.fault == "FOLLOWING_ERROR" and fig.time_to_fault_s is not None
    assert fig.beyond_mm == 0.0
    assert 0 < fig.moved_mm - fig.commanded_mm <= LIMITS.following_error_mu + 1e-9
    assert "hint:" in fig.detail and "rcs reset" in fig.detail


def test_state_from_an_earlier_session_does_not_steer_the_next() -> None:
    """A master's step target 5 mm off the slave's frame, then an honest 40 mm: it moves 40."""
    fig = asyncio.run(motion.poisoned_session())
    assert fig.commanded_mm == 40.0 and fig.fault == "NONE"
    assert fig.moved_mm == pytest.approx(40.0, abs=1e-6)


def test_a_correction_never_carries_the_carriage_past_a_soft_limit() -> None:
    """The step asks 6 mm from 130.4 mm (136.4, past the limit and its 0.5 mm band): trimmed."""
    fig = asyncio.run(motion.beyond_limit())
    assert fig.commanded_mm == 5.0 and fig.moved_mm > 4.9  # it did move, to the band's edge
    assert fig.beyond_mm <= LIMITS.tolerance_mu + 1e-9, fig.detail


class Overshoot(SimDrive):
    """A carriage that overshoots by 1 mm on moves that end near the soft maximum."""

    async def move_absolute(self, target_mu: float, speed_mu_s: float) -> MoveResult:
        result = await super().move_absolute(target_mu, speed_mu_s)
        if target_mu >= 134.0:
            self.sim.position_mm += 1.0
            return MoveResult(self.sim.position_mm, result.move_s)
        return result


def test_a_carriage_measured_past_a_soft_limit_latches_a_fault() -> None:
    async def run() -> tuple[list[AckStatus], AckReason, float]:
        slave = await motion.start_slave(
            IdentityCompensator(), start_mm=120.0, drive_type=Overshoot
        )
        try:
            master = motion.Master(0x77)
            await master.connect(slave.server.port)
            _, acks = await motion._stroke(master, 4)
            await master.close()
            status = slave.server.status()
            return [a.status for a in acks], status.fault_reason, slave.position_mm
        finally:
            await slave.close()

    statuses, reason, end = asyncio.run(run())
    assert statuses == [AckStatus.DONE, AckStatus.DONE, AckStatus.FAULT]
    assert reason is AckReason.BEYOND_LIMIT and end == pytest.approx(136.0)


def test_home_honours_the_clamp_and_the_soft_limits() -> None:
    fig = asyncio.run(motion.home_clamp_open())
    assert fig.moved_mm == 0.0 and "clamp is open" in fig.detail

    async def run() -> tuple[DriveCommandAck, DriveCommandAck, float]:
        slave = await motion.start_slave(
            IdentityCompensator(), start_mm=40.0, drive_type=motion.HomingDrive
        )
        try:
            refused = await motion.admin_drive(slave, DriveAction.HOME)
            forced = await motion.admin_drive(slave, DriveAction.HOME_PAST_LIMITS)
            return refused, forced, slave.position_mm
        finally:
            await slave.close()

    refused, forced, end = asyncio.run(run())
    assert not refused.ok and "outside the soft limits" in refused.detail
    assert "--past-limits" in refused.detail
    assert forced.ok and end == pytest.approx(4.6)


def test_a_non_finite_zero_is_one_line() -> None:
    value = "nan"
    out = subprocess.run(
        [sys.executable, "-m", "tools", "zero", "translation", f"--at={value}"],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert out.returncode == 2 and out.stderr.count("\n") == 1, out.stderr
    assert "not a finite number" in out.stderr and "Traceback" not in out.stderr


def test_a_resumed_session_moves_in_the_slave_frame_after_a_new_reference() -> None:
    """The reference changes during a master's outage (the carriage at 40 mm now reads 20): the
    master resumes with targets in its old frame, and each step still moves by its command."""

    async def run() -> tuple[bool, list[float], int]:
        slave = await motion.start_slave(
            motion.trim_compensator(), start_mm=40.0, drive_type=motion.HomingDrive
        )
        try:
            master = motion.Master(0x2E5)
            await master.connect(slave.server.port)
            await master.step(5.0)
            await master.close()
            await asyncio.sleep(0.05)
            await slave.executor.drive_reference(Axis.TRANSLATION, home=False, position_mu=20.0)
            again = motion.Master(0x2E5)
            again.session = master.session  # the same master reconnecting: its sequence goes on
            hello = await again.connect(slave.server.port)
            again.target_mm = master.target_mm  # the old frame: 45 mm, where it now reads 20
            moved = []
            for _ in range(4):
                before = slave.position_mm
                await again.step(5.0)
                moved.append(slave.position_mm - before)
            await again.close()
            runner = slave.executor.axes[Axis.TRANSLATION]
            return hello.resumed, moved, runner.target_mismatch_n
        finally:
            await slave.close()

    resumed, moved, mismatches = asyncio.run(run())
    assert resumed and mismatches == 4
    assert moved == pytest.approx([5.0] * 4, abs=1e-6)


@pytest.mark.parametrize("value", [0.0, -1.0, math.inf, 500.0])
def test_a_following_error_limit_that_cannot_hold_is_refused(value: float) -> None:
    with pytest.raises(ValidationError, match="following_error"):
        SlaveConfig.model_validate({"translation": {"following_error_mm": value}})
