"""The real AZD-KD client (pymodbus AsyncModbusSerialClient) against the register-level
simulated driver, over a real pty pair: full steps through StepExecutor, both axes on one bus,
each injected fault acknowledged FAULT with its named reason and latched until reset, bad input
rejected with nothing written to the bus."""

from __future__ import annotations

import asyncio
import math
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Any

import pytest
from conftest import started_executor

from firmware_shims.daemon.clock import ScaledClock
from firmware_shims.drive import DriveFault, FaultReason
from firmware_shims.drive.azd_kd import registers as R
from firmware_shims.drive.azd_kd.config import AzdKdSimConfig
from firmware_shims.drive.azd_kd.drive import AzdKdDrive
from firmware_shims.drive.azd_kd.sim import Fault, SimAzdKdServer
from firmware_shims.registry import DRIVE
from protocol.messages import AckReason, AckStatus, Axis, Step, StepAck
from slave_daemon.executor import AxisLimits, StepExecutor

pytestmark = pytest.mark.timeout(30)
TIME_SCALE = 20.0


@dataclass
class Rig:
    executor: StepExecutor
    drives: dict[Axis, AzdKdDrive]
    server: SimAzdKdServer

    @property
    def t(self) -> AzdKdDrive:
        return self.drives[Axis.TRANSLATION]

    def step(
        self, delta_mm: float, v_mm_s: float = 10.0, axis: Axis = Axis.TRANSLATION
    ) -> Awaitable[StepAck]:
        runner = self.executor.axes.get(axis) or next(iter(self.executor.axes.values()))
        target = (0.0 if math.isnan(runner.target_mu) else runner.target_mu) + delta_mm
        return self.executor.execute_step(
            Step(axis=axis, delta_mu=delta_mm, target_mu=target, master_v_mu_s=v_mm_s)
        )


def run(
    body: Callable[[Rig], Awaitable[None]], *, axes: tuple[Axis, ...] = tuple(Axis), **config: Any
) -> None:
    async def main() -> None:
        cfg = AzdKdSimConfig(**{"sigma_mm": 0.0, **config})
        clock = ScaledClock(TIME_SCALE)
        limits = {
            Axis.TRANSLATION: AxisLimits(15.0, 135.0, 10.0, 0.5, 50.0),
            Axis.ROTATION: AxisLimits(-3600.0, 3600.0, 90.0, 1.0, 360.0),
        }
        executor, drives = await started_executor(cfg, clock, {a: limits[a] for a in axes})
        try:
            server = drives[Axis.TRANSLATION].bus.line.server  # type: ignore[attr-defined]
            await body(Rig(executor, drives, server))  # type: ignore[arg-type]
        finally:
            await executor.close()

    asyncio.run(main())


# -- the happy path -------------------------------------------------------------------------------
def test_full_step_through_the_pty() -> None:
    async def body(rig: Rig) -> None:
        sim = rig.server.driver(1)
        ack = await rig.step(2.5)
        assert ack.status is AckStatus.DONE, ack.detail
        assert ack.slave_before_mu == pytest.approx(15.0)
        # the measured position comes from the feedback register, to the step (6 µm)
        assert ack.slave_after_mu == pytest.approx(17.5, abs=0.006)
        assert sim.carriage_mu == pytest.approx(17.5, abs=0.006)
        assert sim.command_steps == rig.t.cfg.to_steps(17.5)
        assert sim.moves_n == 1 and sim.move is None
        assert rig.t.stats.moves == 1 and rig.t.stats.requests >= 3
        assert rig.t.stats.timeouts == rig.t.stats.crc_errors == rig.t.stats.retries == 0
        assert rig.t.stats.extra["latency_n"] == rig.t.stats.requests
        # several steps chain from the drive's own positions
        for _ in range(3):
            ack = await rig.step(-0.5, v_mm_s=20.0)
            assert ack.status is AckStatus.DONE
        assert sim.carriage_mu == pytest.approx(16.0, abs=0.006)
        assert rig.executor.axes[Axis.TRANSLATION].position_mu == pytest.approx(16.0, abs=0.006)
        assert sim.moves_n == 4

    run(body, axes=(Axis.TRANSLATION,))


def test_plant_error_reaches_the_ack() -> None:
    """The carriage follows the plant model: with sigma 0.3 mm the measured steps differ from
    the commanded ones, by the plant's own draws."""

    async def body(rig: Rig) -> None:
        errors = []
        for _ in range(6):
            ack = await rig.step(3.0)
            assert ack.status is AckStatus.DONE
            errors.append(ack.slave_after_mu - ack.slave_before_mu - 3.0)
        assert max(abs(e) for e in errors) > 0.05
        assert all(abs(e) < 5 * 0.3 for e in errors)

    run(body, axes=(Axis.TRANSLATION,), sigma_mm=0.3, seed=7)


