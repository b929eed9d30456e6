"""A cross-axis effect in the simulated world (`cross_axis_loss`: the rotation's step loses
`loss_deg` when the translation is moving as it starts), simulated identically by both
simulated drives, and found by the calibration's cross-axis check (`rcs calibrate --axis
rotation`, stage 7) with its size, where it is; where it is not, the check finds none."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path
from typing import Any

import pytest
from conftest import started_executor

from firmware_shims.world.plant import PlantSpec
from firmware_shims.world.reality import Motions, WorldSimulator
from protocol.messages import AckStatus, Axis, Move, Step

BELT = Path(__file__).resolve().parent.parent / "firmware_shims/world/plant/belt_rotation.json"
#: the AZD-KD simulator's motor step on the rotation (360° a turn, 1000 steps)
ROTATION_STEP_DEG = 0.36


def belt_with_loss(path: Path, loss_deg: float | None) -> Path:
    """The example belt's plant file, its rotation losing `loss_deg` a step while the
    translation moves (None: the belt as it is)."""
    data = json.loads(BELT.read_text(encoding="utf-8"))
    if loss_deg is not None:
        data["rotation"]["world"] = [{"kind": "cross_axis_loss", "loss_deg": loss_deg}]
    path.write_text(json.dumps(data), encoding="utf-8")
    return path


def test_the_loss_needs_the_other_axis_moving_as_the_step_starts() -> None:
    """Its definition on one simulator: nothing alone, `loss_deg` (at most the step) while
    another axis's move spans the step's start, nothing once that move has ended."""
    spec = PlantSpec.model_validate(
        {"rotation": {"world": [{"kind": "cross_axis_loss", "loss_deg": 0.5}]}}
    ).axis("rotation")
    sim = spec.simulator(0)
    assert isinstance(sim, WorldSimulator)
    motions = Motions()
    motions.attach(sim, "rotation")
    motions.begin("rotation", 0.0, 1.0)
    assert sim.step(20.0, 60.0) == pytest.approx(20.0)
    motions.begin("translation", 1.0, 1.3)
    motions.begin("rotation", 1.0, 1.4)
    assert sim.step(20.0, 60.0) == pytest.approx(19.5)
    assert sim.step(-0.3, -60.0) == pytest.approx(0.0)  # never more than the step
    motions.end("translation", 1.2)
    motions.begin("rotation", 1.2, 1.5)  # the translation at rest from 1.2
    assert sim.step(-20.0, -60.0) == pytest.approx(-20.0)


@pytest.mark.timeout(120)
def test_both_simulated_drives_lose_the_same_on_combined_steps(tmp_path: Path) -> None:
    """SimDrive and the register-level AZD-KD simulator, through the executor: a rotation
    step alone moves as commanded, the rotation part of a combined step `loss_deg` less."""
    from firmware_shims.daemon.clock import ScaledClock
    from firmware_shims.drive.azd_kd.config import AzdKdSimConfig
    from firmware_shims.drive.config import SimDriveConfig
    from slave_daemon.executor import AxisLimits

    loss = 2 * ROTATION_STEP_DEG  # whole motor steps: the AZD-KD reads back whole steps
    spec = PlantSpec.model_validate(
        {"rotation": {"world": [{"kind": "cross_axis_loss", "loss_deg": loss}]}}
    )
    plant = tmp_path / "cross.json"
    spec.dump(plant)
    # (combined?, rotation step deg, its speed deg/s); the translation's part 2 mm at 10 mm/s
    steps = [(False, 18.0, 60.0), (True, 18.0, 60.0), (True, -21.6, -90.0), (False, 7.2, 30.0)]
    steps += [(True, 36.0, 90.0), (False, -36.0, -60.0), (True, -3.6, -30.0)]

    async def run(cfg: Any) -> list[float]:
        clock = ScaledClock(5.0)  # slow enough that the bus's own time stays inside a move
        limits = {
            Axis.TRANSLATION: AxisLimits(15.0, 135.0, 10.0, 0.5, 50.0),
            Axis.ROTATION: AxisLimits(-3600.0, 3600.0, 60.0, 1.0, 180.0),
        }
        ex, _drives = await started_executor(cfg, clock, limits)
        moved: list[float] = []
        mm, deg = 50.0, 0.0
        try:
            for i, (combined, d_deg, v_deg_s) in enumerate(steps):
                deg += d_deg
                if combined:
                    d_mm = 2.0 if i % 2 else -2.0
                    mm += d_mm
                    ack = await ex.execute_move(
                        Move(
                            translation_delta_mm=d_mm,
                            translation_target_mm=mm,
                            translation_v_mm_s=5.0 * d_mm,
                            rotation_delta_deg=d_deg,
                            rotation_target_deg=deg,
                            rotation_v_deg_s=v_deg_s,
                        )
                    )
                    assert ack.status is AckStatus.DONE, ack
                    part = ack.part(Axis.ROTATION)
                else:
                    alone = {"delta_mu": d_deg, "target_mu": deg, "master_v_mu_s": v_deg_s}
                    part = await ex.execute_step(Step(axis=Axis.ROTATION, **alone))
                    assert part.status is AckStatus.DONE, part
                moved.append(part.slave_after_mu - part.slave_before_mu)
        finally:
            await ex.close()
        return moved

    with_plant = {"plant_file": str(plant), "seed": 4, "start_mm": 50.0}
    sim = asyncio.run(run(SimDriveConfig(**with_plant)))
    azd = asyncio.run(run(AzdKdSimConfig(**with_plant)))
    expect = [d - (loss if c else 0.0) * (1 if d > 0 else -1) for c, d, _ in steps]
    assert sim == pytest.approx(expect, abs=1e-9)
    assert azd == pytest.approx(expect, abs=ROTATION_STEP_DEG / 2)


@pytest.mark.timeout(240)
@pytest.mark.parametrize("loss_deg", [0.4, None])
def test_the_calibrations_check_finds_the_effect_and_its_size(
    tmp_path: Path, loss_deg: float | None
) -> None:
    """Stage 7 of `rcs calibrate --axis rotation` in loopback (`_with_and_without` on two
    same-noise twins, then `cross_axis`) on the example belt: with the loss in the world it
    reports the effect found, its size within ±30 % of `loss_deg` (every step of the strokes
    runs one way, the belt short of the command, so the loss adds to each |error|); without
    it, no effect and a difference of exactly 0."""
    from tools.calibrate.axis import _with_and_without, cross_axis, rotation_strokes
    from tools.calibrate.pipeline import Twins
    from tools.client import Target

    plant = belt_with_loss(tmp_path / "belt.json", loss_deg)
    twins = Twins(
        plant,
        tmp_path,
        time_scale=10.0,  # the bus inside a 2 mm translation even on a loaded machine
        seed=5,
        store=tmp_path / "store",
        slave_set=[],
        axis="rotation",
    )
    strokes = rotation_strokes(3, 17)
    nobody = Target("127.0.0.1", 0)  # with twins, both sets run on them
    got = cross_axis(*_with_and_without(nobody, twins, strokes, "", None))
    if loss_deg is None:
        assert not got["found"] and got["difference_deg"] == 0.0
        assert got["text"].startswith("no cross-axis effect found: ")
    else:
        assert got["found"] and got["text"].startswith("cross-axis effect found: ")
        assert got["difference_deg"] == pytest.approx(loss_deg, rel=0.3)
