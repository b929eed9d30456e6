"""Typed protocol violations: every rejection carries a machine-readable reason."""

from __future__ import annotations

import enum


class Reason(enum.IntEnum):
    """Why a frame or message was refused. Sent on the wire in `Error.reason`."""

    BAD_MAGIC = 1
    BAD_VERSION = 2
    BAD_LENGTH = 3
    FRAME_TOO_LARGE = 4
    BAD_CRC = 5
    UNKNOWN_TYPE = 6
    BAD_FIELD = 7
    BAD_STATE = 8
    OUT_OF_ORDER = 9
    BUSY = 10
    BAD_SESSION = 11
    TIMEOUT = 12
    INTERNAL = 13
    STALE_SESSION = 14  # a frame or Hello of an earlier session (a replay, or a superseded master)
    FORBIDDEN = 15  # the peer's role may not send this message (see `protocol.state`)
    UNAUTHORISED = 20  # the connection's credentials do not allow this role or message
    RATE_LIMITED = 21  # a monitor asked for status faster than it may


class ProtocolError(Exception):
    """A violation of the wire protocol; the connection that produced it must be closed."""

    def __init__(self, reason: Reason, detail: str = "") -> None:
        self.reason = reason
        self.detail = detail
        super().__init__(f"{reason.name}: {detail}" if detail else reason.name)


class LocalProtocolError(ProtocolError):
    """We tried to send something the session state does not allow (a bug on our side)."""


class RemoteProtocolError(ProtocolError):
    """The peer sent something malformed or not allowed in the current state."""


class VersionMismatch(RemoteProtocolError):
    """The peer's frames carry another protocol version: `peer_version` is theirs. The refusal
    names both versions, and goes back in the peer's own version when its `Error` layout is
    ours (`protocol.frame.ERROR_COMPATIBLE_VERSIONS`), so that an older peer can read why."""

    def __init__(self, peer_version: int, own_version: int) -> None:
        self.peer_version = peer_version
        self.own_version = own_version
        super().__init__(
            Reason.BAD_VERSION,
            f"the peer speaks protocol version {peer_version}, this end speaks {own_version}",
        )
