"""No replay: a connection is bound to the slave's fresh nonce, a master id retired by a later
session is refused, and frames captured from an earlier session never move anything (sans-IO
and over real sockets, on plaintext) — while a master that reconnects after a link cut still
resumes and gets its outstanding step answered from the ledger exactly once. Also: frames
pipelined right behind a Hello are executed after admission."""

from __future__ import annotations

import asyncio
import random

import pytest
from strategies import ack_for, hello_ack, step

from firmware_shims.daemon.clock import ScaledClock
from firmware_shims.daemon.config import LinkConfig
from firmware_shims.motion.sim import ProfileMotionSource
from firmware_shims.world.profiles import UniformProfile
from master_daemon.app import build_master
from master_daemon.config import MasterConfig, ReconnectConfig
from protocol import (
    ActionAcked,
    ClientSession,
    ExecuteAction,
    FrameDecoder,
    HelloAccepted,
    PeerError,
    Reason,
    RemoteProtocolError,
    ReplayAck,
    SlaveSession,
    State,
    StepLedger,
    encode_frame,
)
from protocol import messages as m
from slave_daemon.app import SlaveApp
from slave_daemon.compensation import CompensationConfig
from slave_daemon.config import SlaveConfig

X, Y = 0x0000_00A1, 0x0000_00B2


class Wire:
    """One connection between a client session and a slave session, recording the bytes the
    client wrote (what an eavesdropper on plaintext captures)."""

    def __init__(self, client: ClientSession, ledger: StepLedger) -> None:
        self.client = client
        self.slave = SlaveSession(ledger)
        self.captured = b""
        (_hello,) = self.up(client.connect())
        self.resumed = self.slave.admit()
        (accepted,) = client.receive_data(self.slave.send(hello_ack(resumed=self.resumed)))
        assert isinstance(accepted, HelloAccepted) and client.nonce == self.slave.nonce

    def up(self, data: bytes) -> list:
        self.captured += data
        return self.slave.receive_data(data)

    def execute(self, s: m.Step) -> None:
        (ev,) = self.up(self.client.send_action(s))
        assert isinstance(ev, ExecuteAction)
        (acked,) = self.client.receive_data(self.slave.send(ack_for(s), seq=ev.seq))
        assert isinstance(acked, ActionAcked)


def replay(ledger: StepLedger, captured: bytes) -> tuple[list, RemoteProtocolError | None]:
    """Feed a capture to a fresh slave connection as an attacker would, answering its Hello."""
    slave = SlaveSession(ledger)
    events: list = []
    decoder = FrameDecoder()
    decoder.feed(captured)
    try:
        for frame in decoder.frames():
            raw = encode_frame(frame.message, session_id=frame.session_id, seq=frame.seq)
            for ev in slave.receive_data(raw):
                events.append(ev)
                if slave.state is State.HANDSHAKE:
                    slave.admit()
                    slave.send(hello_ack())
                    events.extend(slave.receive_data(b""))
    except RemoteProtocolError as exc:
        return events, exc
    return events, None


# ---- sans-IO -------------------------------------------------------------------------------
def test_each_connection_gets_a_fresh_nonce_and_frames_carry_it() -> None:
    ledger = StepLedger(rng=random.Random(1))
    master = ClientSession(X)
    nonces = set()
    for _ in range(5):
        wire = Wire(master, ledger)
        wire.execute(step(master.next_seq))
        nonces.add(master.nonce)
        data = master.send(m.Heartbeat(sent_ns=1))
        assert int.from_bytes(data[6:10], "big") == master.nonce != X  # header session id
        master.connection_lost()
    assert len(nonces) == 5 and 0 not in nonces


def test_captured_frames_of_an_earlier_connection_are_stale_even_for_the_same_master() -> None:
    ledger = StepLedger(rng=random.Random(2))
    master = ClientSession(X)
    first = Wire(master, ledger)
    first.execute(step(1))
    master.connection_lost()
    second = Wire(master, ledger)
    assert second.resumed  # the live master resumes its ledger
    # an attacker injects the first connection's step frame into the second connection
    frame = FrameDecoder()
    frame.feed(first.captured)
    old_step = next(f for f in frame.frames() if isinstance(f.message, m.Step))
    with pytest.raises(RemoteProtocolError) as info:
        second.slave.receive_data(
            encode_frame(old_step.message, session_id=old_step.session_id, seq=2)
        )
    assert info.value.reason is Reason.STALE_SESSION
    assert ledger.running is None and ledger.last_executed_seq == 1