def test_rotation_is_a_second_device_on_the_same_bus() -> None:
    async def body(rig: Rig) -> None:
        before = dict(rig.server.requests)
        ack = await rig.step(45.0, v_mm_s=180.0, axis=Axis.ROTATION)
        assert ack.status is AckStatus.DONE, ack.detail
        assert ack.slave_after_mu == pytest.approx(45.0, abs=0.36)
        assert rig.server.driver(2).moves_n == 1 and rig.server.driver(1).moves_n == 0
        assert rig.server.requests[2] > before.get(2, 0)
        assert rig.server.requests[1] == before[1]
        assert rig.drives[Axis.ROTATION].bus is rig.t.bus
        # both axes at once: the bus lock serialises them
        a, b = await asyncio.gather(rig.step(2.0), rig.step(-30.0, 180.0, Axis.ROTATION))
        assert a.status is AckStatus.DONE and b.status is AckStatus.DONE

    run(body)


def test_lost_read_answer_is_retried_and_counted() -> None:
    async def body(rig: Rig) -> None:
        rig.server.inject(1, Fault.NO_ANSWER, skip=1)  # the write answers, the first poll not
        ack = await rig.step(1.0)
        assert ack.status is AckStatus.DONE, ack.detail
        assert rig.t.stats.retries == 1 and rig.t.stats.timeouts == 1
        rig.server.inject(1, Fault.BAD_CRC, skip=1)
        ack = await rig.step(1.0)
        assert ack.status is AckStatus.DONE
        assert rig.t.stats.retries == 2 and rig.t.stats.crc_errors == 1
        assert rig.server.driver(1).moves_n == 2

    run(body, axes=(Axis.TRANSLATION,))


# -- faults ---------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("fault", "reason", "code"),
    [
        (Fault.NO_ANSWER, AckReason.DRIVE_TIMEOUT, 0),
        (Fault.BAD_CRC, AckReason.DRIVE_CRC, 0),
        (Fault.EXCEPTION, AckReason.DRIVE_EXCEPTION, 0),
        (Fault.ALARM_MID_MOVE, AckReason.DRIVE_ALARM, 0x30),
        (Fault.STALL, AckReason.MOVE_TIMEOUT, 0),
    ],
)
def test_injected_fault_is_named_latched_and_reset(
    fault: Fault, reason: AckReason, code: int
) -> None:
    async def body(rig: Rig) -> None:
        sim = rig.server.driver(1)
        rig.server.inject(1, fault)
        ack = await rig.step(4.0)
        assert ack.status is AckStatus.FAULT
        assert ack.reason is reason, ack.detail
        assert ack.alarm_code == code
        if code:
            assert "overload" in ack.detail and "hint" in ack.detail
            # stopped half-way, and the ack says where
            assert 15.5 < ack.slave_after_mu < 18.5
            assert ack.slave_after_mu == pytest.approx(sim.carriage_mu, abs=0.006)
        latched = rig.executor.fault
        assert latched is not None and latched.reason is reason
        assert sim.moves_n <= 1  # an unanswered trigger is never resent
        # latched: the next step is refused without touching the bus
        requests = rig.server.requests[1]
        again = await rig.step(1.0)
        assert again.status is AckStatus.REJECTED and again.reason is AckReason.FAULT_LATCHED
        assert rig.server.requests[1] == requests
        # an explicit reset (ALM-RST over the bus) clears it; stepping works again
        ok, why = await rig.executor.reset()
        assert ok, why
        assert sim.alarm_code == 0 and rig.executor.fault is None
        ack = await rig.step(1.0)
        assert ack.status is AckStatus.DONE, ack.detail

    run(body, axes=(Axis.TRANSLATION,), timeout_s=0.05)


def test_unanswered_move_write_moved_once_and_is_not_resent() -> None:
    async def body(rig: Rig) -> None:
        rig.server.inject(1, Fault.NO_ANSWER)
        writes = rig.server.writes[1]
        ack = await rig.step(3.0)
        assert ack.reason is AckReason.DRIVE_TIMEOUT
        assert rig.server.driver(1).moves_n == 1  # the drive did act on it, once
        # one block write, then STOP on/off from the executor's halt: no second block write
        assert rig.server.writes[1] - writes == 3

    run(body, axes=(Axis.TRANSLATION,), timeout_s=0.05)


