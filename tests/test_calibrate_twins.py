"""The loopback validation's twins (`tools.calibrate.pipeline.Twins`): fresh slave processes
on one plant with one noise seed meet the same noise step for step, whatever they compensate
with, so `rcs bench calibrate`'s ratio to the oracle measures the compensation, not two draws
of the noise. Real slave processes over TCP, as the benchmark runs them.

The noise is recovered from each validation as the measured displacement minus the plant's
deterministic response to what the slave sent. The plant is the "lead" robot with 0.05 mm of
noise, so that the 0.006 mm read-back count is small beside it."""

from __future__ import annotations

import asyncio
from pathlib import Path

import numpy as np
import pytest

from firmware_shims.world.plant import PlantSpec
from tools.bench.calibrate import STEP_MM, excess_steps, robot_plant
from tools.calibrate.pipeline import ORACLE, Twins
from tools.calibrate.runs import positioning_moves, run_validation, validation_strokes
from tools.client import ScriptedMaster, Target
from tools.inprocess import RunTrace

SIGMA_MM = 0.05


def _plant(tmp_path: Path) -> tuple[Path, PlantSpec]:
    spec = robot_plant("lead").model_copy(update={"sigma_mm": SIGMA_MM})
    path = tmp_path / "robot.json"
    spec.dump(path)
    return path, spec


def _innovations(traces: list[RunTrace], spec: PlantSpec) -> np.ndarray:
    """Measured displacement minus the deterministic response to the sent step (the "lead"
    robot's effects have no state: each step's response is its own)."""
    quiet = spec.model_copy(update={"sigma_mm": 0.0}).simulator(0)
    out = []
    for t in traces:
        rows = zip(t.sent_mm, t.v_mm_s, t.before_mm, t.after_mm, strict=True)
        for sent, v, before, after in rows:
            out.append((after - before) - quiet.step(float(sent), float(v)))
    return np.asarray(out)


async def _limits(target: Target) -> tuple[float, float]:
    async with ScriptedMaster(target) as master:
        hello = master.hello
        assert hello is not None
        return hello.translation_min_mm, hello.translation_max_mm


def _validate(twins: Twins, name: str, model_id: str) -> tuple[list[RunTrace], list]:
    with twins.slave(name, model_id) as target:
        lo, hi = asyncio.run(_limits(target))
        strokes = validation_strokes(4, 21, lo, hi)
        return asyncio.run(run_validation(target, strokes)), strokes


def test_positioning_moves_depend_on_the_nominal_path_only() -> None:
    assert positioning_moves(0.5, 5.0) == 1
    assert positioning_moves(-0.5, 5.0) == 1
    assert positioning_moves(118.0, 5.0) == 24  # 119 mm with the margin, in ≤ 5 mm steps
    assert positioning_moves(-118.0, 5.0) == 24


@pytest.mark.heavy  # ~25 s here: three slave processes, four validation runs each
def test_twins_meet_the_same_noise_and_a_new_seed_does_not(tmp_path: Path) -> None:
    plant_file, spec = _plant(tmp_path)

    def twins(seed: int) -> Twins:
        return Twins(
            plant_file, tmp_path, time_scale=50.0, seed=seed, store=tmp_path / "store", slave_set=[]
        )

    oracle, strokes = _validate(twins(3), "oracle", ORACLE)
    shipped, _ = _validate(twins(3), "shipped", "")  # the configured (shipped) GRU
    other_seed, _ = _validate(twins(4), "oracle-seed4", ORACLE)
    # two different compensators: what they sent differs by far more than the read-back count
    sent_gap = np.abs(
        np.concatenate([t.sent_mm for t in oracle]) - np.concatenate([t.sent_mm for t in shipped])
    )
    assert float(np.median(sent_gap)) > 0.02, np.median(sent_gap)
    assert sum(len(t.cmd_mm) for t in oracle) == sum(len(s.steps_mm) for s in strokes)
    e_oracle, e_shipped, e_other = (_innovations(x, spec) for x in (oracle, shipped, other_seed))
    same = float(np.corrcoef(e_oracle, e_shipped)[0, 1])
    new = float(np.corrcoef(e_oracle, e_other)[0, 1])
    assert same > 0.95, same  # the same draws, step for step
    assert abs(new) < 0.35, new  # ~120 steps: independent draws correlate within ±0.09 (1 σ)
    assert float(np.std(e_oracle)) == pytest.approx(SIGMA_MM, rel=0.25)  # it is the noise


def test_the_target_is_judged_in_actuator_steps() -> None:
    """An end-of-stroke max of 0.014 mm is under 3 actuator steps: 1.2× of it is missed by one
    run's rounding. `rcs bench calibrate` says how far in steps, beside the ratio."""
    assert pytest.approx(0.006) == STEP_MM
    assert excess_steps(0.016, 0.014) < 0  # 1.14×: met
    assert 0 < excess_steps(0.020, 0.014) < 1  # 1.43×: 0.53 of a step over
    assert excess_steps(0.030, 0.014) > 1  # 2.1×: not met
    assert excess_steps(0.040, 0.035) < 0  # a per-step max of 6–7 steps: 1.14×


@pytest.mark.heavy  # ~15 s here: a slave process and a small calibration, in this process
def test_a_twin_that_fails_leaves_the_calibrated_slave_on_its_old_model(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The candidate is active on the calibrated slave while its twins run: a twin that cannot
    start ends the calibration in one line, and the slave is rolled back (its store says so)."""
    from slave_daemon.compensation.store import ModelStore
    from tools.calibrate.pipeline import CalibrationError, Options, calibrate_loopback

    plant_file, _ = _plant(tmp_path)
    real = Twins.slave

    def failing(self: Twins, name: str, *args: object, **kwargs: object):  # type: ignore[no-untyped-def]
        if name == "after":
            raise CalibrationError("twin-after did not start: injected")
        return real(self, name, *args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(Twins, "slave", failing)
    opts = Options(
        work=tmp_path / "work",
        steps_n=60,
        epochs_n=1,
        sim_steps_n=0,
        validation_runs_n=2,
        time_scale=50.0,
        progress=False,
        kind="gru",
    )
    with pytest.raises(CalibrationError, match="injected"):
        calibrate_loopback(plant_file, opts)
    state = ModelStore(opts.work / "store").state()
    assert len(state["history"]) == 0 and state["active"] == "", state  # activated, rolled back
    assert any((opts.work / "store" / "models").glob("gru-*.onnx"))  # it was uploaded
