"""The AZD-KD client follows the spec and the device: the spec's t3.5 (1.75 ms above 19200
baud) unless configured down; `home` succeeds only on HOME-END without an alarm and names a
failed homing; an emergency stop reaches both drives in one broadcast frame and by id; a missing
drive is silence, reported in one line that names its id and the port."""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable
from typing import Any

import pytest
from azd_helpers import move_block

from firmware_shims.daemon.clock import ScaledClock
from firmware_shims.drive import DriveFault, FaultReason
from firmware_shims.drive.azd_kd import registers as R
from firmware_shims.drive.azd_kd.config import AzdKdSimConfig
from firmware_shims.drive.azd_kd.drive import AzdKdAxisConfig, AzdKdDrive
from firmware_shims.drive.azd_kd.sim import Fault, SimAzdKdServer
from firmware_shims.registry import DRIVE
from protocol.messages import Axis

pytestmark = pytest.mark.timeout(30)


def run(
    body: Callable[[AzdKdDrive, AzdKdDrive, SimAzdKdServer], Awaitable[None]], **config: Any
) -> None:
    async def main() -> None:
        drives = DRIVE.build(AzdKdSimConfig(sigma_mm=0.0, **config), ScaledClock(50.0))
        t, r = drives[Axis.TRANSLATION], drives[Axis.ROTATION]
        assert isinstance(t, AzdKdDrive) and isinstance(r, AzdKdDrive)
        await t.open()
        await r.open()
        try:
            await body(t, r, t.bus.line.server)  # type: ignore[attr-defined]
        finally:
            await r.close()
            await t.close()

    asyncio.run(main())


def test_the_silence_is_the_specs_unless_configured_down() -> None:
    async def body(t: AzdKdDrive, r: AzdKdDrive, server: SimAzdKdServer) -> None:
        assert t.bus.frame_gap_s == pytest.approx(1.75e-3)

    run(body)

    async def measured(t: AzdKdDrive, r: AzdKdDrive, server: SimAzdKdServer) -> None:
        assert t.bus.frame_gap_s == pytest.approx(0.5e-3)

    run(measured, frame_gap_s=0.5e-3)


def test_home_needs_home_end_and_names_a_failed_homing() -> None:
    async def body(t: AzdKdDrive, r: AzdKdDrive, server: SimAzdKdServer) -> None:
        await t.move_absolute(20.0, 20.0)
        assert await t.home() == pytest.approx(0.0, abs=t.cfg.mu_per_step)
        assert (await t.read_state())["home_end"]
        await t.move_absolute(20.0, 20.0)
        server.inject(1, Fault.ALARM_MID_MOVE)  # the ZHOME stops half-way on an overload
        with pytest.raises(DriveFault) as exc:
            await t.home()
        assert exc.value.reason is FaultReason.DRIVE_ALARM and exc.value.alarm_code == 0x30
        assert "return to home failed on drive 1: alarm 0x30 (overload)" in str(exc.value)

    run(body)


def test_home_without_home_end_on_the_configured_bit_fails() -> None:
    async def body(t: AzdKdDrive, r: AzdKdDrive, server: SimAzdKdServer) -> None:
        await t.move_absolute(20.0, 20.0)
        t.bits = R.BitTable(home_end=9)  # the client looks where the driver never sets it
        with pytest.raises(DriveFault) as exc:
            await t.home()
        assert "the motion ended without HOME-END" in str(exc.value)
        assert "output bit 9" in (exc.value.hint or "")

    run(body)


def test_an_emergency_stop_reaches_both_drives_in_one_broadcast_frame() -> None:
    async def body(t: AzdKdDrive, r: AzdKdDrive, server: SimAzdKdServer) -> None:
        for d in server.drivers.values():  # both moving (started behind the client's back)
            d._start_move(
                move_block(50_000, speed_hz=2000, rate=4000, op_type=R.OP_INCREMENTAL_COMMAND)
            )
        before = dict(server.requests)
        await t.stop()  # translation's own STOP: the broadcast stops rotation too
        assert server.requests[0] - before.get(0, 0) == 2  # STOP on, STOP off
        assert server.requests[2] == before.get(2, 0)  # nothing addressed to rotation
        await asyncio.sleep(0.5 / 50.0 + 0.05)  # the stop rate's deceleration, then some
        for d in server.drivers.values():
            d.update(d.clock.now())
            assert d.move is None and not d.alarm_code
        await t.stop()  # a halt: both axes stopped in turn share one broadcast
        await r.stop()
        assert server.requests[0] - before.get(0, 0) == 4
        await t.move_absolute(await t.read_position_mu() + 1.0, 10.0)  # no STOP left held

    run(body)


def test_a_missing_drive_is_silence_named_by_id_and_port() -> None:
    async def body(t: AzdKdDrive, r: AzdKdDrive, server: SimAzdKdServer) -> None:
        ghost = AzdKdDrive(
            Axis.ROTATION, t.bus, AzdKdAxisConfig(device_id=7), clock=t.clock, bits=t.bits
        )
        with pytest.raises(DriveFault) as exc:
            await ghost.open()
        assert exc.value.reason is FaultReason.DRIVE_TIMEOUT
        message = str(exc.value)
        assert f"no drive answers as id 7 on {t.bus.port}" in message and "\n" not in message
        assert server.requests[7] == 0  # never reached a driver: silence, not an exception
        assert t.stats.exceptions == 0

    run(body, timeout_s=0.03, read_retries=0)


def test_the_wire_limit_counts_the_specs_silences_and_the_reply_delay() -> None:
    from firmware_shims.drive.azd_kd.drive import step_frames
    from firmware_shims.serial_line import char_time_s

    char_s = char_time_s(115200, "E")
    frames = step_frames(R.BitTable())
    bare = R.wire_time_s(frames, char_s, silences=False)
    assert bare == pytest.approx(81 * char_s)
    spec = R.wire_time_s(frames, char_s, silence_s=1.75e-3, reply_delay_s=3e-3)
    assert spec == pytest.approx(bare + 3 * (2 * 1.75e-3 + 3e-3))
    rw = R.read_write_frame_bytes(1, 16)
    assert rw == (45, 7)  # one FC17 against FC16 (41 + 8) and FC03 (8 + 7)
