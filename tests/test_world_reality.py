"""World-only physics (firmware_shims/world/reality): each kind as docs/compensation.md defines
it, one implementation behind both simulated drives, unknown to the analysis, and an oracle
that knows the world reaching the noise floor where the library's inversion cannot."""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import started_executor
from drive_twins import expected_positions

from firmware_shims.world.plant import PlantSpec, load_plant
from firmware_shims.world.reality import KINDS, WorldSimulator
from protocol.messages import StepMode
from tools.evaluation.floor import maxima, noise_floor, oracle, simulate_session
from tools.inprocess import Stroke

WORLD: dict[str, dict[str, Any]] = {
    "speed_limit": {"kind": "speed_limit", "max_mm_s": 12.0, "dwell_s": 0.05},
    "direction_lead": {"kind": "direction_lead", "forward_ratio": -0.02, "backward_ratio": 0.015},
    "warmup_drift": {"kind": "warmup_drift", "ratio": -0.03, "length_m": 0.2},
    "accel_slip": {"kind": "accel_slip", "knee_mm_s2": 10.0, "loss_mm_per_mm_s2": 0.001},
    "cross_axis_loss": {"kind": "cross_axis_loss", "loss_mm": 0.05},  # tests/test_cross_axis.py
    "missed_steps": {"kind": "missed_steps", "probability": 0.05, "loss_mm": 0.024},
    "dahl_hysteresis": {"kind": "dahl_hysteresis", "width_mm": 0.08, "length_mm": 0.5},
}
LIBRARY = [
    {"name": "stiction", "loss_mm": 0.1},
    {"name": "periodic", "amplitude_mm": 0.03, "period_mm": 6.0},
]


def world(*kinds: str, sigma_mm: float = 0.0, effects: list | None = None) -> PlantSpec:
    return PlantSpec.model_validate(
        {"sigma_mm": sigma_mm, "effects": effects or [], "world": [WORLD[k] for k in kinds]}
    )


def sim(*kinds: str) -> WorldSimulator:
    s = world(*kinds).simulator(0)
    assert isinstance(s, WorldSimulator)
    s.reset(50.0)
    return s


def test_every_kind_is_tested_here() -> None:
    assert set(WORLD) == set(KINDS)


def test_speed_limit_lands_the_rest_in_the_next_step() -> None:
    s = sim("speed_limit")
    # 4 mm at 20 mm/s: 0.2 s + 0.05 s of dwell at 12 mm/s covers 3 mm; 1 mm lands next
    assert s.step(4.0, 20.0) == pytest.approx(3.0)
    assert s.step(1.0, 5.0) == pytest.approx(2.0)  # slow enough: its own 1 mm and the rest
    assert s.step(2.0, 8.0) == pytest.approx(2.0)


def test_direction_lead_differs_by_direction() -> None:
    s = sim("direction_lead")
    assert s.step(4.0, 10.0) == pytest.approx(4.0 * 0.98)
    assert s.step(-4.0, -10.0) == pytest.approx(-4.0 * 1.015)


def test_warmup_drift_saturates() -> None:
    s = sim("warmup_drift")
    first = s.step(4.0, 10.0)
    assert first == pytest.approx(4.0)  # cold
    for _ in range(400):  # 1.6 m of travel, 8 lengths: warm
        s.step(4.0, 10.0)
        s.step(-4.0, -10.0)
    warm = s.step(4.0, 10.0)
    assert warm == pytest.approx(4.0 * (1 - 0.03), abs=1e-4)


def test_accel_slip_grows_with_acceleration() -> None:
    s = sim("accel_slip")
    # from rest to 20 mm/s in a 4 mm step (0.2 s): 100 mm/s², 90 above the knee: 0.09 mm lost
    assert s.step(4.0, 20.0) == pytest.approx(4.0 - 0.09)
    assert s.step(4.0, 20.0) == pytest.approx(4.0)  # steady speed: no slip
    assert s.step(4.0, 10.0) == pytest.approx(4.0 - 0.001 * (10.0 / 0.4 - 10.0))


def test_missed_steps_are_rare_random_and_absent_from_the_noise_free_copy() -> None:
    spec = world("missed_steps")
    s = spec.simulator(3)
    s.reset(50.0)
    lost = [4.0 - s.step(4.0, 10.0) for _ in range(2000)]
    hits = sum(1 for x in lost if x > 1e-9)
    assert 60 <= hits <= 140  # p = 0.05
    assert all(x == pytest.approx(0.024) for x in lost if x > 1e-9)
    quiet = spec.simulator(3, noise=False)
    quiet.reset(50.0)
    assert all(quiet.step(4.0, 10.0) == pytest.approx(4.0) for _ in range(200))


def test_dahl_hysteresis_is_smooth_and_saturates_at_its_width() -> None:
    s = sim("dahl_hysteresis")
    fwd = sum(s.step(1.0, 10.0) for _ in range(20))
    assert fwd == pytest.approx(20.0 - 0.08, abs=1e-6)  # the lag taken up once
    small = s.step(-0.05, -10.0)  # a small reversal moves a little, unlike a hard play
    assert -0.05 < small < 0.0
    back = small + sum(s.step(-1.0, -10.0) for _ in range(20))
    assert back == pytest.approx(-20.05 + 2 * 0.08, abs=1e-6)


