"""The link's state machine: one table for both ends, both directions and every role (in the
style of h11's `_state.py`).

Rule 1: every rule about which message may follow which lives here, in `RULES`; the sessions in
`protocol.session` add only what is not about message order (session ids, the slave's ledger).
Rule 2: this module does not know which end it runs in. The client session checks what it
sends, and the slave session what it receives, against the same table, so neither end can be
laxer than the other, and a peer that breaks a rule is refused for the same reason the local end
would have refused to send it.

A connection has one joint state, seen alike by both ends (stop-and-wait couples them):

    IDLE --Hello--> HANDSHAKE --HelloAck--> READY --an action--> OUTSTANDING --its ack--> READY
    (an action: a Step, a combined Move or a Clamp)
    HANDSHAKE, READY, OUTSTANDING --Error--> CLOSED;  any violation --> ERROR (sticky: close)

With a window of 2 (asked in the Hello, granted in the HelloAck: `LOOKAHEAD_RULES`), one Step
may follow the outstanding action before its ack, and the acks come back in order:

    OUTSTANDING --Step/Move--> PIPELINED --the first one's ack--> OUTSTANDING

Which messages a peer may send depends on the role its Hello claims (`MAY_SEND`): a monitor only
observes, an admin may also halt and clear a fault but never moves, the master moves.
"""

from __future__ import annotations

import enum
from collections import deque
from typing import Final, NoReturn

from protocol.errors import LocalProtocolError, ProtocolError, Reason, RemoteProtocolError
from protocol.messages import (
    Clamp,
    ClampAck,
    DriveCommand,
    DriveCommandAck,
    Error,
    Heartbeat,
    HeartbeatAck,
    Hello,
    HelloAck,
    Message,
    ModelCommand,
    ModelCommandAck,
    ModelUpload,
    ModelUploadAck,
    Move,
    MoveAck,
    Reset,
    ResetAck,
    Role,
    Status,
    StatusRequest,
    Step,
    StepAck,
    Stop,
)


class State(enum.Enum):
    IDLE = "idle"  # no Hello yet (a client: not connected)
    HANDSHAKE = "handshake"  # Hello sent, HelloAck not yet
    READY = "ready"
    OUTSTANDING = "outstanding"  # one action (Step, Move or Clamp) sent, its ack not yet
    PIPELINED = "pipelined"  # window 2: a Step or Move sent behind the outstanding action
    CLOSED = "closed"  # an Error was exchanged; reconnect to go on
    ERROR = "error"  # a violation was detected; the connection must close
    # the master's earlier names for the first two (aliases: the same members)
    DISCONNECTED = "idle"
    AWAIT_HELLO_ACK = "handshake"


class Direction(enum.Enum):
    TO_SLAVE = "to_slave"  # sent by the peer (master, monitor or admin)
    FROM_SLAVE = "from_slave"


_ALL: Final = (Role.MASTER, Role.MONITOR, Role.ADMIN)
_LIVE: Final = (State.READY, State.OUTSTANDING, State.PIPELINED)
_OPEN: Final = (State.HANDSHAKE, State.READY, State.OUTSTANDING, State.PIPELINED)
_BOTH: Final = (Direction.TO_SLAVE, Direction.FROM_SLAVE)
_UP, _DOWN = Direction.TO_SLAVE, Direction.FROM_SLAVE
_MASTER, _ADMIN = (Role.MASTER,), (Role.ADMIN,)

