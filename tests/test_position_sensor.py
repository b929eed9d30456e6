"""The position-sensor boundary: the LS7366R scale at the byte level (the master's driver over
the simulated chip), its configuration, its registry, and what each side of the motor's sensor
sees in the simulated world (both simulated drives)."""

from __future__ import annotations

import asyncio
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import ManualClock
from test_ls7366r import Knob, Spy

from firmware_shims.daemon.clock import make_clock
from firmware_shims.daemon.config import ConfigError, load_config
from firmware_shims.drive import DriveFault
from firmware_shims.drive.azd_kd.config import AzdKdSimConfig
from firmware_shims.drive.config import SimDriveConfig
from firmware_shims.drive.sim import SimDrive
from firmware_shims.encoder.ls7366r import Ls7366r
from firmware_shims.encoder.sim import SimLs7366r
from firmware_shims.position_sensor import (
    DriveFeedback,
    SimLs7366rScaleConfig,
    build_position_sensors,
)
from firmware_shims.position_sensor.ls7366r import Ls7366rScale
from firmware_shims.registry import DRIVE, POSITION_SENSOR
from firmware_shims.world.plant import Backlash, PlantSpec, Quantisation, Stiction, default_plant
from firmware_shims.world.plant.effects import EFFECT_ORDER
from firmware_shims.world.plant.sensing import motor_plant, sides
from firmware_shims.world.reality import KINDS
from protocol.messages import Axis
from slave_daemon.config import SlaveConfig

pytestmark = pytest.mark.timeout(60)


def _signed(otr: int) -> int:
    """The counter value the chip last latched and shifted out (OTR), signed."""
    return int.from_bytes(otr.to_bytes(4, "big"), "big", signed=True)


def _scale(cpm: float = 1000.0, *, reversed: bool = False, sign: float = 1.0):
    clock, carriage = ManualClock(), Knob()
    chip = SimLs7366r(lambda t: sign * carriage(t), clock, cpm)
    spy = Spy(chip)
    enc = Ls7366r(spy, "translation_scale", max_counts_per_s=500.0 * cpm, now=clock.now)
    return clock, carriage, chip, spy, Ls7366rScale(enc, cpm, reversed=reversed)


def test_the_scale_reads_the_counter_bytes_and_takes_the_drives_frame() -> None:
    clock, carriage, chip, spy, scale = _scale()
    asyncio.run(scale.open())
    assert spy.sent[:2] == [b"\x88\x03", b"\x90\x00"]  # MDR0 4x free-running, MDR1 4 bytes
    scale.rebase(15.0)  # the drive says 15 mm: the scale's zero is there
    spy.sent.clear()
    clock.t, carriage.mm = 1.0, 2.5
    assert scale.measure_mu(99.0) == pytest.approx(17.5)  # the drive's word is not used
    # one sample = RD CNTR (4 bytes out, big-endian) + RD STR
    assert spy.sent == [b"\x60\x00\x00\x00\x00", b"\x70\x00"]
    assert _signed(chip.otr) == 2500
    clock.t, carriage.mm = 2.0, -1.0  # back past the start: a negative count
    assert scale.measure_mu(0.0) == pytest.approx(14.0)
    assert _signed(chip.otr) == -1000


def test_a_reversed_scale_still_measures_forward_motion() -> None:
    clock, carriage, chip, _spy, scale = _scale(reversed=True, sign=-1.0)
    asyncio.run(scale.open())
    scale.rebase(0.0)
    clock.t, carriage.mm = 1.0, 3.0
    assert scale.measure_mu(0.0) == pytest.approx(3.0)
    assert _signed(chip.otr) == -3000  # it counted down


def test_the_first_measurement_aligns_an_unaligned_scale() -> None:
    clock, carriage, _chip, _spy, scale = _scale()
    asyncio.run(scale.open())
    assert scale.measure_mu(42.0) == pytest.approx(42.0)
    clock.t, carriage.mm = 1.0, 1.0
    assert scale.measure_mu(0.0) == pytest.approx(43.0)


