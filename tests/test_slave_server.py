"""The slave daemon over real TCP sockets: one master at a time, bad frames, the deadman, the
replay across a reconnect, status, stop and reset."""

from __future__ import annotations

import asyncio
import contextlib
import math
import tempfile
from collections.abc import AsyncIterator, Awaitable
from pathlib import Path

import pytest

from firmware_shims.clamp.sim import SimClamp
from firmware_shims.daemon.clock import ScaledClock
from firmware_shims.drive import DriveFault, FaultReason
from firmware_shims.drive.sim import SimDrive
from firmware_shims.world.plant import baseline_plant
from protocol import FrameDecoder, MasterSession, Reason
from protocol import messages as m
from slave_daemon.compensation import IdentityCompensator
from slave_daemon.executor import AxisLimits, AxisRunner, StepExecutor
from slave_daemon.server import SlaveServer
from tools.client import monitor_call

LIMITS = AxisLimits(15.0, 135.0, 10.0, 0.5, 50.0)


class CountingDrive(SimDrive):
    """A SimDrive that counts moves and stops, and can be told to fail."""

    def __init__(self, *a, **kw) -> None:
        super().__init__(*a, **kw)
        self.moves = 0
        self.stops = 0
        self.fail_next: DriveFault | None = None

    async def move_absolute(self, target_mu: float, speed_mu_s: float):
        self.moves += 1
        if self.fail_next is not None:
            fault, self.fail_next = self.fail_next, None
            raise fault
        return await super().move_absolute(target_mu, speed_mu_s)

    async def stop(self) -> None:
        self.stops += 1
        await super().stop()


async def make_server(link_timeout_s: float = 0.5, time_scale: float = 50.0):
    clock = ScaledClock(time_scale)
    drive = CountingDrive(m.Axis.TRANSLATION, baseline_plant(0.0), clock=clock, start_mu=15.0)
    rot = CountingDrive(m.Axis.ROTATION, baseline_plant(0.0), clock=clock)
    executor = StepExecutor(
        {
            m.Axis.TRANSLATION: AxisRunner(drive, LIMITS, IdentityCompensator()),
            m.Axis.ROTATION: AxisRunner(
                rot, AxisLimits(-360, 360, 90, 1, 360), IdentityCompensator()
            ),
        },
        SimClamp(clock),
    )
    await executor.start()
    admin = Path(tempfile.mkdtemp(prefix="rcs-test-")) / "slave.sock"
    server = SlaveServer(executor, port=0, link_timeout_s=link_timeout_s, admin_socket=str(admin))
    await server.start()
    return server, drive


async def admin_reset(server: SlaveServer) -> m.ResetAck:
    """`rcs reset`'s exchange on the local admin socket (the admin role's credential)."""
    _, ack = await monitor_call("", 0, m.Reset(), m.ResetAck, unix_path=str(server.admin_socket))
    assert isinstance(ack, m.ResetAck)
    return ack


@contextlib.asynccontextmanager
async def serving(
    started: Awaitable[tuple[SlaveServer, ...]], client: RawClient | None = None
) -> AsyncIterator[tuple]:
    """The server `started` gives (with whatever it gives beside it, `make_server`'s drive) for
    the test's body, closed however the body ends; with `client`, that client connected to it
    first, and its connection closed too. Yields what `started` gave, then the client."""
    got = await started
    server = got[0]
    try:
        if client is None:
            yield got
            return
        await client.connect(server.port)
        try:
            yield (*got, client)
        finally:
            client.close()
    finally:
        await server.close()