#: (states, peer roles, directions, message, next state; None = unchanged)
Rule = tuple[
    tuple[State, ...], tuple[Role, ...], tuple[Direction, ...], type[Message], State | None
]
RULES: Final[tuple[Rule, ...]] = (
    ((State.IDLE,), _ALL, (_UP,), Hello, State.HANDSHAKE),
    ((State.HANDSHAKE,), _ALL, (_DOWN,), HelloAck, State.READY),
    ((State.READY,), _MASTER, (_UP,), Step, State.OUTSTANDING),
    ((State.READY,), _MASTER, (_UP,), Clamp, State.OUTSTANDING),
    ((State.READY,), _MASTER, (_UP,), Move, State.OUTSTANDING),  # both axes at once
    ((State.OUTSTANDING,), _MASTER, (_DOWN,), StepAck, State.READY),
    ((State.OUTSTANDING,), _MASTER, (_DOWN,), ClampAck, State.READY),
    ((State.OUTSTANDING,), _MASTER, (_DOWN,), MoveAck, State.READY),
    (_LIVE, _ALL, (_UP,), Heartbeat, None),
    (_LIVE, _ALL, (_DOWN,), HeartbeatAck, None),
    (_LIVE, _ALL, (_UP,), StatusRequest, None),
    (_LIVE, _ALL, (_DOWN,), Status, None),
    (_LIVE, (Role.MASTER, Role.ADMIN), (_UP,), Stop, None),
    (_LIVE, _ADMIN, (_UP,), Reset, None),
    (_LIVE, _ADMIN, (_DOWN,), ResetAck, None),
    (_LIVE, _ADMIN, (_UP,), ModelCommand, None),  # the slave's model store (rcs model, calibrate)
    (_LIVE, _ADMIN, (_DOWN,), ModelCommandAck, None),
    (_LIVE, _ADMIN, (_UP,), ModelUpload, None),
    (_LIVE, _ADMIN, (_DOWN,), ModelUploadAck, None),
    (_LIVE, _ADMIN, (_UP,), DriveCommand, None),  # rcs home / rcs zero through the slave
    (_LIVE, _ADMIN, (_DOWN,), DriveCommandAck, None),
    (_OPEN, _ALL, _BOTH, Error, State.CLOSED),
    ((State.ERROR,), _ALL, _BOTH, Error, None),  # say why before closing
)

#: what a window of 2 adds: one step (a Step or a combined Move) of look-ahead behind the
#: outstanding action (never a Clamp: the clamp changes only with nothing in flight), its
#: predecessor's ack first
LOOKAHEAD_RULES: Final[tuple[Rule, ...]] = (
    ((State.OUTSTANDING,), _MASTER, (_UP,), Step, State.PIPELINED),
    ((State.OUTSTANDING,), _MASTER, (_UP,), Move, State.PIPELINED),
    ((State.PIPELINED,), _MASTER, (_DOWN,), StepAck, State.OUTSTANDING),
    ((State.PIPELINED,), _MASTER, (_DOWN,), ClampAck, State.OUTSTANDING),
    ((State.PIPELINED,), _MASTER, (_DOWN,), MoveAck, State.OUTSTANDING),
)

TransitionKey = tuple[State, Role, Direction, type[Message]]


def _transitions(rules: tuple[Rule, ...]) -> dict[TransitionKey, State]:
    return {
        (state, role, direction, kind): nxt or state
        for states, roles, directions, kind, nxt in rules
        for state in states
        for role in roles
        for direction in directions
    }


TRANSITIONS: Final[dict[TransitionKey, State]] = _transitions(RULES)
#: the table in force for each window the handshake can agree (1 until the HelloAck)
TRANSITIONS_BY_WINDOW: Final[dict[int, dict[TransitionKey, State]]] = {
    1: TRANSITIONS,
    2: _transitions(RULES + LOOKAHEAD_RULES),
}

#: what each role may send (or be sent) in some state: anything else is `Reason.FORBIDDEN`
MAY_SEND: Final[dict[tuple[Role, Direction], frozenset[type[Message]]]] = {
    (role, direction): frozenset(
        kind for (_s, r, d, kind) in TRANSITIONS if r is role and d is direction
    )
    for role in _ALL
    for direction in _BOTH
}

ACK_FOR: Final[dict[type[Message], type[Message]]] = {
    Step: StepAck,
    Clamp: ClampAck,
    Move: MoveAck,
}
_ACKS: Final = frozenset(ACK_FOR.values())