def test_a_capture_replayed_after_another_master_is_refused_and_moves_nothing() -> None:
    """A defect once seen: `StepLedger.begin` used to open a fresh ledger for any id it did
    not hold, so session X's frames ran again once session Y had used the ledger."""
    ledger = StepLedger(rng=random.Random(3))
    x = Wire(ClientSession(X), ledger)
    for n in range(1, 4):
        x.execute(step(n))
    y = Wire(ClientSession(Y), ledger)
    y.execute(step(4))
    events, error = replay(ledger, x.captured)
    assert error is not None and error.reason is Reason.STALE_SESSION
    assert events and not any(isinstance(e, ExecuteAction) for e in events)  # only the Hello
    assert ledger.session_id == Y and ledger.last_executed_seq == 1 and ledger.running is None


def test_a_capture_replayed_while_its_master_holds_the_ledger_moves_nothing() -> None:
    ledger = StepLedger(rng=random.Random(4))
    master = ClientSession(X)
    x = Wire(master, ledger)
    x.execute(step(1))
    x.execute(step(2))
    master.connection_lost()  # link cut; nobody else connected
    events, error = replay(ledger, x.captured)
    assert error is not None and error.reason is Reason.STALE_SESSION
    assert not any(isinstance(e, ExecuteAction | ReplayAck) for e in events)
    assert ledger.last_executed_seq == 2 and ledger.running is None


def test_a_pipelined_capture_cannot_run_twice_either() -> None:
    """Frames pipelined behind a Hello carry the Hello's id (the nonce is not known yet); the
    ledger's numbering answers their replay from its cache, and a retired id is refused."""
    ledger = StepLedger(rng=random.Random(5))
    capture = encode_frame(m.Hello(), session_id=X) + encode_frame(step(1), session_id=X, seq=1)
    slave = SlaveSession(ledger)
    slave.receive_data(capture)
    slave.admit()
    slave.send(hello_ack())
    (ev,) = slave.receive_data(b"")
    assert isinstance(ev, ExecuteAction)
    slave.send(ack_for(step(1)), seq=1)
    events, error = replay(ledger, capture)  # X still holds the ledger: answered, not executed
    assert error is None and [type(e) for e in events][-1] is ReplayAck
    Wire(ClientSession(Y), ledger)
    events, error = replay(ledger, capture)  # after Y: X is retired
    assert error is not None and error.reason is Reason.STALE_SESSION
    assert ledger.last_executed_seq == 0 and ledger.running is None  # Y's fresh record


def test_the_hello_id_is_stale_once_the_peer_used_the_nonce() -> None:
    ledger = StepLedger(rng=random.Random(6))
    master = ClientSession(X)
    wire = Wire(master, ledger)
    wire.up(master.send(m.Heartbeat(sent_ns=1)))
    with pytest.raises(RemoteProtocolError) as info:
        wire.slave.receive_data(encode_frame(step(1), session_id=X, seq=1))
    assert info.value.reason is Reason.STALE_SESSION


def test_a_legitimate_reconnect_gets_its_outstanding_step_answered_exactly_once() -> None:
    ledger = StepLedger(rng=random.Random(7))
    master = ClientSession(X)
    wire = Wire(master, ledger)
    wire.execute(step(1))
    (ev,) = wire.up(master.send_action(step(2)))
    master.connection_lost()
    ledger.complete(ev.seq, ack_for(step(2)))  # done while the link was down: held for replay
    again = Wire(master, ledger)
    assert again.resumed
    (replayed,) = again.up(master.resend_outstanding())
    assert isinstance(replayed, ReplayAck) and replayed.session_id == master.nonce
    (acked,) = master.receive_data(replayed.data)
    assert isinstance(acked, ActionAcked) and acked.replay and master.outstanding is None
    assert ledger.last_executed_seq == 2  # executed once


def test_a_retired_master_takes_a_new_id_and_goes_on_as_a_fresh_session() -> None:
    ledger = StepLedger(rng=random.Random(8))
    master = ClientSession(X, new_session_id=lambda: 0xC3)
    Wire(master, ledger).execute(step(1))
    master.send_action(step(2))  # outstanding when the link broke
    master.connection_lost()
    Wire(ClientSession(Y), ledger)  # another master worked meanwhile
    slave = SlaveSession(ledger)
    slave.receive_data(master.connect())
    with pytest.raises(RemoteProtocolError) as info:
        slave.admit()
    assert info.value.reason is Reason.STALE_SESSION and slave.state is State.ERROR
    (refused,) = master.receive_data(encode_frame(m.Error(reason=info.value.reason), session_id=X))
    assert isinstance(refused, PeerError) and master.state is State.CLOSED
    master.connection_lost()
    wire = Wire(master, ledger)  # the next connect uses a new id: a fresh ledger
    assert master.session_id == 0xC3 and not wire.resumed
    assert master.abandon_outstanding(1) == step(2)  # as after a slave restart
    wire.execute(step(1))


