"""Third-party AZ clients against the simulated AZD-KD, over its pty, unmodified:

- Oriental Motor's `om_modbus_master` AZ two-axis sample (sample3: broadcast signal init,
  five relative direct-data moves of 100 / 200 steps on ids 1 / 2, the detected position
  (204 = 00CCh) read after each, broadcast STOP), replayed frame by frame as its node puts them
  on the line (FC10 for its "write", FC03 for its "read", 32-bit values upper word first), with
  its node's 5 ms between transactions;
- `minimalmodbus` (a second client library) running the public Arduino AZ library's sequence:
  a direct-data move, the speed changed mid-move with trigger −4 (OperatingSpeedUpdate), the
  status word, the present alarm, ALM-RST;
- `sciglob`'s `RS485Tracker` (package index, 0.3.0): move both axes, read positions, home
  (it waits for HOME-END), check alarms — through its own serial connection, given (by its
  `connection=` parameter) the spec's t3.5 before each request, which it does not keep.

Differences from each client's own expectations are documented in docs/slave-hardware.md
("Third-party clients")."""

from __future__ import annotations

import asyncio
import os
import struct
import time
import tty
from collections.abc import Callable
from typing import Any, TypeVar

import pytest
from azd_helpers import move_block

from firmware_shims.daemon.clock import ScaledClock
from firmware_shims.drive.azd_kd import registers as R
from firmware_shims.drive.azd_kd.sim import SimAxis, SimAzdKdServer, SimLine
from firmware_shims.serial_line.rtu import crc_ok, silences_s, with_crc

pytestmark = pytest.mark.timeout(60)
T = TypeVar("T")


def serve(client: Callable[[str, SimAzdKdServer], T], *, time_scale: float = 1.0) -> T:
    """Run the blocking third-party `client(port, server)` in a thread beside the drivers."""

    async def main() -> T:
        sim = SimLine([SimAxis(1), SimAxis(2)], ScaledClock(time_scale), baudrate=19200)
        path = await sim.open()
        try:
            assert sim.server is not None
            return await asyncio.to_thread(client, path, sim.server)
        finally:
            await sim.close()

    return asyncio.run(main())


# -- Oriental Motor's om_modbus_master AZ sample 3, frame by frame -------------------------------
def om_write(slave: int, address: int, values32: list[int]) -> bytes:
    """What the om node sends for func_code 1 (write): FC10, write_num 32-bit values."""
    words = [w for v in values32 for w in R.to_registers(v)]
    head = struct.pack(">BBHHB", slave, 0x10, address, len(words), 2 * len(words))
    return with_crc(head + b"".join(struct.pack(">H", w) for w in words))


def om_read(slave: int, address: int, num32: int) -> bytes:
    """... for func_code 0 (read): FC03 of read_num 32-bit values."""
    return with_crc(struct.pack(">BBHH", slave, 0x03, address, 2 * num32))


def om_sample3(port: str, server: SimAzdKdServer) -> dict[str, Any]:
    fd = os.open(port, os.O_RDWR | os.O_NOCTTY)
    tty.setraw(fd)
    replies: list[bytes] = []

    def transact(frame: bytes, answer_len: int) -> None:
        os.write(fd, frame)
        data = b""
        deadline = time.monotonic() + (0.03 if frame[0] == 0 else 1.0)
        while len(data) < answer_len and time.monotonic() < deadline:
            os.set_blocking(fd, False)
            try:
                data += os.read(fd, 256)
            except BlockingIOError:
                time.sleep(0.0005)
        replies.append(data)
        time.sleep(0.005)  # the node's wait around each transaction

    positions: list[tuple[int, int]] = []
    try:
        transact(om_write(0, 124, [0]), 0)  # init: every signal off, broadcast
        for _ in range(5):
            for slave, steps in ((1, 100), (2, 200)):
                transact(om_write(slave, 88, [0, 2, steps, 2000, 2000, 2000, 1000, 1]), 8)
            time.sleep(0.5 / 10)  # the sample's 0.5 s, at the drivers' time scale 10
            pair = []
            for slave in (1, 2):
                transact(om_read(slave, 204, 1), 9)
                pair.append(R.from_registers(list(struct.unpack(">HH", replies[-1][3:7]))))
            positions.append((pair[0], pair[1]))
        moving_before_stop = server.driver(1).moves_n
        transact(om_write(0, 124, [32]), 0)  # stop: STOP on, then off, broadcast
        transact(om_write(0, 124, [0]), 0)
    finally:
        os.close(fd)
    return {"positions": positions, "replies": replies, "moves": moving_before_stop}


def test_oriental_sample3_frames_match() -> None:
    out = serve(om_sample3, time_scale=10.0)
    assert out["positions"] == [(100 * i, 200 * i) for i in range(1, 6)]
    replies: list[bytes] = out["replies"]
    assert replies[0] == b"" and replies[-1] == b"" and replies[-2] == b""  # broadcasts
    for r in replies[1:-2]:
        assert crc_ok(r)
    writes = [r for r in replies if r[1:2] == b"\x10"]
    assert len(writes) == 10 and all(r[2:6] == bytes([0, 88, 0, 16]) for r in writes)
    assert out["moves"] == 5


