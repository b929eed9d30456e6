"""The slave's compensators: a wrong model is refused at start-up with the path and reason,
each compensator reduces the error of a plant with a known effect (through the real
StepExecutor with a SimDrive), corrections are bounded, and the slave's feature window is the
training window."""

from __future__ import annotations

import asyncio
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import pytest

from firmware_shims.world.plant import PlantSpec, Scale, StepSaturation, baseline_plant
from slave_daemon.compensation import CompensationConfig, IdentityCompensator, build_compensator
from slave_daemon.compensation.features import FeatureWindow
from slave_daemon.compensation.onnx import DEFAULT_MODEL, OnnxModel
from tools.inprocess import run_strokes, uniform_stroke

ROOT = Path(__file__).resolve().parents[1]
#: the known effect: the screw's lead is 8 % short and steps above 3 mm lose 10 % more
PLANT = PlantSpec(
    sigma_mm=0.01, effects=[Scale(ratio=-0.08), StepSaturation(knee_mm=3.0, slope=0.1)]
)


@pytest.fixture(scope="module")
def plant_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("plant") / "plant.json"
    PLANT.dump(path)
    return path


@pytest.fixture(scope="module")
def model_file(tmp_path_factory, plant_file) -> Path:
    """A small GRU trained on the known plant (residual target, fast learning rate)."""
    from tools.training.fit import train_and_export
    from tools.training.models import PAPER_CONFIGS
    from tools.training.record import record

    d = tmp_path_factory.mktemp("model")
    record(PLANT, d / "steps.csv", per_value_n=240, seed=3, progress=False)
    cfg = PAPER_CONFIGS["gru"].model_copy(
        update={"residual": True, "lr": 3e-3, "batch_n": 16, "epochs_n": 12}
    )
    train_and_export(
        [d / "steps.csv"], d / "m.onnx", cfg, seed=0, oracle_plant=PLANT, progress=False
    )
    return d / "m.onnx"


def _strokes(n: int = 4):
    return [
        uniform_stroke(15.0, 120.0, s, v)
        for s, v in zip((4.0, 5.0, 3.5, 4.5)[:n], (10.0, 12.0, 8.0, 14.0)[:n], strict=True)
    ]


def _errors(config: CompensationConfig, plant: PlantSpec = PLANT):
    traces = run_strokes(plant, lambda: build_compensator(config), _strokes(), seed=11)
    step = np.concatenate([np.abs(t.step_error_mm) for t in traces])
    end = np.array([abs(t.position_error_mm[-1]) for t in traces])
    return step, end, traces


# --- refusing a wrong model -------------------------------------------------------------------
def test_missing_model_is_a_clear_error(tmp_path):
    path = tmp_path / "nope.onnx"
    with pytest.raises(ValueError, match=r"nope\.onnx: no such file"):
        build_compensator(CompensationConfig(kind="paper", model_file=str(path)))


def test_corrupt_model_is_refused(tmp_path, model_file):
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(model_file.read_bytes()[:300])
    with pytest.raises(ValueError, match=r"bad\.onnx: not a valid ONNX model"):
        OnnxModel(bad)


def test_modified_model_no_longer_matches_its_id(tmp_path, model_file):
    data = model_file.read_bytes()
    assert data.count(b'"seed": 0') == 1
    path = tmp_path / "edited.onnx"
    path.write_bytes(data.replace(b'"seed": 0', b'"seed": 7'))  # still a valid model
    with pytest.raises(ValueError, match="does not match the file's content hash"):
        OnnxModel(path)
    proto = onnx.load(str(model_file))  # a weight changed, metadata untouched
    init = proto.graph.initializer[0]
    arr = onnx.numpy_helper.to_array(init).copy()
    arr.flat[0] += 0.5
    init.CopyFrom(onnx.numpy_helper.from_array(arr, init.name))
    onnx.save(proto, str(tmp_path / "w.onnx"))
    with pytest.raises(ValueError, match="does not match the file's content hash"):
        OnnxModel(tmp_path / "w.onnx")


