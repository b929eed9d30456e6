"""The per-step Modbus exchange is the least the AZD-KD register map allows — one trigger write,
one one-register status poll, one feedback read (81 characters) — through the real pymodbus
client, a pty and the register-level simulated driver; the silence between frames is kept on
the line; the simulator answers only the function codes the driver documents."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable
from typing import Any

import pytest
from pymodbus.pdu import ModbusPDU

from firmware_shims.daemon.clock import ScaledClock
from firmware_shims.drive.azd_kd import registers as R
from firmware_shims.drive.azd_kd.config import AzdKdSimConfig
from firmware_shims.drive.azd_kd.drive import AzdKdDrive, step_frames
from firmware_shims.drive.azd_kd.units import Trapezoid
from firmware_shims.registry import DRIVE
from firmware_shims.serial_line import char_time_s
from protocol.messages import Axis

pytestmark = pytest.mark.timeout(30)


def run(
    body: Callable[[AzdKdDrive], Awaitable[None]], *, time_scale: float = 1e6, **config: Any
) -> None:
    async def main() -> None:
        drive = DRIVE.build(AzdKdSimConfig(sigma_mm=0.0, **config), ScaledClock(time_scale))[
            Axis.TRANSLATION
        ]
        assert isinstance(drive, AzdKdDrive)
        await drive.open()
        try:
            await body(drive)
        finally:
            await drive.close()

    asyncio.run(main())


def test_frame_sizes_and_wire_time() -> None:
    assert R.read_frame_bytes(2) == (8, 9)
    assert R.read_frame_bytes(1) == (8, 7)
    assert R.write_frame_bytes(16) == (41, 8)
    frames = step_frames(R.BitTable())
    assert sum(a + b for a, b in frames) == 81
    char_s = char_time_s(115200, "E")
    assert R.wire_time_s(frames, char_s, silences=False) == pytest.approx(81 * char_s)
    assert R.wire_time_s(frames, char_s) == pytest.approx((81 + 6 * 3.5) * char_s)
    # a status bit moved to the upper word: the status read needs both registers again
    assert step_frames(R.BitTable(in_pos=20))[1] == R.read_frame_bytes(2)


def test_a_step_is_three_transactions_and_81_characters() -> None:
    async def body(drive: AzdKdDrive) -> None:
        pty = drive.bus.line.pty  # type: ignore[attr-defined]
        server = drive.bus.line.server  # type: ignore[attr-defined]
        position = await drive.read_position_mu()
        for i in range(10):
            r0, b0 = drive.stats.requests, pty.bytes_relayed
            position += 2.0 if i % 2 == 0 else -2.0
            result = await drive.move_absolute(position, 10.0)
            assert result.position_mu == pytest.approx(position, abs=0.006)
            # simulated time runs 1e6 times faster: the move is over by the first poll
            assert drive.stats.requests - r0 == 3
            assert pty.bytes_relayed - b0 == 81
        assert server.driver(1).moves_n == 10

    run(body)


def test_status_is_read_as_one_register_unless_a_bit_lives_in_the_upper_word() -> None:
    seen: list[tuple[int, int]] = []

    async def body(drive: AzdKdDrive) -> None:
        client = drive.bus._client
        assert client is not None
        original = client.read_holding_registers

        async def spy(address: int, *, count: int = 1, device_id: int = 1) -> ModbusPDU:
            seen.append((address, count))
            return await original(address, count=count, device_id=device_id)

        client.read_holding_registers = spy  # type: ignore[method-assign]
        await drive.move_absolute(await drive.read_position_mu() + 1.0, 10.0)

    run(body)
    assert (R.OUTPUT_STATUS_LOWER, 1) in seen
    assert (R.OUTPUT_STATUS, 2) not in seen
    seen.clear()
    run(body, bits=R.BitTable(move=17))  # MOVE assigned to bit 17: the upper word is needed
    assert (R.OUTPUT_STATUS, 2) in seen


def test_silence_is_kept_on_the_line_between_frames() -> None:
    """Each request leaves at least 3.5 characters after the previous reply's last byte."""
    gaps: list[float] = []

    async def body(drive: AzdKdDrive) -> None:
        bus = drive.bus
        original = bus._trace
        last_rx = [0.0]

        def trace(sending: bool, data: bytes) -> bytes:
            before = time.monotonic()  # a reply's bytes are in by now
            out = original(sending, data)
            if sending and last_rx[0]:
                gaps.append(time.monotonic() - last_rx[0])  # the request is about to go out
            elif not sending and data:
                last_rx[0] = before
            return out

        bus._trace = trace  # type: ignore[method-assign]
        bus._client.ctx.trace_packet = trace  # type: ignore[union-attr]
        position = await drive.read_position_mu()
        for i in range(5):
            position += 1.0 if i % 2 == 0 else -1.0
            await drive.move_absolute(position, 10.0)

    run(body, byte_timing=True)
    assert len(gaps) >= 14
    assert min(gaps) >= 3.5 * char_time_s(115200, "E") * 0.999