# -- minimalmodbus running the Arduino AZ library's sequence -----------------------------------
def arduino_sequence(port: str, server: SimAzdKdServer) -> dict[str, Any]:
    import minimalmodbus

    inst = minimalmodbus.Instrument(port, 1)
    inst.serial.baudrate = 19200  # its 3.5-character silence equals the spec's below 19200
    inst.serial.timeout = 0.3
    inst.clear_buffers_before_each_transaction = True
    out: dict[str, Any] = {}
    try:
        block = move_block(4000)
        inst.write_registers(R.DIRECT_BLOCK, block)
        out["moving"] = bool(inst.read_register(R.OUTPUT_STATUS_LOWER) >> 13 & 1)
        inst.write_long(R.DIRECT_SPEED, 4000, signed=True)  # the speed field, then trigger -4
        inst.write_long(R.DIRECT_TRIGGER, -4, signed=True)
        out["trigger_after"] = inst.read_long(R.DIRECT_TRIGGER, signed=True)
        running = server.driver(1).running_block or []
        out["running_speed_hz"] = R.from_registers(running, 6) if running else None
        out["moves"] = server.driver(1).moves_n
        while inst.read_register(R.OUTPUT_STATUS_LOWER) >> 13 & 1:
            time.sleep(0.01)
        out["feedback"] = inst.read_long(R.FEEDBACK_POSITION, signed=True)
        out["command"] = inst.read_long(R.COMMAND_POSITION, signed=True)
        out["alarm"] = inst.read_long(R.ALARM_CODE)
        inst.write_long(R.INPUT_COMMAND, 1 << 7)  # ALM-RST on, off (no alarm: no effect)
        inst.write_long(R.INPUT_COMMAND, 0)
        out["ready"] = bool(inst.read_register(R.OUTPUT_STATUS_LOWER) >> 5 & 1)
    finally:
        inst.serial.close()
    return out


def test_minimalmodbus_runs_the_arduino_library_sequence() -> None:
    out = serve(arduino_sequence)
    assert out["moving"] and out["trigger_after"] == 0
    assert out["feedback"] == out["command"] == 4000 and out["alarm"] == 0 and out["ready"]
    # the running move took the new speed and kept its target (the block was not re-run)
    assert out["running_speed_hz"] == 4000 and out["moves"] == 2


# -- sciglob's RS485Tracker ---------------------------------------------------------------------
def sciglob_session(port: str, server: SimAzdKdServer) -> dict[str, Any]:
    from sciglob.core.connection import SerialConnection
    from sciglob.core.protocols import SerialConfig
    from sciglob.devices.rs485_tracker import RS485Tracker

    t35_s = silences_s(19200, "E")[1]

    class SilentConnection(SerialConnection):  # type: ignore[misc]
        """sciglob's own connection, keeping t3.5 after each reply before the next request:
        the tracker writes its next request as soon as it has read a reply, and a strict
        receiver discards it whenever the reply came in just before its 8 ms receive poll."""

        last_rx = 0.0

        def read_exact(self, size: int, timeout: float = 1.0) -> bytes:
            data: bytes = super().read_exact(size, timeout)
            self.last_rx = time.monotonic()
            return data

        def write_frame(self, frame: bytes, drain_first: bool = True) -> None:
            time.sleep(max(0.0, self.last_rx + t35_s - time.monotonic()))
            super().write_frame(frame, drain_first)

    # parity N: a pty refuses even parity (the tracker's own default is 8E1)
    config = SerialConfig(port=port, baudrate=19200, parity="N", stopbits=1, timeout=0)
    connection = SilentConnection(port=port, config=config)
    tracker = RS485Tracker(
        port=port, baudrate=19200, timeout=0.5, serial_config=config, connection=connection
    )
    tracker._motion_start_grace = 0.2
    out: dict[str, Any] = {}
    tracker.connect()
    try:
        out["move"] = tracker.move_to_steps(
            zenith_steps=1000, azimuth_steps=-500, speed=4000, accel=20000, decel=20000, timeout=5
        )
        out["position"] = tracker.get_position_steps()
        out["home"] = tracker.home(timeout=5)
        out["home_position"] = tracker.get_position_steps()
        out["alarms"] = tracker.check_alarms()
    finally:
        tracker.disconnect()
    return out


def test_sciglob_tracker_moves_homes_on_home_end_and_reads_alarms() -> None:
    out = serve(sciglob_session)
    assert out["move"].ok, out["move"].message
    assert out["position"] == (1000, -500)  # its negated wire convention, both ways
    assert out["home"].ok and out["home"].zenith_home_end and out["home"].azimuth_home_end
    assert out["home_position"] == (0, 0) and out["alarms"] == []
