"""The slave's server: one master at a time (a second master gets `Error(BUSY)` and is closed,
the first is untouched), monitors up to a bound, a deadman that halts the drives when the master
falls silent — and then closes and forgets that master, so a pulled cable cannot lock the robot
— and stop-and-wait execution through the `StepExecutor`, or, when the master asks for a window
of 2 and `link.max_window` allows it, one step of look-ahead: the step queued behind the running
one starts when that one completes, without a round trip, and is dropped unstarted when the
master goes silent, leaves or halts (docs/protocol.md, "Look-ahead").

Who may do what (docs/protocol.md, threat model): on TCP with mutual TLS the role is the one the
peer's certificate names (subject OU); on plaintext TCP (loopback mode only, by configuration)
master and monitor roles only; on the local Unix admin socket (file permissions decide who may
connect) any role. Connections that do not finish the handshake quickly are closed, and their
number is bounded; monitors are rate-limited and a flood is cut off."""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import socket
import ssl
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import structlog

from firmware_shims.daemon.tls import (
    AmbiguousRole,
    peer_names,
    peer_role,
    require_loopback_bound,
)
from firmware_shims.drive import DriveFault
from protocol.errors import ProtocolError, Reason, RemoteProtocolError
from protocol.messages import (
    ADMIN_REQUESTS,
    MAX_WINDOW,
    AckReason,
    AckStatus,
    Axis,
    Clamp,
    ClampAck,
    DriveAction,
    DriveCommand,
    DriveCommandAck,
    Heartbeat,
    HeartbeatAck,
    HelloAck,
    ModelAction,
    ModelCommand,
    ModelCommandAck,
    ModelUpload,
    ModelUploadAck,
    Reset,
    ResetAck,
    Role,
    Status,
    StatusRequest,
    Step,
    StepAck,
    Stop,
)
from protocol.session import (
    AwaitRunning,
    Control,
    ExecuteAction,
    HelloReceived,
    PeerError,
    QueueAction,
    ReplayAck,
    SlaveEvent,
    SlaveSession,
    StepLedger,
    error_frame,
)
from protocol.timers import Deadman
from slave_daemon.compensation.admin import ModelAdmin
from slave_daemon.executor import ReferenceRefused, StepExecutor

log = structlog.get_logger("slave.server")
EXTRA_JSON_MAX = 1500


def _fit_json(extra: dict, limit: int) -> str:
    """Compact JSON within `limit` characters: drop the largest sections rather than cut text."""
    extra = dict(extra)
    while True:
        text = json.dumps(extra, default=str, separators=(",", ":"))
        if len(text) <= limit or not extra:
            return text if len(text) <= limit else "{}"
        biggest = max(extra, key=lambda k: len(json.dumps(extra[k], default=str)))
        extra[biggest] = "omitted (too long for one Status frame)"


#: roles in order of privilege: a credential allows its own role and those below it
ROLE_RANK = {Role.MONITOR: 0, Role.MASTER: 1, Role.ADMIN: 2}
ROLE_OF_CERT = {"monitor": Role.MONITOR, "master": Role.MASTER, "admin": Role.ADMIN}


@dataclass(eq=False)
class Connection:
    session: SlaveSession
    writer: asyncio.StreamWriter
    peer: str
    log: structlog.typing.FilteringBoundLogger
    transport: str = "plaintext"  # "tls", "plaintext" or "unix"
    ceiling: Role = Role.MASTER  # the highest role this connection's credentials allow
    role: Role | None = None  # once admitted
    overflow: bool = False  # admitted past every slot: Stop and Status only
    opened_at: float = 0.0
    tokens: float = 0.0  # StatusRequest budget
    tokens_at: float = 0.0
    over_budget: int = 0
    refused_in_bite: int = 0  # StatusRequests refused since the connection was last throttled

    def send(self, data: bytes) -> None:
        if not self.writer.is_closing():
            self.writer.write(data)

    def abort(self) -> None:
        """Close without waiting for the peer (it may be gone: no FIN will come)."""
        transport = self.writer.transport
        if transport is not None and not transport.is_closing():
            transport.abort()


