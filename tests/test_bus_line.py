"""The emulated RS485 line stays faithful while the bus gets faster: every frame holds the line
for its full character time, a request follows a reply (and a reply its request) by at least
3.5 characters of silence, a simulated driver that answers straight onto the line still keeps
its turnaround, the client writes a request the moment its silence ends, and the wait for the
first poll is never short."""

from __future__ import annotations

import asyncio
import itertools
import os
import select
import time
import tty

import pytest

from firmware_shims.daemon.clock import ScaledClock
from firmware_shims.drive import DriveStats
from firmware_shims.drive.azd_kd import registers as R
from firmware_shims.drive.azd_kd.bus import SPIN_S, ModbusBus, PortLine
from firmware_shims.drive.azd_kd.config import AzdKdSimConfig
from firmware_shims.drive.azd_kd.drive import AzdKdDrive, sleep_until
from firmware_shims.registry import DRIVE
from firmware_shims.serial_line import char_time_s
from firmware_shims.serial_line.sim_pty import LineRecord, RelayPty
from protocol.messages import Axis

pytestmark = pytest.mark.timeout(30)
EPS_S = 1e-9  # float rounding of monotonic seconds


def test_every_frame_holds_the_line_and_both_silences_are_kept() -> None:
    char_s = char_time_s(115200, "E")
    records: list[LineRecord] = []
    counts: dict[str, int] = {}

    async def main() -> None:
        drive = DRIVE.build(AzdKdSimConfig(sigma_mm=0.0, byte_timing=True), ScaledClock(1e6))[
            Axis.TRANSLATION
        ]
        assert isinstance(drive, AzdKdDrive)
        await drive.open()
        try:
            relay = drive.bus.line.pty  # type: ignore[attr-defined]
            assert isinstance(relay, RelayPty)
            relay.records = records
            b0, r0 = relay.bytes_relayed, drive.stats.requests
            position = await drive.read_position_mu()
            for i in range(6):
                position += 1.0 if i % 2 == 0 else -1.0
                await drive.move_absolute(position, 10.0)
            counts.update(bytes=relay.bytes_relayed - b0, requests=drive.stats.requests - r0)
        finally:
            await drive.close()

    asyncio.run(main())
    assert counts["requests"] == 1 + 6 * 3
    assert len(records) == 2 * counts["requests"]  # one chunk a frame, each way
    assert sum(r.nbytes for r in records) == counts["bytes"]
    for r in records:  # to the ns: end and start are ~1e4 s, their difference rounds
        assert r.end - r.start == pytest.approx(r.nbytes * char_s, abs=1e-9)
        assert r.delivered >= r.end - EPS_S  # never handed over before its last byte is in
    for before, after in itertools.pairwise(records):
        assert after.to_device != before.to_device  # request, reply, request, ...
        # half duplex, and 3.5 characters of silence before every request and every reply
        assert after.start - before.end >= 3.5 * char_s - EPS_S


def test_a_driver_transmitting_straight_onto_the_line_keeps_its_turnaround() -> None:
    char_s, turnaround_s = 1e-4, 5e-4

    def read(fd: int, n: int) -> bytes:
        got = b""
        while len(got) < n:
            ready, _, _ = select.select([fd], [], [], 5.0)
            assert ready, "nothing arrived"
            got += os.read(fd, 64)
        return got

    async def main() -> None:
        relay = RelayPty(char_s=char_s, turnaround_s=turnaround_s, record=True)
        end_a, end_b = await relay.start()
        fd_a, fd_b = (
            os.open(end_a, os.O_RDWR | os.O_NOCTTY),
            os.open(end_b, os.O_RDWR | os.O_NOCTTY),
        )
        try:
            for fd in (fd_a, fd_b):
                tty.setraw(fd)
            os.write(fd_a, b"\x01\x03")
            assert read(fd_b, 2) == b"\x01\x03"
            relay.transmit(b"\x01\x83\x02")  # answered at once, straight onto the line
            assert read(fd_a, 3) == b"\x01\x83\x02"
            os.write(fd_a, b"\x02")
            assert read(fd_b, 1) == b"\x02"
            os.write(fd_b, b"\x02\x04")  # an answer through the device's own pty: the same
            assert read(fd_a, 2) == b"\x02\x04"
        finally:
            os.close(fd_a)
            os.close(fd_b)
            await relay.close()
        assert relay.bytes_relayed == 8
        recs = relay.records
        assert recs is not None and [r.to_device for r in recs] == [True, False, True, False]
        for request, answer in ((recs[0], recs[1]), (recs[2], recs[3])):
            assert answer.start - request.end >= turnaround_s - EPS_S
            assert answer.end - answer.start == pytest.approx(answer.nbytes * char_s)

    asyncio.run(main())


def test_a_request_is_on_the_port_before_the_loop_turns() -> None:
    """pymodbus' serial transport only registers a writer; the bus writes the request itself the
    moment the silence ends (on the loop's next turn it would be a line-time late)."""
    master, slave = os.openpty()
    tty.setraw(slave)
    os.set_blocking(master, False)

    async def main() -> None:
        bus = ModbusBus(PortLine(os.ttyname(slave)), parity="N", timeout_s=0.05, read_retries=0)
        await bus.acquire()
        try:
            for _ in range(2):  # the first request installs the direct write; the second uses it
                pending = bus.read(1, R.OUTPUT_STATUS_LOWER, 1, DriveStats())
                pending.send(None)  # runs up to the wait for the answer, no loop turn between
                # the pty hands the bytes over in a kernel worker: wait for them, loop stopped
                ready, _, _ = select.select([master], [], [], 2.0)
                assert ready, "the request was not written before the loop's next turn"
                frame = os.read(master, 64)
                pending.close()
                assert frame[:6] == bytes([1, 3, 0, R.OUTPUT_STATUS_LOWER, 0, 1])
                assert len(frame) == 8
                await asyncio.sleep(0.06)  # let the abandoned request's timeout pass
        finally:
            await bus.close()
            os.close(master)
            os.close(slave)

    asyncio.run(main())


def test_the_wait_for_the_first_poll_is_never_short_and_leaves_the_loop_free() -> None:
    async def main() -> None:
        ticks = 0

        async def ticker() -> None:
            nonlocal ticks
            while True:
                ticks += 1
                await asyncio.sleep(0)

        task = asyncio.get_running_loop().create_task(ticker())
        await asyncio.sleep(0)
        try:
            for wait_s in (0.03, 0.0015, 0.0001):  # loop timer + worker + spin, worker + spin, spin
                ticks_before = ticks
                due = time.monotonic() + wait_s
                await sleep_until(due)
                assert time.monotonic() >= due
                if wait_s > SPIN_S:
                    assert ticks > ticks_before  # the loop ran other tasks meanwhile
        finally:
            task.cancel()
        past = sleep_until(time.monotonic() - 1.0)
        with pytest.raises(StopIteration):  # a due time already past: no wait, no loop turn
            past.send(None)

    asyncio.run(main())
