"""Who controls the robot: one master at a time (a second master gets `Error(BUSY)` and is
closed, the first is untouched), monitors up to a bound, a deadman that halts the drives when the
master falls silent — and then closes and forgets that master, so a pulled cable cannot lock the
robot — and stop-and-wait execution through the `StepExecutor`, or, when the master asks for a
window of 2 and `link.max_window` allows it, one step of look-ahead: the step queued behind the
running one starts when that one completes, without a round trip, and is dropped unstarted when
the master goes silent, leaves or halts (docs/protocol.md, "Look-ahead").

The rest of the server is named by what it does: `listening` (the port, the admin socket, the
handshake bound, reading), `access` (credentials and roles), `admin` (the admin's requests) and
`status` (what monitors are told)."""

from __future__ import annotations

import asyncio
import ssl
import time
from collections.abc import Callable

import structlog

from firmware_shims.daemon.endpoints import TokenBucket, peer_label
from protocol.errors import ProtocolError, Reason, RemoteProtocolError
from protocol.messages import (
    MAX_WINDOW,
    AckReason,
    AckStatus,
    ClampAck,
    DriveCommand,
    Heartbeat,
    HeartbeatAck,
    HelloAck,
    ModelCommand,
    ModelUpload,
    Move,
    Reset,
    Role,
    Status,
    StatusRequest,
    Step,
    Stop,
)
from protocol.session import (
    Action,
    ActionAck,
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
from slave_daemon.executor import StepExecutor
from slave_daemon.server.access import Connection, check_role, credentials
from slave_daemon.server.admin import AdminDesk
from slave_daemon.server.listening import Listener, Pending, read_size, throttle
from slave_daemon.server.status import LinkStats, StatusReport

log = structlog.get_logger("slave.server")


class SlaveServer:
    """The slave's end of the link: admits connections, keeps the one master's session and its
    deadman, and runs the actions it sends."""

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
        self.ssl_context = ssl_context
        self.peer_name = peer_name
        self.max_monitors = max_monitors
        self.models = models  # the model store and activation (rcs model, rcs calibrate)
        self.ledger = StepLedger()
        self.deadman = Deadman(link_timeout_s)
        self.stats = LinkStats()
        self.handshake_timeout_s = handshake_timeout_s
        self.status_rate_hz = status_rate_hz
        self.status_burst = status_burst
        self.monitor_idle_s = monitor_idle_s
        self.admin_idle_s = admin_idle_s
        self.max_local = max_local  # slots of the admin socket, apart from the TCP monitors'
        self.max_overflow = max_overflow
        self.action_timeout_s = action_timeout_s
        self.admin_socket = admin_socket
        self.master: Connection | None = None
        self.monitors: set[Connection] = set()  # observers on TCP (monitor, admin certificate)
        self.local: set[Connection] = set()  # observers on the admin socket
        self.overflow: list[Connection] = []  # past their slots: Stop and Status, oldest first
        self._master_left_at: float | None = None  # when the ledger's master was last seen
        self._orphan_since: float | None = None  # a running action no task executes
        self.pending = Pending(max_pending, handshake_timeout_s, self.stats)
        self.listener = Listener(
            host,
            port,
            ssl_context=ssl_context,
            handshake_timeout_s=handshake_timeout_s,
            admin_socket=admin_socket,
            admin_socket_mode=admin_socket_mode,
        )
        self.report = StatusReport(
            executor, self.ledger, self.stats, extra_status or dict, time.monotonic()
        )
        self.admin = AdminDesk(
            executor,
            self.ledger,
            models,
            lambda sessions: self._control_refusal(time.monotonic(), sessions=sessions),
        )
        self._tasks: set[asyncio.Task] = set()
        self._running: asyncio.Task | None = None
        self._queue_stopped: str | None = None  # a Stop came while a step was queued: why

    # -- lifecycle -----------------------------------------------------------------------------
    @property
    def port(self) -> int:
        return self.listener.port

    @property
    def _server(self) -> asyncio.Server | None:
        """The TCP server, once bound."""
        return self.listener.tcp

    async def bind(self) -> int:
        """Bind the port (and the admin socket) without accepting yet: a port in use is found
        before any hardware is opened."""
        return await self.listener.bind(self._handle)

    async def start(self) -> int:
        """Accept connections (binding first if `bind()` was not called)."""
        await self.bind()
        await self.listener.start_serving()
        tls = self.ssl_context is not None
        self._spawn(self._deadman_loop())
        log.info(
            "listening", host=self.host, port=self.port, tls=tls, admin_socket=self.admin_socket
        )
        return self.port

    async def close(self) -> None:
        self.listener.close()
        self._drop_queued("shutdown")
        for conn in [self.master, *self.monitors, *self.local, *self.overflow, *self.pending.conns]:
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
            self.pending.expire(now)

    # -- connections ---------------------------------------------------------------------------
    async def _handle(
        self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, transport: str
    ) -> None:
        peer = peer_label(writer, transport)
        conn = Connection(
            SlaveSession(self.ledger),
            writer,
            peer,
            log.bind(peer=peer),
            TokenBucket(self.status_rate_hz, self.status_burst),
            transport=transport,
            opened_at=time.monotonic(),
        )
        self.stats.connections += 1
        self.pending.admit(conn)
        try:
            credentials(conn, self.peer_name, self.stats)
            while True:
                try:
                    async with asyncio.timeout(self._read_timeout(conn)):
                        data = await reader.read(read_size(conn))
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
                await throttle(conn)
        except ProtocolError as exc:
            self._refuse(conn, exc.reason, exc.detail, cause=exc)
        except (ConnectionError, ssl.SSLError) as exc:
            conn.log.info("connection_error", error=str(exc))
        finally:
            self.pending.discard(conn)
            if self.master is conn:
                self._forget_master(conn)
            self.monitors.discard(conn)
            self.local.discard(conn)
            if conn in self.overflow:
                self.overflow.remove(conn)
            writer.close()

    def _read_timeout(self, conn: Connection) -> float:
        """How long a connection may send nothing: the master's silence is the deadman's, an
        observer's closes it (past its slots, soon)."""
        if conn.role is None:
            return self.handshake_timeout_s
        if conn.role is Role.MASTER:
            return self.deadman.timeout_s
        idle = self.monitor_idle_s if conn.role is Role.MONITOR else self.admin_idle_s
        return min(idle, 4 * self.handshake_timeout_s) if conn.overflow else idle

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

    def _refusal(self, action: Action, detail: str) -> ActionAck:
        """The ack of an action refused without touching the robot."""
        if isinstance(action, Step | Move):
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

    def _refuse(
        self, conn: Connection, reason: Reason, detail: str, cause: ProtocolError | None = None
    ) -> None:
        self.stats.frames_rejected += 1
        self.stats.reasons[reason.name] = self.stats.reasons.get(reason.name, 0) + 1
        self.stats.last_error = f"{reason.name}: {detail}"
        conn.log.warning("protocol_error", reason=reason.name, detail=detail, action="close")
        conn.send(error_frame(reason, detail, conn.session.session_id or 0, cause=cause))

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
                status = self.report.cached(now, master_connected=self.master is not None)
                conn.send(session.send(status))
        elif conn.overflow and isinstance(msg, Reset | ModelCommand | ModelUpload | DriveCommand):
            detail = (
                f"refused: every slot of this kind ({self._slots_of(conn)}) is taken; Stop and "
                "Status are answered, close an idle connection for the rest"
            )
            conn.send(session.send(self.admin.refused(msg, detail)))
        elif isinstance(msg, Reset | ModelCommand | ModelUpload | DriveCommand):
            conn.send(session.send(await self.admin.answer(msg, conn.log)))

    def _status_allowed(self, conn: Connection, now: float) -> bool:
        """Token bucket per connection: monitoring must never starve the steps or the bus. A
        connection far past its budget is cut off."""
        if conn.bucket.take(now):
            return True
        self.stats.status_throttled += 1
        conn.refused_in_bite += 1
        if conn.bucket.flooding:
            self.stats.floods_cut += 1
            raise conn.bucket.cut_off()
        return False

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
            self.pending.discard(conn)  # it said Hello: not an idle handshake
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

    async def _on_hello(self, conn: Connection, event: HelloReceived) -> None:
        role = event.hello.role
        check_role(conn, role, self.stats)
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
        self.pending.discard(conn)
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
        return self.report.hello_ack(self.deadman.timeout_s, resumed, window)

    async def _run_action(self, seq: int, action: Action) -> None:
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
            assert isinstance(action, Step | Move)  # the table lets only a step queue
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

    async def _execute(self, seq: int, action: Action) -> ActionAck:
        try:
            async with asyncio.timeout(self.action_timeout_s):
                if isinstance(action, Step):
                    return await self.executor.execute_step(action)
                if isinstance(action, Move):
                    return await self.executor.execute_move(action)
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

    def _deliver(self, seq: int, ack: ActionAck) -> None:
        master = self.master
        if master is not None and master.session.awaits_ack(seq):
            master.send(master.session.send(ack, seq=seq))  # the session records it in the ledger
        else:
            self.ledger.complete(seq, ack)
            log.info("ack_held", seq=seq, why="master not waiting; kept for replay")

    def status(self) -> Status:
        return self.report.status(time.monotonic(), master_connected=self.master is not None)
