"""The binary frame and an incremental decoder (sans-IO: bytes in, messages out).

    offset size field
    0      2    magic  b"\\xCA\\x7E"
    2      1    protocol version (3)
    3      1    message type
    4      1    flags (bit 0: REPLAY, this ack comes from the slave's ledger)
    5      1    reserved, must be 0
    6      4    session id (u32): in Hello and HelloAck the peer instance; in every later frame
                the slave's nonce from HelloAck (see protocol.session)
    10     8    sequence number (u64; steps and clamps: the action's number)
    18     4    payload length (u32, <= MAX_PAYLOAD)
    22     n    payload (see protocol.codec)
    22+n   4    CRC-32 (zlib) over header and payload
All integers big-endian. A decoder that raised is poisoned: the stream cannot be resynchronised
safely, so the connection must be closed.
"""

from __future__ import annotations

import struct
import zlib
from typing import NamedTuple

from protocol.errors import Reason, RemoteProtocolError, VersionMismatch
from protocol.messages import MESSAGE_TYPES, Message

MAGIC = b"\xca\x7e"
#: 2: HelloAck carries the session nonce, later frames are bound to it; 3: the combined step
#: (`Move`/`MoveAck`) that moves both axes at once
VERSION = 3
#: versions whose `Error` frame is byte for byte ours: a refusal for a peer of one of them is
#: sent in its own version, so that it can read the reason
ERROR_COMPATIBLE_VERSIONS = frozenset({2, 3})
HEADER = struct.Struct(">2sBBBBIQI")
CRC = struct.Struct(">I")
HEADER_SIZE = HEADER.size
MAX_PAYLOAD = 2048
MAX_FRAME = HEADER_SIZE + MAX_PAYLOAD + CRC.size

FLAG_REPLAY = 0x01
_KNOWN_FLAGS = FLAG_REPLAY
U32_MAX = 2**32 - 1
U64_MAX = 2**64 - 1


class Frame(NamedTuple):
    """One decoded frame: the message and its header fields."""

    message: Message
    session_id: int
    seq: int
    flags: int = 0

    @property
    def replay(self) -> bool:
        return bool(self.flags & FLAG_REPLAY)


def encode_frame(
    message: Message, *, session_id: int, seq: int = 0, flags: int = 0, version: int = VERSION
) -> bytes:
    """`version` other than ours only for an `Error` to a peer of another version."""
    payload = message.encode_payload()
    if len(payload) > MAX_PAYLOAD:
        raise ValueError(f"{type(message).__name__} payload {len(payload)} B > {MAX_PAYLOAD}")
    if not (0 <= session_id <= U32_MAX and 0 <= seq <= U64_MAX and 0 <= flags <= 0xFF):
        raise ValueError("header field out of range")
    head = HEADER.pack(MAGIC, version, message.TYPE, flags, 0, session_id, seq, len(payload))
    body = head + payload
    return body + CRC.pack(zlib.crc32(body))


class FrameDecoder:
    """Feed bytes in any chunking with `feed`; take whole frames with `next_frame` (None when
    more bytes are needed). Every violation raises `RemoteProtocolError` with a reason."""

    __slots__ = ("_buf", "_poisoned")

    def __init__(self) -> None:
        self._buf = bytearray()
        self._poisoned: RemoteProtocolError | None = None

    @property
    def buffered(self) -> int:
        return len(self._buf)

    def feed(self, data: bytes) -> None:
        if self._poisoned is not None:
            raise self._poisoned
        self._buf += data

    def _fail(self, reason: Reason, detail: str) -> RemoteProtocolError:
        self._poisoned = RemoteProtocolError(reason, detail)
        return self._poisoned

    def _version(self, peer_version: int) -> VersionMismatch:
        self._poisoned = VersionMismatch(peer_version, VERSION)
        return self._poisoned

    def next_frame(self) -> Frame | None:
        if self._poisoned is not None:
            raise self._poisoned
        buf = self._buf
        have = len(buf)
        if have < HEADER_SIZE:
            # check what has arrived of the header already, so that garbage fails fast
            if have >= 2 and buf[:2] != MAGIC:
                raise self._fail(Reason.BAD_MAGIC, f"magic {bytes(buf[:2]).hex()}")
            if have >= 3 and buf[2] != VERSION:
                raise self._version(buf[2])
            return None
        magic, version, mtype, flags, reserved, session_id, seq, length = HEADER.unpack_from(buf)
        if magic != MAGIC:
            raise self._fail(Reason.BAD_MAGIC, f"magic {magic.hex()}")
        if version != VERSION:
            raise self._version(version)
        if length > MAX_PAYLOAD:
            raise self._fail(Reason.FRAME_TOO_LARGE, f"payload length {length} > {MAX_PAYLOAD}")
        end = HEADER_SIZE + length
        if have < end + 4:
            return None
        if zlib.crc32(memoryview(buf)[:end]) != CRC.unpack_from(buf, end)[0]:
            raise self._fail(Reason.BAD_CRC, f"CRC mismatch in frame of type {mtype}")
        if reserved or flags & ~_KNOWN_FLAGS:
            raise self._fail(Reason.BAD_FIELD, f"reserved bits set (flags {flags:#x})")
        cls = MESSAGE_TYPES.get(mtype)
        if cls is None:
            raise self._fail(Reason.UNKNOWN_TYPE, f"message type {mtype}")
        payload = buf[HEADER_SIZE:end]
        del buf[: end + 4]
        try:
            message = cls.decode_payload(payload)
        except RemoteProtocolError as exc:
            self._poisoned = exc
            raise
        return Frame(message, session_id, seq, flags)

    def frames(self) -> list[Frame]:
        """All whole frames buffered now."""
        out: list[Frame] = []
        while (frame := self.next_frame()) is not None:
            out.append(frame)
        return out
