"""Sessions for both ends of the link (sans-IO, in the style of h11): bytes in, typed events out,
bytes to write out of `send`; never a socket. Which message may follow which is decided by the
one table in `protocol.state`; this module adds what is not about message order: the session
binding, the action numbering and the slave's ledger.

Events. Every event is a `Frame` (message, session id, seq, flags) of a more telling type, and
the two ends mirror each other: the slave gets `HelloReceived`, `ExecuteAction` (`QueueAction`
for a look-ahead step behind the running one; `ReplayAck` / `AwaitRunning` for an action it
already has), `Control` and `PeerError`; the client gets `HelloAccepted`, `ActionAcked`,
`Reply` and `PeerError`.

Session binding. A Hello carries the peer's instance id as its header session id; the slave
answers with a fresh nonce in `HelloAck.session_nonce`, and every later frame of the connection,
both ways, carries that nonce as its session id. A frame captured from another connection never
matches: `Reason.STALE_SESSION` when the slave issued that id before, `BAD_SESSION` otherwise.
Frames a peer pipelines right behind its Hello cannot know the nonce yet: the slave holds them
until it has answered the Hello, and accepts the Hello's id on them until the peer's first frame
that carries the nonce. (`ClientSession` itself never pipelines.)

Exactly once. The slave's `StepLedger` outlives connections: a master that reconnects with the
same id and resends its outstanding action gets the cached ack instead of a second move. Once
another master has used the ledger, the earlier id is retired and its Hello is refused
(`STALE_SESSION`), so a captured session cannot run again; a live master whose id was retired
(its link was down while another master worked) goes on under a new id, as a restarted master
does.
"""

from __future__ import annotations

import contextlib
import enum
import random
import secrets
from collections import OrderedDict, deque
from collections.abc import Callable
from typing import Final, cast

from protocol.errors import (
    LocalProtocolError,
    ProtocolError,
    Reason,
    RemoteProtocolError,
    VersionMismatch,
)
from protocol.frame import (
    ERROR_COMPATIBLE_VERSIONS,
    FLAG_REPLAY,
    MAX_FRAME,
    VERSION,
    Frame,
    FrameDecoder,
    encode_frame,
)
from protocol.messages import (
    Clamp,
    ClampAck,
    Error,
    Hello,
    HelloAck,
    Message,
    Move,
    MoveAck,
    Role,
    Step,
    StepAck,
)
from protocol.state import ConnectionState, Direction, State

#: what the master's actions are: one axis's step, a combined step of both axes, the clamp
Action = Step | Move | Clamp
ActionAck = StepAck | MoveAck | ClampAck
_UP, _DOWN = Direction.TO_SLAVE, Direction.FROM_SLAVE
#: bytes a peer may send behind a Hello before it is answered (a resend and a few controls fit)
MAX_HELD_BYTES: Final = 16 * MAX_FRAME

#: the state names of both ends: one machine (`protocol.state.State`) serves both
MasterState = State
SlaveState = State


# -- events ----------------------------------------------------------------------------------
class HelloReceived(Frame):
    """Slave: a peer said Hello. The daemon admits it (`SlaveSession.admit`, after checking the
    claimed `role`) or refuses it (a second master gets `Error(BUSY)`); the ledger is untouched
    until admission."""

    __slots__ = ()

    @property
    def hello(self) -> Hello:
        return cast(Hello, self.message)

    @property
    def role(self) -> Role:
        return self.hello.role


class ExecuteAction(Frame):
    """Slave: a new action; execute it, then `send` its ack with the same seq."""

    __slots__ = ()

    @property
    def action(self) -> Action:
        return cast(Action, self.message)


class QueueAction(Frame):
    """Slave, window 2: a new step behind the running action. The ledger holds it
    (`StepLedger.queued`); the daemon starts it when the running one completes
    (`StepLedger.promote`), or drops it unstarted (`StepLedger.drop_queued`)."""

    __slots__ = ()

    @property
    def action(self) -> Action:
        return cast(Action, self.message)


class AwaitRunning(Frame):
    """Slave: this action is executing (started on an earlier connection); its ack follows."""

    __slots__ = ()


