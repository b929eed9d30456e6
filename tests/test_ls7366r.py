"""The LS7366R driver against the byte-level simulated chip on the simulated SPI bus."""

from __future__ import annotations

import asyncio

import pytest
from conftest import ManualClock

from firmware_shims.encoder import EncoderError
from firmware_shims.encoder.ls7366r import Ls7366r
from firmware_shims.encoder.sim import SimLs7366r
from firmware_shims.encoder.spi import SpiBus


class Knob:
    """A knob the test moves by hand (position in mm)."""

    def __init__(self) -> None:
        self.mm = 0.0

    def __call__(self, _t: float) -> float:
        return self.mm


class Spy(SpiBus):
    def __init__(self, inner: SpiBus) -> None:
        self.inner = inner
        self.sent: list[bytes] = []

    def xfer(self, data: bytes) -> bytes:
        self.sent.append(bytes(data))
        return self.inner.xfer(data)


def _rig(cpm: float = 500.0):
    clock, knob = ManualClock(), Knob()
    chip = SimLs7366r(knob, clock, cpm)
    spy = Spy(chip)
    enc = Ls7366r(spy, "translation", max_counts_per_s=1000.0 * cpm, now=clock.now)
    return clock, knob, chip, spy, enc


def test_configuration_bytes_on_the_wire() -> None:
    _, _, chip, spy, enc = _rig()
    enc.configure()
    assert spy.sent[:2] == [b"\x88\x03", b"\x90\x00"]  # MDR0 4x free-running, MDR1 4-byte
    assert b"\x20" in spy.sent and b"\x30" in spy.sent  # CLR CNTR, CLR STR
    assert (chip.mdr0, chip.mdr1) == (0x03, 0x00)
    assert any(s[0] == 0x60 and len(s) == 5 for s in spy.sent)  # RD CNTR + 4 bytes


def test_count_follows_the_knob_both_ways() -> None:
    clock, knob, _, _, enc = _rig()
    enc.configure()
    for mm in (1.0, 10.5, 3.25, -20.0):
        clock.t += 0.1
        knob.mm = mm
        r = enc.read()
        assert r.count == round(mm * 500) and r.errors_n == 0
    status = enc.read_status()
    assert status.count_enabled and not status.power_loss and status.negative
    assert not status.counting_up


def test_unwraps_the_32_bit_counter() -> None:
    clock, knob, chip, _, enc = _rig()
    enc.configure()
    # preload CNTR just below 2^31 through DTR, as a long session would reach it
    start = 2**31 - 300
    chip.xfer(bytes([0x98, *start.to_bytes(4, "big")]))  # WR DTR
    chip.xfer(b"\xe0")  # LOAD CNTR from DTR
    enc.read()  # the jump from 0 is rejected as an error, and re-based
    base = enc.count
    for k in range(1, 6):
        clock.t += 0.01
        knob.mm = k * 0.5  # +250 counts a time: through +2^31 into negative raw values
        r = enc.read()
        assert r.errors_n == 0
    assert enc.read_raw_count() < 0  # the register wrapped...
    assert enc.count - base == 5 * 250  # ...the unwrapped count did not


def test_sim_counter_width_follows_mdr1() -> None:
    _, knob, chip, _, _ = _rig()
    chip.xfer(b"\x88\x03")
    chip.xfer(b"\x90\x02")  # 2-byte counter
    chip.xfer(b"\x20")
    knob.mm = 140.0  # 70,000 counts
    reply = chip.xfer(b"\x60\x00\x00")
    assert int.from_bytes(reply[1:3], "big") == 70_000 % 65536
    assert chip.xfer(b"\x70\x00")[1] & 0x80  # carry latched


def test_disconnected_chip_fails_configuration_with_a_hint() -> None:
    _, _, chip, _, enc = _rig()
    chip.connected = False
    with pytest.raises(EncoderError) as err:
        asyncio.run(enc.open())
    assert "not answering" in err.value.reason and "MISO" in err.value.hint


def test_unplugged_or_reset_at_runtime_is_fatal_and_not_motion() -> None:
    clock, knob, chip, _, enc = _rig()
    enc.configure()
    knob.mm = 2.0
    clock.t = 0.1
    assert enc.read().count == 1000
    chip.connected = False
    r = enc.read()
    assert r.fatal and "0xff" in r.fatal and r.count == 1000
    chip.connected = True
    chip.power_cycle()
    knob.mm = 3.0
    r = enc.read()
    assert "power-loss" in r.fatal and r.count == 1000


def test_noise_jump_is_an_error_not_motion() -> None:
    clock, _, chip, _, enc = _rig()
    enc.configure()
    clock.t = 0.001
    chip.inject_noise(50_000)  # 100 mm in 1 ms: no hand does that
    r = enc.read()
    assert r.errors_n == 1 and "jumped" in r.error and r.count == 0
    clock.t = 0.002
    assert enc.read().count == 0  # re-based on the new raw value, no late jump
