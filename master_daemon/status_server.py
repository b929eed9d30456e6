"""The master's status endpoint: what the handle, the teleoperation and the link are doing
(`status_report.py` builds it), for `rcs status --master` and `rcs watch`.

It speaks the slave's monitor protocol (the same frames, `SlaveSession` on this end, so the one
state table refuses anything but Hello, Heartbeat and StatusRequest from a monitor with
`FORBIDDEN`) and authorises as the slave does: mutual TLS when `[link.tls]` is configured,
plaintext TCP only in loopback mode (`link.plaintext = true`, a loopback address), and an
optional local Unix socket whose file permissions decide who may connect. Only the MONITOR role
is admitted: nobody steers the master through it.

The endpoint must never slow the sampling: it answers from a `Status` rebuilt at most every
`cache_s` from in-memory counters (no I/O), and each connection has a token bucket of status
requests; a flood is cut off. It is an observer, so a port it cannot bind is logged and the
master runs on without it. It knows its source only as a `StatusSource`, so that the
configuration (which holds `StatusEndpointConfig`) never depends on the link or the
teleoperation.
"""

from __future__ import annotations

import asyncio
import ssl
import time
from dataclasses import dataclass, field
from typing import Protocol

import structlog
from pydantic import BaseModel, ConfigDict, Field

from firmware_shims.daemon.endpoints import (
    PlaintextRefused,
    TokenBucket,
    listen_tcp,
    listen_unix,
    peer_label,
    remove_unix_socket,
)
from protocol.errors import ProtocolError, Reason, RemoteProtocolError
from protocol.messages import Heartbeat, HeartbeatAck, HelloAck, Role, Status, StatusRequest
from protocol.session import (
    Control,
    HelloReceived,
    PeerError,
    SlaveSession,
    StepLedger,
    error_frame,
)

log = structlog.get_logger("master.status")


class StatusEndpointConfig(BaseModel):
    """`[status]`: where the master answers monitors."""

    model_config = ConfigDict(extra="forbid")
    enabled: bool = True
    host: str = "127.0.0.1"
    port: int | None = Field(default=5711, ge=0, le=65535)  # None: no TCP; 0: any free port
    #: a local Unix socket as well (e.g. /run/rcs/master.sock); its mode decides who may read
    socket: str | None = None
    socket_mode: int = Field(default=0o660, ge=0, le=0o777)
    #: TLS: the name in the master's certificate that `rcs status --master` checks
    server_name: str | None = None
    max_monitors: int = Field(default=4, ge=1, le=64)
    status_rate_hz: float = Field(default=50.0, gt=0.0, le=10000.0)
    status_burst: int = Field(default=20, ge=1, le=10000)
    handshake_timeout_s: float = Field(default=1.0, gt=0.0, le=30.0)
    monitor_idle_s: float = Field(default=60.0, gt=0.0)
    cache_s: float = Field(default=0.02, ge=0.0, le=1.0)  # one Status serves every monitor


class StatusSource(Protocol):
    """What the endpoint serves (`status_report.MasterStatus`)."""

    def status(self) -> Status: ...

    def hello_ack(self) -> HelloAck: ...


@dataclass
class EndpointStats:
    connections: int = 0
    monitors: int = 0
    refused: dict[str, int] = field(default_factory=dict)
    status_throttled: int = 0


class _Closing(Exception):
    """The peer said Error: close quietly."""


