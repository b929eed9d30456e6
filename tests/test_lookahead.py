"""One step of look-ahead (link window 2): negotiated in the handshake, never more than the slave
allows; the queued step starts when the one before it completes, compensated from the position
measured then, its interlocks checked then; it is dropped unstarted when the master goes silent,
disconnects or halts; and it is still executed exactly once across reconnects. Sans-IO where the
rule is the protocol's, over real sockets where it is the daemon's."""

from __future__ import annotations

import asyncio

import pytest
import strategies
from test_slave_server import CountingDrive, RawClient, make_server, serving

from firmware_shims.clamp.sim import SimClamp
from firmware_shims.drive import DriveFault, FaultReason
from protocol import MasterSession, Reason
from protocol import messages as m
from protocol.codec import Layout
from protocol.errors import LocalProtocolError, RemoteProtocolError
from protocol.frame import encode_frame
from protocol.session import QueueAction, ReplayAck, SlaveSession, StepLedger
from protocol.state import State
from slave_daemon.compensation import IdentityCompensator, StepContext
from slave_daemon.server import SlaveServer


def step(seq: int, delta: float = 1.0) -> m.Step:
    return m.Step(axis=m.Axis.TRANSLATION, delta_mu=delta, target_mu=15.0 + seq * delta)


def hello_ack(window: int = 1) -> m.HelloAck:
    return strategies.hello_ack(window=window)


def done_ack(seq: int) -> m.StepAck:
    return strategies.ack_for(step(seq))


def pair(asked: int, granted: int, ledger: StepLedger | None = None):
    """A master session and a slave session, handshaken at `granted` (of `asked`)."""
    master = MasterSession(0x42, window=asked)
    slave = SlaveSession(ledger or StepLedger())
    (hello,) = slave.receive_data(master.connect())
    assert hello.hello.window == asked
    slave.admit()
    master.receive_data(slave.send(hello_ack(granted)))
    return master, slave


# -- the handshake -------------------------------------------------------------------------------
def test_a_window_1_hello_and_hello_ack_are_the_protocols_original_bytes() -> None:
    """The window is a tail field: absent on the wire at 1, so an old peer reads a new one's
    stop-and-wait messages unchanged, and refuses (never misreads) a window of 2."""
    for kind, msg in ((m.Hello, m.Hello(software="x")), (m.HelloAck, hello_ack())):
        old = Layout.compile(tuple(f for f in kind.WIRE if f[0] != "window"))
        assert msg.encode_payload() == old.pack(msg)
        assert kind.decode_payload(old.pack(msg)) == msg  # an old peer's bytes: window 1
        wide = msg.model_copy(update={"window": 2})
        assert kind.decode_payload(wide.encode_payload()).window == 2
        with pytest.raises(RemoteProtocolError) as exc:
            old.unpack(wide.encode_payload())
        assert exc.value.reason is Reason.BAD_LENGTH
    with pytest.raises(RemoteProtocolError) as exc:  # beyond one step of look-ahead: refused
        m.Hello.decode_payload(m.Hello(window=2).encode_payload()[:-1] + b"\x03")
    assert exc.value.reason is Reason.BAD_FIELD


def test_window_1_refuses_a_second_action_and_window_2_a_third() -> None:
    master, _slave = pair(asked=1, granted=1)
    master.send_action(step(1))
    with pytest.raises(LocalProtocolError) as exc:
        master.send_action(step(2))
    assert exc.value.reason is Reason.BAD_STATE
    master, slave = pair(asked=2, granted=2)
    assert master.granted_window == 2
    events = slave.receive_data(master.send_action(step(1)) + master.send_action(step(2)))
    assert [type(e).__name__ for e in events] == ["ExecuteAction", "QueueAction"]
    assert master.state is State.PIPELINED and slave.state is State.PIPELINED
    assert not master.can_send_action
    with pytest.raises(LocalProtocolError):
        master.send_action(step(3))


