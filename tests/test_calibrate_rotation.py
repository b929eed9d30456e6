"""`rcs calibrate --axis rotation`: the rotation's design in degrees, its candidates (a GRU
trained on the rotation rows against the plant inversion, on held-out runs), and a small
calibration of the example belt (analysed in degrees) through a slave process that deploys a
rotation model which beats identity."""

from __future__ import annotations

import gzip
import json
from pathlib import Path

import numpy as np
import pytest

from firmware_shims.world.plant import belt_rotation_path, load_plant, reference_robot_path
from protocol.messages import Axis
from tools.calibrate import axis
from tools.calibrate.axis import (
    DEG_PER_MM,
    SPAN_DEG,
    by_axis,
    calibrate_rotation,
    excitation_runs,
    kind_choice,
    rotation_design,
    rotation_strokes,
    train_rotation,
)
from tools.calibrate.pipeline import LOOPBACK_SETS, CalibrationError, Options, loopback_slave


def test_the_design_is_the_translations_in_degrees_over_two_turns() -> None:
    design = rotation_design(2000, seed=0)
    sizes = np.array([s.size_mm for s in design.steps])
    assert design.n == 2000 and sizes.max() <= 10 * DEG_PER_MM and sizes.min() > 0.1
    runs = excitation_runs(design)
    assert sum(len(s.steps_mm) for s, _ in runs) <= 2000  # within the budget
    at, lo, hi = 0.0, 0.0, 0.0
    for stroke, dwells in runs:
        assert len(dwells) == len(stroke.steps_mm)
        for step in stroke.steps_mm:
            at += step
            lo, hi = min(lo, at), max(hi, at)
    assert -SPAN_DEG / 2 <= lo < -0.8 * SPAN_DEG / 2 and 0.8 * SPAN_DEG / 2 < hi <= SPAN_DEG / 2
    strokes = rotation_strokes(4, seed=11)
    assert all(abs(sum(s.steps_mm) - (-1) ** i * SPAN_DEG) < 1e-6 for i, s in enumerate(strokes))


#: the example belt's 2,000-step excitation recorded through a loopback slave (rotation rows)
RECORDED = Path(__file__).parent / "data" / "rotation_excitation.csv.gz"


@pytest.mark.heavy
@pytest.mark.timeout(240)  # ~35 s alone on one core (most of it the analysis of 70 % of the runs)
def test_a_gru_trained_on_the_rotation_degrees_is_compared_with_the_plant_inversion(
    tmp_path: Path,
) -> None:
    from slave_daemon.compensation import CompensationConfig, build_with_model
    from slave_daemon.compensation.admin import validate_compensator
    from slave_daemon.compensation.onnx import OnnxModel
    from tools.training.dataset import load_steplogs

    steplog = tmp_path / "excitation.csv"
    steplog.write_bytes(gzip.decompress(RECORDED.read_bytes()))
    with pytest.raises(ValueError, match="no translation steps"):
        load_steplogs([steplog])  # the rows are the rotation's: the translation reads none
    belt = load_plant(belt_rotation_path())
    opts = Options(work=tmp_path, epochs_n=60, progress=False, oracle_plant=belt)
    res = train_rotation(steplog, belt, opts)
    m = res["metrics"]
    assert res["split"]["test_runs_n"] >= 10 and res["residual"] is None  # no plant + learned
    # the GRU learnt the belt in degrees (its scaling fitted on them): well under identity
    assert m["test"]["mae_mm"] < 0.5 * m["uncompensated"]["mae_mm"], m
    # the plant inversion fitted on the same training runs, judged on the same held-out ones
    gru, plant = m["test"]["mae_mm"], m["extended_plant"]["mae_mm"]
    assert res["kind"] == ("gru" if gru < plant else "plant"), res["kind_reason"]
    assert "deg" in res["kind_reason"] and "mm" not in res["kind_reason"]
    choice = kind_choice(res)
    assert choice["margin_deg"] == pytest.approx(abs(gru - plant))
    assert choice["text"].startswith(f"the {'GRU' if gru < plant else 'plant inversion'} won")
    assert m["noise_floor"]["mae_mm"] < m["uncompensated"]["mae_mm"]  # the belt's own section
    # the artefact says its axis and unit, runs as exported, and spans degree-sized steps
    model = OnnxModel(res["path"])
    assert model.model_id == res["model_id"] and res["parity_max_abs"] < 1e-4
    assert (model.training["axis"], model.training["unit"]) == ("rotation", "deg")
    assert model.domain["displacement_mm"][1] > 30.0  # degrees, not millimetres
    # and it passes the store's check on the rotation's validation set (as deployed: inverted)
    comp = build_with_model(CompensationConfig(), res["path"], Axis.ROTATION)
    validate_compensator(comp, res["model_id"], Axis.ROTATION)


