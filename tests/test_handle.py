"""The handle (real code) over the simulated LS7366R, PCF8591 and clutch switch: the clutch
never makes a jump, bad input never becomes motion, the battery refuses motion when critical."""

from __future__ import annotations

import asyncio

import numpy as np
from conftest import ManualClock, drain

from firmware_shims.adc.pcf8591 import AnalogMonitor, Pcf8591
from firmware_shims.adc.sim import SimI2cBus, SimPcf8591
from firmware_shims.encoder.ls7366r import Ls7366r
from firmware_shims.encoder.sim import SimLs7366r
from firmware_shims.gpio import DebouncedSwitch
from firmware_shims.gpio.sim import SimSwitch
from firmware_shims.motion.config import SimHardwareMotionConfig
from firmware_shims.motion.handle import Handle, HandleConfig
from firmware_shims.motion.sim_hardware import build_sim_handle

CPM = 500.0
DT = 0.001


class Rig:
    """A handle whose knob, switch and analog inputs the test sets directly."""

    def __init__(self, **handle_cfg) -> None:
        self.clock = ManualClock()
        self.knob_mm = 10.0
        self.angle = 0.0
        # the ADC's staleness is real (wall-clock) time, the rig's clock is manual: a loaded
        # machine must not make a deterministic run stale, so only the staleness test sets it
        handle_cfg.setdefault("analog", {"stale_s": 60.0})
        self.config = HandleConfig(**handle_cfg)
        self.tchip = SimLs7366r(lambda _t: self.knob_mm, self.clock, CPM)
        self.rchip = SimLs7366r(
            lambda _t: self.angle, self.clock, self.config.rotation_counts_per_deg
        )
        self.switch = SimSwitch(self.clock.now, bounce_s=0.003, seed=1)
        self.bus = SimI2cBus()
        self.adc = SimPcf8591(3.3)
        self.bus.attach(0x48, self.adc)
        a = self.config.analog
        self.adc.set_input_v(a.clamp_channel, 2.8)
        self.set_battery(12.2)
        self.monitor = AnalogMonitor(Pcf8591(self.bus), a)
        self.handle = Handle(
            self.clock,
            self.config,
            Ls7366r(self.tchip, "translation", max_counts_per_s=1000 * CPM, now=self.clock.now),
            Ls7366r(self.rchip, "rotation", max_counts_per_s=1e7, now=self.clock.now),
            DebouncedSwitch(self.switch, self.config.clutch),
            self.monitor,
        )
        self.samples = []

    def set_battery(self, pack_v: float) -> None:
        a = self.config.analog
        self.adc.set_input_v(a.battery_channel, pack_v / a.battery_divider)

    async def open(self) -> None:
        await self.handle.open()
        await self.monitor.stop()  # the test polls the ADC itself, deterministically

    async def run(self, seconds: float, velocity_mm_s: float = 0.0) -> None:
        for _ in range(round(seconds / DT)):
            self.clock.t += DT
            self.knob_mm += velocity_mm_s * DT
            if round(self.clock.t / DT) % 10 == 0:
                self.monitor.poll_once()
            self.samples.append(await self.handle.read())

    def press(self, pressed: bool) -> None:
        self.switch.add(self.clock.t, pressed)

    @property
    def x(self) -> np.ndarray:
        return np.array([s.translation_mm for s in self.samples])


def test_clutch_absorbs_the_return_with_no_jump() -> None:
    rig = Rig()

    async def main() -> None:
        await rig.open()
        await rig.run(1.0, 40.0)  # +40 mm
        rig.press(True)
        await rig.run(0.875, -40.0)  # knob back -35 mm, not sent
        rig.press(False)
        await rig.run(0.5, 0.0)
        await rig.run(0.5, 30.0)  # +15 mm from the new knob position

    asyncio.run(main())
    x = rig.x - rig.x[0]
    assert abs(x[-1] - (40 + 15)) <= 0.1  # the travel outside clutch, to a few counts
    assert np.max(np.abs(np.diff(x))) <= 40.0 * DT + 2 / CPM  # never more than the hand moved
    assert rig.handle.clutch.presses_n == 1
    assert not any(s.fault for s in rig.samples)


def test_encoder_noise_burst_faults_freezes_and_rearms_without_a_jump() -> None:
    rig = Rig()

    async def main() -> None:
        await rig.open()
        await rig.run(0.2, 20.0)
        for _ in range(6):  # a noisy line: the count jumps again and again
            rig.tchip.inject_noise(20_000)
            await rig.run(0.002)
        assert rig.handle.fault.startswith("encoder error burst")
        frozen = rig.samples[-1].translation_mm
        await rig.run(0.3, 20.0)  # the operator keeps moving: none of it is sent
        assert all(s.translation_mm == frozen and s.fault for s in rig.samples[-300:])
        await rig.run(0.4)  # the noise is gone: still latched until re-armed
        assert rig.handle.fault
        rig.press(True)
        await rig.run(0.05)
        rig.press(False)
        await rig.run(0.05)
        assert rig.handle.fault == ""
        await rig.run(0.1, 20.0)

    asyncio.run(main())
    x = rig.x
    assert np.max(np.abs(np.diff(x))) <= 20.0 * DT + 2 / CPM
    # sent travel: before the fault and after the re-arm only (0.2 s + 0.1 s at 20 mm/s)
    assert abs((x[-1] - x[0]) - 6.0) < 0.1


