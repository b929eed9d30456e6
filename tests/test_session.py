"""Session state machines: every illegal transition, the duplicate-step replay (same connection
and after a reconnect), out-of-order numbers, the deadman and the heartbeat schedule. (The state
table and roles: tests/test_session_table.py; session binding and replay of captured frames:
tests/test_session_replay.py.)"""

from __future__ import annotations

import pytest
from strategies import ack_for, hello_ack, step

from protocol import (
    FLAG_REPLAY,
    AwaitRunning,
    Control,
    ExecuteAction,
    HelloReceived,
    LocalProtocolError,
    MasterSession,
    MasterState,
    Reason,
    RemoteProtocolError,
    ReplayAck,
    SlaveSession,
    SlaveState,
    StepLedger,
    encode_frame,
)
from protocol import messages as m
from protocol.timers import Deadman, HeartbeatSchedule

SID = 0xABCD


def pair(ledger: StepLedger | None = None) -> tuple[MasterSession, SlaveSession]:
    master = MasterSession(SID)
    slave = SlaveSession(ledger or StepLedger())
    (ev,) = slave.receive_data(master.connect())
    assert isinstance(ev, HelloReceived)
    resumed = slave.admit()
    master.receive_data(
        slave.send(hello_ack(resumed=resumed, last_executed_seq=slave.ledger.last_executed_seq))
    )
    assert master.state is MasterState.READY and slave.state is SlaveState.READY
    assert master.nonce == slave.nonce and master.nonce not in (None, 0)
    return master, slave


def to_master(master: MasterSession, msg, seq: int = 0) -> bytes:
    """A frame from the slave on this connection (bound to its nonce)."""
    return encode_frame(msg, session_id=master.nonce, seq=seq)


def to_slave(slave: SlaveSession, msg, seq: int = 0) -> bytes:
    """A frame from the peer on this connection (bound to the slave's nonce)."""
    return encode_frame(msg, session_id=slave.nonce, seq=seq)


def execute(master: MasterSession, slave: SlaveSession, s: m.Step) -> m.StepAck:
    (ev,) = slave.receive_data(master.send_action(s))
    assert isinstance(ev, ExecuteAction) and ev.action == s
    ack = ack_for(s)
    (frame,) = master.receive_data(slave.send(ack, seq=ev.seq))  # recorded in the ledger too
    assert frame.message == ack and not frame.replay
    assert slave.ledger.cached_ack(ev.seq) == ack
    return ack


def test_happy_path_stop_and_wait() -> None:
    master, slave = pair()
    for n in range(1, 6):
        execute(master, slave, step(n))
    assert master.last_acked_seq == 5 and slave.ledger.last_executed_seq == 5
    assert slave.ledger.running is None


# ---- master side ---------------------------------------------------------------------------
def test_master_cannot_send_a_second_action_while_one_is_outstanding() -> None:
    master, _ = pair()
    master.send_action(step(1))
    with pytest.raises(LocalProtocolError) as info:
        master.send_action(step(2))
    assert info.value.reason is Reason.BAD_STATE


def test_master_cannot_send_before_the_handshake() -> None:
    master = MasterSession(SID)
    with pytest.raises(LocalProtocolError):
        master.send(m.Heartbeat(sent_ns=1))
    master.connect()
    with pytest.raises(LocalProtocolError):
        master.send_action(step(1))  # HelloAck not yet received


@pytest.mark.parametrize(
    "msg",
    [m.Hello(), m.Step(axis=0, delta_mu=1, target_mu=1), m.Stop()],
    ids=["hello", "step", "stop"],
)
def test_master_refuses_messages_a_slave_never_sends(msg) -> None:
    master, _ = pair()
    with pytest.raises(RemoteProtocolError) as info:
        master.receive_data(to_master(master, msg))
    assert info.value.reason is Reason.BAD_STATE
    assert master.state is MasterState.ERROR


def test_master_refuses_an_ack_for_another_step_or_none() -> None:
    master, _ = pair()
    with pytest.raises(RemoteProtocolError) as info:
        master.receive_data(to_master(master, ack_for(step(1)), seq=1))
    assert info.value.reason is Reason.BAD_STATE
    master, _ = pair()
    master.send_action(step(1))
    with pytest.raises(RemoteProtocolError) as info:
        master.receive_data(to_master(master, ack_for(step(1)), seq=7))
    assert info.value.reason is Reason.OUT_OF_ORDER
    master, _slave = pair()
    master.send_action(step(1))
    with pytest.raises(RemoteProtocolError) as info:  # a ClampAck for a Step
        master.receive_data(to_master(master, m.ClampAck(closed=True, status=0), seq=1))
    assert info.value.reason is Reason.BAD_STATE


