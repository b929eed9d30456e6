"""The 4× decoding table, the numpy batch decoder against the per-edge reference, and the gpiod
backend over the simulated edge stream (a real fd in the event loop)."""

from __future__ import annotations

import asyncio
import math

import numpy as np
import pytest
from conftest import ManualClock
from hypothesis import given
from hypothesis import strategies as st

from firmware_shims.encoder.gpiod_edges import GpiodEncoder
from firmware_shims.encoder.quadrature import (
    DELTA,
    ILLEGAL,
    EdgeBatch,
    QuadratureDecoder,
    decode_states,
    reference_decode_edges,
)
from firmware_shims.encoder.sim import SimEdgeRequest, SimEdgeType, SimValue, edges_between

# A leads B when counting up: AB = 00 -> 10 -> 11 -> 01 -> 00
FORWARD = {(0b00, 0b10), (0b10, 0b11), (0b11, 0b01), (0b01, 0b00)}


def test_table_covers_all_sixteen_transitions() -> None:
    for prev in range(4):
        for cur in range(4):
            i = prev * 4 + cur
            if (prev, cur) in FORWARD:
                assert DELTA[i] == 1 and not ILLEGAL[i]
            elif (cur, prev) in FORWARD:
                assert DELTA[i] == -1 and not ILLEGAL[i]
            elif prev == cur:
                assert DELTA[i] == 0 and not ILLEGAL[i]
            else:  # both lines changed: direction unknowable
                assert bin(prev ^ cur).count("1") == 2
                assert DELTA[i] == 0 and ILLEGAL[i]
    assert int(ILLEGAL.sum()) == 4 and int((DELTA != 0).sum()) == 8


def test_sampled_states_count_illegal_jumps() -> None:
    # up three, rest, down one, an illegal jump 11 -> 00 (no count), down one
    delta, illegal = decode_states(np.array([0b10, 0b11, 0b01, 0b01, 0b11, 0b00, 0b01]), 0b00)
    assert (delta, illegal) == (3 - 1 - 1, 1)


def _stream(c0: int, c1: int, seq0: int = 1) -> list[tuple[int, int, int, int]]:
    line, level = edges_between(c0, c1)
    return [
        (i * 1000, int(a), int(b), seq0 + i)
        for i, (a, b) in enumerate(zip(line, level, strict=True))
    ]


def _batch(events: list[tuple[int, int, int, int]]) -> EdgeBatch:
    cols = list(zip(*events, strict=True)) if events else [[], [], [], []]
    return EdgeBatch.from_lists(*cols)


def test_clean_motion_decodes_exactly_both_ways() -> None:
    dec = QuadratureDecoder()
    r = dec.feed(_batch(_stream(0, 1001)))
    assert (r.delta_n, r.errors_n) == (1001, 0)
    r = dec.feed(_batch(_stream(1001, -250, seq0=1002)))
    assert (r.delta_n, r.errors_n) == (-1251, 0) and dec.count == -250


def test_lost_edge_is_an_illegal_transition_not_a_count() -> None:
    events = _stream(0, 40)
    del events[17]  # one edge lost without a trace (no sequence number consumed)
    events = [(t, ln, lv, i + 1) for i, (t, ln, lv, _) in enumerate(events)]
    r = QuadratureDecoder().feed(_batch(events))
    assert r.illegal_n >= 1 and r.lost_n == 0
    assert abs(r.delta_n) < 40  # never more motion than there was


def test_kernel_drops_are_sequence_gaps() -> None:
    events = _stream(0, 100)
    kept = events[:30] + events[37:]  # the kernel's queue dropped 7 events (seqnos skip)
    dec = QuadratureDecoder(first_seqno=1)
    r = dec.feed(_batch(kept[:50]))
    r2 = dec.feed(_batch(kept[50:]))
    assert r.lost_n + r2.lost_n == 7
    assert r.reordered_n == r2.reordered_n == 0


def test_rejects_bad_line_numbers() -> None:
    with pytest.raises(ValueError):
        QuadratureDecoder().feed(EdgeBatch.from_lists([0], [2], [1], [1]))