def test_a_slave_grants_at_most_what_was_asked_and_a_peer_sending_beyond_is_refused() -> None:
    master, slave = pair(asked=2, granted=1)  # the slave's link.max_window = 1
    assert master.granted_window == 1
    slave.receive_data(master.send_action(step(1)))
    with pytest.raises(LocalProtocolError):
        master.send_action(step(2))
    # a peer that pipelines anyway is refused by the slave's table, for the same reason
    with pytest.raises(RemoteProtocolError) as exc:
        slave.receive_data(encode_frame(step(2), session_id=slave.nonce or 0, seq=2))
    assert exc.value.reason is Reason.BAD_STATE
    # a HelloAck granting more than the Hello asked: the slave's table never says it, and the
    # master refuses it
    master = MasterSession(0x43, window=1)
    slave = SlaveSession(StepLedger())
    slave.receive_data(master.connect())
    slave.admit()
    with pytest.raises(LocalProtocolError):
        slave.send(hello_ack(2))
    forged = encode_frame(hello_ack(2).model_copy(update={"session_nonce": 7}), session_id=0x43)
    with pytest.raises(RemoteProtocolError) as exc:
        master.receive_data(forged)
    assert exc.value.reason is Reason.BAD_FIELD


def test_a_clamp_never_queues_and_acks_come_back_in_order() -> None:
    master, slave = pair(asked=2, granted=2)
    slave.receive_data(master.send_action(step(1)))
    with pytest.raises(LocalProtocolError) as exc:
        master.send_action(m.Clamp(closed=False))
    assert exc.value.reason is Reason.BAD_STATE
    master, slave = pair(asked=2, granted=2)
    slave.receive_data(master.send_action(step(1)) + master.send_action(step(2)))
    with pytest.raises(LocalProtocolError) as exc:
        slave.send(done_ack(2), seq=2)  # the queued step's ack before the running one's
    assert exc.value.reason is Reason.OUT_OF_ORDER
    master, slave = pair(asked=2, granted=2)
    slave.receive_data(master.send_action(step(1)) + master.send_action(step(2)))
    master.receive_data(slave.send(done_ack(1), seq=1))
    assert master.state is State.OUTSTANDING and master.outstanding == (2, step(2))
    assert slave.ledger.promote() == (2, step(2))
    master.receive_data(slave.send(done_ack(2), seq=2))
    assert master.state is State.READY and master.last_acked_seq == 2
    with pytest.raises(LocalProtocolError):
        slave.send(m.ClampAck(closed=True, status=m.AckStatus.DONE), seq=3)


def test_a_dropped_queued_step_is_new_again_after_a_reconnect_and_runs_once() -> None:
    ledger = StepLedger()
    master, slave = pair(asked=2, granted=2, ledger=ledger)
    slave.receive_data(master.send_action(step(1)) + master.send_action(step(2)))
    assert ledger.queued == (2, step(2))
    assert ledger.drop_queued() == (2, step(2))  # the connection is lost
    master.connection_lost()
    ledger.complete(1, done_ack(1))  # step 1 finishes with nobody waiting
    slave2 = SlaveSession(ledger)
    slave2.receive_data(master.connect())
    assert slave2.admit() is True
    master.receive_data(slave2.send(hello_ack(2)))
    events = slave2.receive_data(master.resend_outstanding() or b"")
    assert [type(e).__name__ for e in events] == ["ReplayAck", "ExecuteAction"]
    assert events[1].seq == 2 and ledger.running == (2, step(2))
    # resent while it runs (another reconnect): awaited, not started again
    master.connection_lost()
    slave3 = SlaveSession(ledger)
    slave3.receive_data(master.connect())
    slave3.admit()
    master.receive_data(slave3.send(hello_ack(2)))
    (replay1, await2) = slave3.receive_data(master.resend_outstanding() or b"")
    assert type(await2).__name__ == "AwaitRunning"
    assert isinstance(replay1, ReplayAck)
    master.receive_data(replay1.data)
    # a step behind a running one of this connection queues; behind nothing, it starts
    (queued,) = slave3.receive_data(master.send_action(step(3)))
    assert isinstance(queued, QueueAction) and ledger.queued == (3, step(3))


# -- the daemon, over real sockets --------------------------------------------------------------
class RecordingCompensator(IdentityCompensator):
    """Records the slave position each step was compensated from."""

    def __init__(self) -> None:
        super().__init__()
        self.positions: list[float] = []

    def compensate(self, ctx: StepContext) -> float:
        self.positions.append(ctx.slave_position_mu)
        return super().compensate(ctx)


