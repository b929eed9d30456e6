"""Who is on the other end and what it may do (docs/protocol.md, threat model): on TCP with
mutual TLS the role is the one the peer's certificate names (subject OU); on plaintext TCP
(loopback mode only, by configuration) master and monitor roles only; on the local Unix admin
socket (file permissions decide who may connect) any role. A connection's credentials set the
ceiling of the roles its Hello may claim."""

from __future__ import annotations

import asyncio
import contextlib
import socket
import struct
from dataclasses import dataclass

import structlog

from firmware_shims.daemon.endpoints import TokenBucket
from firmware_shims.daemon.tls import AmbiguousRole, peer_names, peer_role
from protocol.errors import Reason, RemoteProtocolError
from protocol.messages import Role
from protocol.session import SlaveSession
from slave_daemon.server.status import LinkStats

log = structlog.get_logger("slave.server")

#: roles in order of privilege: a credential allows its own role and those below it
ROLE_RANK = {Role.MONITOR: 0, Role.MASTER: 1, Role.ADMIN: 2}
ROLE_OF_CERT = {"monitor": Role.MONITOR, "master": Role.MASTER, "admin": Role.ADMIN}


@dataclass(eq=False)
class Connection:
    session: SlaveSession
    writer: asyncio.StreamWriter
    peer: str
    log: structlog.typing.FilteringBoundLogger
    bucket: TokenBucket  # its StatusRequest budget
    transport: str = "plaintext"  # "tls", "plaintext" or "unix"
    ceiling: Role = Role.MASTER  # the highest role this connection's credentials allow
    role: Role | None = None  # once admitted
    overflow: bool = False  # admitted past every slot: Stop and Status only
    opened_at: float = 0.0
    refused_in_bite: int = 0  # StatusRequests refused since the connection was last throttled

    def send(self, data: bytes) -> None:
        if not self.writer.is_closing():
            self.writer.write(data)

    def abort(self) -> None:
        """Close without waiting for the peer (it may be gone: no FIN will come)."""
        transport = self.writer.transport
        if transport is not None and not transport.is_closing():
            transport.abort()


def credentials(conn: Connection, peer_name: str | None, stats: LinkStats) -> None:
    """What the transport proves about the peer: the ceiling of the roles it may take (and,
    on TLS, that its certificate names `peer_name`)."""
    writer = conn.writer
    if conn.transport == "unix":
        conn.ceiling = Role.ADMIN  # the socket's file permissions let it connect
        cred = writer.get_extra_info("socket")
        with contextlib.suppress(OSError, AttributeError):
            creds = cred.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
            pid, uid, gid = struct.unpack("3i", creds)
            conn.peer = f"unix:pid={pid},uid={uid},gid={gid}"
            conn.log = log.bind(peer=conn.peer)
        return
    if conn.transport == "plaintext":
        conn.ceiling = Role.MASTER  # loopback mode: no administration on plaintext TCP
        return
    cert = writer.get_extra_info("peercert")
    if peer_name:
        names = peer_names(cert)
        if peer_name not in names:
            raise RemoteProtocolError(
                Reason.UNAUTHORISED, f"peer certificate names {sorted(names)}"
            )
    try:
        role = peer_role(cert)
    except AmbiguousRole as exc:
        stats.unauthorised += 1
        raise RemoteProtocolError(Reason.UNAUTHORISED, str(exc)) from exc
    if role is None:
        conn.log.warning(
            "certificate_without_role",
            hint="issue it with OU=master, OU=monitor or OU=admin",
            action="monitor only",
        )
    conn.ceiling = ROLE_OF_CERT.get(role or "monitor", Role.MONITOR)


def check_role(conn: Connection, role: Role, stats: LinkStats) -> None:
    """A Hello may claim the connection's ceiling or a role below it, never more."""
    if ROLE_RANK[role] > ROLE_RANK[conn.ceiling]:
        stats.unauthorised += 1
        raise RemoteProtocolError(
            Reason.UNAUTHORISED,
            f"role {role.name} not allowed on this connection ({conn.transport}: at most "
            f"{conn.ceiling.name})",
        )