def test_master_refuses_a_second_hello_ack_and_a_foreign_session() -> None:
    master, _ = pair()
    with pytest.raises(RemoteProtocolError):
        master.receive_data(encode_frame(hello_ack(session_nonce=5), session_id=SID))
    master, _ = pair()
    with pytest.raises(RemoteProtocolError) as info:
        master.receive_data(encode_frame(m.HeartbeatAck(sent_ns=1), session_id=master.nonce + 1))
    assert info.value.reason is Reason.BAD_SESSION
    master, _ = pair()  # after the handshake, the master's own id is not the connection's
    with pytest.raises(RemoteProtocolError) as info:
        master.receive_data(encode_frame(m.HeartbeatAck(sent_ns=1), session_id=SID))
    assert info.value.reason is Reason.BAD_SESSION


def test_master_refuses_a_hello_ack_without_a_nonce() -> None:
    master = MasterSession(SID)
    master.connect()
    with pytest.raises(RemoteProtocolError) as info:
        master.receive_data(encode_frame(hello_ack(), session_id=SID))
    assert info.value.reason is Reason.BAD_FIELD and master.state is MasterState.ERROR


# ---- slave side ----------------------------------------------------------------------------
@pytest.mark.parametrize(
    "msg",
    [
        m.Step(axis=0, delta_mu=1, target_mu=1),
        m.Heartbeat(sent_ns=0),
        m.StatusRequest(),
        m.Reset(),
        m.Stop(),
    ],
    ids=["step", "heartbeat", "status", "reset", "stop"],
)
def test_slave_refuses_anything_before_hello(msg) -> None:
    slave = SlaveSession(StepLedger())
    with pytest.raises(RemoteProtocolError) as info:
        slave.receive_data(encode_frame(msg, session_id=SID, seq=1))
    assert info.value.reason is Reason.BAD_STATE


def test_slave_holds_frames_behind_an_unanswered_hello() -> None:
    """Pipelined frames wait for the handshake: nothing is decoded before the Hello is admitted
    and answered, then they are delivered (they may carry the Hello's id: the peer could not
    know the nonce yet)."""
    slave = SlaveSession(StepLedger())
    stream = encode_frame(m.Hello(), session_id=SID) + encode_frame(step(1), session_id=SID, seq=1)
    (hello,) = slave.receive_data(stream)
    assert isinstance(hello, HelloReceived) and slave.state is SlaveState.HANDSHAKE
    assert slave.receive_data(encode_frame(m.Heartbeat(sent_ns=3), session_id=SID)) == []
    assert slave.ledger.running is None  # nothing ran before admission
    slave.admit()
    slave.send(hello_ack())
    first, second = slave.receive_data(b"")
    assert isinstance(first, ExecuteAction) and first.seq == 1
    assert isinstance(second, Control) and second.message == m.Heartbeat(sent_ns=3)


@pytest.mark.parametrize(
    "msg",
    [hello_ack(), ack_for(step(1)), m.Status(translation_mm=0, rotation_deg=0)],
    ids=["hello_ack", "step_ack", "status"],
)
def test_slave_refuses_messages_a_master_never_sends(msg) -> None:
    _, slave = pair()
    with pytest.raises(RemoteProtocolError) as info:
        slave.receive_data(to_slave(slave, msg, seq=1))
    assert info.value.reason is Reason.BAD_STATE
    assert slave.state is SlaveState.ERROR


def test_slave_refuses_a_second_action_while_executing() -> None:
    master, slave = pair()
    slave.receive_data(master.send_action(step(1)))
    with pytest.raises(RemoteProtocolError) as info:
        slave.receive_data(to_slave(slave, step(2), seq=2))
    assert info.value.reason is Reason.BAD_STATE


def test_slave_refuses_out_of_order_numbers() -> None:
    _master, slave = pair()
    with pytest.raises(RemoteProtocolError) as info:
        slave.receive_data(to_slave(slave, step(3), seq=3))
    assert info.value.reason is Reason.OUT_OF_ORDER
    assert slave.state is SlaveState.ERROR  # a ledger refusal ends the connection too


def test_slave_refuses_a_foreign_session_id_mid_connection() -> None:
    _, slave = pair()
    with pytest.raises(RemoteProtocolError) as info:
        slave.receive_data(encode_frame(step(1), session_id=slave.nonce + 1, seq=1))
    assert info.value.reason is Reason.BAD_SESSION


