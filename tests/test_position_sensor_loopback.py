"""What each position sensor can see, end to end: `rcs loopback` (both daemons as processes on
127.0.0.1, the register-level simulated AZD-KD on a pty) on a robot with 1 mm of coupling play,
out and back. The drive's feedback (the motor's sensor) cannot see the play; the external
scale on the carriage can; the default simulated feedback keeps today's placement (it reads
the carriage, as every loopback figure was made)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from processes import rcs_loopback

from firmware_shims.world.plant import Backlash, PlantSpec

pytestmark = pytest.mark.timeout(240)

GAP_MM = 1.0


def out_and_back(tmp_path: Path, *slave_sets: str) -> dict[str, np.ndarray]:
    plant = tmp_path / "play.json"
    PlantSpec(effects=[Backlash(gap_mm=GAP_MM)], description="1 mm coupling play").dump(plant)
    args = ["--plant", str(plant), "--compensator", "none", "--no-feedback", "--runs", "2"]
    args += ["--step-mm", "5", "--distance-mm", "20", "--seed", "1"]
    for s in slave_sets:
        args += ["--slave-set", s]
    summary, cols = rcs_loopback(tmp_path, *args, timeout_s=200)
    assert summary["steps"] == 8
    assert (cols["status"] == "DONE").all()
    return cols


def measured(cols: dict[str, np.ndarray]) -> np.ndarray:
    return cols["slave_after_mm"] - cols["slave_before_mm"]


RESOLUTION_MM = 0.005  # the drive's step (0.002 mm) and the scale's count (0.001 mm), rounded


@pytest.mark.parametrize(
    ("sets", "sees_play"),
    [
        (['drive.feedback_sees="motor"', 'position_sensor.backend="drive"'], False),
        (['drive.feedback_sees="motor"', 'position_sensor.backend="sim_ls7366r"'], True),
        ([], True),  # the default: the simulated feedback register reads the carriage
    ],
    ids=["real-robot-drive-feedback", "real-robot-external-scale", "default"],
)
def test_the_play_shows_only_to_a_sensor_after_it(
    tmp_path: Path, sets: list[str], sees_play: bool
) -> None:
    cols = out_and_back(tmp_path, *sets)
    d = measured(cols)
    out, back = d[cols["run"] == 0], d[cols["run"] == 1]
    # going out the play is taken up already (engaged in the first direction): full steps
    assert np.allclose(out, 5.0, atol=RESOLUTION_MM)
    # the reversal's first step loses the gap, on the carriage
    lost = GAP_MM if sees_play else 0.0
    assert back[0] == pytest.approx(-5.0 + lost, abs=RESOLUTION_MM)
    assert np.allclose(back[1:], -5.0, atol=RESOLUTION_MM)
    assert back.sum() == pytest.approx(-20.0 + lost, abs=2 * RESOLUTION_MM)