def test_the_choice_says_which_candidate_won_and_by_how_much() -> None:
    metrics = {"test": {"mae_mm": 0.10}, "extended_plant": {"mae_mm": 0.15}}
    won = kind_choice({"kind": "gru", "kind_reason": "", "metrics": metrics})
    assert won["margin_deg"] == pytest.approx(0.05)
    assert "the GRU won" in won["text"] and "0.0500 deg (33%) lower" in won["text"]
    forced = kind_choice({"kind": "plant", "kind_reason": "plant asked for", "metrics": metrics})
    assert "asked for" in forced["text"] and "0.0500 deg worse" in forced["text"]
    alone = {"kind": "gru", "kind_reason": "no extended plant", "metrics": {"test": {"mae_mm": 1}}}
    assert kind_choice(alone)["text"] == "the GRU (no extended plant)"
    assert kind_choice(alone, "gru")["text"] == "the GRU (asked for, not compared)"
    assert "margin_deg" not in kind_choice(alone)


def test_the_translation_is_calibrated_as_before_and_both_is_one_then_the_other(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    opts = Options(work=tmp_path)
    assert by_axis("translation", opts, lambda o: {"o": o}, tmp_path) == {"o": opts}
    done: list[str] = []

    def rotation(plant: Path, o: Options, *, store_dir: Path) -> dict:
        done.append("rotation")
        return {"work": o.work, "store": store_dir}

    def translation(o: Options) -> dict:
        done.append("translation")
        return {"work": o.work}

    monkeypatch.setattr(axis, "calibrate_rotation_loopback", rotation)
    both = by_axis("both", opts, translation, belt_rotation_path())
    assert done == ["translation", "rotation"]
    assert both["translation"]["work"] == tmp_path
    # the rotation's work beside the translation's, its model into the same store
    assert both["rotation"] == {"work": tmp_path / "rotation", "store": tmp_path / "store"}
    # a robot whose rotation is ideal is refused before the translation's calibration starts
    with pytest.raises(CalibrationError, match="has no rotation section"):
        by_axis("both", opts, translation, reference_robot_path())
    assert done == ["translation", "rotation"]


@pytest.mark.heavy
@pytest.mark.timeout(180)  # ~50 s alone on one core; more on a loaded machine
def test_a_small_rotation_calibration_deploys_a_model_that_beats_identity(tmp_path: Path) -> None:
    """The candidate the choice makes goes through the store and the rotation's slot (the GRU's
    artefact passing the store's rotation check is tested on the recorded log above; a run
    with the GRU forced costs another ~40 s of the suite)."""
    kind = "auto"
    belt = belt_rotation_path()
    store = tmp_path / "store"
    opts = Options(
        work=tmp_path / "work",
        steps_n=300,
        validation_runs_n=2,
        time_scale=100.0,
        analyze_bootstrap=4,
        progress=False,
        report_dir=tmp_path / "report",
        kind=kind,
    )
    with loopback_slave(
        belt,
        tmp_path / "logs",
        time_scale=100.0,
        seed=2,
        extra=[f'compensation.store_dir="{store}"', *LOOPBACK_SETS],
    ) as target:
        res = calibrate_rotation(target, opts, cross_runs_n=2)
    assert res["steps_recorded"] <= 300 and res["unit"] == "deg"
    assert "scale" in {e["name"] for e in res["effects"]}, res["effects"]  # the belt's −2 %
    trained = res["training"]
    assert trained["kind"] == (kind if kind != "auto" else res["choice"]["kind"])
    assert res["model_id"].startswith("gru-" if trained["kind"] == "gru" else "plant-")
    assert "training" in res["stages_s"]
    # the rotation model is in the store, for the rotation, and active on its axis
    assert res["deployed"] and res["active_model_id_after"] == res["model_id"]
    meta = json.loads((store / "models" / f"{res['model_id']}.json").read_text())
    assert meta["axis"] == "rotation"
    state = json.loads((store / "state.json").read_text())
    assert state["rotation"]["active"] == res["model_id"] and not state.get("active")
    before, after = res["before"], res["after"]
    assert after["step_max_mm"] < 0.5 * before["step_max_mm"], (before, after)
    assert after["step_median_mm"] < 0.5 * before["step_median_mm"], (before, after)
    assert res["cross_axis"]["text"].startswith(("no cross-axis effect", "cross-axis effect"))
    report = (tmp_path / "report" / "rotation.md").read_text(encoding="utf-8")
    assert f"candidate: {res['choice']['text']}" in report