class ReplayAck(Frame):
    """Slave: the action was executed already. This frame is its cached ack (flag REPLAY), to
    be written back as `data`; nothing moves."""

    __slots__ = ()

    @property
    def ack(self) -> ActionAck:
        return cast(ActionAck, self.message)

    @property
    def data(self) -> bytes:
        return encode_frame(
            self.message, session_id=self.session_id, seq=self.seq, flags=self.flags
        )


class Control(Frame):
    """Slave: Heartbeat, Stop, StatusRequest or Reset (the table has checked the role)."""

    __slots__ = ()


class HelloAccepted(Frame):
    """Client: the slave admitted us (`message` is the HelloAck)."""

    __slots__ = ()

    @property
    def hello_ack(self) -> HelloAck:
        return cast(HelloAck, self.message)


class ActionAcked(Frame):
    """Client: the ack of our outstanding action (`replay` if it came from the ledger)."""

    __slots__ = ()

    @property
    def ack(self) -> ActionAck:
        return cast(ActionAck, self.message)


class Reply(Frame):
    """Client: HeartbeatAck, Status or ResetAck."""

    __slots__ = ()


class PeerError(Frame):
    """Either end: the other end sent `Error` and is closing; the session is CLOSED."""

    __slots__ = ()

    @property
    def error(self) -> Error:
        return cast(Error, self.message)


SlaveEvent = (
    HelloReceived | ExecuteAction | QueueAction | ReplayAck | AwaitRunning | Control | PeerError
)
ClientEvent = HelloAccepted | ActionAcked | Reply | PeerError


# -- the connecting end ------------------------------------------------------------------------
def _random_u32() -> int:
    return secrets.randbits(32)