def test_a_bad_world_entry_is_one_line(tmp_path: Path) -> None:
    p = tmp_path / "p.json"
    p.write_text(json.dumps({"world": [{"kind": "dahl_hysteresis", "width_mm": -1}]}))
    with pytest.raises(ValueError, match=r"world\.0\.dahl_hysteresis\.width_mm") as exc:
        load_plant(p)
    assert "\n" not in str(exc.value)
    p.write_text(json.dumps({"world": [{"kind": "warp_drive"}]}))
    with pytest.raises(ValueError, match="world"):
        load_plant(p)


def test_the_analysis_cannot_name_the_world() -> None:
    """Imported on its own, the analysis loads no world module, and no world kind is a name it
    has (its effect table, its sources)."""
    code = (
        "import sys, tools.analysis.core, tools.analysis.fit, tools.analysis.model, "
        "tools.analysis.data, tools.analysis.paper\n"
        "from firmware_shims.world.plant import EFFECT_TYPES\n"
        "print(sorted(m for m in sys.modules if 'reality' in m)); print(sorted(EFFECT_TYPES))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60
    ).stdout.splitlines()
    assert out[0] == "[]"
    names = set(out[1].strip("[]").replace("'", "").split(", "))
    assert names and not names & set(KINDS)
    root = Path(__file__).resolve().parent.parent / "tools" / "analysis"
    text = "\n".join(f.read_text(encoding="utf-8") for f in root.glob("*.py"))
    assert not [k for k in KINDS if k in text]
    assert "world.reality" not in text


def strokes() -> list[Stroke]:
    """Forward then back on one drive, with a change of speed in each (3–5 mm steps)."""
    rng = np.random.default_rng(5)
    out = []
    for sign in (1.0, -1.0, 1.0, -1.0):
        steps = list(rng.uniform(3.0, 5.0, 24))
        v = list(rng.choice([6.0, 11.0, 16.0], 24))
        out.append(Stroke(20.0, [sign * s for s in steps], [sign * x for x in v], StepMode.VARYING))
    return out


@pytest.mark.parametrize("kind", KINDS)
def test_the_world_oracle_reaches_the_floor_with_library_effects(kind: str) -> None:
    """Each kind beside stiction and a cyclic lead error: the inversion of the world (the
    noise-free world simulator as predictor) is at the floor of the same noise draw; the
    library plant's inversion is not, where the kind is deterministic."""
    p = world(kind, sigma_mm=0.005, effects=LIBRARY)
    st = strokes()
    fl = noise_floor(p, st, seed=2, draws_n=1)
    got = maxima(simulate_session(p, oracle(p, max_correction_mm=2.0), st, 2))
    assert got["step_max_mm"] <= 1.3 * fl["step_max_mm"]
    assert got["end_max_mm"] <= max(1.3 * fl["end_max_mm"], fl["end_max_mm"] + 0.006)
    library_only = p.model_copy(update={"world": []})
    lib = maxima(simulate_session(p, oracle(library_only, max_correction_mm=2.0), st, 2))
    if kind not in ("missed_steps", "cross_axis_loss"):  # random; acts with the other axis
        assert lib["step_max_mm"] > 1.5 * fl["step_max_mm"]


def test_both_simulated_drives_run_the_one_world_simulator(tmp_path: Path) -> None:
    """SimDrive and the register-level AZD-KD simulator hold a `WorldSimulator`; each carriage
    is where that simulator, fed the steps its drive executed, puts it."""
    from firmware_shims.daemon.clock import ScaledClock
    from firmware_shims.drive.azd_kd.config import AzdKdSimConfig
    from firmware_shims.drive.config import SimDriveConfig
    from protocol.messages import Axis, Step
    from slave_daemon.executor import AxisLimits

    spec = world(*KINDS, sigma_mm=0.004, effects=LIBRARY)
    moves = [(3.0, 20.0), (4.5, 8.0), (-2.0, -14.0), (3.3, 30.0), (-4.0, -5.0)]

    async def drive(cfg: Any) -> tuple[list[float], Any]:
        clock = ScaledClock(50.0)
        limits = {Axis.TRANSLATION: AxisLimits(15.0, 135.0, 10.0, 0.5, 50.0)}
        ex, drives = await started_executor(cfg, clock, limits)
        target, after = 50.0, []
        try:
            for d, v in moves:
                target += d
                ack = await ex.execute_step(
                    Step(axis=Axis.TRANSLATION, delta_mu=d, target_mu=target, master_v_mu_s=v)
                )
                after.append(ack.slave_after_mu)
            t = drives[Axis.TRANSLATION]
            held = t.sim if hasattr(t, "sim") else t.bus.line.server.driver(1).plant  # type: ignore[attr-defined]
        finally:
            await ex.close()
        return after, held

    with_plant = {"seed": 4, "start_mm": 50.0}
    tmp = tmp_path / "world.json"
    spec.dump(tmp)
    sim_after, sim_held = asyncio.run(drive(SimDriveConfig(plant_file=str(tmp), **with_plant)))
    azd_after, azd_held = asyncio.run(drive(AzdKdSimConfig(plant_file=str(tmp), **with_plant)))
    assert isinstance(sim_held, WorldSimulator) and isinstance(azd_held, WorldSimulator)
    q = 0.006  # the AZD-KD simulator moves and reads back whole steps of the motor
    expect, expect_grid = expected_positions(spec, 4, 50.0, moves, q)
    library, _ = expected_positions(spec.model_copy(update={"world": []}), 4, 50.0, moves, q)
    assert sim_after == pytest.approx(expect, abs=1e-9)
    assert azd_after == pytest.approx(expect_grid, abs=q + 1e-9)
    assert max(abs(a - b) for a, b in zip(library, expect, strict=True)) > 5 * q
