"""The master's link to the slave: connect (TCP, TLS off loopback), handshake, heartbeats, and
reconnect with backoff; `submit(action)` sends one action and returns a future of its
acknowledgement, `request(action)` waits for it (stop-and-wait). With `[link] window = 2` (and a
slave that grants it, `window`) a second step may be submitted while the first is unacknowledged:
one step of look-ahead. After a reconnect the unacknowledged actions go again under their own
sequence numbers (`resend_unacked`), which the slave answers from its ledger if it already
executed them.

The link knows nothing about motion: it drives a `LinkPeer` (the teleoperation), telling it when
a session is up or lost and what the heartbeats say. Backoff and the give-up clock restart from
each session that completed its handshake, so a link that keeps coming back is never given up on
while each outage is shorter than `reconnect.give_up_after_s`. A slave whose advertised link
timeout is not ours (one deadman for both ends) is never retried: `run` ends, saying why.
"""

from __future__ import annotations

import asyncio
import math
import secrets
import ssl
import time
from dataclasses import dataclass, field
from typing import Any, Protocol

import structlog

from firmware_shims.daemon.config import LinkConfig
from master_daemon.config import ReconnectConfig
from protocol.errors import ProtocolError, Reason, RemoteProtocolError, VersionMismatch
from protocol.frame import VERSION, Frame
from protocol.messages import (
    Error,
    Heartbeat,
    HeartbeatAck,
    HelloAck,
    Stop,
)
from protocol.session import Action, ActionAck, MasterSession, MasterState, error_frame
from protocol.timers import Deadman, HeartbeatSchedule, link_timeout_refusal

log = structlog.get_logger("master")

#: an action's acknowledgement and its round trip, ms (from its last sending)
Acked = tuple[Frame, float]

SOFTWARE = "rcs-master 0.1"


class LinkDown(Exception):
    """The connection to the slave is gone (closed, silent, or refused us)."""


class SessionRefused(Exception):
    """The slave's handshake contradicts this master's configuration: no session, and no
    retry (a reconnect would meet the same slave)."""


@dataclass
class LinkStats:
    connects: int = 0  # TCP connections made
    sessions: int = 0  # handshakes completed
    reconnects: int = 0  # sessions the slave resumed (it kept our ledger)
    outages: int = 0  # sessions lost while the work was not done
    replays: int = 0  # acks the slave answered from its ledger
    resent: int = 0
    heartbeat_rtt_ms: float = math.nan
    errors: dict[str, int] = field(default_factory=dict)


class LinkPeer(Protocol):
    """What the link serves: the teleoperation."""

    @property
    def done(self) -> bool:
        """The work is finished: a lost link no longer matters."""
        ...

    async def on_connected(self, ack: HelloAck) -> None:
        """A session is up. If the slave did not resume ours (it restarted), the outstanding
        action was dropped: its travel is still pending for the peer to give up."""

    def on_heartbeat_ack(self, ack: HeartbeatAck) -> None: ...

    def on_link_down(self, reason: str) -> None:
        """The session that was up is lost."""

    async def serve(self, link: SlaveLink) -> None:
        """Work over this session; return once the work is done."""


