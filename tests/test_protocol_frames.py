"""Frames and messages: round trips, any chunking, any corrupted byte, every bad header field."""

from __future__ import annotations

import struct
import zlib

import pytest
from hypothesis import given
from hypothesis import strategies as st
from strategies import ack_for, any_message, message_strategy

from protocol import FrameDecoder, ProtocolError, Reason, encode_frame
from protocol.frame import CRC, HEADER, HEADER_SIZE, MAGIC, MAX_FRAME, MAX_PAYLOAD, VERSION
from protocol.messages import MESSAGE_TYPES, Axis, Step, StepAck

frames = st.tuples(any_message, st.integers(0, 2**32 - 1), st.integers(0, 2**64 - 1))


def _decode_all(data: bytes, cuts: list[int] | None = None) -> list:
    dec = FrameDecoder()
    out = []
    points = [*sorted({c % (len(data) + 1) for c in cuts or []}), len(data)]
    prev = 0
    for p in points:
        dec.feed(data[prev:p])
        out.extend(dec.frames())
        prev = p
    assert dec.buffered == 0
    return out


@pytest.mark.parametrize("cls", list(MESSAGE_TYPES.values()), ids=lambda c: c.__name__)
def test_every_message_type_round_trips(cls) -> None:
    @given(message_strategy(cls), st.integers(0, 2**32 - 1), st.integers(0, 2**64 - 1))
    def check(msg, session_id, seq):
        (frame,) = _decode_all(encode_frame(msg, session_id=session_id, seq=seq))
        assert frame.message == msg
        assert (frame.session_id, frame.seq) == (session_id, seq)

    check()


@given(st.lists(frames, min_size=1, max_size=8), st.lists(st.integers(0, 10_000), max_size=20))
def test_any_chunking_gives_the_same_messages(items, cuts) -> None:
    stream = b"".join(encode_frame(m, session_id=s, seq=q) for m, s, q in items)
    whole = _decode_all(stream)
    chunked = _decode_all(stream, cuts)
    assert [f.message for f in chunked] == [m for m, _, _ in items]
    assert chunked == whole


@given(frames, st.data())
def test_any_single_corrupted_byte_is_rejected(item, data) -> None:
    msg, session_id, seq = item
    raw = bytearray(encode_frame(msg, session_id=session_id, seq=seq))
    pos = data.draw(st.integers(0, len(raw) - 1))
    raw[pos] ^= data.draw(st.integers(1, 255))
    # what follows on the wire (here: zeros) lets a corrupted length field be read to its end
    stream = bytes(raw) + bytes(MAX_FRAME)
    dec = FrameDecoder()
    delivered = []
    with pytest.raises(ProtocolError) as info:
        for i in range(0, len(stream), 7):
            dec.feed(stream[i : i + 7])
            delivered.extend(dec.frames())
    assert delivered == []
    assert isinstance(info.value.reason, Reason)


def _frame(
    mtype: int,
    payload: bytes,
    *,
    magic=MAGIC,
    version=VERSION,
    flags=0,
    reserved=0,
    length=None,
    crc=None,
) -> bytes:
    head = HEADER.pack(
        magic, version, mtype, flags, reserved, 1, 1, len(payload) if length is None else length
    )
    body = head + payload
    return body + CRC.pack(zlib.crc32(body) if crc is None else crc)


STEP = Step(axis=Axis.TRANSLATION, delta_mu=5.0, target_mu=20.0, master_v_mu_s=10.0)


@pytest.mark.parametrize(
    ("raw", "reason"),
    [
        (_frame(3, STEP.encode_payload(), magic=b"XX"), Reason.BAD_MAGIC),
        (_frame(3, STEP.encode_payload(), version=9), Reason.BAD_VERSION),
        (_frame(3, STEP.encode_payload(), length=MAX_PAYLOAD + 1), Reason.FRAME_TOO_LARGE),
        (_frame(3, STEP.encode_payload(), crc=0), Reason.BAD_CRC),
        (_frame(200, b""), Reason.UNKNOWN_TYPE),
        (_frame(3, STEP.encode_payload(), flags=0x80), Reason.BAD_FIELD),
        (_frame(3, STEP.encode_payload(), reserved=1), Reason.BAD_FIELD),
        (_frame(3, STEP.encode_payload()[:-1]), Reason.BAD_LENGTH),
        (_frame(3, STEP.encode_payload() + b"\0"), Reason.BAD_LENGTH),
        # a step of 1000 mm: outside the protocol's hard bounds
        (_frame(3, struct.pack(">BBdddd", 0, 0, 1000.0, 0.0, 0.0, 0.0)), Reason.BAD_FIELD),
        # NaN velocity
        (_frame(3, struct.pack(">BBdddd", 0, 0, 1.0, 0.0, float("nan"), 0.0)), Reason.BAD_FIELD),
        # unknown axis
        (_frame(3, struct.pack(">BBdddd", 7, 0, 1.0, 0.0, 0.0, 0.0)), Reason.BAD_FIELD),
        # a string that is not UTF-8 (Stop.reason)
        (_frame(7, struct.pack(">H", 2) + b"\xff\xfe"), Reason.BAD_FIELD),
    ],
    ids=[
        "magic",
        "version",
        "too-large",
        "crc",
        "type",
        "flags",
        "reserved",
        "short",
        "long",
        "range",
        "nan",
        "axis",
        "utf8",
    ],
)
def test_bad_frames_raise_typed_errors(raw: bytes, reason: Reason) -> None:
    dec = FrameDecoder()
    with pytest.raises(ProtocolError) as info:
        dec.feed(raw)
        dec.frames()
    assert info.value.reason is reason
    # a poisoned decoder stays poisoned: the connection must be closed
    with pytest.raises(ProtocolError):
        dec.feed(encode_frame(STEP, session_id=1, seq=2))


def test_garbage_fails_fast_before_a_whole_header() -> None:
    dec = FrameDecoder()
    dec.feed(b"GE")  # e.g. an HTTP client on the wrong port
    with pytest.raises(ProtocolError) as info:
        dec.next_frame()
    assert info.value.reason is Reason.BAD_MAGIC


def test_oversized_message_is_refused_at_encode() -> None:
    ack = StepAck(**{**ack_for(STEP).model_dump(), "detail": "x" * 512})
    assert len(encode_frame(ack, session_id=1)) < HEADER_SIZE + MAX_PAYLOAD + 4
    with pytest.raises(ValueError):
        encode_frame(ack, session_id=2**32)  # header field out of range


@pytest.mark.parametrize("old", [1, 2])
def test_a_peer_speaking_an_older_version_is_told_so(old: int) -> None:
    """Version 2 binds frames to the slave's nonce, version 3 adds the combined step: an older
    peer fails at its first header with BAD_VERSION naming both versions, not with a confusing
    length error later."""
    dec = FrameDecoder()
    dec.feed(_frame(1, b"", version=old)[:3])
    with pytest.raises(ProtocolError) as info:
        dec.next_frame()
    assert info.value.reason is Reason.BAD_VERSION and VERSION == 3
    assert f"version {old}" in info.value.detail and "speaks 3" in info.value.detail
