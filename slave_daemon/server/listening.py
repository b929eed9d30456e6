"""Where the slave listens and how it reads: the link's TCP port (TLS, or plaintext on a
loopback address only) and the local admin socket; the connections that have not said Hello
yet (bounded, and closed after the handshake timeout); how much of a connection is read at once
and how long it may stay silent."""

from __future__ import annotations

import asyncio
import ssl
from collections.abc import Awaitable, Callable

from firmware_shims.daemon.endpoints import (
    PlaintextRefused,
    listen_tcp,
    listen_unix,
    remove_unix_socket,
)
from protocol.messages import Role
from slave_daemon.server.access import Connection
from slave_daemon.server.status import LinkStats

#: serves one connection: its streams and how it came ("tls", "plaintext" or "unix")
Serve = Callable[[asyncio.StreamReader, asyncio.StreamWriter, str], Awaitable[None]]


class Listener:
    """The TCP port and the admin socket: bound first (a port in use is found before any
    hardware is opened), then served."""

    def __init__(
        self,
        host: str,
        port: int,
        *,
        ssl_context: ssl.SSLContext | None,
        handshake_timeout_s: float,
        admin_socket: str | None,
        admin_socket_mode: int,
    ) -> None:
        self.host = host
        self.port = port
        self.ssl_context = ssl_context
        self.handshake_timeout_s = handshake_timeout_s
        self.admin_socket = admin_socket
        self.admin_socket_mode = admin_socket_mode
        self.tcp: asyncio.Server | None = None
        self.unix: asyncio.Server | None = None

    async def bind(self, serve: Serve) -> int:
        """Bind the port (and the admin socket) without accepting yet; the bound port."""
        if self.tcp is not None:
            return self.port
        tls = self.ssl_context is not None
        transport = "tls" if tls else "plaintext"
        try:
            tcp = await listen_tcp(
                lambda r, w: serve(r, w, transport),
                self.host,
                self.port,
                ssl_context=self.ssl_context,
                handshake_timeout_s=self.handshake_timeout_s,
                setting="link",
            )
        except PlaintextRefused:
            raise
        except OSError as exc:
            raise OSError(f"link {self.host}:{self.port}: {exc.strerror or exc}") from exc
        self.tcp = tcp
        self.port = tcp.sockets[0].getsockname()[1]
        if self.admin_socket:
            self.unix = await listen_unix(
                lambda r, w: serve(r, w, "unix"),
                self.admin_socket,
                self.admin_socket_mode,
                setting="link.admin_socket",
            )
        return self.port

    async def start_serving(self) -> None:
        assert self.tcp is not None
        await self.tcp.start_serving()
        if self.unix is not None:
            await self.unix.start_serving()

    def close(self) -> None:
        if self.tcp is not None:
            self.tcp.close()
        if self.unix is not None:
            self.unix.close()
            remove_unix_socket(str(self.admin_socket))


class Pending:
    """Connections accepted and not yet past the handshake: at most `bound` of each kind (TCP,
    the admin socket: a TCP flood never evicts the admin socket's), the oldest evicted."""

    def __init__(self, bound: int, timeout_s: float, stats: LinkStats) -> None:
        self.bound = bound
        self.timeout_s = timeout_s
        self.stats = stats
        self.conns: list[Connection] = []

    def admit(self, conn: Connection) -> None:
        """Count a new connection as pending; past the bound the oldest pending one goes (none
        of them has proved anything yet, and a real master says Hello at once)."""
        self.conns.append(conn)
        local = conn.transport == "unix"
        while sum((c.transport == "unix") == local for c in self.conns) > self.bound:
            oldest = next(c for c in self.conns if (c.transport == "unix") == local)
            self.conns.remove(oldest)
            self.stats.pending_evicted += 1
            oldest.log.info("pending_evicted", pending=self.bound, action="close")
            oldest.abort()

    def discard(self, conn: Connection) -> None:
        if conn in self.conns:
            self.conns.remove(conn)

    def expire(self, now: float) -> None:
        """Close the connections that did not say Hello within the handshake timeout."""
        for conn in [c for c in self.conns if now - c.opened_at > self.timeout_s]:
            self.stats.handshake_timeouts += 1
            conn.log.info("handshake_timeout", after_s=self.timeout_s, action="close")
            self.conns.remove(conn)
            conn.abort()


def read_size(conn: Connection) -> int:
    """Observers are read in small bites: a flood is decoded a little at a time, never in one
    long burst that would hold up a step."""
    return 65536 if conn.role is Role.MASTER or conn.role is None else 512


async def throttle(conn: Connection) -> None:
    """An observer out of its status budget is not read until it has earned a request again:
    the kernel's buffers fill and TCP flow control slows the peer, at no cost here."""
    bucket = conn.bucket
    if conn.role in (Role.MONITOR, Role.ADMIN) and bucket.tokens < 1.0:
        owed = conn.refused_in_bite + 1.0 - bucket.tokens  # what it asked beyond its budget
        conn.refused_in_bite = 0
        await asyncio.sleep(min(0.25, owed / bucket.rate_hz))
