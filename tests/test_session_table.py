"""The link's one state table (`protocol.state`): what each role may send, that both ends judge
every message alike (the client refusing to send exactly what the slave refuses to receive, for
the same reason), and that any violation leaves the connection in ERROR."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from strategies import ack_for, hello_ack, step

from protocol import (
    MAY_SEND,
    ClientSession,
    ConnectionState,
    Direction,
    LocalProtocolError,
    ProtocolError,
    Reason,
    RemoteProtocolError,
    SlaveSession,
    State,
    StepLedger,
    encode_frame,
)
from protocol import messages as m

SID = 0x5EED


SAMPLES: dict[type[m.Message], m.Message] = {
    m.Hello: m.Hello(),
    m.HelloAck: hello_ack(),
    m.Step: step(1),
    m.StepAck: ack_for(step(1)),
    m.Heartbeat: m.Heartbeat(sent_ns=7),
    m.HeartbeatAck: m.HeartbeatAck(sent_ns=7),
    m.Stop: m.Stop(reason="test"),
    m.StatusRequest: m.StatusRequest(),
    m.Status: m.Status(translation_mm=15.0, rotation_deg=0.0),
    m.Error: m.Error(reason=Reason.INTERNAL, detail="test"),
    m.Clamp: m.Clamp(closed=False),
    m.ClampAck: m.ClampAck(closed=False, status=m.AckStatus.DONE),
    m.Reset: m.Reset(),
    m.ResetAck: m.ResetAck(ok=True),
}
UP = (m.Hello, m.Step, m.Heartbeat, m.Stop, m.StatusRequest, m.Error, m.Clamp, m.Reset)
DOWN = (m.HelloAck, m.StepAck, m.HeartbeatAck, m.Status, m.Error, m.ClampAck, m.ResetAck)


# ---- the role table, as docs/protocol.md states it ------------------------------------------
def test_what_each_role_may_send() -> None:
    common = {m.Hello, m.Heartbeat, m.StatusRequest, m.Error}
    assert MAY_SEND[m.Role.MONITOR, Direction.TO_SLAVE] == common
    assert MAY_SEND[m.Role.ADMIN, Direction.TO_SLAVE] == common | {
        m.Stop,
        m.Reset,
        m.ModelCommand,
        m.ModelUpload,
        m.DriveCommand,
    }
    assert MAY_SEND[m.Role.MASTER, Direction.TO_SLAVE] == common | {m.Stop, m.Step, m.Move, m.Clamp}
    assert MAY_SEND[m.Role.MONITOR, Direction.FROM_SLAVE] == {
        m.HelloAck,
        m.HeartbeatAck,
        m.Status,
        m.Error,
    }
    assert m.ResetAck in MAY_SEND[m.Role.ADMIN, Direction.FROM_SLAVE]
    assert m.StepAck in MAY_SEND[m.Role.MASTER, Direction.FROM_SLAVE]


def connected(role: m.Role) -> tuple[ClientSession, SlaveSession]:
    client = ClientSession(SID, role=role)
    slave = SlaveSession(StepLedger())
    (hello,) = slave.receive_data(client.connect())
    assert hello.role is role and slave.role is role
    slave.admit()
    client.receive_data(slave.send(hello_ack()))
    assert client.state is State.READY and slave.state is State.READY
    return client, slave


FORBIDDEN = [
    (role, kind)
    for role in m.Role
    for kind in (m.Step, m.Clamp, m.Stop, m.Reset)
    if kind not in MAY_SEND[role, Direction.TO_SLAVE]
]


@pytest.mark.parametrize(
    ("role", "kind"), FORBIDDEN, ids=[f"{r.name.lower()}-{k.__name__}" for r, k in FORBIDDEN]
)
def test_out_of_role_messages_are_forbidden_at_both_ends(role: m.Role, kind) -> None:
    client, slave = connected(role)
    with pytest.raises(LocalProtocolError) as local:
        client.send(SAMPLES[kind])
    assert local.value.reason is Reason.FORBIDDEN and client.state is State.ERROR
    with pytest.raises(RemoteProtocolError) as remote:
        slave.receive_data(encode_frame(SAMPLES[kind], session_id=slave.nonce, seq=1))
    assert remote.value.reason is Reason.FORBIDDEN and slave.state is State.ERROR
    assert slave.ledger.running is None  # nothing was started


def test_the_slave_never_sends_a_reset_ack_to_a_monitor() -> None:
    _client, slave = connected(m.Role.MONITOR)
    with pytest.raises(LocalProtocolError) as info:
        slave.send(m.ResetAck(ok=True))
    assert info.value.reason is Reason.FORBIDDEN


def test_a_hello_must_claim_the_sessions_own_role() -> None:
    state = ConnectionState(m.Role.MONITOR)
    with pytest.raises(LocalProtocolError) as info:
        state.process(Direction.TO_SLAVE, m.Hello(role=m.Role.MASTER), 0, local=True)
    assert info.value.reason is Reason.BAD_FIELD and state.state is State.ERROR


def test_error_state_is_sticky_and_may_still_say_why() -> None:
    client, slave = connected(m.Role.MASTER)
    with pytest.raises(RemoteProtocolError) as first:
        slave.receive_data(encode_frame(SAMPLES[m.Reset], session_id=slave.nonce))
    # every later frame, however legal, gets the same error back: the connection is over
    with pytest.raises(RemoteProtocolError) as again:
        slave.receive_data(client.send(m.Heartbeat(sent_ns=1)))
    assert again.value is first.value
    with pytest.raises(LocalProtocolError):
        slave.send(m.HeartbeatAck(sent_ns=1))
    data = slave.send(m.Error(reason=first.value.reason, detail=first.value.detail))
    (event,) = client.receive_data(data)
    assert event.error.reason is Reason.FORBIDDEN and client.state is State.CLOSED
    with pytest.raises(LocalProtocolError):
        client.send(m.Heartbeat(sent_ns=2))  # closed by the slave: reconnect to go on
    client.connection_lost()
    assert client.state is State.IDLE


def test_the_client_session_survives_errors_across_reconnects() -> None:
    client, slave = connected(m.Role.MASTER)
    with pytest.raises(LocalProtocolError):
        client.send(m.ResetAck(ok=True))
    assert client.state is State.ERROR
    client.connection_lost()
    slave2 = SlaveSession(slave.ledger)
    slave2.receive_data(client.connect())
    slave2.admit()
    client.receive_data(slave2.send(hello_ack()))
    assert client.state is State.READY


# ---- both ends agree on every message, for any role and any order ---------------------------
def _client_sends(client: ClientSession, slave: SlaveSession, kind) -> None:
    """The client tries to send; the slave must accept what it sent, and refuse what the client
    would not send, for the same reason."""
    msg = SAMPLES[kind]
    if kind is m.Hello:
        if client.state is State.IDLE:  # (a Hello on a live connection is a new connection)
            slave.receive_data(client.connect())
        return
    if slave.state is State.HANDSHAKE:
        return  # the slave would hold it until it answers the Hello (test_session.py)
    seq = client.next_seq if kind in (m.Step, m.Clamp) else 0
    try:
        data = client.send(msg)
    except LocalProtocolError as exc:
        if client.outstanding is not None and kind in (m.Step, m.Clamp):
            return  # stop-and-wait across connections: the client's own bookkeeping
        if slave.state is State.IDLE:
            return  # before a Hello the slave knows no role
        with pytest.raises(ProtocolError) as remote:
            slave.receive_data(encode_frame(msg, session_id=slave.nonce or SID, seq=seq))
        assert remote.value.reason is exc.reason, (kind, exc, remote.value)
        return
    slave.receive_data(data)  # must not raise


def _slave_sends(client: ClientSession, slave: SlaveSession, kind) -> None:
    """The slave tries to send; the client must accept it, or refuse it as the slave did."""
    msg = SAMPLES[kind]
    if slave.state is State.IDLE:
        return  # no Hello yet: nobody to talk to
    seq = slave.executing_seq or 0
    try:
        if kind is m.HelloAck and slave.state is State.HANDSHAKE:
            slave.admit()
        data = slave.send(msg, seq=seq)
    except LocalProtocolError as exc:
        sid = client.session_id if kind is m.HelloAck else (slave.nonce or client.session_id)
        forged = msg.model_copy(update={"session_nonce": 99}) if kind is m.HelloAck else msg
        with pytest.raises(ProtocolError) as remote:
            client.receive_data(encode_frame(forged, session_id=sid, seq=seq))
        assert remote.value.reason is exc.reason, (kind, exc, remote.value)
        return
    client.receive_data(data)  # must not raise


ops = st.lists(st.tuples(st.booleans(), st.integers(0, 7)), max_size=14)


@settings(max_examples=2000)
@given(st.sampled_from(list(m.Role)), st.booleans(), ops)
def test_both_ends_judge_every_message_alike(role: m.Role, handshake: bool, steps) -> None:
    if handshake:  # most sequences are worth starting from READY
        client, slave = connected(role)
    else:
        client, slave = ClientSession(SID, role=role), SlaveSession(StepLedger())
    for up, index in steps:
        if client.state is State.ERROR or slave.state is State.ERROR:
            assert slave.state is State.ERROR or client.state is State.ERROR
            break
        if up:
            _client_sends(client, slave, UP[index % len(UP)])
        else:
            _slave_sends(client, slave, DOWN[index % len(DOWN)])
        if client.state is not State.ERROR and slave.state is not State.ERROR:
            # without a violation both ends are in the same joint state
            assert client.state is slave.state, (client.state, slave.state)


def test_the_role_table_in_the_docs_is_the_code_s() -> None:
    """docs/protocol.md lists what each role may send; it must say what `MAY_SEND` says."""
    import re
    from pathlib import Path

    doc = (Path(__file__).parent.parent / "docs" / "protocol.md").read_text()
    for role in m.Role:
        (row,) = [line for line in doc.splitlines() if line.startswith(f"| `{role.name}` |")]
        may = row.split("|")[3]
        listed = set(re.findall(r"`(\w+)`", may))
        expected = MAY_SEND[role, Direction.TO_SLAVE] - {m.Hello, m.Error}
        assert listed == {k.__name__ for k in expected}, role