def _rewrite(model_file: Path, out: Path, **meta: str) -> Path:
    """A re-signed copy with changed metadata (a consistent id, a wrong content)."""
    from tools.training.export import sign

    proto = onnx.load(str(model_file))
    props = {p.key: p.value for p in proto.metadata_props}
    props.update(meta)
    data, _ = sign(proto, props, "gru")
    out.write_bytes(data)
    return out


def test_mismatched_input_spec_is_refused(tmp_path, model_file):
    spec = json.loads(OnnxModel(model_file).metadata["input_spec"])
    spec["window_n"] = 5
    path = _rewrite(model_file, tmp_path / "w5.onnx", input_spec=json.dumps(spec))
    with pytest.raises(ValueError, match=r"w5\.onnx: input spec window_n=5"):
        OnnxModel(path)
    spec["window_n"], spec["features"] = 3, ["cmd_mm", "master_v_mm_s", "slave_v_mm_s"]
    path = _rewrite(model_file, tmp_path / "f.onnx", input_spec=json.dumps(spec))
    with pytest.raises(ValueError, match="input spec features"):
        OnnxModel(path)


def test_foreign_onnx_is_refused(tmp_path, model_file):
    path = _rewrite(model_file, tmp_path / "foreign.onnx", rcs_format="something/9")
    with pytest.raises(ValueError, match="format 'something/9'"):
        OnnxModel(path)


def test_slave_process_refuses_to_start_with_a_missing_model(tmp_path):
    missing = tmp_path / "absent.onnx"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "slave_daemon",
            "--set",
            "compensation.kind=paper",
            "--set",
            f'compensation.model_file="{missing}"',
            "--set",
            "link.port=0",
            "--set",
            "link.plaintext=true",
            "--set",
            "time_scale=100.0",
        ],
        capture_output=True,
        text=True,
        timeout=30,
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    assert proc.returncode == 1, proc.stderr
    assert f"{missing}: no such file" in proc.stderr


def test_model_kind_needs_a_plant_file():
    with pytest.raises(ValueError, match="needs plant_file"):
        CompensationConfig(kind="model")


def test_model_id_reaches_hello_ack(plant_file, model_file):
    from slave_daemon.app import SlaveApp
    from slave_daemon.config import SlaveConfig

    app = SlaveApp(
        SlaveConfig.model_validate(
            {
                "link": {"port": 0, "plaintext": True},
                "compensation": {
                    "kind": "inverse",
                    "model_file": str(model_file),
                    "feedback": True,
                },
            }
        )
    )

    async def hello():
        await app.start()  # a real listening server on an ephemeral port
        try:
            return app.server.hello_ack(False)
        finally:
            await app.close()

    ack = asyncio.run(hello())
    assert ack.model_id == OnnxModel(model_file).model_id + "+fb"
    assert ack.model_id.startswith("gru-")


def test_shipped_default_model_loads():
    model = OnnxModel(DEFAULT_MODEL)
    assert model.model_id.startswith("gru-")
    assert model.training["metrics"]["test"]["mae_mm"] > 0
    comp = build_compensator(CompensationConfig(kind="paper", feedback=False))
    assert comp.model_id == model.model_id


# --- the compensators reduce a known effect ---------------------------------------------------
@pytest.fixture(scope="module")
def uncompensated():
    return _errors(CompensationConfig(kind="none", feedback=False))