class Client(RawClient):
    def __init__(self, session_id: int = 0x77, window: int = 2) -> None:
        super().__init__(session_id)
        self.session = MasterSession(session_id, window=window)

    def keep_alive(self) -> asyncio.Task[None]:
        """Heartbeats every 0.1 s, as the master daemon sends them (the deadman stays fed)."""

        async def beat() -> None:
            while not self.writer.is_closing():
                self.writer.write(self.session.send(m.Heartbeat(sent_ns=1)))
                await asyncio.sleep(0.1)

        return asyncio.create_task(beat())

    def send(self, delta: float, target: float, v: float) -> None:
        s = m.Step(axis=m.Axis.TRANSLATION, delta_mu=delta, target_mu=target, master_v_mu_s=v)
        self.writer.write(self.session.send_action(s))

    async def acks(self, n: int, timeout: float = 20.0) -> list[tuple[int, m.StepAck, bool]]:
        out: list[tuple[int, m.StepAck, bool]] = []
        while len(out) < n:
            for f in await self.frames(timeout):
                if isinstance(f.message, m.StepAck):
                    out.append((f.seq, f.message, f.replay))
        return out


async def lookahead_server(
    *, link_timeout_s: float = 0.5, time_scale: float = 50.0, max_window: int = 2
) -> tuple[SlaveServer, CountingDrive, RecordingCompensator]:
    server, drive = await make_server(link_timeout_s=link_timeout_s, time_scale=time_scale)
    server.max_window = max_window
    comp = RecordingCompensator()
    server.executor.axes[m.Axis.TRANSLATION].swap_compensator(comp)
    return server, drive, comp


async def until(cond, timeout_s: float = 20.0) -> None:
    async with asyncio.timeout(timeout_s):
        while not cond():
            await asyncio.sleep(0.005)


async def test_the_queued_step_starts_on_completion_from_the_measured_position() -> None:
    async with serving(lookahead_server(), Client()) as (server, drive, comp, c):
        hello = c.hello
        assert isinstance(hello, m.HelloAck) and hello.window == 2
        c.send(5.0, 20.0, 10.0)
        c.send(3.0, 23.0, 10.0)  # arrives while step 1 moves (0.5 s of simulated motion)
        (s1, a1, _), (s2, a2, _) = await c.acks(2)
        assert (s1, s2) == (1, 2) and a1.status is a2.status is m.AckStatus.DONE
        assert server.stats.steps_queued == 1 and drive.moves == 2
        # compensated from where step 1 was measured to end, not from where the carriage was when
        # step 2 arrived (15.0)
        assert comp.positions == [15.0, pytest.approx(a1.slave_after_mu)]
        assert a2.slave_before_mu == pytest.approx(a1.slave_after_mu) and a1.slave_after_mu > 19.0


async def test_a_slave_limited_to_window_1_grants_1() -> None:
    async with serving(lookahead_server(max_window=1), Client()) as (_server, _drive, _, c):
        hello = c.hello
        assert isinstance(hello, m.HelloAck) and hello.window == 1
        assert (await c.step(1.0, 16.0)).status is m.AckStatus.DONE


async def test_the_interlocks_are_checked_again_when_the_queued_step_starts() -> None:
    async with serving(lookahead_server(time_scale=1.0), Client()) as (server, drive, _, c):
        beat = c.keep_alive()
        c.send(1.0, 16.0, 2.0)  # 0.5 s
        c.send(1.0, 17.0, 2.0)  # ... queued behind it: refused when its turn comes
        await until(lambda: server.ledger.queued is not None)
        clamp = server.executor.clamp
        assert isinstance(clamp, SimClamp)
        clamp.travel_s = 0.0  # the simulated clamp opens at once
        await clamp.set_closed(False)  # the clamp opens while step 1 moves ...
        assert server.ledger.running is not None and server.ledger.running[0] == 1
        (_, a1, _), (_, a2, _) = await c.acks(2)
        assert a1.status is m.AckStatus.DONE
        assert a2.status is m.AckStatus.REJECTED and a2.reason is m.AckReason.CLAMP_OPEN
        assert drive.moves == 1
        await server.executor.clamp.set_closed(True)
        # a drive fault on the running step: the queued one finds it latched and never moves
        drive.fail_next = drive_timeout()
        c.send(1.0, 17.0, 4.0)
        c.send(1.0, 18.0, 4.0)
        (_, a3, _), (_, a4, _) = await c.acks(2)
        assert a3.status is m.AckStatus.FAULT
        assert a4.status is m.AckStatus.REJECTED and a4.reason is m.AckReason.FAULT_LATCHED
        assert drive.moves == 2  # the failed attempt of step 3, nothing for step 4
        beat.cancel()


def drive_timeout() -> DriveFault:
    return DriveFault(FaultReason.DRIVE_TIMEOUT, "no answer from device 1")


