"""The "plant + learned residual" candidate: a GRU trained on what the plant's prediction gets
wrong, exported with that plant in its metadata, run by the slave as one compensator (the
plant's inversion plus the learned part) through the ordinary model-file path."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from firmware_shims.world.plant import PlantSpec
from protocol.messages import Axis
from slave_daemon.compensation import CompensationConfig, StepContext
from slave_daemon.compensation.compensators import (
    OnnxPredictor,
    PhysicsPredictor,
    build,
    learned_predictor,
)
from slave_daemon.compensation.onnx import DEFAULT_MODEL

LIBRARY = [{"name": "stiction", "loss_mm": 0.05}]
WORLD = [{"kind": "dahl_hysteresis", "width_mm": 0.08, "length_mm": 0.5}]


@pytest.fixture(scope="module")
def artefact(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, PlantSpec, np.ndarray]:
    from tools.calibrate.train import CANDIDATE, train_residual
    from tools.training.dataset import load_steplogs, oracle_predictions, split_by_run
    from tools.training.models import PAPER_CONFIGS
    from tools.training.record import record

    work = tmp_path_factory.mktemp("residual")
    true = PlantSpec.model_validate({"sigma_mm": 0.003, "effects": LIBRARY, "world": WORLD})
    lib = true.model_copy(update={"world": []})
    record(true, work / "rec.csv", per_value_n=40, seed=1, design="wide", progress=False)
    ds = load_steplogs([work / "rec.csv"])
    tr, he = split_by_run(ds, 0.3, 0)
    train, held = ds.subset(tr), ds.subset(he)
    config = PAPER_CONFIGS["gru"].model_copy(update={**CANDIDATE, "epochs_n": 25})
    err, rep = train_residual(train, held, lib, config, 1, work / "res.onnx", False)
    plant_err = oracle_predictions(held, lib) - held.y
    assert rep["parity_max_abs"] <= 1e-5
    return Path(rep["path"]), lib, np.array([np.mean(np.abs(plant_err)), np.mean(np.abs(err))])


def test_the_residual_learns_what_the_plant_misses(artefact) -> None:
    """On held-out runs of a robot with hysteresis the library cannot name, the plant plus the
    learned residual predicts better than the plant alone."""
    _, _, (plant_mae, combined_mae) = artefact
    assert combined_mae < 0.8 * plant_mae


def test_the_slave_runs_plant_plus_residual_as_one_compensator(artefact) -> None:
    path, lib, _ = artefact
    comp = build(CompensationConfig(kind="inverse", model_file=str(path)))
    pred = comp.predictor
    assert isinstance(pred, PhysicsPredictor) and pred.residual is not None
    assert comp.model_id.startswith("gru-") and pred.model_id == pred.residual.model_id
    ctx = StepContext(Axis.TRANSLATION, 4.0, 54.0, 10.0, 50.0, 50.0)
    u = np.array([3.5, 4.0, 4.5])
    got = pred.predict(ctx, u)
    alone = PhysicsPredictor(lib).predict(ctx, u)
    learned = OnnxPredictor(path).predict(ctx, u)
    assert got == pytest.approx(alone + learned - u, abs=1e-9)
    sent = comp.compensate(ctx)
    assert float(pred.predict(ctx, np.array([sent]))[0]) == pytest.approx(4.0, abs=1e-3)


def test_a_plain_artefact_stays_a_learned_model() -> None:
    assert isinstance(learned_predictor(DEFAULT_MODEL), OnnxPredictor)
