"""Raw RTU frames against the simulated drivers on their pty, as a third-party master sends
them: broadcast (id 0) executed by every driver and answered by none, silence for an id that is
not on the bus, FC 0x17 writing and reading in one transaction, the receive-side framing
(two requests with no silence between them, or a 20 ms pause inside one, are discarded, on an
emulated line; on a bare pty, requests are taken by their length), and the transmission waiting
time before every reply."""

from __future__ import annotations

import asyncio
import os
import select
import struct
import time
import tty
from collections.abc import Awaitable, Callable

import pytest
from azd_helpers import move_block

from firmware_shims.daemon.clock import ScaledClock
from firmware_shims.drive.azd_kd import registers as R
from firmware_shims.drive.azd_kd.sim import SimAxis, SimAzdKdServer, SimLine
from firmware_shims.serial_line.rtu import crc_ok, with_crc

pytestmark = pytest.mark.timeout(30)
QUIET_S = 0.004  # more than t3.5 (1.75 ms) between the frames of a well-behaved master


def read_frame(address: int, count: int, device_id: int = 1) -> bytes:
    return with_crc(struct.pack(">BBHH", device_id, 3, address, count))


def write_frame(address: int, values: list[int], device_id: int = 1) -> bytes:
    head = struct.pack(">BBHHB", device_id, 0x10, address, len(values), 2 * len(values))
    return with_crc(head + b"".join(struct.pack(">H", v) for v in values))


class Port:
    def __init__(self, path: str) -> None:
        self.fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        tty.setraw(self.fd)

    def send(self, *chunks: bytes, pause_s: float = 0.0) -> None:
        for i, chunk in enumerate(chunks):
            if i and pause_s:
                time.sleep(pause_s)
            os.write(self.fd, chunk)

    async def answer(self, wait_s: float = 0.15) -> bytes:
        """Whatever comes back within `wait_s` (the simulated drivers answer in ~1 ms)."""
        data = b""
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline:
            r, _, _ = select.select([self.fd], [], [], 0)
            if r:
                data += os.read(self.fd, 4096)
            await asyncio.sleep(0.001)
        await asyncio.sleep(QUIET_S)
        return data


def run(
    body: Callable[[Port, SimAzdKdServer], Awaitable[None]],
    *,
    byte_timing: bool = True,
    reply_delay_s: float = 0.0,
) -> None:
    """On an emulated 115200 8E1 line by default: timing is what framing is judged on."""

    async def main() -> None:
        sim = SimLine(
            [SimAxis(1), SimAxis(2)],
            ScaledClock(1.0),
            byte_timing=byte_timing,
            reply_delay_s=reply_delay_s,
        )
        path = await sim.open()
        port = Port(path)
        try:
            assert sim.server is not None
            await body(port, sim.server)
        finally:
            os.close(port.fd)
            await sim.close()

    asyncio.run(main())


def moving(server: SimAzdKdServer, device_id: int) -> bool:
    d = server.driver(device_id)
    d.update(d.clock.now())
    return d.move is not None


def test_broadcast_is_executed_by_every_driver_and_answered_by_none() -> None:
    async def body(port: Port, server: SimAzdKdServer) -> None:
        for dev in (1, 2):
            port.send(write_frame(R.DIRECT_BLOCK, block(), dev))
            assert crc_ok(await port.answer())
        assert moving(server, 1) and moving(server, 2)
        port.send(write_frame(R.INPUT_COMMAND, [0, 1 << 5], 0))  # STOP to everyone
        assert await port.answer() == b""
        port.send(write_frame(R.INPUT_COMMAND, [0, 0], 0))
        assert await port.answer() == b""
        await asyncio.sleep(0.6)  # the deceleration at the stop rate
        assert not moving(server, 1) and not moving(server, 2)
        port.send(read_frame(R.OUTPUT_STATUS_LOWER, 1, 2))
        reply = await port.answer()
        assert crc_ok(reply) and reply[:3] == bytes([2, 3, 2])  # the line is clean after it

    run(body)


def block() -> list[int]:
    return move_block(100_000, rate=2000)


def test_an_absent_id_gets_silence_and_the_next_request_is_answered() -> None:
    async def body(port: Port, server: SimAzdKdServer) -> None:
        port.send(read_frame(R.FEEDBACK_POSITION, 2, 9))
        assert await port.answer() == b""
        port.send(read_frame(R.FEEDBACK_POSITION, 2, 1))
        assert crc_ok(await port.answer())

    run(body)


def test_fc17_writes_then_reads_in_one_transaction() -> None:
    async def body(port: Port, server: SimAzdKdServer) -> None:
        values = block()
        head = struct.pack(">BBHHHHB", 1, 0x17, R.OUTPUT_STATUS_LOWER, 1, R.DIRECT_BLOCK, 16, 32)
        port.send(with_crc(head + b"".join(struct.pack(">H", v) for v in values)))
        reply = await port.answer()
        assert crc_ok(reply) and reply[:3] == bytes([1, 0x17, 2])
        status = R.BitTable().status(int.from_bytes(reply[3:5], "big"))
        assert status["move"]  # the write ran first: the status read shows the move

    run(body)


def test_two_requests_without_silence_and_a_paused_request_are_discarded() -> None:
    async def body(port: Port, server: SimAzdKdServer) -> None:
        frame = read_frame(R.FEEDBACK_POSITION, 2)
        port.send(frame + frame)  # no silence between them: one broken frame
        assert await port.answer() == b""
        port.send(frame[:4], frame[4:], pause_s=0.02)  # 20 ms inside one request
        assert await port.answer() == b""
        n = server.requests[1]
        port.send(frame)
        assert crc_ok(await port.answer()) and server.requests[1] == n + 1
        assert sum(server_discards(server).values()) >= 3

    run(body)


def server_discards(server: SimAzdKdServer) -> dict[str, int]:
    return dict(server.receiver.discarded) if server.receiver else {}


def test_every_reply_waits_the_transmission_waiting_time() -> None:
    async def body(port: Port, server: SimAzdKdServer) -> None:
        frame = read_frame(R.FEEDBACK_POSITION, 2)
        for _ in range(3):
            t0 = time.monotonic()
            port.send(frame)
            data = b""
            while len(data) < 9 and time.monotonic() - t0 < 1.0:
                if select.select([port.fd], [], [], 0)[0]:
                    data += os.read(port.fd, 64)
                await asyncio.sleep(0)  # the drivers share this loop
            assert crc_ok(data) and time.monotonic() - t0 >= 0.010
            await asyncio.sleep(QUIET_S)

    run(body, reply_delay_s=0.010)


def test_on_a_bare_pty_requests_are_taken_by_their_length() -> None:
    async def body(port: Port, server: SimAzdKdServer) -> None:
        frame = read_frame(R.FEEDBACK_POSITION, 2)
        port.send(read_frame(R.FEEDBACK_POSITION, 2, 9) + frame)  # 9 is absent, 1 is not
        reply = await port.answer()
        assert len(reply) == 9 and crc_ok(reply) and reply[0] == 1

    run(body, byte_timing=False)