@pytest.mark.parametrize("fault", ["unplugged", "power_cut"])
def test_a_dead_scale_is_one_line_drive_fault(fault: str) -> None:
    _clock, _carriage, chip, _spy, scale = _scale()
    asyncio.run(scale.open())
    scale.rebase(0.0)
    if fault == "unplugged":
        chip.connected = False
    else:
        chip.power_cycle()
    with pytest.raises(DriveFault) as err:
        scale.measure_mu(0.0)
    text = f"{err.value} (hint: {err.value.hint})"
    assert "\n" not in text and "position sensor translation_scale" in text
    assert ("MISO" in text) if fault == "unplugged" else ("power-loss" in text)


def test_a_glitch_keeps_the_count_and_is_counted() -> None:
    clock, _carriage, chip, _spy, scale = _scale()
    asyncio.run(scale.open())
    scale.rebase(0.0)
    clock.t = 0.001
    chip.inject_noise(10**6)  # far more than the carriage can move in a millisecond
    assert scale.measure_mu(0.0) == 0.0
    assert scale.status()["errors_n"] == 1


# -- configuration -----------------------------------------------------------------------------
def _slave(*overrides: str) -> SlaveConfig:
    return load_config(SlaveConfig, None, ["link.plaintext=true", *overrides])


def test_the_default_is_the_drives_feedback() -> None:
    assert _slave().position_sensor.backend == "drive"


def test_the_scale_section_in_its_own_units() -> None:
    c = _slave(
        'position_sensor.backend="ls7366r"',
        "position_sensor.spi_bus=1",
        "position_sensor.translation.counts_per_mm=200.0",
        "position_sensor.rotation.spi_device=2",
    )
    ps = c.position_sensor
    assert ps.backend == "ls7366r"
    assert ps.scale(Axis.TRANSLATION).counts_per_mu() == 200.0  # type: ignore[union-attr]
    assert ps.scale(Axis.ROTATION).spi_device == 2  # type: ignore[union-attr]


@pytest.mark.parametrize(
    ("override", "where"),
    [
        ("position_sensor.translation.counts_per_mm=0", "translation.counts_per_mm"),
        ("position_sensor.translation.counts_per_mm=-5", "translation.counts_per_mm"),
        ("position_sensor.spi_bus=99", "spi_bus"),
        ("position_sensor.translation.spi_device=-1", "translation.spi_device"),
        ('position_sensor.translation.counts_per_inch="x"', "translation.counts_per_inch"),
    ],
)
def test_a_bad_value_is_one_line_naming_the_field(override: str, where: str) -> None:
    with pytest.raises(ConfigError) as err:
        _slave('position_sensor.backend="ls7366r"', override)
    lines = str(err.value).splitlines()
    assert len(lines) == 2 and f"position_sensor.ls7366r.{where}" in lines[1]


def test_an_unknown_backend_names_the_known_ones() -> None:
    with pytest.raises(ConfigError) as err:
        _slave('position_sensor.backend="glass"')
    assert "drive" in str(err.value) and "ls7366r" in str(err.value)


def test_a_simulated_scale_beside_real_drives_is_refused() -> None:
    with pytest.raises(ConfigError) as err:
        _slave(
            'drive.backend="azd_kd"',
            'clamp.backend="none"',
            'position_sensor.backend="sim_ls7366r"',
        )
    lines = str(err.value).splitlines()
    assert (
        len(lines) == 2
        and 'set [position_sensor] backend = "drive" or backend = "ls7366r"' in lines[1]
    )


# -- registry -------------------------------------------------------------------------------
def test_the_registry_names_the_simulation() -> None:
    assert POSITION_SENSOR.names() == ["drive", "ls7366r", "sim_ls7366r"]
    assert [POSITION_SENSOR.is_simulated(n) for n in POSITION_SENSOR.names()] == [
        False,
        False,
        True,
    ]


PROBE = r"""
import json, sys
from firmware_shims.daemon.config import load_config
from firmware_shims.registry import is_simulation_module
from slave_daemon.config import SlaveConfig
from slave_daemon.app import SlaveApp
app = SlaveApp(load_config(SlaveConfig, None, sys.argv[1:]))
from protocol.messages import Axis
sensor = type(app.executor.axes[Axis.TRANSLATION].sensor)
print(json.dumps({"sim": [m for m in sorted(sys.modules) if is_simulation_module(m)],
                  "sensor": sensor.__name__}))
"""