def test_the_simulator_refuses_function_codes_the_driver_does_not_document() -> None:
    async def body(drive: AzdKdDrive) -> None:
        client = drive.bus._client
        assert client is not None
        rr = await client.read_input_registers(R.OUTPUT_STATUS, count=2, device_id=1)  # FC04
        assert rr.isError() and rr.exception_code == 1  # illegal function
        ok = await client.read_holding_registers(R.OUTPUT_STATUS_LOWER, count=1, device_id=1)
        assert not ok.isError()
        assert R.BitTable().status(ok.registers[0])["ready"]

    run(body)


def test_a_reply_of_the_wrong_shape_is_never_taken_for_data() -> None:
    """RTU has no transaction ids: a late one-register status answer arriving while the bus
    waits for a two-register position read must be refused (and the read retried)."""

    async def body(drive: AzdKdDrive) -> None:
        client = drive.bus._client
        assert client is not None
        original = client.read_holding_registers
        calls = {"n": 0}

        async def stale_first(address: int, *, count: int = 1, device_id: int = 1) -> ModbusPDU:
            calls["n"] += 1
            if calls["n"] == 1:  # the answer to an earlier one-register status poll
                return await original(R.OUTPUT_STATUS_LOWER, count=1, device_id=device_id)
            return await original(address, count=count, device_id=device_id)

        client.read_holding_registers = stale_first  # type: ignore[method-assign]
        crc0, retries0 = drive.stats.crc_errors, drive.stats.retries
        position = await drive.read_position_mu()
        assert position == pytest.approx(15.0, abs=0.006)  # the real position, read again
        assert drive.stats.crc_errors == crc0 + 1 and drive.stats.retries == retries0 + 1

    run(body)


def test_the_first_poll_waits_for_the_predicted_completion() -> None:
    """In real time on the emulated line, the status poll is not sent before the move can be
    over: trigger sent + its line time + the trapezoid, less the poll's own line time."""
    sends: list[tuple[float, int]] = []

    async def body(drive: AzdKdDrive) -> None:
        bus = drive.bus
        original = bus._trace

        def trace(sending: bool, data: bytes) -> bytes:
            out = original(sending, data)
            if sending:
                sends.append((time.monotonic(), len(data)))
            return out

        bus._client.ctx.trace_packet = trace  # type: ignore[union-attr]
        cfg = drive.cfg
        start = await drive.read_position_mu()
        sends.clear()
        await drive.move_absolute(start + 1.0, 20.0)
        u_steps = cfg.to_steps(start + 1.0) - cfg.to_steps(start)
        expected_s = Trapezoid(
            u_steps,
            cfg.speed_hz(20.0),
            cfg.rate_hz_s(cfg.accel_mu_s2),
            cfg.rate_hz_s(cfg.decel_mu_s2),
        ).duration
        (t_write, n_write), (t_poll, n_poll) = sends[0], sends[1]
        assert (n_write, n_poll) == (41, 8)
        assert t_poll - t_write >= expected_s + bus.wire_s(41 - 8) - 1e-4
        assert expected_s > 0.1  # the bound means something: a real wait, not the bus time

    run(body, time_scale=1.0, byte_timing=True)
