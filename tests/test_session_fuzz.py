"""Any frame sequence a peer can send to an admitted slave session: nothing escapes but a typed
`ProtocolError`, a violation leaves the session in ERROR for good, and an action is executed
only when the table, the session binding and the ledger all allow it."""

from __future__ import annotations

import random

from hypothesis import given, settings
from hypothesis import strategies as st
from strategies import any_message

from protocol import (
    ClientSession,
    ExecuteAction,
    PeerError,
    ProtocolError,
    ReplayAck,
    SlaveSession,
    State,
    StepLedger,
    encode_frame,
)
from protocol.messages import Clamp, Role, Step
from tools.chaos.fuzz import done_ack, hello_ack

HELLO_ID = 0x1D


# mostly well-formed actions with plausible numbers, so that some get through
actions = st.one_of(
    st.builds(Clamp, closed=st.booleans()),
    st.builds(
        Step, axis=st.sampled_from([0, 1]), delta_mu=st.floats(-5, 5), target_mu=st.floats(0, 100)
    ),
)
frames = st.lists(
    st.tuples(
        st.one_of(actions, actions, actions, any_message),
        st.sampled_from(["nonce", "nonce", "nonce", "hello", "other"]),
        st.one_of(st.just("next"), st.just("next"), st.just("same"), st.integers(0, 6)),
    ),
    max_size=16,
)


@settings(max_examples=400)
@given(st.sampled_from([Role.MASTER, Role.MASTER, Role.MONITOR, Role.ADMIN]), frames)
def test_no_frame_sequence_escapes_the_table(role: Role, sequence) -> None:
    ledger = StepLedger(rng=random.Random(0))
    client = ClientSession(HELLO_ID, role=role)
    slave = SlaveSession(ledger)
    slave.receive_data(client.connect())
    slave.admit()
    slave.send(hello_ack())
    bound = False  # has the peer used the nonce yet?
    for message, which, number in sequence:
        last = ledger.last_executed_seq
        seq = last + 1 if number == "next" else last if number == "same" else number
        sid = {"nonce": slave.nonce, "hello": HELLO_ID, "other": 0xBAD}[which]
        if which == "other" and sid == slave.nonce:
            continue
        try:
            events = slave.receive_data(encode_frame(message, session_id=sid, seq=seq))
        except ProtocolError as exc:
            assert slave.state is State.ERROR
            try:
                slave.receive_data(b"")
            except ProtocolError as again:
                assert again is exc  # sticky: the connection is over
            else:
                raise AssertionError("a failed session accepted more data") from exc
            return
        # the Hello's id is accepted only until the peer has used the nonce
        hello_ok = which == "hello" and not bound
        bound = bound or which == "nonce"
        for event in events:
            if isinstance(event, ExecuteAction):
                assert role is Role.MASTER
                assert which == "nonce" or hello_ok
                assert event.seq == last + 1 and ledger.running == (event.seq, event.action)
                slave.send(done_ack(event.action, at_mu=0.0), seq=event.seq)
                assert ledger.last_executed_seq == event.seq
            elif isinstance(event, ReplayAck):
                assert event.seq <= ledger.last_executed_seq
            # only an Error is taken from any session id (the sender may have none left)
            assert which != "other" or isinstance(event, PeerError)