@pytest.mark.timeout(120)
@pytest.mark.parametrize("backend", ["ls7366r", "sim_ls7366r"])
def test_the_real_scale_imports_no_simulation(backend: str) -> None:
    drive = ['drive.backend="azd_kd"', 'clamp.backend="gpio"', 'force.backend="serial"']
    if backend == "sim_ls7366r":  # the probe can fail: with simulated drives it sees the sims
        drive = ['drive.backend="sim"']
    out = subprocess.run(
        [
            sys.executable,
            "-c",
            PROBE,
            "link.plaintext=true",
            *drive,
            f'position_sensor.backend="{backend}"',
        ],
        capture_output=True,
        text=True,
        timeout=90,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["sensor"] == "Ls7366rScale"
    if backend == "ls7366r":
        # (the compensation's plant model loads firmware_shims.world.plant on its own: not ours)
        assert [m for m in got["sim"] if not m.startswith("firmware_shims.world")] == []
    else:
        assert "firmware_shims.position_sensor.sim_ls7366r" in got["sim"]


# -- the two sides of the motor's sensor ---------------------------------------------------
def test_every_effect_of_the_world_has_a_side() -> None:
    assert set(sides()) == set(EFFECT_ORDER) | set(KINDS)


def test_the_motor_sees_only_the_before_sensor_effects() -> None:
    spec = PlantSpec(
        sigma_mm=0.01,
        effects=[Quantisation(step_mm=0.01), Stiction(loss_mm=0.1), Backlash(gap_mm=1.0)],
        world=[
            {"kind": "missed_steps", "probability": 0.1, "loss_mm": 0.02},
            {"kind": "dahl_hysteresis", "width_mm": 0.1, "length_mm": 1.0},
        ],
    )
    m = motor_plant(spec)
    assert [e.name for e in m.effects] == ["quantisation"]
    assert [w["kind"] for w in m.world] == ["missed_steps"]
    assert m.sigma_mm == spec.sigma_mm
    # the reference robot's shortfalls are the mechanism's: its motor sees only the noise
    assert motor_plant(default_plant()).effects == []


BACKLASH = PlantSpec(effects=[Backlash(gap_mm=1.0)])


async def _there_and_back(drive: SimDrive, sees_play: bool) -> None:
    await drive.move_absolute(20.0, 50.0)
    r = await drive.move_absolute(15.0, 50.0)  # the reversal takes up the play
    carriage = drive.carriage_at(0.0)
    assert carriage == pytest.approx(16.0)  # the carriage lost the 1 mm gap
    assert r.position_mu == pytest.approx(16.0 if sees_play else 15.0)


@pytest.mark.parametrize("sees", ["carriage", "motor"])
def test_sim_drive_feedback_sees_the_play_only_when_it_reads_the_carriage(sees: str) -> None:
    clock = make_clock(1000.0)
    drive = SimDrive(Axis.TRANSLATION, BACKLASH, clock=clock, start_mu=15.0, feedback_sees=sees)  # type: ignore[arg-type]
    asyncio.run(_there_and_back(drive, sees_play=sees == "carriage"))


def test_the_default_feedback_is_todays_carriage_exactly() -> None:
    """Every loopback figure was made with the feedback reading the carriage: unchanged."""
    clock = make_clock(1000.0)
    spec = default_plant()
    old = spec.simulator(3)
    old.reset(15.0)
    drive = SimDrive(Axis.TRANSLATION, spec, clock=clock, seed=3, start_mu=15.0)

    async def go() -> list[float]:
        return [(await drive.move_absolute(15.0 + 4.0 * i, 30.0)).position_mu for i in range(1, 6)]

    got = asyncio.run(go())
    want = []
    for _ in range(5):
        want.append(old.position_mm + old.step(4.0, 30.0))
    assert got == want  # bit for bit


async def _azd_there_and_back(sees: str, plant: Path) -> tuple[float, float, float]:
    config = AzdKdSimConfig(plant_file=str(plant), feedback_sees=sees, start_mm=15.0)  # type: ignore[arg-type]
    clock = make_clock(2.0)  # gentle: the client times the move in wall time
    drives = DRIVE.build(config, clock)
    sensors = build_position_sensors(SimLs7366rScaleConfig(backend="sim_ls7366r"), drives, clock)
    drive, scale = drives[Axis.TRANSLATION], sensors[Axis.TRANSLATION]
    assert isinstance(sensors[Axis.ROTATION], DriveFeedback)  # no scale configured there
    await drive.open()
    await drives[Axis.ROTATION].open()
    try:
        await scale.open()
        scale.rebase(await drive.read_position_mu())
        await drive.move_absolute(20.0, 20.0)
        r = await drive.move_absolute(15.0, 20.0)
        return r.position_mu, await drive.read_position_mu(), scale.measure_mu(r.position_mu)
    finally:
        await scale.close()
        await drives[Axis.ROTATION].close()
        await drive.close()


@pytest.mark.timeout(60)
@pytest.mark.parametrize("sees", ["carriage", "motor"])
def test_the_register_level_driver_reports_the_motor_side_in_0x00cc(
    tmp_path: Path, sees: str
) -> None:
    plant = tmp_path / "backlash.json"
    BACKLASH.dump(plant)
    ack, feedback, scale = asyncio.run(_azd_there_and_back(sees, plant))
    assert ack == feedback
    assert feedback == pytest.approx(16.0 if sees == "carriage" else 15.0, abs=0.01)
    assert scale == pytest.approx(16.0, abs=0.002)  # the carriage-side scale sees the play


def test_sim_drive_config_carries_the_choice() -> None:
    assert SimDriveConfig().feedback_sees == "carriage"
    assert math.isfinite(SimDriveConfig(feedback_sees="motor").start_mm)


def test_the_executor_acknowledges_the_scale_and_latches_when_it_dies() -> None:
    """In process: steps through the executor measure with the scale (the play shows on the
    reversal); a scale that stops answering latches a fault with one line and a hint."""
    from firmware_shims.clamp.sim import SimClamp
    from protocol.messages import AckReason, AckStatus, Step
    from slave_daemon.compensation import IdentityCompensator
    from slave_daemon.executor import AxisLimits, AxisRunner, StepExecutor

    async def run() -> list:
        clock = make_clock(200.0)
        drives = {
            Axis.TRANSLATION: SimDrive(
                Axis.TRANSLATION, BACKLASH, clock=clock, start_mu=50.0, feedback_sees="motor"
            )
        }
        sensors = build_position_sensors(
            SimLs7366rScaleConfig(backend="sim_ls7366r"), drives, clock
        )
        limits = AxisLimits(15.0, 135.0, 10.0, 0.5, 50.0)
        runner = AxisRunner(
            drives[Axis.TRANSLATION], limits, IdentityCompensator(), sensors[Axis.TRANSLATION]
        )
        ex = StepExecutor({Axis.TRANSLATION: runner}, SimClamp(clock))
        await ex.start()
        acks, target = [], 50.0
        try:
            for d in (4.0, -4.0, -4.0):
                target += d
                step = Step(axis=Axis.TRANSLATION, delta_mu=d, target_mu=target, master_v_mu_s=20)
                acks.append(await ex.execute_step(step))
            scale = sensors[Axis.TRANSLATION]
            assert isinstance(scale, Ls7366rScale)
            scale.encoder.bus.connected = False  # type: ignore[attr-defined]
            acks.append(
                await ex.execute_step(
                    Step(axis=Axis.TRANSLATION, delta_mu=1.0, target_mu=target + 1.0)
                )
            )
            acks.append(ex.status()["axes"]["translation"]["position_sensor"])
        finally:
            await ex.close()
        return acks

    out, back, back2, dead, status = asyncio.run(run())
    assert out.slave_after_mu == pytest.approx(54.0, abs=0.002)
    assert back.slave_after_mu - back.slave_before_mu == pytest.approx(-3.0, abs=0.002)
    assert back2.slave_after_mu - back2.slave_before_mu == pytest.approx(-4.0, abs=0.002)
    assert dead.status is AckStatus.FAULT and dead.reason is AckReason.POSITION_MISMATCH
    assert "position sensor translation_scale" in dead.detail and "\n" not in dead.detail
    assert "hint:" in dead.detail
    assert status["backend"] == "ls7366r" and status["offset_mu"] == pytest.approx(50.0)
