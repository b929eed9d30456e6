"""Training: a small generated data set with a known effect is learned (test MAE well below
the uncompensated error, near the oracle's noise floor), onnxruntime reproduces torch, the
model id is a stable content hash, the split is by run, and torch never reaches the slave."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from firmware_shims.world.plant import PlantSpec, Scale, StepSaturation, baseline_plant
from protocol.steplog import REQUIRED_COLUMNS, read_steplog, write_steplog
from slave_daemon.compensation.onnx import OnnxModel
from tools.training.dataset import load_steplogs, oracle_predictions, split_by_run
from tools.training.fit import train_and_export
from tools.training.models import PAPER_CONFIGS
from tools.training.record import FAR_END_MM, design_strokes, record

ROOT = Path(__file__).resolve().parents[1]
PLANT = PlantSpec(
    sigma_mm=0.01, effects=[Scale(ratio=-0.08), StepSaturation(knee_mm=3.0, slope=0.1)]
)
FAST = PAPER_CONFIGS["gru"].model_copy(
    update={"residual": True, "lr": 3e-3, "batch_n": 16, "epochs_n": 10}
)


@pytest.fixture(scope="module")
def steplog(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("data") / "steps.csv"
    rows = record(PLANT, path, per_value_n=240, seed=1, progress=False)
    assert rows == 1200
    return path


@pytest.fixture(scope="module")
def trained(tmp_path_factory, steplog):
    out = tmp_path_factory.mktemp("m") / "gru.onnx"
    return train_and_export([steplog], out, FAST, seed=0, oracle_plant=PLANT, progress=False)


def test_learns_a_known_effect(trained):
    m = trained["metrics"]
    # uncompensated, a step falls ~0.3 mm short on average; the oracle's floor is σ·√(2/π)
    assert m["uncompensated"]["mae_mm"] > 0.2
    assert m["test"]["mae_mm"] < 0.1 * m["uncompensated"]["mae_mm"]
    assert m["test"]["mae_mm"] < 2.5 * m["noise_floor"]["mae_mm"]
    assert m["noise_floor"]["mae_mm"] == pytest.approx(0.01 * math.sqrt(2 / math.pi), rel=0.25)


def test_onnxruntime_reproduces_torch(trained, steplog, tmp_path):
    import torch

    from tools.training.export import export, parity
    from tools.training.fit import fit

    assert trained["parity_max_abs"] <= 1e-5  # checked by the command on its test set
    # independently: a fresh fit, exported, on windows it never saw (perturbed, other speeds)
    ds = load_steplogs([steplog])
    result = fit(ds, FAST.model_copy(update={"epochs_n": 2}), seed=5, progress=False)
    path = tmp_path / "p.onnx"
    export(result.model, path, domain=ds.domain(), training={})
    rng = np.random.default_rng(0)
    x = (ds.x[:200] * rng.uniform(0.8, 1.2, ds.x[:200].shape)).astype(np.float32)
    assert parity(result.model, path, x) <= 1e-5
    with torch.no_grad():
        ref = result.model(torch.from_numpy(x)).numpy()
    np.testing.assert_allclose(OnnxModel(path).predict(x), ref, rtol=0, atol=1e-5)


def test_artefact_carries_id_spec_and_metadata(trained):
    model = OnnxModel(trained["path"])
    assert model.model_id == trained["model_id"]
    assert model.input_spec["features"] == ["displacement_mm", "master_v_mm_s", "velocity_ratio"]
    assert model.input_spec["window_n"] == 3 and model.input_spec["domain"]
    t = model.training
    assert t["config"]["arch"] == "gru" and t["seed"] == 0 and t["split"]["by"] == "run"
    assert t["data"][0]["sha256"] and t["metrics"]["noise_floor"]["mae_mm"] > 0
    assert "opset 17" in t["exporter"]


def test_model_id_is_a_stable_content_hash(tmp_path, steplog, trained):
    again = train_and_export(
        [steplog], tmp_path / "again.onnx", FAST, seed=0, oracle_plant=PLANT, progress=False
    )
    assert again["model_id"] == trained["model_id"]
    assert Path(again["path"]).read_bytes() == Path(trained["path"]).read_bytes()
    other = train_and_export(
        [steplog], tmp_path / "other.onnx", FAST, seed=1, oracle_plant=PLANT, progress=False
    )
    assert other["model_id"] != trained["model_id"]


def test_split_is_by_run(steplog):
    ds = load_steplogs([steplog])
    train, test = split_by_run(ds, 0.3, seed=4)
    assert not set(ds.run_key[train]) & set(ds.run_key[test])
    assert 0.2 < test.mean() < 0.45


def test_windows_stay_within_a_run(steplog):
    ds = load_steplogs([steplog])
    first = np.flatnonzero(np.r_[True, ds.run_key[1:] != ds.run_key[:-1]])
    # a run's first window is padded with two rest rows (0, 0, 1), never the previous run
    np.testing.assert_array_equal(ds.x[first, 0, :], np.tile([0.0, 0.0, 1.0], (len(first), 1)))
    np.testing.assert_array_equal(ds.x[first, 1, :], np.tile([0.0, 0.0, 1.0], (len(first), 1)))


def test_compensated_log_is_refused(tmp_path, steplog):
    cols = read_steplog(steplog)
    cols = {k: v for k, v in cols.items() if k in REQUIRED_COLUMNS}
    cols["sent_mm"] = cols["cmd_mm"] * 1.1
    write_steplog(tmp_path / "comp.csv", cols)
    with pytest.raises(ValueError, match="sent compensated"):
        load_steplogs([tmp_path / "comp.csv"])
    assert load_steplogs([tmp_path / "comp.csv"], "sent_mm").n == len(cols["run"])


def test_noise_floor_of_the_paper_baseline(tmp_path):
    plant = baseline_plant(0.5)
    record(plant, tmp_path / "b.csv", per_value_n=300, seed=2, progress=False)
    ds = load_steplogs([tmp_path / "b.csv"])
    mae = np.mean(np.abs(oracle_predictions(ds, plant) - ds.y))
    assert mae == pytest.approx(0.5 * math.sqrt(2 / math.pi), rel=0.08)


def test_paper_lstm_configuration_exports_with_parity(tmp_path, steplog):
    cfg = PAPER_CONFIGS["lstm"].model_copy(update={"epochs_n": 2})
    assert cfg.hidden_n == 32 and cfg.batch_n == 32 and cfg.val_fraction == 0.2
    rep = train_and_export([steplog], tmp_path / "lstm.onnx", cfg, seed=0, progress=False)
    assert rep["model_id"].startswith("lstm-") and rep["parity_max_abs"] <= 1e-5
    assert "val_loss" in rep["history"][-1]


def test_rcs_train_command(tmp_path, capsys):
    from tools.cli import main

    out = tmp_path / "m.onnx"
    rc = main(
        [
            "train",
            "--record",
            str(tmp_path / "rec.csv"),
            "--per-value",
            "60",
            "--epochs",
            "2",
            "-o",
            str(out),
            "--json",
            str(tmp_path / "r.json"),
            "--no-progress",
            "--seed",
            "3",
        ]
    )
    assert rc == 0
    text = capsys.readouterr().out
    assert "| GRU (this run" in text and "noise floor" in text and "paper LSTM (Table 2)" in text
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["model_id"] == OnnxModel(out).model_id
    assert report["split"]["test_steps_n"] > 0 and report["recorded"]["design"] == "mixed"


def test_wide_design_covers_retractions_and_long_steps():
    from tools.commands import train as train_cmd
    from tools.training import record as rec

    assert train_cmd.DESIGNS == rec.DESIGNS  # the command offers every design
    strokes = design_strokes("wide", 300, seed=0)
    steps = np.concatenate([st.steps_mm for st in strokes])
    v = np.concatenate([st.v_mm_s for st in strokes])
    assert steps.size == 8 * 300
    assert np.all(np.sign(steps) == np.sign(v))  # velocity signed like the step
    # retractions: runs from the far end back, every step and speed negative
    back = [st for st in strokes if st.start_mm == FAR_END_MM and max(st.steps_mm) < 0]
    assert len(back) >= 5 and all(max(st.v_mm_s) < 0 for st in back)
    assert (steps < 0).mean() > 0.2
    # steps up to the master's 10 mm (and the 1 mm a correction adds), speeds to 30 mm/s
    assert np.any(steps == 10.0) and np.any(steps == -10.0)
    assert 10.5 < np.abs(steps).max() <= 11.0 and np.abs(steps).min() >= 1.0
    assert np.abs(v).min() < 4.0 and 16.0 < np.abs(v).max() <= 30.0
    # a forward core like "mixed" is kept (the in-RCS strokes), and runs stay on the stroke
    assert (steps > 0).mean() > 0.6
    for st in strokes:
        pos = st.start_mm + np.cumsum(st.steps_mm)
        assert pos.min() >= 15.0 - 1e-9 and pos.max() <= FAR_END_MM + 5.0


def test_model_trained_on_the_wide_design_is_in_domain_for_retractions(tmp_path, trained):
    narrow = OnnxModel(trained["path"])  # the default "mixed" design: forward 1–5 mm only
    assert not narrow.in_domain(-4.0, -10.0) and not narrow.in_domain(9.0, 12.0)
    data = tmp_path / "wide.csv"
    assert record(PLANT, data, per_value_n=120, seed=1, design="wide", progress=False) == 960
    ds = load_steplogs([data])
    assert ds.u_mm.min() < -10.0 and ds.v_mm_s.min() < -16.0
    rep = train_and_export(
        [data],
        tmp_path / "wide.onnx",
        FAST.model_copy(update={"epochs_n": 3}),
        seed=0,
        progress=False,
    )
    model = OnnxModel(rep["path"])
    for u, v in (
        (-4.0, -10.0),
        (-10.0, -16.0),
        (-1.0, -2.0),
        (9.0, 12.0),
        (10.0, 16.0),
        (3.0, 8.0),
    ):
        assert model.in_domain(u, v), (u, v)
    assert not model.in_domain(-14.0, -16.0) and not model.in_domain(4.0, 45.0)


def test_slave_never_imports_torch(tmp_path):
    code = (
        "import sys\n"
        "from slave_daemon.app import SlaveApp\n"
        "from slave_daemon.config import SlaveConfig\n"
        "app = SlaveApp(SlaveConfig.model_validate({'link': {'port': 0, 'plaintext': True},"
        " 'compensation': {'kind': 'inverse', 'feedback': True}}))\n"
        "assert app.executor.axes[next(iter(app.executor.axes))].compensator.model_id\n"
        "assert 'torch' not in sys.modules, 'torch imported'\n"
        "print('ok')\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=30, cwd=ROOT
    )
    assert proc.returncode == 0 and "ok" in proc.stdout, proc.stderr
