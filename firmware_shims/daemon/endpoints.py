"""What the slave's link server and the master's status endpoint share: listening on TCP (TLS, or
plaintext only where the bound socket really is loopback) and on a local Unix socket whose file
permissions decide who may connect, a token bucket per connection so that monitoring never
starves the steps, and packing a daemon's report into one `Status.extra_json`."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import ssl
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from firmware_shims.daemon.tls import require_loopback_bound
from protocol.errors import Reason, RemoteProtocolError

#: `Status.extra_json`'s bound (the frame's): the daemons' sections are packed to fit it
EXTRA_JSON_MAX = 1500
#: what stands for a section too long for the frame
OMITTED = "omitted (too long for one Status frame)"
#: a connection this many times its burst past its budget is flooding: it is cut off
FLOOD_BURSTS = 4

Handler = Callable[[asyncio.StreamReader, asyncio.StreamWriter], Awaitable[None]]


class PlaintextRefused(OSError):
    """Plaintext TCP bound to an address that is not loopback."""


async def listen_tcp(
    handler: Handler,
    host: str,
    port: int,
    *,
    ssl_context: ssl.SSLContext | None,
    handshake_timeout_s: float,
    setting: str,
) -> asyncio.Server:
    """A TCP server, not yet serving. Plaintext is refused (`PlaintextRefused`, naming
    `setting`.host) unless every bound socket is loopback: a wildcard or a name resolving
    elsewhere is never served without TLS. A bind failure is an `OSError` as the OS says it."""
    tls = ssl_context is not None
    server = await asyncio.start_server(
        handler,
        host,
        port,
        ssl=ssl_context,
        ssl_handshake_timeout=handshake_timeout_s if tls else None,
        start_serving=False,
    )
    if not tls:
        try:
            require_loopback_bound(f"{setting}.host", server.sockets)
        except OSError as exc:
            server.close()
            raise PlaintextRefused(str(exc)) from exc
    return server


async def listen_unix(handler: Handler, path: str, mode: int, *, setting: str) -> asyncio.Server:
    """A local Unix socket server, not yet serving, with the file mode that decides who may
    connect. A stale socket of an earlier run is replaced (the caller's TCP bind is the lock);
    a failure is one `OSError` line naming `setting` and the path."""
    sock_path = Path(path)
    try:
        if sock_path.is_socket():
            sock_path.unlink()
        server = await asyncio.start_unix_server(handler, path=path, start_serving=False)
        os.chmod(path, mode)
    except OSError as exc:
        raise OSError(f"{setting} {path}: {exc.strerror or exc}") from exc
    return server


def remove_unix_socket(path: str) -> None:
    """Remove the socket file at shutdown (already gone: nothing to do)."""
    with contextlib.suppress(OSError):
        os.unlink(path)


def peer_label(writer: asyncio.StreamWriter, transport: str) -> str:
    """host:port of a TCP peer; the transport's name for a Unix socket peer."""
    name = writer.get_extra_info("peername")
    return "{}:{}".format(*name[:2]) if isinstance(name, tuple) else transport


@dataclass
class TokenBucket:
    """StatusRequests a connection may send: `rate_hz` on average, `burst` at once. A
    connection far past its budget (`FLOOD_BURSTS` bursts refused in a row) is cut off."""

    rate_hz: float
    burst: int
    tokens: float = 0.0
    at: float = 0.0
    over: int = 0  # requests refused in a row

    def take(self, now: float) -> bool:
        """One request now: True if it is within the budget."""
        self.tokens = min(float(self.burst), self.tokens + (now - self.at) * self.rate_hz)
        self.at = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            self.over = 0
            return True
        self.over += 1
        return False

    @property
    def flooding(self) -> bool:
        """So far past the budget that the connection is cut off (`cut_off`)."""
        return self.over > FLOOD_BURSTS * self.burst

    def cut_off(self) -> RemoteProtocolError:
        """The error that closes a flooding connection."""
        return RemoteProtocolError(
            Reason.RATE_LIMITED,
            f"status requested faster than {self.rate_hz:g}/s; connection closed",
        )


def fit_json(extra: dict[str, Any], limit: int = EXTRA_JSON_MAX, *, trim: str = "") -> str:
    """Compact JSON within `limit` characters: the list under `trim` loses its oldest rows
    first, then the largest sections are replaced by a note rather than cut mid-text (`{}` if
    even the notes do not fit)."""
    extra = dict(extra)
    while True:
        text = json.dumps(extra, default=str, separators=(",", ":"))
        if len(text) <= limit:
            return text
        rows = extra.get(trim)
        if isinstance(rows, list) and len(rows) > 1:
            extra[trim] = rows[1:]
            continue
        whole = [k for k, v in extra.items() if v != OMITTED]
        if not whole:
            return "{}"
        extra[max(whole, key=lambda k: len(json.dumps(extra[k], default=str)))] = OMITTED