class RawClient:
    """A master (or monitor) built from the sans-IO session and a real socket."""

    def __init__(self, session_id: int = 0x1234) -> None:
        self.session = MasterSession(session_id)

    async def connect(self, port: int, role: m.Role | None = None) -> m.HelloAck | m.Error:
        self.reader, self.writer = await asyncio.open_connection("127.0.0.1", port)
        if role is not None:  # a monitor or an admin: the session speaks for that role
            self.session = MasterSession(self.session.session_id, role=role)
        self.writer.write(self.session.connect())
        self.hello = (await self.frames())[0].message
        return self.hello

    async def frames(self, timeout: float = 5.0):
        while True:
            data = await asyncio.wait_for(self.reader.read(65536), timeout)
            if not data:
                raise ConnectionError("closed")
            frames = self.session.receive_data(data)
            if frames:
                return frames

    async def step(self, delta: float, target: float, v: float = 10.0) -> m.StepAck:
        s = m.Step(axis=m.Axis.TRANSLATION, delta_mu=delta, target_mu=target, master_v_mu_s=v)
        self.writer.write(self.session.send_action(s))
        while True:
            for f in await self.frames():
                if isinstance(f.message, m.StepAck):
                    return f.message

    async def request(self, msg, kind):
        self.writer.write(self.session.send(msg))
        while True:
            for f in await self.frames():
                if isinstance(f.message, kind):
                    return f.message

    def close(self) -> None:
        self.writer.close()


async def test_step_executes_and_acks_with_the_measured_position() -> None:
    async with serving(make_server(), RawClient()) as (_server, drive, c):
        hello = c.hello
        assert isinstance(hello, m.HelloAck) and hello.translation_mm == 15.0
        ack = await c.step(5.0, 20.0)
        assert ack.status is m.AckStatus.DONE
        assert ack.slave_before_mu == 15.0 and ack.slave_after_mu == pytest.approx(20.0)
        assert ack.sent_delta_mu == 5.0 and drive.moves == 1


async def test_second_master_is_refused_and_the_first_is_untouched() -> None:
    async with serving(make_server(), RawClient(1)) as (server, _drive, first):
        second = RawClient(2)
        reply = await second.connect(server.port)
        assert isinstance(reply, m.Error) and reply.reason is Reason.BUSY
        with pytest.raises(ConnectionError):
            await second.frames(timeout=2.0)
        ack = await first.step(2.0, 17.0)
        assert ack.status is m.AckStatus.DONE
        assert server.stats.refused_busy == 1


async def test_monitor_reads_status_while_a_master_is_connected() -> None:
    server, _ = await make_server()
    master = RawClient(1)
    await master.connect(server.port)
    await master.step(1.0, 16.0)
    mon = RawClient(99)
    assert isinstance(await mon.connect(server.port, m.Role.MONITOR), m.HelloAck)
    status = await mon.request(m.StatusRequest(), m.Status)
    assert status.master_connected and status.steps_done == 1
    assert status.translation_mm == pytest.approx(16.0)
    master.close()
    mon.close()
    await server.close()


@pytest.mark.parametrize(
    "garbage", [b"GET / HTTP/1.1\r\n\r\n", b"\xca\x7e\x01" + bytes(40)], ids=["http", "bad-crc"]
)
async def test_malformed_frame_gets_error_and_close_and_server_goes_on(garbage: bytes) -> None:
    server, drive = await make_server()
    r, w = await asyncio.open_connection("127.0.0.1", server.port)
    w.write(garbage)
    data = await asyncio.wait_for(r.read(65536), 5)
    dec = FrameDecoder()
    dec.feed(data)
    (frame,) = dec.frames()
    assert isinstance(frame.message, m.Error)
    assert await asyncio.wait_for(r.read(65536), 5) == b""  # closed
    assert drive.moves == 0 and server.stats.frames_rejected == 1
    c = RawClient()
    await c.connect(server.port)  # still serving
    assert (await c.step(1.0, 16.0)).status is m.AckStatus.DONE
    c.close()
    await server.close()


async def test_step_out_of_range_is_rejected_and_nothing_moves() -> None:
    async with serving(make_server(), RawClient()) as (_server, drive, c):
        ack = await c.step(-5.0, 10.0)  # below the 15 mm soft limit
        assert ack.status is m.AckStatus.REJECTED and ack.reason is m.AckReason.OUT_OF_LIMITS
        ack = await c.step(1.0, 16.0, v=400.0)  # absurd speed
        assert ack.reason is m.AckReason.SPEED_OUT_OF_RANGE
        assert drive.moves == 0