class SlaveLink:
    """The master's end of the link: one `MasterSession` across every reconnect, so the
    sequence numbers and the unacknowledged actions survive a broken connection."""

    def __init__(
        self,
        config: LinkConfig,
        reconnect: ReconnectConfig,
        *,
        session_id: int | None = None,
        ssl_context: ssl.SSLContext | None = None,
        server_hostname: str | None = None,
    ) -> None:
        self.config = config
        self.reconnect = reconnect
        self.ssl_context = ssl_context
        self.server_hostname = server_hostname
        self.session = MasterSession(
            session_id if session_id is not None else secrets.randbits(32),
            heartbeat_interval_ms=max(1, round(config.heartbeat_interval_s * 1e3)),
            software=SOFTWARE,
            window=config.window,
        )
        self.stats = LinkStats()
        self.hello_ack: HelloAck | None = None
        self.failure: str | None = None  # why `run` gave up
        self._watch = Deadman(config.link_timeout_s)
        self._writer: asyncio.StreamWriter | None = None
        self._waiters: dict[int, tuple[asyncio.Future[Acked], float]] = {}  # seq → (ack, t0)
        self._up = False  # a session completed its handshake on this connection

    # -- the connection loop -------------------------------------------------------------------
    async def run(self, peer: LinkPeer) -> int:
        """Connect and serve `peer` until its work is done (0) or the slave stayed unreachable
        for `give_up_after_s` (1, `failure` says why)."""
        backoff = self.reconnect.initial_s
        down_since = time.monotonic()
        while True:
            try:
                await self._connect_and_serve(peer)
                return 0
            except SessionRefused as exc:
                self.session.connection_lost()
                self.failure = str(exc)
                log.error("session_refused", why=str(exc), action="exit")
                return 1
            except (OSError, LinkDown, ProtocolError, TimeoutError) as exc:
                self.session.connection_lost()
                self._fail_waiters(exc)
                if self._up:  # a session was up: a fresh outage starts now
                    self._up = False
                    backoff = self.reconnect.initial_s
                    down_since = time.monotonic()
                    if not peer.done:
                        self.stats.outages += 1
                        peer.on_link_down(str(exc))
                if peer.done:
                    return 0
                limit = self.reconnect.give_up_after_s
                down_s = time.monotonic() - down_since
                if limit is not None and down_s > limit:
                    self.failure = (
                        f"gave up: no session with the slave at {self.config.host}:"
                        f"{self.config.port} for {down_s:.1f} s ({exc})"
                    )
                    log.error("giving_up", after_s=limit, error=str(exc))
                    return 1
                log.warning("link_down", error=str(exc), retry_in_s=round(backoff, 3))
                await asyncio.sleep(backoff)
                backoff = min(backoff * self.reconnect.factor, self.reconnect.max_s)

    async def _connect_and_serve(self, peer: LinkPeer) -> None:
        link = self.config
        # asyncio.timeout, not wait_for: on Python 3.11 wait_for can swallow a cancellation
        # that races with its inner future, and a swallowed cancel hangs the shutdown
        async with asyncio.timeout(max(1.0, 4 * link.link_timeout_s)):
            reader, writer = await asyncio.open_connection(
                link.host,
                link.port,
                ssl=self.ssl_context,
                server_hostname=self.server_hostname if self.ssl_context else None,
            )
        self.stats.connects += 1
        try:
            writer.write(self.session.connect())
            async with asyncio.timeout(max(1.0, 4 * link.link_timeout_s)):
                ack = await self._read_hello_ack(reader)
            self._check_hello_ack(ack, writer)
            self._on_hello_ack(ack)
            self._writer = writer
            self._up = True
            await peer.on_connected(ack)
            await self._serve(reader, writer, peer)
        except VersionMismatch as exc:
            raise SessionRefused(
                f"refused the session with the slave at {link.host}:{link.port}: it speaks "
                f"protocol version {exc.peer_version}, this master speaks {exc.own_version} "
                "(run the same release on both)"
            ) from exc
        except RemoteProtocolError as exc:
            # tell the slave why before closing, as it does for us; then reconnect
            self.stats.errors[exc.reason.name] = self.stats.errors.get(exc.reason.name, 0) + 1
            log.warning(
                "protocol_error",
                reason=exc.reason.name,
                detail=exc.detail,
                action="close and reconnect",
            )
            writer.write(error_frame(exc.reason, exc.detail, self.session.session_id))
            raise
        finally:
            self._writer = None
            writer.close()

    async def _read_hello_ack(self, reader: asyncio.StreamReader) -> HelloAck:
        while True:
            data = await reader.read(65536)
            if not data:
                raise LinkDown("slave closed the connection during the handshake")
            for frame in self.session.receive_data(data):
                self._watch.feed(time.monotonic())
                if isinstance(frame.message, Error):
                    if frame.message.reason is Reason.BAD_VERSION:  # a retry meets the same
                        raise SessionRefused(
                            f"refused the session with the slave at {self.config.host}:"
                            f"{self.config.port}: {frame.message.detail} (this master speaks "
                            f"protocol version {VERSION})"
                        )
                    raise LinkDown(
                        f"slave refused us: {frame.message.reason.name} {frame.message.detail}"
                    )
                if isinstance(frame.message, HelloAck):
                    return frame.message

    def _check_hello_ack(self, ack: HelloAck, writer: asyncio.StreamWriter) -> None:
        """Refuse a session whose slave's deadman is not ours (telling the slave why)."""
        refusal = link_timeout_refusal(ack.link_timeout_ms, self.config.link_timeout_s)
        if refusal:
            writer.write(error_frame(Reason.BAD_FIELD, refusal, ack.session_nonce))
            raise SessionRefused(
                f"refused the session with the slave at {self.config.host}:{self.config.port}: "
                + refusal
            )

    def _on_hello_ack(self, ack: HelloAck) -> None:
        self.hello_ack = ack
        self.stats.sessions += 1
        if ack.resumed:
            self.stats.reconnects += 1
        else:
            dropped = self.session.abandon_unacked(ack.last_executed_seq + 1)
            if dropped:
                log.error(
                    "outstanding_lost",
                    actions=len(dropped),
                    why="the slave restarted and lost our ledger",
                    action="position mapping re-based on the slave's reported position",
                )
        log.info(
            "connected",
            resumed=ack.resumed,
            window=ack.window,
            window_asked=self.config.window,
            last_executed=ack.last_executed_seq,
            slave_mm=ack.translation_mm,
            rotation_limits_deg=ack.rotation_limits(),  # None: a slave that does not say
            model_id=ack.model_id,
            fault=ack.fault,
        )

    # -- one session ---------------------------------------------------------------------------
    async def _serve(
        self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, peer: LinkPeer
    ) -> None:
        tasks = [
            asyncio.create_task(self._reader(reader, peer)),
            asyncio.create_task(self._heartbeats(writer)),
            asyncio.create_task(peer.serve(self)),
        ]
        try:
            done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
            for task in done:
                task.result()  # re-raise LinkDown / ProtocolError
        finally:
            for task in tasks:
                task.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)

    async def _reader(self, reader: asyncio.StreamReader, peer: LinkPeer) -> None:
        while data := await reader.read(65536):
            for frame in self.session.receive_data(data):
                self._watch.feed(time.monotonic())
                msg = frame.message
                if isinstance(msg, Error):
                    raise LinkDown(f"slave sent Error {msg.reason.name}: {msg.detail}")
                if isinstance(msg, HeartbeatAck):
                    self.stats.heartbeat_rtt_ms = (time.monotonic_ns() - msg.sent_ns) / 1e6
                    peer.on_heartbeat_ack(msg)
                elif isinstance(msg, ActionAck):
                    if frame.replay:
                        self.stats.replays += 1
                    waiter = self._waiters.pop(frame.seq, None)
                    if waiter is not None and not waiter[0].done():
                        waiter[0].set_result((frame, (time.perf_counter() - waiter[1]) * 1e3))
        raise LinkDown("slave closed the connection")

    async def _heartbeats(self, writer: asyncio.StreamWriter) -> None:
        schedule = HeartbeatSchedule(self.config.heartbeat_interval_s)
        self._watch.feed(time.monotonic())
        while True:
            now = time.monotonic()
            if self._watch.expired(now):
                raise LinkDown(f"slave silent for {self._watch.timeout_s} s")
            if schedule.due(now):
                writer.write(self.session.send(Heartbeat(sent_ns=time.monotonic_ns())))
                schedule.sent(now)
            await asyncio.sleep(
                min(schedule.wait_s(now) or schedule.interval_s, self._watch.remaining(now)) + 1e-4
            )

    def _fail_waiters(self, exc: BaseException) -> None:
        waiters, self._waiters = self._waiters, {}
        for future, _t0 in waiters.values():
            if not future.done():
                future.set_exception(LinkDown(str(exc)))

    def _waiter(self, seq: int) -> asyncio.Future[Acked]:
        future: asyncio.Future[Acked] = asyncio.get_running_loop().create_future()
        # a future nobody awaits any more (its session was lost) must not warn at exit
        future.add_done_callback(lambda f: f.cancelled() or f.exception())
        self._waiters[seq] = (future, time.perf_counter())
        return future

    # -- what the peer uses --------------------------------------------------------------------
    @property
    def window(self) -> int:
        """Actions that may be unacknowledged at once on this session (the slave's grant)."""
        return self.session.granted_window

    @property
    def can_submit(self) -> bool:
        """`submit` may send an action now (connected, and the window has room)."""
        return self._writer is not None and self.session.can_send_action

    def submit(self, action: Action) -> asyncio.Future[Acked]:
        """Send one action; the future resolves to (ack frame, round trip in ms), or raises
        `LinkDown` if the session is lost first (the action stays unacknowledged: resent)."""
        if self._writer is None:
            raise LinkDown("not connected")
        data = self.session.send_action(action)
        future = self._waiter(self.session.unacked[-1][0])
        self._writer.write(data)
        return future

    async def request(self, action: Action) -> Acked:
        """Send one action and wait for its acknowledgement: (ack frame, round trip in ms)."""
        return await self.submit(action)

    def resend_unacked(self) -> dict[int, asyncio.Future[Acked]]:
        """After a reconnect: the actions left unacknowledged on the broken connection go
        again under their own numbers, oldest first; returns the future of each one's ack by
        sequence number (empty if nothing was unacknowledged)."""
        if self._writer is None or self.session.state is not MasterState.READY:
            return {}
        data = self.session.resend_outstanding()
        if data is None:
            return {}
        futures = {seq: self._waiter(seq) for seq, _action in self.session.unacked}
        self.stats.resent += len(futures)
        log.info("resend", seqs=list(futures))
        self._writer.write(data)
        return futures

    @property
    def idle(self) -> bool:
        """No action awaits an acknowledgement."""
        return not self.session.unacked

    def stop_slave(self, reason: str) -> None:
        """Ask the slave to halt now (best effort: only while a session is up)."""
        if self._writer is not None and self.session.state in (
            MasterState.READY,
            MasterState.OUTSTANDING,
            MasterState.PIPELINED,
        ):
            self._writer.write(self.session.send(Stop(reason=reason)))

    def status(self) -> dict[str, Any]:
        s = self.stats
        return {
            "connected": self._up,
            "session_id": self.session.session_id,
            "connects": s.connects,
            "sessions": s.sessions,
            "reconnects": s.reconnects,
            "outages": s.outages,
            "replays": s.replays,
            "resent": s.resent,
            "window": self.window,
            "heartbeat_rtt_ms": s.heartbeat_rtt_ms,
            "errors": dict(s.errors),
            "limits": slave_limits(self.hello_ack),
        }


def slave_limits(ack: HelloAck | None) -> dict[str, list[float] | None]:
    """The slave's limits per axis as its last HelloAck gave them, `[min, max, max step, max
    speed]` in the axis's unit; None for an axis the slave did not say (before the first
    session; the rotation's, from a slave that predates those fields)."""
    if ack is None:
        return {"translation_mm": None, "rotation_deg": None}
    rotation = ack.rotation_limits()
    return {
        "translation_mm": [
            ack.translation_min_mm,
            ack.translation_max_mm,
            ack.max_step_mm,
            ack.max_speed_mm_s,
        ],
        "rotation_deg": None
        if rotation is None or ack.max_step_deg is None or ack.max_speed_deg_s is None
        else [*rotation, ack.max_step_deg, ack.max_speed_deg_s],
    }