class StatusServer:
    """Monitors of the master: TCP (TLS unless loopback mode) and/or a local Unix socket."""

    def __init__(
        self,
        config: StatusEndpointConfig,
        source: StatusSource,
        *,
        ssl_context: ssl.SSLContext | None = None,
    ) -> None:
        self.config = config
        self.source = source
        self.ssl_context = ssl_context
        self.port: int | None = None
        self.stats = EndpointStats()
        self._ledger = StepLedger()  # only for the connection nonces: monitors never act
        self._monitors = 0
        self._cache: tuple[float, Status] | None = None
        self._servers: list[asyncio.base_events.Server] = []
        self._socket_bound = False  # ours to remove at close

    async def start(self) -> None:
        """Listen; a place that cannot be bound is logged, never fatal (an observer must not
        stop the teleoperation)."""
        cfg = self.config
        if cfg.port is not None:
            await self._start_tcp(cfg)
        if cfg.socket:
            try:
                server = await listen_unix(
                    lambda r, w: self._handle(r, w, "unix"),
                    cfg.socket,
                    cfg.socket_mode,
                    setting="status.socket",
                )
            except OSError as exc:
                log.error(
                    "status_endpoint_unavailable",
                    where=cfg.socket,
                    error=str(exc),
                    action="teleoperation goes on without the status socket",
                )
                return
            await server.start_serving()
            self._servers.append(server)
            self._socket_bound = True
            log.info("status_listening", socket=cfg.socket)

    async def _start_tcp(self, cfg: StatusEndpointConfig) -> None:
        """The TCP endpoint; plaintext only where the bound socket really is loopback (a
        wildcard or a name resolving elsewhere is refused, logged, and not served)."""
        assert cfg.port is not None
        tls = self.ssl_context is not None
        try:
            server = await listen_tcp(
                lambda r, w: self._handle(r, w, "tls" if tls else "plaintext"),
                cfg.host,
                cfg.port,
                ssl_context=self.ssl_context,
                handshake_timeout_s=cfg.handshake_timeout_s,
                setting="status",
            )
        except PlaintextRefused as exc:
            log.error(
                "status_endpoint_refused",
                error=str(exc),
                action="teleoperation goes on without the status endpoint",
            )
            return
        except OSError as exc:
            log.error(
                "status_endpoint_unavailable",
                where=f"{cfg.host}:{cfg.port}",
                error=exc.strerror or str(exc),
                hint="another master on this machine? set status.port (0: any free port)",
                action="teleoperation goes on without the status endpoint",
            )
            return
        await server.start_serving()
        self._servers.append(server)
        self.port = server.sockets[0].getsockname()[1]
        log.info("status_listening", host=cfg.host, port=self.port, tls=tls)

    async def close(self) -> None:
        for server in self._servers:
            server.close()
        self._servers.clear()
        if self._socket_bound and self.config.socket:
            self._socket_bound = False
            remove_unix_socket(self.config.socket)

    def _status(self, now: float) -> Status:
        cached = self._cache
        if cached is None or now - cached[0] > self.config.cache_s:
            cached = (now, self.source.status())
            self._cache = cached
        return cached[1]

    async def _handle(
        self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, transport: str
    ) -> None:
        peer = peer_label(writer, transport)
        conn_log = log.bind(peer=peer, transport=transport)
        session = SlaveSession(self._ledger)
        bucket = TokenBucket(self.config.status_rate_hz, self.config.status_burst)
        admitted = False
        self.stats.connections += 1
        try:
            while True:
                limit = self.config.monitor_idle_s if admitted else self.config.handshake_timeout_s
                try:
                    async with asyncio.timeout(limit):
                        data = await reader.read(65536)
                except TimeoutError:
                    conn_log.info("idle" if admitted else "handshake_timeout", action="close")
                    break
                if not data:
                    break
                events = session.receive_data(data)
                while events:
                    for event in events:
                        if isinstance(event, HelloReceived):
                            self._admit(session, event, writer)
                            admitted = True
                        else:
                            self._answer(session, event, bucket, writer)
                    events = session.receive_data(b"")
                await writer.drain()
        except ProtocolError as exc:
            reason = exc.reason.name
            self.stats.refused[reason] = self.stats.refused.get(reason, 0) + 1
            conn_log.warning("refused", reason=reason, detail=exc.detail, action="close")
            if not writer.is_closing():
                writer.write(error_frame(exc.reason, exc.detail, session.nonce or 0))
        except _Closing:
            pass
        except (ConnectionError, ssl.SSLError) as exc:
            conn_log.info("connection_error", error=str(exc))
        finally:
            if admitted:
                self._monitors -= 1
            writer.close()

    def _admit(
        self, session: SlaveSession, event: HelloReceived, writer: asyncio.StreamWriter
    ) -> None:
        if event.role is not Role.MONITOR:
            raise RemoteProtocolError(
                Reason.UNAUTHORISED,
                f"the master's status endpoint admits monitors only (not {event.role.name})",
            )
        if self._monitors >= self.config.max_monitors:
            raise RemoteProtocolError(Reason.BUSY, "too many monitors")
        session.admit()
        self._monitors += 1
        self.stats.monitors += 1
        writer.write(session.send(self.source.hello_ack()))

    def _answer(
        self,
        session: SlaveSession,
        event: object,
        bucket: TokenBucket,
        writer: asyncio.StreamWriter,
    ) -> None:
        if isinstance(event, PeerError):
            raise _Closing
        # the table admits nothing else from a monitor: anything but a Control is a bug here
        assert isinstance(event, Control), type(event).__name__
        msg = event.message
        now = time.monotonic()
        if isinstance(msg, Heartbeat):
            st = self._status(now)
            writer.write(
                session.send(
                    HeartbeatAck(sent_ns=msg.sent_ns, busy=False, fault=st.state == "fault")
                )
            )
        elif isinstance(msg, StatusRequest):
            if bucket.take(now):
                writer.write(session.send(self._status(now)))
                return
            self.stats.status_throttled += 1
            if bucket.flooding:
                raise bucket.cut_off()