def test_slave_cannot_ack_what_it_is_not_executing() -> None:
    _, slave = pair()
    with pytest.raises(LocalProtocolError):
        slave.send(ack_for(step(1)), seq=1)
    assert slave.state is SlaveState.ERROR  # a local violation ends the connection as well
    _, slave = pair()
    with pytest.raises(LocalProtocolError):
        slave.send(hello_ack())  # handshake already done
    slave = SlaveSession(StepLedger())
    slave.receive_data(encode_frame(m.Hello(), session_id=SID))
    with pytest.raises(LocalProtocolError):
        slave.send(hello_ack())  # not admitted


def test_monitor_may_not_command_motion_and_does_not_touch_the_ledger() -> None:
    ledger = StepLedger()
    _master, _ = pair(ledger)
    monitor = SlaveSession(ledger)
    monitor.receive_data(encode_frame(m.Hello(role=m.Role.MONITOR), session_id=99))
    assert monitor.role is m.Role.MONITOR
    assert monitor.admit() is False
    monitor.send(hello_ack())
    assert ledger.session_id == SID
    (ev,) = monitor.receive_data(to_slave(monitor, m.StatusRequest()))
    assert isinstance(ev, Control)
    with pytest.raises(RemoteProtocolError) as info:
        monitor.receive_data(to_slave(monitor, step(1), seq=1))
    assert info.value.reason is Reason.FORBIDDEN and ledger.running is None


def test_controls_are_allowed_while_a_step_executes() -> None:
    master, slave = pair()
    slave.receive_data(master.send_action(step(1)))
    for msg in (m.Heartbeat(sent_ns=5), m.StatusRequest(), m.Stop(reason="operator")):
        (ev,) = slave.receive_data(master.send(msg))
        assert isinstance(ev, Control) and ev.message == msg
    (frame,) = master.receive_data(slave.send(m.HeartbeatAck(sent_ns=5, busy=True)))
    assert frame.message.busy


# ---- duplicates and replay -----------------------------------------------------------------
def test_duplicate_on_the_same_connection_is_replayed_not_executed() -> None:
    master, slave = pair()
    ack = execute(master, slave, step(1))
    raw = to_slave(slave, step(1), seq=1)  # the same step again
    (ev,) = slave.receive_data(raw)
    assert isinstance(ev, ReplayAck) and ev.ack == ack
    assert slave.state is SlaveState.READY
    assert ev.data[4] & FLAG_REPLAY  # the flags byte of the header marks it a replay


def test_reused_number_with_different_content_is_an_error() -> None:
    master, slave = pair()
    execute(master, slave, step(1))
    with pytest.raises(RemoteProtocolError) as info:
        slave.receive_data(to_slave(slave, step(9), seq=1))
    assert info.value.reason is Reason.BAD_FIELD


def test_reconnect_resends_outstanding_step_and_gets_the_cached_ack() -> None:
    ledger = StepLedger()
    master, slave = pair(ledger)
    execute(master, slave, step(1))
    (ev,) = slave.receive_data(master.send_action(step(2)))
    ack2 = ack_for(step(2))
    master.connection_lost()
    ledger.complete(ev.seq, ack2)  # executed after the link broke: no session waits for it
    # same master reconnects
    slave2 = SlaveSession(ledger)
    (hello,) = slave2.receive_data(master.connect())
    assert isinstance(hello, HelloReceived)
    assert slave2.admit() is True  # same session id: resumed
    master.receive_data(slave2.send(hello_ack(resumed=True, last_executed_seq=2)))
    (ev,) = slave2.receive_data(master.resend_outstanding())
    assert isinstance(ev, ReplayAck) and ev.ack == ack2
    (frame,) = master.receive_data(ev.data)
    assert frame.replay and frame.message == ack2
    assert master.state is MasterState.READY and master.last_acked_seq == 2
    assert ledger.last_executed_seq == 2  # executed once


def test_reconnect_while_the_step_still_runs_waits_for_it() -> None:
    ledger = StepLedger()
    master, slave = pair(ledger)
    (_ev,) = slave.receive_data(master.send_action(step(1)))
    master.connection_lost()
    slave2 = SlaveSession(ledger)
    slave2.receive_data(master.connect())
    slave2.admit()
    master.receive_data(slave2.send(hello_ack(resumed=True)))
    (ev2,) = slave2.receive_data(master.resend_outstanding())
    assert isinstance(ev2, AwaitRunning) and ev2.seq == 1
    assert slave2.awaits_ack(1)
    master.receive_data(slave2.send(ack_for(step(1)), seq=1))  # completes the ledger
    assert master.state is MasterState.READY
    assert ledger.running is None and ledger.last_executed_seq == 1