events_st = st.lists(
    st.tuples(st.integers(0, 1), st.integers(0, 1), st.integers(-1, 3)),
    min_size=0,
    max_size=300,
)


@given(events_st, st.integers(0, 3), st.lists(st.integers(1, 50), min_size=1, max_size=8))
def test_batch_decoder_equals_reference(raw, initial, cuts) -> None:
    """Random lines, levels (legal or not) and sequence steps (gaps, repeats), cut into random
    batches: the numpy decoder agrees with the per-edge loop on every figure."""
    seq, events = 100, []
    for i, (line, level, step) in enumerate(raw):
        seq += step
        events.append((i, line, level, seq))
    ref = reference_decode_edges(events, initial, last_seqno=99)
    dec = QuadratureDecoder(initial, first_seqno=100)
    i = 0
    for cut in [*cuts, len(events)]:
        if i >= len(events):
            break
        dec.feed(_batch(events[i : i + cut]))
        i += cut
    while i < len(events):
        dec.feed(_batch(events[i : i + 64]))
        i += 64
    assert (dec.count, dec.illegal_n, dec.lost_n, dec.reordered_n, dec.state) == ref


@given(st.lists(st.integers(-60, 60), min_size=1, max_size=30))
def test_simulated_random_walk_decodes_exactly(walk) -> None:
    c, events, seq = 0, [], 1
    for target in np.cumsum(walk):
        chunk = _stream(c, int(target), seq)
        events += chunk
        seq += len(chunk)
        c = int(target)
    dec = QuadratureDecoder(first_seqno=1)
    dec.feed(_batch(events))
    assert dec.count == c and dec.illegal_n == dec.lost_n == 0


# -- the gpiod backend over the simulated edge stream ------------------------------------------
def _encoder(req: SimEdgeRequest) -> GpiodEncoder:
    def open_request() -> SimEdgeRequest:
        return req

    return GpiodEncoder(
        open_request,
        req.offsets,
        rising=SimEdgeType.RISING_EDGE,
        active=SimValue.ACTIVE,
        name="wheel",
    )


async def _drain(
    enc: GpiodEncoder, req: SimEdgeRequest, clock: ManualClock, until_s: float, dt_s: float = 0.002
) -> None:
    while clock.t < until_s:
        clock.t = min(until_s, clock.t + dt_s)
        req.generate(clock.t)
        await asyncio.sleep(0)  # the loop's reader callback runs on the readable fd
        await asyncio.sleep(0)


def test_gpiod_backend_reads_the_fd_in_the_loop() -> None:
    clock = ManualClock()
    pos = lambda t: 12.0 * math.sin(t * 2.0) + 0.1  # noqa: E731 - forward and back
    req = SimEdgeRequest(pos, clock, counts_per_unit=40.0, offsets=(5, 6), substeps_n=20)
    enc = _encoder(req)

    async def main() -> None:
        await enc.open()
        await _drain(enc, req, clock, 4.0)
        for _ in range(5):
            await asyncio.sleep(0)
        reading = enc.read()
        assert reading.count == math.floor(pos(4.0) * 40.0) - math.floor(pos(0.0) * 40.0)
        assert reading.errors_n == 0 and enc.batches_n > 10
        await enc.close()

    asyncio.run(main())


def test_gpiod_backend_reports_lost_and_dropped_edges() -> None:
    clock = ManualClock()
    req = SimEdgeRequest(
        lambda t: 30.0 * t,
        clock,
        counts_per_unit=40.0,
        lose_prob=0.02,
        event_buffer_size=64,
        seed=3,
    )
    enc = _encoder(req)

    async def main() -> None:
        await enc.open()
        await _drain(enc, req, clock, 1.0)
        req.generate(1.5)  # 2,400 edges at once: the 64-event kernel queue overflows
        for _ in range(200):
            await asyncio.sleep(0)
        reading = enc.read()
        assert req.lost_n > 0 and req.dropped_n > 0
        assert enc.decoder.lost_n == req.dropped_n  # every drop seen as a gap
        assert enc.decoder.illegal_n > 0 and reading.errors_n > 0 and reading.error
        assert reading.count < 1.5 * 30.0 * 40.0  # errors never add motion
        await enc.close()

    asyncio.run(main())
