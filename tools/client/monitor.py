"""Monitor and admin requests to a daemon: one request on a connection of its own
(`call`, `monitor_call`: `rcs status`, `rcs reset`, `rcs stop`, the chaos suite), or a
persistent monitor connection polled for the daemon's Status (`MonitorClient`: `rcs watch`;
any failure closes it, and the next poll connects again, so a watcher keeps retrying)."""

from __future__ import annotations

import ssl

from protocol.messages import HelloAck, Message, Reset, Role, Status, StatusRequest, Stop
from tools.client.connection import Connection, Target


def role_for(request: Message | None) -> Role:
    """The least role that may send `request`: halting and clearing a fault change the
    slave's state (admin), anything else only reads it (monitor)."""
    return Role.ADMIN if isinstance(request, Reset | Stop) else Role.MONITOR


async def call(
    target: Target,
    request: Message | None,
    reply_type: type[Message] | None,
    *,
    role: Role | None = None,
) -> tuple[HelloAck, Message | None]:
    """Connect as `role` (default: `role_for(request)`), send `request`, return the HelloAck
    and the first `reply_type` (no request: after the handshake; no reply type: once the
    request has left, as for a Stop)."""
    async with Connection(target, role or role_for(request)) as conn:
        assert conn.hello is not None
        if request is None:
            return conn.hello, None
        if reply_type is None:
            conn.send(request)
            await conn.drain()
            return conn.hello, None
        return conn.hello, await conn.request(request, reply_type)


async def monitor_call(
    host: str,
    port: int,
    request: Message | None,
    reply_type: type[Message] | None,
    *,
    ssl_context: ssl.SSLContext | None = None,
    server_hostname: str | None = None,
    timeout_s: float = 5.0,
    role: Role | None = None,
    unix_path: str | None = None,
) -> tuple[HelloAck, Message | None]:
    """`call` on the slave at `host:port` (or its admin socket `unix_path`)."""
    target = Target(host, port, ssl_context, server_hostname, timeout_s, unix_path)
    return await call(target, request, reply_type, role=role)


class MonitorClient:
    """Polls one daemon's Status (each answer within the target's `timeout_s`)."""

    def __init__(self, target: Target) -> None:
        self.target = target
        self._conn = Connection(target, Role.MONITOR)

    @property
    def hello(self) -> HelloAck | None:
        return self._conn.hello

    async def status(self) -> Status:
        """The daemon's Status now (connecting first if needed)."""
        try:
            if not self._conn.is_open:
                await self._conn.open()
            status = await self._conn.request(StatusRequest(), Status)
        except BaseException:
            await self._conn.close()
            raise
        assert isinstance(status, Status)
        return status

    async def close(self) -> None:
        await self._conn.close()