def test_unplugged_counter_is_a_fault_not_motion() -> None:
    rig = Rig()

    async def main() -> None:
        await rig.open()
        await rig.run(0.1, 10.0)
        rig.tchip.connected = False
        await rig.run(0.1, 10.0)

    asyncio.run(main())
    assert "no chip answering" in rig.samples[-1].fault
    assert rig.x[-1] == rig.x[-100]


def test_encoder_missing_at_start_faults_immediately() -> None:
    rig = Rig()
    rig.rchip.connected = False

    async def main() -> None:
        await rig.open()
        await rig.run(0.01, 10.0)

    asyncio.run(main())
    assert "rotation" in rig.samples[0].fault and "not answering" in rig.samples[0].fault


def test_bouncing_clutch_switch_is_reported() -> None:
    rig = Rig()

    async def main() -> None:
        await rig.open()
        rig.switch.chatter = True
        await rig.run(0.2, 10.0)

    asyncio.run(main())
    assert "bouncing" in rig.samples[-1].fault
    assert rig.handle.clutch.presses_n == 0  # chatter never counted as a press


def test_ordinary_contact_bounce_is_debounced() -> None:
    rig = Rig()

    async def main() -> None:
        await rig.open()
        await rig.run(0.05)  # released at start-up (held at start-up is not a press)
        for _ in range(5):
            rig.press(True)
            await rig.run(0.1)
            rig.press(False)
            await rig.run(0.1)

    asyncio.run(main())
    assert rig.handle.clutch.presses_n == 5 and rig.handle.clutch.raw_changes_n >= 10
    assert not any(s.fault for s in rig.samples)


def test_i2c_failure_goes_stale_and_faults() -> None:
    rig = Rig(analog={"stale_s": 0.05})

    async def main() -> None:
        await rig.open()
        rig.bus.fail_next(10**6)
        await asyncio.sleep(0.08)  # staleness is real time (the bus is real time)
        await rig.run(0.02, 10.0)

    asyncio.run(main())
    assert "ADC (PCF8591) silent" in rig.samples[-1].fault


def test_battery_low_warns_critical_refuses_motion() -> None:
    rig = Rig()

    async def main() -> None:
        await rig.open()
        rig.set_battery(10.5)
        await rig.run(0.1, 10.0)
        assert rig.samples[-1].fault == "" and rig.monitor.state.battery == "low"
        rig.set_battery(9.5)
        await rig.run(0.1, 10.0)
        assert "battery critically low" in rig.samples[-1].fault
        rig.set_battery(10.1)  # above critical but within the re-arm margin: refused
        rig.press(True)
        await rig.run(0.05)
        rig.press(False)
        await rig.run(0.05)
        assert rig.handle.fault

    asyncio.run(main())


def test_clamp_lever_and_force_indicator() -> None:
    rig = Rig()

    async def main() -> None:
        await rig.open()
        await rig.run(0.05)
        assert rig.samples[-1].clamp_closed
        rig.adc.set_input_v(rig.config.analog.clamp_channel, 0.5)
        await rig.run(0.05)
        assert not rig.samples[-1].clamp_closed and not rig.samples[-1].fault
        rig.handle.show_force(0.5)
        await rig.run(0.02)
        assert rig.adc.dac == round(0.25 * 255)

    asyncio.run(main())


def test_sim_hardware_handle_follows_the_operator_through_the_clutch() -> None:
    """The factory-built handle: operator script with a clutch return, LS7366R sims."""
    cfg = SimHardwareMotionConfig(
        backend="sim_hardware",
        targets_mm=[150.0],
        retract=False,
        seed=4,
        handle={"analog": {"stale_s": 60.0}},  # wall-clock staleness, manual clock: see Rig
    )
    clock = ManualClock()
    handle, sims = build_sim_handle(cfg, clock)
    assert sims.script.clutch  # 150 mm on a 120 mm handle needs a re-grip

    samples = drain(handle, clock)
    x = np.array([s.translation_mm for s in samples])
    assert abs((x[-1] - x[0]) - sims.script.effective_travel_mm) <= 2 / CPM
    assert np.max(np.abs(np.diff(x))) < 1.0  # no jump at the clutch
    assert any(s.clutch_engaged for s in samples) and not any(s.fault for s in samples)
