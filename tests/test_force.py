"""The force stream: the parser against garbage, staleness reported as None (never zero), and
the real pyserial-asyncio-fast reader over a pty fed by the simulated amplifier."""

from __future__ import annotations

import asyncio
import os
import time

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from firmware_shims.daemon.clock import Clock
from firmware_shims.force import ForceConfig, NullForceSensor
from firmware_shims.force.serial import LineParser, SerialForceSensor
from firmware_shims.force.sim import SimForceSensor
from firmware_shims.registry import FORCE
from firmware_shims.serial_line.sim_pty import RelayPty

pytestmark = pytest.mark.timeout(30)


@pytest.mark.parametrize(
    ("line", "value"),
    [
        (b"+0.1234 N\r\n", 0.1234),
        (b"-1.500\n", -1.5),
        (b"0\r\n", 0.0),
        (b"  .5 N \n", 0.5),
        (b"1e-3\n", 0.001),
    ],
)
def test_parser_accepts_readings(line: bytes, value: float) -> None:
    parser = LineParser()
    assert parser.parse(line) == pytest.approx(value)
    assert parser.valid_n == 1 and parser.malformed_n == 0


@pytest.mark.parametrize(
    "line",
    [
        b"",
        b"\r\n",
        b"N\n",
        b"abc\n",
        b"1.2.3\n",
        b"0x10\n",
        b"--1\n",
        b"1,5\n",
        b"nan\n",
        b"inf\n",
        b"\x00\xff\xfe\n",
        b"1.0 kN\n",
        b"1" * 200 + b"\n",
        b"+0.1 N +0.2 N\n",
    ],
)
def test_parser_rejects_garbage_and_counts_it(line: bytes) -> None:
    parser = LineParser()
    assert parser.parse(line) is None
    assert parser.malformed_n == 1 and parser.valid_n == 0


def test_parser_rejects_over_range() -> None:
    parser = LineParser(range_n=2.0, overrange=1.1)
    assert parser.parse(b"2.2\n") == pytest.approx(2.2)
    assert parser.parse(b"-2.21\n") is None and parser.parse(b"99\n") is None
    assert parser.overrange_n == 2 and parser.valid_n == 1


@given(st.binary(max_size=80))
def test_parser_never_raises_and_every_line_is_counted(line: bytes) -> None:
    parser = LineParser()
    value = parser.parse(line)
    assert parser.valid_n + parser.malformed_n + parser.overrange_n == 1
    assert value is None or abs(value) <= 2.2


def test_missing_and_stale_are_none_not_zero() -> None:
    sensor = SerialForceSensor("/nonexistent", max_age_ms=50.0)
    assert sensor.reading() == (None, None)  # nothing yet
    sensor.feed(b"0.000 N\n")  # a real zero is a reading
    force, age = sensor.reading()
    assert force == 0.0 and age is not None and 0.0 <= age < 50.0
    time.sleep(0.08)
    assert sensor.reading() == (None, None)  # stale
    assert sensor.stats()["stale"] is True
    sensor.feed(b"garbage\n")  # garbage does not refresh it
    assert sensor.reading() == (None, None) and sensor.parser.malformed_n == 1
    assert NullForceSensor().reading() == (None, None)


def test_real_reader_over_a_pty_with_garbage_and_torn_lines() -> None:
    async def main() -> None:
        pty = RelayPty()
        reader_end, writer_end = await pty.start()
        sensor = SerialForceSensor(reader_end, max_age_ms=500.0)
        await sensor.start()
        fd = os.open(writer_end, os.O_RDWR | os.O_NOCTTY)
        try:
            os.write(fd, b"23 N\r\n")  # a torn first line (we joined mid-stream): dropped
            await asyncio.sleep(0.05)
            stream = b"+0.100 N\r\n#!?\r\n+0.120 N\r\n" + b"x" * 1000 + b"\r\n-0.050 N\r\n"
            os.write(fd, stream)
            deadline = time.monotonic() + 5.0
            while sensor.parser.valid_n < 3 and time.monotonic() < deadline:
                await asyncio.sleep(0.01)
            force, age = sensor.reading()
            assert force == pytest.approx(-0.05) and age is not None
            stats = sensor.stats()
            assert stats["valid_n"] == 3 and stats["malformed_n"] == 2
        finally:
            os.close(fd)
            await sensor.close()
            await pty.close()

    asyncio.run(main())


def test_simulated_amplifier_stream_end_to_end() -> None:
    async def main() -> None:
        cfg = ForceConfig(
            backend="sim", sim_rate_hz=200.0, sim_garbage_every_n=7, max_age_ms=100.0, seed=3
        )
        sensor = FORCE.build(cfg, Clock())
        assert isinstance(sensor, SimForceSensor)
        await sensor.start()
        try:
            samples = []
            deadline = time.monotonic() + 5.0
            while len(samples) < 30 and time.monotonic() < deadline:
                force, age = sensor.reading()
                if force is not None:
                    assert age is not None and age <= 100.0
                    samples.append(force)
                await asyncio.sleep(0.01)
            assert len(samples) >= 30
            assert all(abs(f) <= cfg.sim_amplitude_n + 5 * cfg.sim_noise_n for f in samples)
            # resolution 0.002 N
            assert np.allclose(np.round(np.array(samples) / 0.002) * 0.002, samples, atol=1e-6)
            stats = sensor.stats()
            assert stats["malformed_n"] >= 1 and stats["valid_n"] > stats["malformed_n"]
            assert sensor.amplifier is not None
            sensor.amplifier.paused = True  # the amplifier goes quiet: stale, not zero
            await asyncio.sleep(0.25)
            assert sensor.reading() == (None, None)
        finally:
            await sensor.close()

    asyncio.run(main())


def test_force_config_is_strict() -> None:
    with pytest.raises(ValueError):
        ForceConfig(backend="sim", bogus=1)  # type: ignore[call-arg]
    assert isinstance(FORCE.build(ForceConfig(), Clock()), NullForceSensor)