async def test_a_queued_step_behind_a_refused_one_is_refused_unstarted() -> None:
    async with serving(lookahead_server(), Client()) as (_server, drive, _, c):
        c.send(-5.0, 10.0, 10.0)  # below the 15 mm soft limit: refused
        c.send(3.0, 13.0, 10.0)  # planned from where the refused one would have ended
        (_, a1, _), (_, a2, _) = await c.acks(2)
        assert a1.reason is m.AckReason.OUT_OF_LIMITS
        assert a2.status is m.AckStatus.REJECTED and a2.reason is m.AckReason.PREVIOUS_REFUSED
        assert drive.moves == 0


async def test_a_stop_refuses_the_queued_step_before_it_starts() -> None:
    async with serving(lookahead_server(time_scale=1.0), Client()) as (server, drive, _, c):
        c.send(10.0, 25.0, 5.0)  # 2 s
        c.send(10.0, 35.0, 5.0)
        await until(lambda: server.ledger.queued is not None)
        c.writer.write(c.session.send(m.Stop(reason="operator")))
        (_, a1, _), (_, a2, _) = await c.acks(2)
        assert a1.status is m.AckStatus.FAULT and a1.reason is m.AckReason.STOPPED
        assert a2.status is m.AckStatus.REJECTED and a2.reason is m.AckReason.STOPPED
        assert drive.moves == 1 and a2.slave_after_mu == pytest.approx(a1.slave_after_mu)


@pytest.mark.parametrize("how", ["close", "reset"])
async def test_a_disconnect_drops_the_queued_step_and_its_resend_runs_it_once(how: str) -> None:
    # (a long deadman: step 1 must end by itself, however loaded the machine)
    started = lookahead_server(link_timeout_s=5.0, time_scale=5.0)
    async with serving(started, Client(0x99)) as (server, drive, _, c):
        c.send(4.0, 19.0, 10.0)  # 0.4 s simulated, 80 ms here
        c.send(2.0, 21.0, 10.0)
        await until(lambda: server.ledger.queued is not None)
        if how == "reset":  # as a killed master's kernel, or a pulled cable's RST
            c.writer.transport.abort()
        else:
            c.writer.close()
        await until(lambda: server.ledger.running is None)
        assert drive.moves == 1 and server.ledger.queued is None
        assert server.stats.queued_dropped == 1
        assert server.executor.axes[m.Axis.TRANSLATION].position_mu == pytest.approx(19.0, abs=0.05)
        c.session.connection_lost()
        hello = await c.connect(server.port)
        assert isinstance(hello, m.HelloAck) and hello.resumed and hello.last_executed_seq == 1
        c.writer.write(c.session.resend_outstanding() or b"")
        (s1, _a1, replay1), (s2, a2, replay2) = await c.acks(2)
        assert (s1, replay1, s2, replay2) == (1, True, 2, False)
        assert a2.status is m.AckStatus.DONE and drive.moves == 2
        assert a2.slave_after_mu == pytest.approx(21.0, abs=0.05)


async def test_the_deadman_drops_the_queued_step_it_never_starts() -> None:
    started = lookahead_server(link_timeout_s=0.2, time_scale=1.0)
    async with serving(started, Client(0x55)) as (server, drive, _, c):
        c.send(10.0, 25.0, 2.0)  # a 5 s move, then silence
        c.send(10.0, 35.0, 2.0)
        with pytest.raises(ConnectionError):  # halted, then the silent master is closed
            while True:
                await c.frames(timeout=10.0)
        await until(lambda: server.ledger.running is None)
        assert server.stats.deadman_trips == 1 and server.stats.queued_dropped == 1
        assert drive.moves == 1
        stopped_at = server.executor.axes[m.Axis.TRANSLATION].position_mu
        assert 15.0 < stopped_at < 25.0  # at most the step that had started, and not all of it
        # back again: the resend is answered from the ledger (the fault) and the dropped step, new
        # to the slave, is refused on the latched fault: still nothing more moves
        c.session.connection_lost()
        hello = await c.connect(server.port)
        assert isinstance(hello, m.HelloAck) and hello.resumed and hello.fault
        c.writer.write(c.session.resend_outstanding() or b"")
        (_, a1, replay1), (_, a2, replay2) = await c.acks(2)
        assert replay1 and a1.reason is m.AckReason.STOPPED
        assert not replay2 and a2.reason is m.AckReason.FAULT_LATCHED
        assert drive.moves == 1