class ConnectionState:
    """The joint state of one connection and its unacknowledged actions (one, or two at a
    window of 2). `role` is the peer's (a client knows its own; the slave learns it from the
    Hello); `window` is 1 until a HelloAck grants more."""

    __slots__ = ("asked_window", "error", "in_flight", "role", "state", "window")

    def __init__(self, role: Role | None = None) -> None:
        self.role = role
        self.state = State.IDLE
        self.in_flight: deque[tuple[int, type[Message]]] = deque()  # (seq, the action's type)
        self.error: ProtocolError | None = None
        self.asked_window = 1
        self.window = 1

    @property
    def outstanding(self) -> tuple[int, type[Message]] | None:
        """The oldest unacknowledged action: the next ack must be its."""
        return self.in_flight[0] if self.in_flight else None

    def process(self, direction: Direction, message: Message, seq: int, *, local: bool) -> State:
        """Apply one message (sent if `local`, else received); a violation raises a
        `LocalProtocolError` or `RemoteProtocolError` and leaves the connection in ERROR."""
        kind = type(message)
        if isinstance(message, Hello):
            if self.role is None:
                self.role = message.role
            elif message.role is not self.role:
                self.fail(Reason.BAD_FIELD, f"Hello claims {message.role.name}", local=local)
        role = self.role
        if role is None:
            self.fail(Reason.BAD_STATE, f"{kind.__name__} before Hello", local=local)
        nxt = TRANSITIONS_BY_WINDOW[self.window].get((self.state, role, direction, kind))
        if nxt is None:
            if self.state is State.ERROR:
                self.fail(Reason.BAD_STATE, f"{kind.__name__} after {self.error}", local=local)
            if kind not in MAY_SEND[role, direction] and any(
                kind in MAY_SEND[other, direction] for other in _ALL
            ):
                who = f"a {role.name.lower()}"
                what = f"{who} may not send" if direction is _UP else f"{who} is never sent"
                self.fail(Reason.FORBIDDEN, f"{what} {kind.__name__}", local=local)
            if kind not in MAY_SEND[role, direction]:
                where = "to" if direction is _UP else "from"
                self.fail(
                    Reason.BAD_STATE, f"{kind.__name__} never goes {where} the slave", local=local
                )
            self.fail(Reason.BAD_STATE, f"{kind.__name__} in state {self.state.value}", local=local)
        if isinstance(message, Hello):
            self.asked_window = message.window
        elif isinstance(message, HelloAck):
            if message.window > self.asked_window:
                self.fail(
                    Reason.BAD_FIELD,
                    f"window {message.window} granted, {self.asked_window} asked",
                    local=local,
                )
            self.window = message.window
        if kind in ACK_FOR:
            if self.in_flight and seq != self.in_flight[-1][0] + 1:
                last = self.in_flight[-1][0]
                self.fail(Reason.OUT_OF_ORDER, f"action {seq} behind {last}", local=local)
            self.in_flight.append((seq, kind))
        elif kind in _ACKS:
            assert self.in_flight  # OUTSTANDING and PIPELINED imply it
            want_seq, action = self.in_flight[0]
            if seq != want_seq:
                self.fail(
                    Reason.OUT_OF_ORDER, f"ack for {seq}, outstanding {want_seq}", local=local
                )
            if ACK_FOR[action] is not kind:
                self.fail(
                    Reason.BAD_STATE, f"{kind.__name__} for {action.__name__} {seq}", local=local
                )
            self.in_flight.popleft()
        self.state = nxt
        return nxt

    def fail(self, reason: Reason, detail: str, *, local: bool) -> NoReturn:
        """Record a violation and raise it; the connection stays in ERROR."""
        cls = LocalProtocolError if local else RemoteProtocolError
        self.poison(cls(reason, detail))

    def poison(self, exc: ProtocolError) -> NoReturn:
        """Enter ERROR because of `exc` (raised here, or by the decoder or the ledger)."""
        self.state = State.ERROR
        if self.error is None:
            self.error = exc
        raise exc
