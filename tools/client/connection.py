"""Where a daemon answers (`Target`: TCP, TLS or the slave's admin Unix socket), the one error
for not reaching it or being refused (`ClientError`, one line for the user), and one session
with it (`Connection`): the handshake as a role, then messages both ways, every frame checked
by the sans-IO `ClientSession` against the same state table as the daemons'."""

from __future__ import annotations

import asyncio
import contextlib
import secrets
import ssl
import time
from dataclasses import dataclass

from protocol import ClientSession
from protocol.errors import ProtocolError, VersionMismatch
from protocol.messages import Error, HelloAck, Message, Role

#: why a connection needs the admin role and how to get it
ADMIN_HINT = (
    "needs the admin role: give the slave's admin socket (--socket /run/rcs/slave.sock) "
    "or a [link.tls] admin certificate"
)


class ClientError(RuntimeError):
    """A daemon that cannot be reached, does not answer in time, is not an RCS daemon, or
    refused us: one line for the user, naming the daemon."""


@dataclass(frozen=True)
class Target:
    """Where a daemon answers: `unix_path` (the slave's admin socket, whose permissions are
    the credential) when given, else TCP `host:port`, with TLS when `ssl_context` is set."""

    host: str
    port: int
    ssl_context: ssl.SSLContext | None = None
    server_hostname: str | None = None
    timeout_s: float = 10.0
    unix_path: str | None = None
    daemon: str = "slave"  # "slave" or "master": named in every error

    @property
    def where(self) -> str:
        return self.unix_path or f"{self.host}:{self.port}"

    def require_admin(self) -> None:
        """`ClientError` before connecting when nothing here can carry the admin role."""
        if self.unix_path is None and self.ssl_context is None:
            raise ClientError(ADMIN_HINT)

    async def open(self, timeout_s: float) -> tuple[asyncio.StreamReader, asyncio.StreamWriter]:
        try:
            async with asyncio.timeout(timeout_s):
                if self.unix_path:
                    return await asyncio.open_unix_connection(self.unix_path)
                return await asyncio.open_connection(
                    self.host,
                    self.port,
                    ssl=self.ssl_context,
                    server_hostname=self.server_hostname if self.ssl_context else None,
                )
        except (OSError, TimeoutError) as exc:
            raise ClientError(f"cannot reach the {self.daemon} at {self.where}: {exc}") from exc


class Connection:
    """One session with a daemon as `role`. A reader task turns the bytes into messages; an
    `Error` from the daemon, its closing the link or a frame outside the protocol ends the
    session, and every later `receive` raises `ClientError` saying so."""

    def __init__(
        self, target: Target, role: Role, *, software: str = "rcs", timeout_s: float | None = None
    ) -> None:
        self.target = target
        self.role = role
        self.software = software
        self.timeout_s = timeout_s if timeout_s is not None else target.timeout_s
        self.hello: HelloAck | None = None
        self._reset()

    def _reset(self) -> None:
        self.session = ClientSession(secrets.randbits(32), role=self.role, software=self.software)
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None
        self._inbox: asyncio.Queue[Message | None] = asyncio.Queue()  # None: link closed
        self._pump: asyncio.Task[None] | None = None
        self._closed_why = ""

    @property
    def is_open(self) -> bool:
        return self._writer is not None and not self._writer.is_closing()

    async def open(self) -> HelloAck:
        """Connect and hand-shake, in a fresh session (a connection open before is closed)."""
        await self.close()
        self._reset()
        self._reader, self._writer = await self.target.open(self.timeout_s)
        self._writer.write(self.session.connect())
        self._pump = asyncio.create_task(self._read_loop())
        msg = await self.receive(HelloAck)
        assert isinstance(msg, HelloAck)
        self.hello = msg
        return msg

    async def __aenter__(self) -> Connection:
        await self.open()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def _read_loop(self) -> None:
        assert self._reader is not None
        t = self.target
        try:
            while data := await self._reader.read(65536):
                for event in self.session.receive_data(data):
                    await self._inbox.put(event.message)
            self._closed_why = f"the {t.daemon} at {t.where} closed the connection"
        except VersionMismatch as exc:
            self._closed_why = (
                f"the {t.daemon} at {t.where} speaks protocol version {exc.peer_version}, this "
                f"tool {exc.own_version} (run the same release on both)"
            )
        except ProtocolError as exc:
            answered = " ".join(str(exc).split())
            if exc.reason.name in ("BAD_MAGIC", "BAD_VERSION"):
                self._closed_why = f"{t.where} is not an RCS {t.daemon} (it answered: {answered})"
            else:
                self._closed_why = f"protocol error from the {t.daemon}: {answered}"
        except (OSError, ssl.SSLError) as exc:
            self._closed_why = f"the {t.daemon} at {t.where}: {exc}"
        await self._inbox.put(None)

    async def receive(
        self, kind: type[Message] | tuple[type[Message], ...], timeout_s: float | None = None
    ) -> Message:
        """The next message of `kind` (others are passed over)."""
        wait_s = timeout_s or self.timeout_s
        deadline = time.monotonic() + wait_s
        while True:
            try:
                async with asyncio.timeout(max(0.0, deadline - time.monotonic())):
                    msg = await self._inbox.get()
            except TimeoutError as exc:
                raise ClientError(
                    f"no answer from the {self.target.daemon} within {wait_s:g} s"
                ) from exc
            if msg is None:
                self._inbox.put_nowait(None)  # stays closed for the next caller
                raise ClientError(self._closed_why)
            if isinstance(msg, Error):
                raise ClientError(
                    f"refused by the {self.target.daemon}: {msg.reason.name} {msg.detail}".strip()
                )
            if isinstance(msg, kind):
                return msg

    def send_bytes(self, data: bytes) -> None:
        if self._writer is None or self._writer.is_closing():
            raise ClientError(self._closed_why or "not connected")
        self._writer.write(data)

    def send(self, message: Message) -> None:
        """Send a request (checked against the state table for this role first)."""
        try:
            data = self.session.send(message)
        except ProtocolError as exc:
            raise ClientError(
                f"{type(message).__name__} cannot be sent as {self.role.name.lower()}: {exc}"
            ) from exc
        self.send_bytes(data)

    async def request(
        self, message: Message, reply: type[Message], timeout_s: float | None = None
    ) -> Message:
        self.send(message)
        return await self.receive(reply, timeout_s)

    async def drain(self) -> None:
        if self._writer is not None:
            await self._writer.drain()

    async def close(self) -> None:
        if self._pump is not None:
            self._pump.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self._pump
            self._pump = None
        if self._writer is not None:
            self._writer.close()
            with contextlib.suppress(Exception):
                await self._writer.wait_closed()
            self._writer = self._reader = None