class ClientSession:
    """The connecting end: the master, or (by `role`) a monitor or an admin. It persists across
    reconnects: the sequence counter and the unacknowledged actions survive `connection_lost()`
    so that they can be resent under their own numbers after the next handshake. `window` is
    what the Hello asks for (2: one step of look-ahead); the slave grants at most that
    (`granted_window`)."""

    def __init__(
        self,
        session_id: int,
        *,
        heartbeat_interval_ms: int = 100,
        software: str = "",
        role: Role = Role.MASTER,
        new_session_id: Callable[[], int] = _random_u32,
        window: int = 1,
    ) -> None:
        self.session_id = session_id
        self.window = window
        self.role = role
        self.heartbeat_interval_ms = heartbeat_interval_ms
        self.software = software
        self.next_seq = 1
        self.last_acked_seq = 0
        self.unacked: deque[tuple[int, Action]] = deque()  # oldest first
        self.hello_ack: HelloAck | None = None
        self.nonce: int | None = None  # the slave's, for this connection
        self._new_session_id = new_session_id
        self._superseded = False  # the slave retired our id: take a new one at the next connect
        self._earlier_nonces: deque[int] = deque(maxlen=16)
        self._conn = ConnectionState(role)
        self._decoder = FrameDecoder()

    @property
    def state(self) -> State:
        return self._conn.state

    @property
    def outstanding(self) -> tuple[int, Action] | None:
        """The oldest unacknowledged action (the only one at window 1)."""
        return self.unacked[0] if self.unacked else None

    @property
    def granted_window(self) -> int:
        """The window the slave granted on this connection (1 before its HelloAck)."""
        return self._conn.window

    @property
    def can_send_action(self) -> bool:
        """An action may go now: every unacknowledged one is on this connection and the
        window has room."""
        return (
            self._conn.state in (State.READY, State.OUTSTANDING)
            and len(self._conn.in_flight) == len(self.unacked) < self._conn.window
        )

    # -- connection lifecycle ------------------------------------------------------------------
    def connect(self) -> bytes:
        """A new transport is up: start a fresh connection state and produce the Hello."""
        if self._superseded:
            old = self.session_id
            while self.session_id == old:
                self.session_id = self._new_session_id()
            self._superseded = False
        if self.nonce is not None:
            self._earlier_nonces.append(self.nonce)
        self.nonce = None
        self.hello_ack = None
        self._decoder = FrameDecoder()
        self._conn = ConnectionState(self.role)
        hello = Hello(
            role=self.role,
            last_acked_seq=self.last_acked_seq,
            heartbeat_interval_ms=self.heartbeat_interval_ms,
            software=self.software,
            window=self.window if self.role is Role.MASTER else 1,
        )
        return self._encode(hello)

    def connection_lost(self) -> None:
        self._conn = ConnectionState(self.role)

    # -- sending -------------------------------------------------------------------------------
    def _encode(self, message: Message, seq: int = 0) -> bytes:
        self._conn.process(_UP, message, seq, local=True)
        bound = self.nonce if self.nonce is not None and not isinstance(message, Hello) else None
        return encode_frame(message, session_id=bound or self.session_id, seq=seq)

    def send_action(self, action: Action) -> bytes:
        if not isinstance(action, Action):
            self._conn.fail(Reason.BAD_STATE, f"{type(action).__name__} is no action", local=True)
        if self.unacked and not (
            len(self._conn.in_flight) == len(self.unacked) < self._conn.window
        ):
            self._conn.fail(
                Reason.BAD_STATE, f"action {self.unacked[-1][0]} is unacknowledged", local=True
            )
        seq = self.next_seq
        data = self._encode(action, seq)
        self.next_seq += 1
        self.unacked.append((seq, action))
        return data

    def resend_outstanding(self) -> bytes | None:
        """After a reconnect: send the unacknowledged actions again under their own numbers,
        oldest first (the slave answers what it executed from its ledger)."""
        if not self.unacked:
            return None
        return b"".join(self._encode(action, seq) for seq, action in self.unacked)

    def abandon_unacked(self, next_seq: int) -> list[Action]:
        """The slave lost our ledger (it restarted, or retired our id): drop the actions we
        cannot prove were or were not executed, and go on numbering where the slave now
        stands. Returns them, oldest first."""
        if self._conn.state in (State.OUTSTANDING, State.PIPELINED):
            self._conn.fail(Reason.BAD_STATE, "an action is on the wire", local=True)
        dropped = [action for _seq, action in self.unacked]
        self.unacked.clear()
        self.next_seq = next_seq
        self.last_acked_seq = next_seq - 1
        return dropped

    def abandon_outstanding(self, next_seq: int) -> Action | None:
        """`abandon_unacked`, for a window of 1: the one action dropped, if any."""
        dropped = self.abandon_unacked(next_seq)
        return dropped[0] if dropped else None

    def send(self, message: Message) -> bytes:
        """Any message the table allows our role to send now (actions via `send_action`)."""
        if isinstance(message, Action):
            return self.send_action(message)
        return self._encode(message)

    # -- receiving -----------------------------------------------------------------------------
    def receive_data(self, data: bytes) -> list[ClientEvent]:
        """Bytes from the slave → the events they complete, each checked against the table."""
        if self._conn.state is State.ERROR and self._conn.error is not None:
            raise self._conn.error
        try:
            self._decoder.feed(data)
            out: list[ClientEvent] = []
            while (frame := self._decoder.next_frame()) is not None:
                out.append(self._on_frame(frame))
            return out
        except ProtocolError as exc:
            self._conn.poison(exc)

    def _on_frame(self, frame: Frame) -> ClientEvent:
        msg = frame.message
        if not isinstance(msg, Error):
            self._check_session(frame)
        was = self._conn.state
        self._conn.process(_DOWN, msg, frame.seq, local=False)
        if isinstance(msg, HelloAck):
            if msg.session_nonce == 0:
                self._conn.fail(Reason.BAD_FIELD, "HelloAck without a session nonce", local=False)
            self.nonce = msg.session_nonce
            self.hello_ack = msg
            return HelloAccepted(*frame)
        if isinstance(msg, ActionAck):
            if self.unacked and self.unacked[0][0] == frame.seq:
                self.unacked.popleft()
            self.last_acked_seq = frame.seq
            return ActionAcked(*frame)
        if isinstance(msg, Error):
            if msg.reason is Reason.STALE_SESSION and was is State.HANDSHAKE:
                self._superseded = True
            return PeerError(*frame)
        return Reply(*frame)

    def _check_session(self, frame: Frame) -> None:
        want = self.session_id if isinstance(frame.message, HelloAck) else self.nonce
        if want is None or frame.session_id == want:
            return  # (None: not admitted yet, the table refuses what is early)
        sid = frame.session_id
        stale = sid in self._earlier_nonces
        self._conn.fail(
            Reason.STALE_SESSION if stale else Reason.BAD_SESSION,
            f"frame of session {sid:#010x}, this connection is {want:#010x}",
            local=False,
        )


#: the master daemon's name for it (a monitor or an admin passes `role`)
MasterSession = ClientSession