@dataclass
class LinkStats:
    connections: int = 0
    refused_busy: int = 0
    frames_rejected: int = 0
    steps_replayed: int = 0
    steps_queued: int = 0  # look-ahead steps held behind a running one
    queued_dropped: int = 0  # ... dropped unstarted (master silent, gone or halted)
    deadman_trips: int = 0
    silent_masters_closed: int = 0
    handshake_timeouts: int = 0
    pending_evicted: int = 0
    unauthorised: int = 0
    status_throttled: int = 0
    floods_cut: int = 0
    overflow_admitted: int = 0  # admin / local connections past their slots (Stop, Status)
    idle_closed: int = 0
    hellos_held: int = 0  # new master sessions held while the previous one could resume
    actions_abandoned: int = 0  # started, then failed unexecuted (their batch broke the rules)
    watchdog_failed: int = 0  # running actions the watchdog failed (orphaned or hung)
    last_error: str = ""
    reasons: dict[str, int] = field(default_factory=dict)


class SlaveServer:
    def __init__(
        self,
        executor: StepExecutor,
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        link_timeout_s: float = 0.5,
        ssl_context: ssl.SSLContext | None = None,
        peer_name: str | None = None,
        max_monitors: int = 4,
        extra_status: Callable[[], dict] | None = None,
        handshake_timeout_s: float = 1.0,
        max_pending: int = 16,
        status_rate_hz: float = 50.0,
        status_burst: int = 20,
        monitor_idle_s: float = 60.0,
        admin_socket: str | None = None,
        admin_socket_mode: int = 0o660,
        models: ModelAdmin | None = None,
        max_window: int = MAX_WINDOW,
        max_local: int = 8,
        max_overflow: int = 8,
        admin_idle_s: float = 30.0,
        action_timeout_s: float = 120.0,
    ) -> None:
        self.executor = executor
        self.max_window = max(1, min(max_window, MAX_WINDOW))
        self.host = host
        self.port = port
        self.ssl_context = ssl_context
        self.peer_name = peer_name
        self.max_monitors = max_monitors
        self.extra_status = extra_status or dict  # more sections for Status (force sensor)
        self.models = models  # the model store and activation (rcs model, rcs calibrate)
        self.ledger = StepLedger()
        self.deadman = Deadman(link_timeout_s)
        self.stats = LinkStats()
        self.handshake_timeout_s = handshake_timeout_s
        self.max_pending = max_pending
        self.status_rate_hz = status_rate_hz
        self.status_burst = status_burst
        self.monitor_idle_s = monitor_idle_s
        self.admin_idle_s = admin_idle_s
        self.max_local = max_local  # slots of the admin socket, apart from the TCP monitors'
        self.max_overflow = max_overflow
        self.action_timeout_s = action_timeout_s
        self.admin_socket = admin_socket
        self.admin_socket_mode = admin_socket_mode
        self.master: Connection | None = None
        self.monitors: set[Connection] = set()  # observers on TCP (monitor, admin certificate)
        self.local: set[Connection] = set()  # observers on the admin socket
        self.overflow: list[Connection] = []  # past their slots: Stop and Status, oldest first
        self._master_left_at: float | None = None  # when the ledger's master was last seen
        self._orphan_since: float | None = None  # a running action no task executes
        self.pending: list[Connection] = []  # accepted, not yet past the handshake
        self._unix_server: asyncio.base_events.Server | None = None
        self._status_cache: tuple[float, Status] | None = None
        self._server: asyncio.base_events.Server | None = None
        self._tasks: set[asyncio.Task] = set()
        self._running: asyncio.Task | None = None
        self._queue_stopped: str | None = None  # a Stop came while a step was queued: why
        self._started = time.monotonic()

    # -- lifecycle -----------------------------------------------------------------------------
    async def bind(self) -> int:
        """Bind the port (and the admin socket) without accepting yet: a port in use is found
        before any hardware is opened."""
        if self._server is not None:
            return self.port
        tls = self.ssl_context is not None
        try:
            self._server = await asyncio.start_server(
                lambda r, w: self._handle(r, w, "tls" if tls else "plaintext"),
                self.host,
                self.port,
                ssl=self.ssl_context,
                ssl_handshake_timeout=self.handshake_timeout_s if tls else None,
                start_serving=False,
            )
        except OSError as exc:
            raise OSError(f"link {self.host}:{self.port}: {exc.strerror or exc}") from exc
        if not tls:
            try:
                require_loopback_bound("link.host", self._server.sockets)
            except OSError:
                self._server.close()
                self._server = None
                raise
        self.port = self._server.sockets[0].getsockname()[1]
        if self.admin_socket:
            await self._start_admin_socket(self.admin_socket)
        return self.port

    async def start(self) -> int:
        """Accept connections (binding first if `bind()` was not called)."""
        await self.bind()
        assert self._server is not None
        await self._server.start_serving()
        if self._unix_server is not None:
            await self._unix_server.start_serving()
        tls = self.ssl_context is not None
        self._spawn(self._deadman_loop())
        log.info(
            "listening", host=self.host, port=self.port, tls=tls, admin_socket=self.admin_socket
        )
        return self.port

    async def _start_admin_socket(self, path: str) -> None:
        sock_path = Path(path)
        if sock_path.is_socket():
            sock_path.unlink()  # a stale socket of an earlier run (the port bind is the lock)
        try:
            self._unix_server = await asyncio.start_unix_server(
                lambda r, w: self._handle(r, w, "unix"), path=path, start_serving=False
            )
            os.chmod(path, self.admin_socket_mode)
        except OSError as exc:
            raise OSError(f"link.admin_socket {path}: {exc.strerror or exc}") from exc

    async def close(self) -> None:
        if self._server is not None:
            self._server.close()
        if self._unix_server is not None:
            self._unix_server.close()
            with contextlib.suppress(OSError):
                os.unlink(str(self.admin_socket))
        self._drop_queued("shutdown")
        for conn in [self.master, *self.monitors, *self.local, *self.overflow, *self.pending]:
            if conn is not None:
                conn.writer.close()
        if self._running is not None:
            await asyncio.wait([self._running], timeout=5.0)
        for task in self._tasks:
            task.cancel()
        await self.executor.halt("shutdown")

    def _spawn(self, coro) -> asyncio.Task:
        task = asyncio.create_task(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
        return task

    # -- deadman -------------------------------------------------------------------------------
    async def _deadman_loop(self) -> None:
        period = min(0.02, self.deadman.timeout_s / 5)
        while True:
            await asyncio.sleep(period)
            now = time.monotonic()
            if self.deadman.expired(now):
                self.stats.deadman_trips += 1
                master = self.master
                log.warning(
                    "deadman",
                    timeout_s=self.deadman.timeout_s,
                    master_connected=master is not None,
                    action="halt" + (", close the silent master" if master else ""),
                )
                self._drop_queued("deadman")  # before the halt: it must never start
                await self.executor.halt("deadman")
                if master is not None and self.master is master:
                    # halted, closed and forgotten: the next master is admitted at once, and
                    # its resend of the outstanding step is answered from the ledger
                    self.stats.silent_masters_closed += 1
                    self._forget_master(master)
                    master.abort()
            self._watch_running(now)
            for conn in [c for c in self.pending if now - c.opened_at > self.handshake_timeout_s]:
                self.stats.handshake_timeouts += 1
                conn.log.info("handshake_timeout", after_s=self.handshake_timeout_s, action="close")
                self.pending.remove(conn)
                conn.abort()

    # -- connections ---------------------------------------------------------------------------
    def _credentials(self, conn: Connection, writer: asyncio.StreamWriter) -> None:
        """What the transport proves about the peer: the ceiling of the roles it may take."""
        if conn.transport == "unix":
            conn.ceiling = Role.ADMIN  # the socket's file permissions let it connect
            cred = writer.get_extra_info("socket")
            with contextlib.suppress(OSError, AttributeError):
                creds = cred.getsockopt(
                    socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i")
                )
                pid, uid, gid = struct.unpack("3i", creds)
                conn.peer = f"unix:pid={pid},uid={uid},gid={gid}"
                conn.log = log.bind(peer=conn.peer)
            return
        if conn.transport == "plaintext":
            conn.ceiling = Role.MASTER  # loopback mode: no administration on plaintext TCP
            return
        cert = writer.get_extra_info("peercert")
        if self.peer_name:
            names = peer_names(cert)
            if self.peer_name not in names:
                raise RemoteProtocolError(
                    Reason.UNAUTHORISED, f"peer certificate names {sorted(names)}"
                )
        try:
            role = peer_role(cert)
        except AmbiguousRole as exc:
            self.stats.unauthorised += 1
            raise RemoteProtocolError(Reason.UNAUTHORISED, str(exc)) from exc
        if role is None:
            conn.log.warning(
                "certificate_without_role",
                hint="issue it with OU=master, OU=monitor or OU=admin",
                action="monitor only",
            )
        conn.ceiling = ROLE_OF_CERT.get(role or "monitor", Role.MONITOR)

    async def _handle(
        self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, transport: str
    ) -> None:
        name = writer.get_extra_info("peername")
        peer = "{}:{}".format(*name[:2]) if isinstance(name, tuple) else transport
        conn = Connection(
            SlaveSession(self.ledger),
            writer,
            peer,
            log.bind(peer=peer),
            transport=transport,
            opened_at=time.monotonic(),
        )
        self.stats.connections += 1
        self._admit_pending(conn)
        try:
            self._credentials(conn, writer)
            while True:
                try:
                    async with asyncio.timeout(self._read_timeout(conn)):
                        data = await reader.read(self._read_size(conn))
                except TimeoutError:
                    if conn.role is not Role.MASTER:
                        self.stats.idle_closed += conn.role is not None
                        conn.log.info("idle", role=getattr(conn.role, "name", None), action="close")
                        break
                    continue  # the master's silence is the deadman's to judge
                if not data:
                    break
                events = conn.session.receive_data(data)
                while events:
                    await self._on_events(conn, events)
                    events = conn.session.receive_data(b"")  # held behind the Hello; or the error
                await writer.drain()
                await self._throttle(conn)
        except ProtocolError as exc:
            self._refuse(conn, exc.reason, exc.detail)
        except (ConnectionError, ssl.SSLError) as exc:
            conn.log.info("connection_error", error=str(exc))
        finally:
            if conn in self.pending:
                self.pending.remove(conn)
            if self.master is conn:
                self._forget_master(conn)
            self.monitors.discard(conn)
            self.local.discard(conn)
            if conn in self.overflow:
                self.overflow.remove(conn)
            writer.close()

    @staticmethod
    def _read_size(conn: Connection) -> int:
        """Observers are read in small bites: a flood is decoded a little at a time, never in
        one long burst that would hold up a step."""
        return 65536 if conn.role is Role.MASTER or conn.role is None else 512

    async def _throttle(self, conn: Connection) -> None:
        """An observer out of its status budget is not read until it has earned a request
        again: the kernel's buffers fill and TCP flow control slows the peer, at no cost here."""
        if conn.role in (Role.MONITOR, Role.ADMIN) and conn.tokens < 1.0:
            owed = conn.refused_in_bite + 1.0 - conn.tokens  # what it asked beyond its budget
            conn.refused_in_bite = 0
            await asyncio.sleep(min(0.25, owed / self.status_rate_hz))

    def _read_timeout(self, conn: Connection) -> float:
        """How long a connection may send nothing: the master's silence is the deadman's, an
        observer's closes it (past its slots, soon)."""
        if conn.role is None:
            return self.handshake_timeout_s
        if conn.role is Role.MASTER:
            return self.deadman.timeout_s
        idle = self.monitor_idle_s if conn.role is Role.MONITOR else self.admin_idle_s
        return min(idle, 4 * self.handshake_timeout_s) if conn.overflow else idle

    def _admit_pending(self, conn: Connection) -> None:
        """Count a new connection as pending; past the bound the oldest pending one goes (none
        of them has proved anything yet, and a real master says Hello at once)."""
        self.pending.append(conn)
        local = conn.transport == "unix"  # a TCP flood never evicts the admin socket's
        while sum((c.transport == "unix") == local for c in self.pending) > self.max_pending:
            oldest = next(c for c in self.pending if (c.transport == "unix") == local)
            self.pending.remove(oldest)
            self.stats.pending_evicted += 1
            oldest.log.info("pending_evicted", pending=self.max_pending, action="close")
            oldest.abort()

    def _drop_queued(self, why: str) -> None:
        """The look-ahead step, if one is queued, never starts: its master is silent or gone
        (without an ack: a resend after a reconnect is a new step again)."""
        dropped = self.ledger.drop_queued()
        if dropped is not None:
            self.stats.queued_dropped += 1
            log.warning("queued_step_dropped", seq=dropped[0], why=why, moved=False)

    def _forget_master(self, conn: Connection) -> None:
        self._drop_queued("master disconnected")
        self.master = None
        self._master_left_at = time.monotonic()
        if self.models is not None:
            self.models.master_left()
        idle = self.ledger.running is None
        if idle:  # nothing moving: nothing for the deadman to stop
            self.deadman.disarm()
        conn.log.info("master_disconnected", moving=not idle)

    async def _on_events(self, conn: Connection, events: list[SlaveEvent]) -> None:
        """Handle a batch in order. If one of them breaks a rule, the actions decoded behind
        it (already started or queued in the ledger) are failed unexecuted, never left
        running; then the error closes the connection."""
        for i, event in enumerate(events):
            try:
                await self._on_event(conn, event)
            except ProtocolError:
                self._abandon(events[i + 1 :], "the connection broke the protocol before it")
                raise

    def _abandon(self, events: list[SlaveEvent], why: str) -> None:
        for event in events:
            if isinstance(event, QueueAction):
                self._drop_queued(why)
            elif isinstance(event, ExecuteAction) and self._running_seq() == event.seq:
                self.stats.actions_abandoned += 1
                log.warning("action_abandoned", seq=event.seq, why=why, moved=False)
                self._deliver(event.seq, self._refusal(event.action, f"not started: {why}"))

    def _running_seq(self) -> int | None:
        return self.ledger.running[0] if self.ledger.running is not None else None

    def _refusal(self, action: Step | Clamp, detail: str) -> StepAck | ClampAck:
        """The ack of an action refused without touching the robot."""
        if isinstance(action, Step):
            return self.executor.refuse(action, AckReason.STOPPED, detail)
        return ClampAck(
            closed=self.executor.clamp.closed,
            status=AckStatus.REJECTED,
            reason=AckReason.STOPPED,
            detail=detail[:500],
        )

    def _watch_running(self, now: float) -> None:
        """The watchdog of the ledger: an action marked running that no task executes (it
        was started, then lost) is failed after a grace, so that nothing waits on it for
        ever. (A hung execution is bounded by `action_timeout_s` in `_execute`.)"""
        running = self.ledger.running
        if running is None or (self._running is not None and not self._running.done()):
            self._orphan_since = None
            return
        if self._orphan_since is None:
            self._orphan_since = now
            return
        if now - self._orphan_since < max(1.0, self.deadman.timeout_s):
            return
        self._orphan_since = None
        self.stats.watchdog_failed += 1
        seq, action = running
        log.error("action_orphaned", seq=seq, action="failed unexecuted by the watchdog")
        self._drop_queued("watchdog")
        self._deliver(seq, self._refusal(action, "not executed: lost before it started"))

    def _control_refusal(self, now: float, *, sessions: bool = True) -> str:
        """Why the admin may not act now ("" if it may): a master in control, an action
        running, or (`sessions`: for moving or re-referencing a drive) a master session
        that may still resume (its link went down less than a link timeout ago)."""
        if self.master is not None:
            return f"refused: a master is in control ({self.master.peer})"
        if sessions and self._session_live_for_s(now) > 0:
            assert self._master_left_at is not None
            return (
                "refused: a master session is live (its link went down "
                f"{now - self._master_left_at:.2f} s ago; it may resume within the link "
                f"timeout of {self.deadman.timeout_s:g} s)"
            )
        if self.ledger.running is not None:
            return "refused: an action is running"
        return ""

    def _refuse(self, conn: Connection, reason: Reason, detail: str) -> None:
        self.stats.frames_rejected += 1
        self.stats.reasons[reason.name] = self.stats.reasons.get(reason.name, 0) + 1
        self.stats.last_error = f"{reason.name}: {detail}"
        conn.log.warning("protocol_error", reason=reason.name, detail=detail, action="close")
        conn.send(error_frame(reason, detail, conn.session.session_id or 0))

    async def _on_event(self, conn: Connection, event: SlaveEvent) -> None:
        now = time.monotonic()
        session = conn.session
        if isinstance(event, HelloReceived):
            await self._on_hello(conn, event)
            return
        if isinstance(event, ExecuteAction):
            self.deadman.feed(now)
            self._queue_stopped = None
            self._running = self._spawn(self._run_action(event.seq, event.action))
            return
        if isinstance(event, QueueAction):  # the running task starts it when it may
            self.deadman.feed(now)
            self.stats.steps_queued += 1
            self._queue_stopped = None
            return
        if isinstance(event, ReplayAck):
            self.deadman.feed(now)
            self.stats.steps_replayed += 1
            conn.log.info("replay", seq=event.seq)
            conn.send(event.data)
            return
        if isinstance(event, AwaitRunning):
            self.deadman.feed(now)
            conn.log.info("await_running", seq=event.seq)
            return
        if isinstance(event, PeerError):
            conn.log.warning(
                "peer_error",
                reason=event.error.reason.name,
                detail=event.error.detail,
                action="close",
            )
            return
        assert isinstance(event, Control)
        msg = event.message
        if isinstance(msg, Heartbeat):
            if conn is self.master:
                self.deadman.feed(now)
            conn.send(
                session.send(
                    HeartbeatAck(
                        sent_ns=msg.sent_ns,
                        busy=self.ledger.running is not None,
                        fault=self.executor.fault is not None,
                    )
                )
            )
        elif isinstance(msg, Stop):
            conn.log.warning("stop_requested", reason=msg.reason)
            if self.ledger.queued is not None:  # refused when its turn comes: it never starts
                self._queue_stopped = f"stop: {msg.reason}"
            await self.executor.halt(f"stop: {msg.reason}")
        elif isinstance(msg, StatusRequest):
            if self._status_allowed(conn, now):
                conn.send(session.send(self._cached_status(now)))
        elif conn.overflow and isinstance(msg, Reset | ModelCommand | ModelUpload | DriveCommand):
            detail = (
                f"refused: every slot of this kind ({self._slots_of(conn)}) is taken; Stop and "
                "Status are answered, close an idle connection for the rest"
            )
            conn.send(session.send(self._refused_ack(msg, detail)))
        elif isinstance(msg, Reset):  # the session table admits it from the admin role only
            if self.ledger.running is not None:
                conn.send(session.send(ResetAck(ok=False, detail="an action is running")))
            else:
                ok, detail = await self.executor.reset()
                conn.send(session.send(ResetAck(ok=ok, detail=detail)))
        elif isinstance(msg, ADMIN_REQUESTS):
            conn.send(session.send(self._on_admin(conn, msg)))
        elif isinstance(msg, DriveCommand):
            conn.send(session.send(await self._on_drive_command(conn, msg)))

    async def _on_drive_command(self, conn: Connection, msg: DriveCommand) -> DriveCommandAck:
        """Home or zero a drive for the admin; never while a master is in control or an action
        runs (the master's frame would jump under it)."""
        refuse = self._control_refusal(time.monotonic())
        if refuse:
            return DriveCommandAck(action=msg.action, ok=False, detail=refuse)
        past = msg.action is DriveAction.HOME_PAST_LIMITS
        home = msg.action is DriveAction.HOME or past
        try:
            before, after = await self.executor.drive_reference(
                msg.axis, home, msg.position_mu, past_limits=past
            )
        except (DriveFault, NotImplementedError, ReferenceRefused) as exc:
            conn.log.warning("drive_command_failed", action=msg.action.name, error=str(exc))
            return DriveCommandAck(action=msg.action, ok=False, detail=str(exc)[:500])
        conn.log.info(
            "drive_command",
            action=msg.action.name,
            axis=msg.axis.name,
            before_mu=before,
            after_mu=after,
        )
        return DriveCommandAck(
            action=msg.action, ok=True, before_mu=_finite(before), after_mu=_finite(after)
        )

    def _on_admin(
        self, conn: Connection, msg: ModelCommand | ModelUpload
    ) -> ModelCommandAck | ModelUploadAck:
        """Model store requests (`rcs model`, `rcs calibrate`). The admin-role check is the
        server's authorisation's; here: never while a master is in control, and never while an
        action runs (the compensator is swapped between steps)."""
        busy = self._control_refusal(time.monotonic(), sessions=False)
        if not busy and self.models is None:
            busy = "refused: this slave has no model administration"
        if isinstance(msg, ModelCommand):
            if busy and not (msg.action is ModelAction.QUERY and self.models is not None):
                return ModelCommandAck(
                    action=msg.action,
                    ok=False,
                    detail=busy,
                    active_model_id=self.executor.axes[Axis.TRANSLATION].compensator.model_id[:500],
                )
            assert self.models is not None
            ack = self.models.command(msg)
            conn.log.info(
                "model_command",
                action=msg.action.name,
                model_id=msg.model_id,
                ok=ack.ok,
                active=ack.active_model_id,
                detail=ack.detail,
            )
            return ack
        if busy:
            return ModelUploadAck(ok=False, detail=busy)
        assert self.models is not None
        return self.models.upload(msg)

    def _status_allowed(self, conn: Connection, now: float) -> bool:
        """Token bucket per connection: monitoring must never starve the steps or the bus. A
        connection far past its budget is cut off."""
        conn.tokens = min(
            float(self.status_burst), conn.tokens + (now - conn.tokens_at) * self.status_rate_hz
        )
        conn.tokens_at = now
        if conn.tokens >= 1.0:
            conn.tokens -= 1.0
            conn.over_budget = 0
            return True
        self.stats.status_throttled += 1
        conn.over_budget += 1
        conn.refused_in_bite += 1
        if conn.over_budget > 4 * self.status_burst:
            self.stats.floods_cut += 1
            raise RemoteProtocolError(
                Reason.RATE_LIMITED,
                f"status requested faster than {self.status_rate_hz:g}/s; connection closed",
            )
        return False

    def _cached_status(self, now: float) -> Status:
        """One Status shared by every monitor for a few milliseconds (it is cheap, not free)."""
        cached = self._status_cache
        if cached is None or now - cached[0] > 0.005:
            cached = (now, self.status())
            self._status_cache = cached
        return cached[1]

    def _session_live_for_s(self, now: float) -> float:
        """How much longer the ledger's master session may resume (0: it has lapsed, or a
        master is connected)."""
        left = self._master_left_at
        if self.master is not None or left is None or self.ledger.session_id is None:
            return 0.0
        return max(0.0, left + self.deadman.timeout_s - now)

    async def _hold_until_lapsed(self, conn: Connection) -> None:
        """A new master session (a master restarted, `rcs jog`) is admitted only once the
        previous one can no longer resume: until then its Hello is held, unanswered."""
        while (wait_s := self._session_live_for_s(time.monotonic())) > 0:
            if conn in self.pending:
                self.pending.remove(conn)  # it said Hello: not an idle handshake
            self.stats.hellos_held += 1
            conn.log.info("hello_held", why="a master session may still resume", for_s=wait_s)
            await asyncio.sleep(wait_s)

    def _slots_of(self, conn: Connection) -> int:
        return self.max_local if conn.transport == "unix" else self.max_monitors

    def _admit_overflow(self, conn: Connection) -> None:
        """An admin (or a local observer) past every slot is still admitted, for Stop and
        Status only and with a short idle timeout; the oldest such connection goes when
        there are too many."""
        conn.overflow = True
        self.stats.overflow_admitted += 1
        self.overflow.append(conn)
        while len(self.overflow) > self.max_overflow:
            oldest = self.overflow.pop(0)
            oldest.log.info("overflow_evicted", overflow=self.max_overflow, action="close")
            oldest.abort()

    def _refused_ack(
        self, msg: Reset | ModelCommand | ModelUpload | DriveCommand, detail: str
    ) -> ResetAck | ModelCommandAck | ModelUploadAck | DriveCommandAck:
        """The refusal of an admin request, in its own ack type."""
        if isinstance(msg, Reset):
            return ResetAck(ok=False, detail=detail)
        if isinstance(msg, ModelCommand):
            return ModelCommandAck(
                action=msg.action,
                ok=False,
                detail=detail,
                active_model_id=self.executor.axes[Axis.TRANSLATION].compensator.model_id[:500],
            )
        if isinstance(msg, ModelUpload):
            return ModelUploadAck(ok=False, detail=detail)
        assert isinstance(msg, DriveCommand)
        return DriveCommandAck(action=msg.action, ok=False, detail=detail)

    async def _on_hello(self, conn: Connection, event: HelloReceived) -> None:
        role = event.hello.role
        if ROLE_RANK[role] > ROLE_RANK[conn.ceiling]:
            self.stats.unauthorised += 1
            raise RemoteProtocolError(
                Reason.UNAUTHORISED,
                f"role {role.name} not allowed on this connection ({conn.transport}: at most "
                f"{conn.ceiling.name})",
            )
        takes_control = role is Role.MASTER  # admin and monitor connections observe
        window = min(event.hello.window, self.max_window) if takes_control else 1
        if takes_control and self.master is not None:
            self.stats.refused_busy += 1
            raise RemoteProtocolError(Reason.BUSY, f"a master is connected ({self.master.peer})")
        if takes_control and event.session_id != self.ledger.session_id:
            await self._hold_until_lapsed(conn)  # another master's session may still resume
            if self.master is not None:
                self.stats.refused_busy += 1
                raise RemoteProtocolError(
                    Reason.BUSY, f"a master is connected ({self.master.peer})"
                )
        pool = self.local if conn.transport == "unix" else self.monitors
        full = not takes_control and len(pool) >= self._slots_of(conn)
        if full and role is not Role.ADMIN and conn.transport != "unix":
            raise RemoteProtocolError(Reason.BUSY, "too many monitors")
        resumed = conn.session.admit()
        conn.role = role
        if conn in self.pending:
            self.pending.remove(conn)
        if takes_control:
            self.master = conn
            self.deadman.feed(time.monotonic())
            if self.models is not None:
                self.models.master_joined()
            if not resumed:
                self.executor.new_master_session()
        elif full:
            self._admit_overflow(conn)
        else:
            pool.add(conn)
        conn.log.info(
            "hello",
            role=role.name,
            session=f"{event.session_id:#010x}",
            resumed=resumed,
            software=event.hello.software,
            window=window,
        )
        conn.send(conn.session.send(self.hello_ack(resumed, window)))

    def hello_ack(self, resumed: bool, window: int = 1) -> HelloAck:
        tr = self.executor.axes[Axis.TRANSLATION]
        rot = self.executor.axes.get(Axis.ROTATION)
        return HelloAck(
            resumed=resumed,
            last_executed_seq=self.ledger.last_executed_seq,
            translation_mm=tr.position_mu,
            translation_target_mm=tr.target_mu,
            rotation_deg=rot.position_mu if rot else 0.0,
            rotation_target_deg=rot.target_mu if rot else 0.0,
            translation_min_mm=tr.limits.min_mu,
            translation_max_mm=tr.limits.max_mu,
            max_step_mm=tr.limits.max_step_mu,
            max_speed_mm_s=tr.limits.max_speed_mu_s,
            link_timeout_ms=max(1, round(self.deadman.timeout_s * 1e3)),
            clamp_closed=self.executor.clamp.closed,
            fault=self.executor.fault is not None,
            model_id=self.executor.model_id,
            window=window,
        )

    async def _run_action(self, seq: int, action: Step | Clamp) -> None:
        """Execute the action and acknowledge it; then, at a window of 2, start the step queued
        behind it at once (no round trip): its interlocks and limits are checked now, at its
        start, and it is compensated from the position just measured. A queued step whose
        predecessor did not complete, or that a Stop overtook, is refused without moving."""
        while True:
            ack = await self._execute(seq, action)
            self._deliver(seq, ack)
            queued = self.ledger.promote()
            if queued is None:
                return
            seq, action = queued
            assert isinstance(action, Step)  # the table lets only a Step queue
            stopped, self._queue_stopped = self._queue_stopped, None
            if stopped is not None or ack.status is not AckStatus.DONE:
                why = stopped or f"step {seq - 1} ended {ack.status.name}/{ack.reason.name}"
                reason = AckReason.STOPPED if stopped else AckReason.PREVIOUS_REFUSED
                if self.executor.fault is not None and not stopped:
                    reason = AckReason.FAULT_LATCHED
                self._deliver(seq, self.executor.refuse(action, reason, f"not started: {why}"))
                queued = self.ledger.promote()
                assert queued is None  # one step of look-ahead, never two
                return

    async def _execute(self, seq: int, action: Step | Clamp) -> StepAck | ClampAck:
        try:
            async with asyncio.timeout(self.action_timeout_s):
                if isinstance(action, Step):
                    return await self.executor.execute_step(action)
                return await self.executor.execute_clamp(action)
        except TimeoutError:  # the watchdog: an action never stays running
            self.stats.watchdog_failed += 1
            log.error("action_hung", seq=seq, after_s=self.action_timeout_s, action="halt, fail")
            self._drop_queued("watchdog")
            await self.executor.halt("watchdog: action hung")
            return self.executor.internal_error_ack(
                action, f"did not complete within {self.action_timeout_s:g} s (watchdog)"
            )
        except Exception as exc:  # a bug must still answer the master and stop the robot
            log.exception("action_crashed", seq=seq)
            self._drop_queued("internal error")
            await self.executor.halt("internal error")
            return self.executor.internal_error_ack(action, str(exc))

    def _deliver(self, seq: int, ack: StepAck | ClampAck) -> None:
        master = self.master
        if master is not None and master.session.awaits_ack(seq):
            master.send(master.session.send(ack, seq=seq))  # the session records it in the ledger
        else:
            self.ledger.complete(seq, ack)
            log.info("ack_held", seq=seq, why="master not waiting; kept for replay")

    def status(self) -> Status:
        ex = self.executor
        tr = ex.axes[Axis.TRANSLATION]
        rot = ex.axes.get(Axis.ROTATION)
        force_n, age_ms = ex.force()
        extra = {
            "link": {
                **vars(self.stats),
                "queued_seq": self.ledger.queued[0] if self.ledger.queued else None,
            },
            "drives": {a.name.lower(): r.drive.status() for a, r in ex.axes.items()},
            **self.extra_status(),
        }
        return Status(
            translation_mm=tr.position_mu,
            rotation_deg=rot.position_mu if rot else 0.0,
            fault_reason=ex.fault.reason if ex.fault else AckReason.NONE,
            alarm_code=ex.fault.alarm_code if ex.fault else 0,
            clamp_closed=ex.clamp.closed,
            master_connected=self.master is not None,
            steps_done=ex.steps_done,
            steps_rejected=ex.steps_rejected,
            steps_fault=ex.steps_fault,
            steps_replayed=self.stats.steps_replayed,
            frames_rejected=self.stats.frames_rejected,
            deadman_trips=self.stats.deadman_trips,
            uptime_s=time.monotonic() - self._started,
            force_n=force_n,
            force_age_ms=age_ms,
            state="fault" if ex.fault else ("busy" if self.ledger.running else "ready"),
            model_id=ex.model_id,
            fault_detail=(f"{ex.fault.detail} {ex.fault.hint}".strip() if ex.fault else "")[:500],
            extra_json=_fit_json(extra, EXTRA_JSON_MAX),
        )


def _finite(x: float) -> float:
    return x if math.isfinite(x) else 0.0