def test_the_ledger_remembers_a_bounded_number_of_sessions() -> None:
    ledger = StepLedger(remember=3, rng=random.Random(9))
    for sid in range(1, 7):
        ledger.begin(sid)
        ledger.issue_nonce(avoid=sid)
    assert not ledger.is_stale(1) and ledger.is_stale(4)
    assert len(ledger._retired) == 3 and len(ledger._nonces) == 3


def test_a_flood_behind_an_unanswered_hello_is_refused() -> None:
    slave = SlaveSession(StepLedger())
    beats = b"".join(encode_frame(m.Heartbeat(sent_ns=i), session_id=X) for i in range(2000))
    events = slave.receive_data(encode_frame(m.Hello(), session_id=X) + beats)
    # the Hello before the flood is not lost; the connection is in ERROR and says so next
    assert [type(e).__name__ for e in events] == ["HelloReceived"]
    assert slave.state is State.ERROR
    with pytest.raises(RemoteProtocolError) as info:
        slave.receive_data(b"")
    assert info.value.reason is Reason.BAD_STATE


# ---- over real sockets ---------------------------------------------------------------------
SCALE = 50.0


async def start_slave() -> SlaveApp:
    app = SlaveApp(
        SlaveConfig(
            link=LinkConfig(plaintext=True, port=0, link_timeout_s=0.5),
            time_scale=SCALE,
            compensation=CompensationConfig(kind="none"),
        )
    )
    await app.start()
    return app


class Peer:
    """A client session on a real socket; records what it wrote."""

    def __init__(self, session_id: int, role: m.Role = m.Role.MASTER) -> None:
        self.session = ClientSession(session_id, role=role)
        self.captured = b""

    async def open(self, port: int) -> None:
        self.reader, self.writer = await asyncio.open_connection("127.0.0.1", port)

    def write(self, data: bytes) -> None:
        self.captured += data
        self.writer.write(data)

    async def events(self) -> list:
        while True:
            data = await asyncio.wait_for(self.reader.read(65536), 10)
            if not data:
                raise ConnectionError("closed")
            if events := self.session.receive_data(data):
                return events

    async def connect(self, port: int) -> m.HelloAck:
        await self.open(port)
        self.write(self.session.connect())
        (ev,) = await self.events()
        assert isinstance(ev, HelloAccepted)
        return ev.hello_ack

    async def step(self, s: m.Step) -> m.StepAck:
        self.write(self.session.send_action(s))
        while True:
            for ev in await self.events():
                if isinstance(ev, ActionAcked):
                    return ev.ack

    async def close(self) -> None:
        self.writer.close()
        await self.writer.wait_closed()


async def raw_exchange(port: int, data: bytes) -> list:
    """Write `data` on a new connection, return every frame the slave sends until it closes."""
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    writer.write(data)
    decoder = FrameDecoder()
    out = []
    while chunk := await asyncio.wait_for(reader.read(65536), 10):
        decoder.feed(chunk)
        out.extend(decoder.frames())
        if any(isinstance(f.message, m.Error) for f in out):
            break
    writer.close()
    return out


def position(app: SlaveApp) -> float:
    return app.executor.axes[m.Axis.TRANSLATION].position_mu


async def test_replaying_a_captured_session_over_tcp_moves_nothing() -> None:
    app = await start_slave()
    try:
        x = Peer(X)
        hello = await x.connect(app.server.port)
        start = hello.translation_target_mm
        for n in range(1, 4):
            assert (
                await x.step(
                    m.Step(
                        axis=m.Axis.TRANSLATION,
                        delta_mu=1.0,
                        target_mu=start + n,
                        master_v_mu_s=10.0,
                    )
                )
            ).status is m.AckStatus.DONE
        await x.close()
        # replayed while X still holds the ledger: the Hello resumes, its steps are stale
        frames = await raw_exchange(app.server.port, x.captured)
        kinds = [type(f.message) for f in frames]
        assert kinds == [m.HelloAck, m.Error] and frames[1].message.reason is Reason.STALE_SESSION
        y = Peer(Y)
        await y.connect(app.server.port)
        assert (
            await y.step(
                m.Step(
                    axis=m.Axis.TRANSLATION, delta_mu=-1.0, target_mu=start + 2, master_v_mu_s=10.0
                )
            )
        ).status is m.AckStatus.DONE
        await y.close()
        done, where = app.executor.steps_done, position(app)
        # replayed after another session: refused at the Hello
        frames = await raw_exchange(app.server.port, x.captured)
        assert [type(f.message) for f in frames] == [m.Error]
        assert frames[0].message.reason is Reason.STALE_SESSION
        assert app.executor.steps_done == done == 4 and position(app) == where
        assert app.server.stats.reasons == {"STALE_SESSION": 2}
    finally:
        await app.close()