# -- the slave's ledger ------------------------------------------------------------------------
class Verdict(enum.Enum):
    NEW = "new"  # execute it
    DUPLICATE = "duplicate"  # already executed: replay the cached ack
    RUNNING = "running"  # it is executing now (sent again after a reconnect): wait for it


class StepLedger:
    """What the slave executed for the current master session, kept across that master's
    reconnects, and which sessions it has seen: the master ids it retired and the connection
    nonces it issued (the last `remember` of each), so that their frames are refused as stale.
    Bounded: the last `capacity` acks can be replayed (stop-and-wait needs only the last).

    At a window of 2 it also holds the step `queued` behind the running one: not executed, not
    recorded; `promote` starts it, `drop_queued` forgets it unstarted, so that a resend after a
    reconnect is a new step again (executed once, then)."""

    def __init__(
        self, capacity: int = 256, *, remember: int = 1024, rng: random.Random | None = None
    ) -> None:
        self.capacity = capacity
        self.remember = remember
        self.session_id: int | None = None
        self.last_executed_seq = 0
        self.running: tuple[int, Action] | None = None
        self.queued: tuple[int, Action] | None = None
        self._running_session: int | None = None  # whose action is running
        self._cache: OrderedDict[int, tuple[Action, ActionAck]] = OrderedDict()
        self._retired: OrderedDict[int, None] = OrderedDict()
        self._nonces: OrderedDict[int, None] = OrderedDict()
        self._rng = rng if rng is not None else secrets.SystemRandom()

    def begin(self, session_id: int) -> bool:
        """A master is admitted. Returns True if it resumes the session this ledger holds;
        a master id retired by a later session is refused (`STALE_SESSION`)."""
        if self.session_id == session_id:
            return True
        if session_id in self._retired:
            raise RemoteProtocolError(
                Reason.STALE_SESSION,
                f"session {session_id:#010x} was superseded by a later master session",
            )
        if self.session_id is not None:
            self._remember(self._retired, self.session_id)
        self.session_id = session_id
        self.last_executed_seq = 0
        self._cache.clear()
        self.queued = None
        # an action of an earlier master may still run: it is finished, but never counted in
        # (nor replayed to) this session
        return False

    def issue_nonce(self, *, avoid: int | None = None) -> int:
        """A fresh, non-zero nonce for one admitted connection."""
        while True:
            nonce = self._rng.getrandbits(32)
            if nonce and nonce != avoid and nonce not in self._nonces:
                self._remember(self._nonces, nonce)
                return nonce

    def is_stale(self, session_id: int) -> bool:
        """An id this slave issued or retired before (a frame of an earlier session)."""
        return session_id in self._nonces or session_id in self._retired

    def _remember(self, seen: OrderedDict[int, None], key: int) -> None:
        seen[key] = None
        seen.move_to_end(key)
        while len(seen) > self.remember:
            seen.popitem(last=False)

    def classify(
        self, seq: int, action: Action, *, behind: bool = False
    ) -> tuple[Verdict, ActionAck | None]:
        """What to do with action `seq`. `behind`: it came behind this connection's running
        action, in a window of 2 (NEW then means: queue it)."""
        cached = self._cache.get(seq)
        if cached is not None:
            if cached[0] != action:
                raise RemoteProtocolError(
                    Reason.BAD_FIELD, f"sequence number {seq} reused for a different action"
                )
            return Verdict.DUPLICATE, cached[1]
        if self.running is not None:
            if self._running_session != self.session_id:
                raise RemoteProtocolError(
                    Reason.BAD_STATE, "the previous master's last action is still executing"
                )
            if self.running[0] == seq and self.running[1] == action:
                return Verdict.RUNNING, None
            if behind and self.queued is None and seq == self.running[0] + 1:
                return Verdict.NEW, None
            raise RemoteProtocolError(
                Reason.BAD_STATE, f"action {seq} while {self.running[0]} is executing"
            )
        if seq == self.last_executed_seq + 1:
            return Verdict.NEW, None
        if seq <= self.last_executed_seq:
            raise RemoteProtocolError(Reason.OUT_OF_ORDER, f"action {seq} too old to replay")
        raise RemoteProtocolError(
            Reason.OUT_OF_ORDER, f"action {seq}, expected {self.last_executed_seq + 1}"
        )

    def start(self, seq: int, action: Action) -> None:
        if self.running is not None:
            raise LocalProtocolError(Reason.BAD_STATE, "an action is already running")
        self.running = (seq, action)
        self._running_session = self.session_id

    def enqueue(self, seq: int, action: Action) -> None:
        """Hold the step behind the running action (window 2; `classify` said NEW)."""
        if self.running is None or self.queued is not None or seq != self.running[0] + 1:
            raise LocalProtocolError(Reason.BAD_STATE, f"action {seq} cannot be queued")
        self.queued = (seq, action)

    def promote(self) -> tuple[int, Action] | None:
        """The running action completed: start the queued one, if any (returned)."""
        queued, self.queued = self.queued, None
        if queued is not None:
            self.start(*queued)
        return queued

    def drop_queued(self) -> tuple[int, Action] | None:
        """Forget the queued step unstarted (its master went silent, left or halted)."""
        dropped, self.queued = self.queued, None
        return dropped

    def complete(self, seq: int, ack: ActionAck) -> None:
        """Record the ack of the running action. `SlaveSession.send(ack)` calls this; the
        daemon calls it directly only when no connection waits for the ack (kept for replay)."""
        if self.running is None or self.running[0] != seq:
            raise LocalProtocolError(Reason.BAD_STATE, f"action {seq} is not running")
        action = self.running[1]
        self.running = None
        if self._running_session != self.session_id:
            self.queued = None  # (never another session's: begin() drops it, for certainty)
            return  # an earlier master's action: not part of this session's record
        self.last_executed_seq = seq
        self._cache[seq] = (action, ack)
        while len(self._cache) > self.capacity:
            self._cache.popitem(last=False)

    def cached_ack(self, seq: int) -> ActionAck | None:
        entry = self._cache.get(seq)
        return entry[1] if entry else None