@pytest.mark.parametrize("kind", ["paper", "inverse", "model"])
@pytest.mark.parametrize("feedback", [False, True])
def test_each_compensator_reduces_the_error(kind, feedback, model_file, plant_file, uncompensated):
    base_step, base_end, _ = uncompensated
    extra = {"plant_file": str(plant_file)} if kind == "model" else {"model_file": str(model_file)}
    step, end, traces = _errors(CompensationConfig(kind=kind, feedback=feedback, **extra))
    # uncompensated: every step falls ~0.4 mm short and the stroke ends ~12 mm behind
    assert np.median(base_step) > 0.3 and base_end.min() > 8.0
    # the paper's rule is one first-order correction: it leaves (slope − 1)·shortfall per
    # step (~0.08 mm here), which accumulates; the inversions leave only the model's error
    gain = 3.0 if kind == "paper" else 10.0
    assert np.median(step) < np.median(base_step) / gain
    assert end.max() < base_end.min() / gain
    if feedback:
        # the trim stops the accumulation: what is left is about one step's residual
        assert end.max() < (0.15 if kind == "paper" else 0.08)
    sent = np.concatenate([t.sent_mm for t in traces])
    cmd = np.concatenate([t.cmd_mm for t in traces])
    assert np.all(sent > cmd)  # the ack reports both; the plant is short, so it sends more


def test_feedback_alone_stops_the_accumulation(uncompensated):
    _, base_end, _ = uncompensated
    _, end, _ = _errors(CompensationConfig(kind="none", feedback=True))
    assert end.max() < 0.1 * base_end.min()


def test_identity_on_an_ideal_plant_is_exact():
    step, end, _ = _errors(CompensationConfig(kind="none", feedback=False), baseline_plant(0.0))
    assert step.max() < 1e-9 and end.max() < 1e-9


# --- bounded correction -----------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["paper", "inverse", "model"])
def test_every_correction_is_bounded(kind, model_file, plant_file):
    extra = {"plant_file": str(plant_file)} if kind == "model" else {"model_file": str(model_file)}
    config = CompensationConfig(kind=kind, feedback=True, max_correction_mm=0.05, **extra)
    comps = []

    def make():
        comps.append(build_compensator(config))
        return comps[-1]

    traces = run_strokes(PLANT, make, _strokes(2), seed=5)
    corr = np.concatenate([t.sent_mm - t.cmd_mm for t in traces])
    assert np.all(np.abs(corr) <= 0.05 + 1e-12)
    assert np.isclose(corr.max(), 0.05)  # the plant wants more: the bound is what limits it
    assert comps[0].bounded_n > 0


def test_steps_outside_the_training_domain_pass_through(model_file):
    comp = build_compensator(
        CompensationConfig(kind="paper", model_file=str(model_file), feedback=False)
    )
    traces = run_strokes(PLANT, lambda: comp, [uniform_stroke(15.0, 40.0, 20.0, 10.0)], seed=1)
    assert np.allclose(traces[0].sent_mm, traces[0].cmd_mm)  # 20 mm steps were never trained
    assert comp.predictor.out_of_domain_n == 2


def test_zero_step_is_never_turned_into_a_move(plant_file):
    comp = build_compensator(
        CompensationConfig(kind="model", plant_file=str(plant_file), feedback=True)
    )
    from protocol.messages import Axis
    from slave_daemon.compensation import StepContext

    ctx = StepContext(Axis.TRANSLATION, 0.0, 20.0, 0.0, 19.0, 19.5)
    assert comp.compensate(ctx) == 0.0
    none = CompensationConfig(kind="none", feedback=False)
    assert isinstance(build_compensator(none), IdentityCompensator)


# --- one feature definition -------------------------------------------------------------------
def test_slave_window_equals_training_window(tmp_path):
    from tools.training.dataset import load_steplogs
    from tools.training.record import record

    record(PLANT, tmp_path / "s.csv", per_value_n=48, seed=2, progress=False)
    ds = load_steplogs([tmp_path / "s.csv"])
    win = FeatureWindow()
    first = np.r_[True, ds.run_key[1:] != ds.run_key[:-1]]
    for i in range(ds.n):
        if first[i]:
            win.reset()
        u, v = float(ds.u_mm[i]), float(ds.v_mm_s[i])
        np.testing.assert_allclose(win.window(u, v)[0], ds.x[i], rtol=0, atol=1e-6)
        win.push(u, v, float(ds.y[i]))