async def test_deadman_halts_the_drive_when_the_master_falls_silent() -> None:
    async with serving(make_server(link_timeout_s=0.2), RawClient()) as (server, drive, c):
        stops_before = drive.stops
        for _ in range(5):  # heartbeats keep it alive
            await c.request(m.Heartbeat(sent_ns=1), m.HeartbeatAck)
            await asyncio.sleep(0.05)
        assert drive.stops == stops_before
        await asyncio.sleep(0.4)  # silence
        assert drive.stops > stops_before and server.stats.deadman_trips == 1


async def test_deadman_stops_a_move_in_progress_and_latches_a_fault() -> None:
    started = make_server(link_timeout_s=0.15, time_scale=1.0)
    async with serving(started, RawClient()) as (server, _drive, c):
        s = m.Step(axis=m.Axis.TRANSLATION, delta_mu=10.0, target_mu=25.0, master_v_mu_s=2.0)
        c.writer.write(c.session.send_action(s))  # a 5 s move, then silence
        # the deadman halts the move, then closes and forgets the silent master ...
        with pytest.raises(ConnectionError):
            while True:
                await c.frames(timeout=10.0)
        assert server.master is None and server.stats.silent_masters_closed == 1
        # ... so the same master, coming back, is admitted at once and its resend is answered from
        # the ledger: the fault, never a second move
        moves = _drive.moves
        c.session.connection_lost()
        hello = await c.connect(server.port)
        assert isinstance(hello, m.HelloAck) and hello.resumed and hello.fault
        c.writer.write(c.session.resend_outstanding())
        (frame,) = await c.frames()
        ack = frame.message
        assert frame.replay and isinstance(ack, m.StepAck)
        assert ack.status is m.AckStatus.FAULT and ack.reason is m.AckReason.STOPPED
        assert 15.0 < ack.slave_after_mu < 25.0  # stopped part-way
        assert _drive.moves == moves
        rs = await admin_reset(server)  # clearing a latched fault needs the admin role
        assert rs.ok


async def test_replay_after_reconnect_never_moves_twice() -> None:
    async with serving(make_server(), RawClient(7)) as (server, drive, c):
        await c.step(1.0, 16.0)
        s = m.Step(axis=m.Axis.TRANSLATION, delta_mu=2.0, target_mu=18.0, master_v_mu_s=10.0)
        c.writer.write(c.session.send_action(s))
        await asyncio.sleep(0.3)  # executed; pretend the ack is lost with the connection
        c.writer.close()
        c.session.connection_lost()
        hello = await c.connect(server.port)
        assert isinstance(hello, m.HelloAck) and hello.resumed and hello.last_executed_seq == 2
        c.writer.write(c.session.resend_outstanding())
        (frame,) = await c.frames()
        assert frame.replay and isinstance(frame.message, m.StepAck)
        assert frame.message.slave_after_mu == pytest.approx(18.0)
        assert drive.moves == 2 and server.stats.steps_replayed == 1


async def test_drive_fault_is_latched_until_reset() -> None:
    async with serving(make_server(), RawClient()) as (server, drive, c):
        drive.fail_next = DriveFault(
            FaultReason.DRIVE_TIMEOUT, "no answer from device 1", hint="check RS485 wiring"
        )
        ack = await c.step(1.0, 16.0)
        assert ack.status is m.AckStatus.FAULT and ack.reason is m.AckReason.DRIVE_TIMEOUT
        assert "RS485" in ack.detail
        ack = await c.step(1.0, 16.0)
        assert ack.status is m.AckStatus.REJECTED and ack.reason is m.AckReason.FAULT_LATCHED
        status = await c.request(m.StatusRequest(), m.Status)
        assert status.state == "fault" and status.fault_reason is m.AckReason.DRIVE_TIMEOUT
        assert (await admin_reset(server)).ok  # the admin role, on the local admin socket
        ack = await c.step(1.0, 16.0)
        assert ack.status is m.AckStatus.DONE


async def test_stop_halts_the_drives() -> None:
    async with serving(make_server(), RawClient()) as (server, drive, c):
        before = drive.stops
        c.writer.write(c.session.send(m.Stop(reason="operator")))
        await c.request(m.Heartbeat(sent_ns=1), m.HeartbeatAck)
        assert drive.stops == before + 1
        assert not math.isnan(server.executor.axes[m.Axis.TRANSLATION].position_mu)