# -- the slave end -----------------------------------------------------------------------------
class SlaveSession:
    """Slave end of one connection. Several may exist (one master, any monitors and admins);
    the ledger is shared and only the admitted master's session touches its record."""

    def __init__(self, ledger: StepLedger) -> None:
        self.ledger = ledger
        self.session_id: int | None = None  # the Hello's: the peer instance (a master's key)
        self.nonce: int | None = None  # ours, for this connection, once admitted
        self._admitted = False
        self._peer_bound = False  # the peer has used the nonce: the Hello's id is stale now
        self._conn = ConnectionState()
        self._decoder = FrameDecoder()

    @property
    def state(self) -> State:
        return self._conn.state

    @property
    def role(self) -> Role | None:
        """The role the peer's Hello claims (None before it): the daemon authorises it."""
        return self._conn.role

    @property
    def executing_seq(self) -> int | None:
        out = self._conn.outstanding
        live = self._conn.state in (State.OUTSTANDING, State.PIPELINED)
        return out[0] if out is not None and live else None

    def awaits_ack(self, seq: int) -> bool:
        return self.executing_seq == seq

    # -- receiving -----------------------------------------------------------------------------
    def receive_data(self, data: bytes) -> list[SlaveEvent]:
        """Bytes from the peer → events. After a Hello, the frames behind it stay buffered
        until the Hello is answered; the next call (with `b""` or more data) delivers them.
        A violation after some events returns those events (never lost) and raises at the
        next call; the connection is in ERROR from the violation on."""
        if self._conn.state is State.ERROR and self._conn.error is not None:
            raise self._conn.error
        events: list[SlaveEvent] = []
        try:
            self._decoder.feed(data)
            while self._conn.state is not State.HANDSHAKE:
                frame = self._decoder.next_frame()
                if frame is None:
                    break
                events.append(self._on_frame(frame))
            if self._conn.state is State.HANDSHAKE and self._decoder.buffered > MAX_HELD_BYTES:
                raise RemoteProtocolError(
                    Reason.BAD_STATE, f"{self._decoder.buffered} B behind an unanswered Hello"
                )
            return events
        except ProtocolError as exc:
            if not events:
                self._conn.poison(exc)
            # the events before the violation stand (an action in them is started in the
            # ledger: it must be executed and acknowledged); the next call raises the error
            with contextlib.suppress(ProtocolError):
                self._conn.poison(exc)
            return events

    def _on_frame(self, frame: Frame) -> SlaveEvent:
        msg = frame.message
        if isinstance(msg, Hello) and self._conn.state is State.IDLE:
            self._conn.process(_UP, msg, frame.seq, local=False)
            self.session_id = frame.session_id
            return HelloReceived(*frame)
        if not isinstance(msg, Error):
            self._check_session(frame)
        self._conn.process(_UP, msg, frame.seq, local=False)
        if isinstance(msg, Action):
            return self._action(frame, msg)
        if isinstance(msg, Error):
            return PeerError(*frame)
        return Control(*frame)

    def _check_session(self, frame: Frame) -> None:
        sid = frame.session_id
        if self.nonce is None:
            return  # no Hello answered yet: the table refuses what is early
        if sid == self.nonce:
            self._peer_bound = True
            return
        if sid == self.session_id and not self._peer_bound:
            return  # pipelined behind the Hello, before the peer knew the nonce
        stale = sid == self.session_id or self.ledger.is_stale(sid)
        self._conn.fail(
            Reason.STALE_SESSION if stale else Reason.BAD_SESSION,
            f"frame of session {sid:#010x}, this connection is {self.nonce:#010x}",
            local=False,
        )

    def _action(self, frame: Frame, action: Action) -> SlaveEvent:
        if self.ledger.session_id != self.session_id:
            self._conn.fail(
                Reason.STALE_SESSION, "another master session holds the ledger", local=False
            )
        behind = self._conn.state is State.PIPELINED
        verdict, ack = self.ledger.classify(frame.seq, action, behind=behind)
        if verdict is Verdict.DUPLICATE:
            assert ack is not None and self.nonce is not None
            self._conn.process(_DOWN, ack, frame.seq, local=True)
            return ReplayAck(ack, self.nonce, frame.seq, FLAG_REPLAY)
        if verdict is Verdict.RUNNING:
            return AwaitRunning(*frame)
        if self.ledger.running is not None:  # a look-ahead step behind the running one
            self.ledger.enqueue(frame.seq, action)
            return QueueAction(*frame)
        self.ledger.start(frame.seq, action)
        return ExecuteAction(*frame)

    # -- admission and sending -----------------------------------------------------------------
    def admit(self) -> bool:
        """Accept the peer that said Hello (after the daemon has authorised its role): issue
        this connection's nonce and, for a master, open or resume its ledger. Returns True
        when a master resumes the session the ledger holds; a retired master id raises
        `STALE_SESSION`."""
        if self._conn.state is not State.HANDSHAKE or self._admitted:
            self._conn.fail(Reason.BAD_STATE, f"admit in {self._conn.state.value}", local=True)
        assert self.session_id is not None
        resumed = False
        if self.role is Role.MASTER:
            try:
                resumed = self.ledger.begin(self.session_id)
            except ProtocolError as exc:
                self._conn.poison(exc)
        self.nonce = self.ledger.issue_nonce(avoid=self.session_id)
        self._admitted = True
        return resumed

    def send(self, message: Message, *, seq: int = 0) -> bytes:
        """Encode a message the table allows now. A HelloAck gets this connection's nonce; an
        action ack is recorded in the ledger (for replay) before it is encoded."""
        if isinstance(message, HelloAck) and self._conn.state is State.HANDSHAKE:
            if not self._admitted:
                self._conn.fail(Reason.BAD_STATE, "HelloAck before admit()", local=True)
            message = message.model_copy(update={"session_nonce": self.nonce})
        self._conn.process(_DOWN, message, seq, local=True)
        if isinstance(message, ActionAck):
            try:
                self.ledger.complete(seq, message)
            except ProtocolError as exc:
                self._conn.poison(exc)
        if isinstance(message, HelloAck) or self.nonce is None:
            session_id = self.session_id or 0
        else:
            session_id = self.nonce
        return encode_frame(message, session_id=session_id, seq=seq)


def error_frame(
    reason: Reason, detail: str, session_id: int = 0, *, cause: ProtocolError | None = None
) -> bytes:
    """An Error frame for a connection whose session may be unusable (decoder poisoned). A
    refusal of a peer of another protocol version (`cause`) goes in that peer's version when
    its Error layout is ours, so that it can read why."""
    version = VERSION
    if isinstance(cause, VersionMismatch) and cause.peer_version in ERROR_COMPATIBLE_VERSIONS:
        version = cause.peer_version
    return encode_frame(
        Error(reason=reason, detail=detail[:500]), session_id=session_id or 0, version=version
    )