def test_position_mismatch() -> None:
    async def body(rig: Rig) -> None:
        ack = await rig.step(2.0)
        assert ack.status is AckStatus.FAULT and ack.reason is AckReason.POSITION_MISMATCH
        assert "tolerance" in ack.detail and ack.slave_after_mu != pytest.approx(17.0, abs=0.1)

    # a plant far worse than the configured tolerance
    run(
        body,
        axes=(Axis.TRANSLATION,),
        sigma_mm=5.0,
        seed=1,
        translation={"device_id": 1, "tolerance_mu": 0.05},
    )


def test_drive_not_ready_when_stop_is_held() -> None:
    async def body(rig: Rig) -> None:
        await rig.t.bus.write(1, R.INPUT_COMMAND, [0, 1 << 5], rig.t.stats)  # STOP held on
        ack = await rig.step(2.0)
        assert ack.reason is AckReason.DRIVE_NOT_READY, ack.detail
        assert rig.server.driver(1).moves_n == 0

    run(body, axes=(Axis.TRANSLATION,))


def test_travel_beyond_the_stroke_raises_overtravel() -> None:
    async def body(rig: Rig) -> None:
        ack = await rig.step(8.0)  # soft limits allow 23 mm; the (narrowed) stroke ends at 20
        assert ack.reason is AckReason.DRIVE_ALARM and ack.alarm_code == 0x66
        assert "hardware overtravel" in ack.detail
        assert ack.slave_after_mu == pytest.approx(20.0, abs=0.006)

    run(body, axes=(Axis.TRANSLATION,), stroke_mm=(0.0, 20.0))


def test_stop_during_a_move() -> None:
    async def body(rig: Rig) -> None:
        task = asyncio.create_task(rig.step(10.0, v_mm_s=1.0))  # 10 s of simulated motion
        await asyncio.sleep(0.1)  # 2 s simulated
        await rig.executor.halt("test")
        ack = await task
        assert ack.reason is AckReason.STOPPED
        sim = rig.server.driver(1)
        assert sim.move is None and 15.5 < sim.carriage_mu < 24.0
        assert ack.slave_after_mu == pytest.approx(sim.carriage_mu, abs=0.006)

    run(body, axes=(Axis.TRANSLATION,))


def test_missing_drive_faults_at_open() -> None:
    async def main() -> None:
        drives = DRIVE.build(AzdKdSimConfig(timeout_s=0.05), ScaledClock(TIME_SCALE))
        drive = drives[Axis.TRANSLATION]
        drive.device_id = 9  # nobody on the bus answers to 9
        with pytest.raises(DriveFault) as info:
            await drive.open()
        assert drive.bus.line.server is not None  # type: ignore[attr-defined]
        assert drive.bus._users == 0  # the failed open released the bus (and the pty)
        # pymodbus 3.16 answers an unknown id with an exception (GATEWAY_NO_RESPONSE)
        assert info.value.reason in (FaultReason.DRIVE_EXCEPTION, FaultReason.DRIVE_TIMEOUT)

    asyncio.run(main())


# -- bad input never reaches the bus --------------------------------------------------------------
@pytest.mark.parametrize(
    ("delta_mm", "v_mm_s", "reason"),
    [
        (-5.0, 10.0, AckReason.OUT_OF_LIMITS),  # 15 - 5 = 10 mm: below the 15 mm soft limit
        (9.0, 500.0, AckReason.SPEED_OUT_OF_RANGE),
        (12.0, 10.0, AckReason.STEP_TOO_LARGE),
    ],
)
def test_bad_input_writes_nothing(delta_mm: float, v_mm_s: float, reason: AckReason) -> None:
    async def body(rig: Rig) -> None:
        requests = sum(rig.server.requests.values())
        ack = await rig.step(delta_mm, v_mm_s)
        assert ack.status is AckStatus.REJECTED and ack.reason is reason
        assert sum(rig.server.requests.values()) == requests
        assert rig.server.driver(1).moves_n == 0

    run(body, axes=(Axis.TRANSLATION,))


def test_unknown_axis_writes_nothing() -> None:
    async def body(rig: Rig) -> None:
        requests = sum(rig.server.requests.values())
        ack = await rig.executor.execute_step(
            Step(axis=Axis.ROTATION, delta_mu=1.0, target_mu=1.0, master_v_mu_s=10.0)
        )
        assert ack.status is AckStatus.REJECTED and ack.reason is AckReason.UNKNOWN_AXIS
        assert sum(rig.server.requests.values()) == requests

    run(body, axes=(Axis.TRANSLATION,))