async def test_hello_and_step_in_one_write_are_both_served() -> None:
    app = await start_slave()
    try:
        peer = Peer(X)
        await peer.open(app.server.port)
        start = 15.0  # the simulated drive's start position (config default min_mm)
        pipelined = m.Step(
            axis=m.Axis.TRANSLATION, delta_mu=2.0, target_mu=start + 2.0, master_v_mu_s=10.0
        )
        # Hello and the first step in one write: the step carries the Hello's id
        peer.writer.write(
            encode_frame(m.Hello(), session_id=X) + encode_frame(pipelined, session_id=X, seq=1)
        )
        decoder = FrameDecoder()
        frames: list = []
        while len(frames) < 2:
            decoder.feed(await asyncio.wait_for(peer.reader.read(65536), 10))
            frames.extend(decoder.frames())
        hello, ack = frames
        assert isinstance(hello.message, m.HelloAck) and hello.session_id == X
        assert isinstance(ack.message, m.StepAck) and ack.message.status is m.AckStatus.DONE
        assert ack.seq == 1 and ack.session_id == hello.message.session_nonce
        assert ack.message.slave_after_mu == pytest.approx(start + 2.0, abs=0.05)  # plant
        assert app.executor.steps_done == 1 and app.server.stats.frames_rejected == 0
        await peer.close()
        # a monitor asking for status in its first write gets it too
        frames = []
        reader, writer = await asyncio.open_connection("127.0.0.1", app.server.port)
        writer.write(
            encode_frame(m.Hello(role=m.Role.MONITOR), session_id=Y)
            + encode_frame(m.StatusRequest(), session_id=Y)
            + encode_frame(m.Heartbeat(sent_ns=5), session_id=Y)
        )
        decoder = FrameDecoder()
        while len(frames) < 3:
            decoder.feed(await asyncio.wait_for(reader.read(65536), 10))
            frames.extend(decoder.frames())
        assert [type(f.message) for f in frames] == [m.HelloAck, m.Status, m.HeartbeatAck]
        assert frames[1].message.steps_done == 1
        writer.close()
    finally:
        await app.close()


@pytest.mark.parametrize(
    ("role", "forged"),
    [
        (m.Role.MONITOR, m.Step(axis=m.Axis.TRANSLATION, delta_mu=1.0, target_mu=16.0)),
        (m.Role.MONITOR, m.Stop(reason="not yours")),
        (m.Role.MASTER, m.Reset()),
    ],
    ids=["monitor-step", "monitor-stop", "master-reset"],
)
async def test_out_of_role_frames_are_refused_over_tcp(role: m.Role, forged) -> None:
    app = await start_slave()
    try:
        peer = Peer(Y, role)
        await peer.connect(app.server.port)
        halts = app.executor.axes[m.Axis.TRANSLATION].drive.stats
        before = dict(vars(halts))
        # the session would refuse to send it: forge the frame, bound to the right nonce
        peer.writer.write(encode_frame(forged, session_id=peer.session.nonce, seq=1))
        (refused,) = await peer.events()
        assert isinstance(refused, PeerError) and refused.error.reason is Reason.FORBIDDEN
        assert app.executor.steps_done == 0 and dict(vars(halts)) == before
        await peer.close()
    finally:
        await app.close()


async def test_a_master_whose_id_was_retired_completes_its_run_under_a_new_id() -> None:
    """End to end through the master daemon: its id was retired by another master; the slave
    refuses it with STALE_SESSION, the session takes a new id, and the run completes."""
    app = await start_slave()
    try:
        for sid in (X, Y):  # X used the ledger, then Y did: X is retired
            peer = Peer(sid)
            await peer.connect(app.server.port)
            await peer.close()
            await asyncio.sleep(0.05)  # let the slave see the close before the next master
        cfg = MasterConfig(
            link=LinkConfig(plaintext=True, port=app.server.port, link_timeout_s=0.5),
            reconnect=ReconnectConfig(initial_s=0.02, give_up_after_s=10.0),
            time_scale=SCALE,
            exit_when_done=True,
        )
        clock = ScaledClock(SCALE)
        master = build_master(
            cfg,
            motion=ProfileMotionSource(UniformProfile(6.0, 2.0), clock),
            clock=clock,
            session_id=X,
        )
        before = position(app)
        assert await asyncio.wait_for(master.run(), 60) == 0
        assert master.link.session.session_id != X and master.link.stats.connects == 2
        assert app.executor.steps_done == master.teleop.stats.steps_done >= 2  # each ran once
        assert master.teleop.travel_mm() == pytest.approx(6.0)
        assert position(app) - before == pytest.approx(6.0, abs=0.05)  # slave = master travel
        assert app.server.stats.reasons.get("STALE_SESSION") == 1
    finally:
        await app.close()