def test_a_new_master_session_starts_a_fresh_ledger() -> None:
    ledger = StepLedger()
    master, slave = pair(ledger)
    execute(master, slave, step(1))
    other = MasterSession(SID + 7)
    s2 = SlaveSession(ledger)
    s2.receive_data(other.connect())
    assert s2.admit() is False
    assert ledger.last_executed_seq == 0


def test_an_earlier_masters_running_action_never_enters_the_new_session() -> None:
    ledger = StepLedger()
    master, slave = pair(ledger)
    for n in range(1, 4):
        execute(master, slave, step(n))
    (ev,) = slave.receive_data(master.send_action(step(4)))  # running when the master dies
    other = MasterSession(SID + 1)
    s2 = SlaveSession(ledger)
    s2.receive_data(other.connect())
    assert s2.admit() is False
    other.receive_data(s2.send(hello_ack()))
    with pytest.raises(RemoteProtocolError) as info:  # must wait for the old move to end
        s2.receive_data(other.send_action(step(1)))
    assert info.value.reason is Reason.BAD_STATE
    ledger.complete(ev.seq, ack_for(step(4)))
    assert ledger.last_executed_seq == 0 and ledger.cached_ack(4) is None
    s3 = SlaveSession(ledger)
    fresh = MasterSession(SID + 1)
    s3.receive_data(fresh.connect())
    assert s3.admit() is True  # the same new master, reconnecting
    fresh.receive_data(s3.send(hello_ack(resumed=True)))
    (ev,) = s3.receive_data(fresh.send_action(step(1)))
    assert isinstance(ev, ExecuteAction) and ev.seq == 1


def test_abandon_outstanding_after_slave_restart() -> None:
    master, _slave = pair()
    master.send_action(step(1))
    master.connection_lost()
    master.connect()
    master.receive_data(encode_frame(hello_ack(resumed=False, session_nonce=9), session_id=SID))
    dropped = master.abandon_outstanding(1)
    assert dropped == step(1) and master.outstanding is None and master.next_seq == 1


def test_ledger_is_bounded() -> None:
    ledger = StepLedger(capacity=4)
    ledger.begin(1)
    for n in range(1, 11):
        ledger.start(n, step(n))
        ledger.complete(n, ack_for(step(n)))
    assert ledger.cached_ack(10) is not None and ledger.cached_ack(6) is None
    with pytest.raises(RemoteProtocolError) as info:
        ledger.classify(3, step(3))
    assert info.value.reason is Reason.OUT_OF_ORDER


def test_clamp_is_an_action_like_a_step() -> None:
    master, slave = pair()
    (ev,) = slave.receive_data(master.send_action(m.Clamp(closed=False)))
    assert isinstance(ev, ExecuteAction)
    ack = m.ClampAck(closed=False, status=m.AckStatus.DONE)
    (frame,) = master.receive_data(slave.send(ack, seq=ev.seq))
    assert frame.message == ack and master.state is MasterState.READY


# ---- timers --------------------------------------------------------------------------------
def test_deadman_fires_once_per_silence_and_not_before_armed() -> None:
    dm = Deadman(0.5)
    assert not dm.expired(100.0)  # never fed: nothing to guard
    dm.feed(0.0)
    assert not dm.expired(0.49)
    assert dm.expired(0.5)
    assert not dm.expired(0.9)  # fired once
    dm.feed(1.0)
    assert not dm.expired(1.2)
    assert dm.expired(1.6) and dm.trips == 2
    assert dm.remaining(1.6) == 0.0


def test_heartbeat_schedule() -> None:
    hb = HeartbeatSchedule(0.1)
    assert hb.due(0.0)
    hb.sent(0.0)
    assert not hb.due(0.05) and hb.wait_s(0.05) == pytest.approx(0.05)
    assert hb.due(0.1)
    with pytest.raises(ValueError):
        Deadman(0)


def test_protocol_package_is_sans_io() -> None:
    """No module of protocol/ imports a socket, asyncio, threads or a serial port."""
    import ast
    from pathlib import Path

    import protocol

    banned = {"asyncio", "socket", "selectors", "ssl", "threading", "serial", "trio"}
    for path in Path(protocol.__file__).parent.glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module]
            for name in names:
                assert name.split(".")[0] not in banned, f"{path.name} imports {name}"
