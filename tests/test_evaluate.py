"""A small `rcs evaluate` end to end: models trained on each plant, every compensator run
through the slave's StepExecutor with a SimDrive, the oracle, the JSON, the report and plots."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from firmware_shims.world.plant import PlantSpec, StepSaturation
from tools.evaluation.experiments import compensators, experiments
from tools.evaluation.metrics import summarize
from tools.inprocess import run_strokes


def _evaluate_argv(tmp_path: Path, experiments: str, report: str, json_path: Path) -> list[str]:
    """A small `rcs evaluate` (two runs, GRU only, short training, no loopback) that keeps its
    models in `tmp_path/work`, so that a second call reuses them."""
    return [
        "evaluate",
        "--runs",
        "2",
        "--variants",
        "gru",
        "--experiments",
        experiments,
        "--epochs-scale",
        "0.1",
        "--per-value",
        "100",
        "--loopback-runs",
        "0",
        "--report",
        str(tmp_path / report),
        "--json",
        str(json_path),
        "--work",
        str(tmp_path / "work"),
        "--no-progress",
    ]


def test_small_evaluate_end_to_end(tmp_path, capsys):
    from tools.cli import main

    out = tmp_path / "ev.json"
    rc = main(_evaluate_argv(tmp_path, "in_silico_s1.0,in_rcs", "rep", out))
    assert rc == 0
    res = json.loads(out.read_text())
    names = {c.name for c in compensators(["gru"])}
    for exp in ("in_silico_s1.0", "in_rcs"):
        rows = res["experiments"][exp]["compensators"]
        assert set(rows) == names
        for row in rows.values():
            assert row["runs_n"] == 2 and row["steps_n"] > 40
            assert (
                row["step_error_min_mm"] <= row["step_error_median_mm"] <= row["step_error_max_mm"]
            )
        assert rows["oracle"]["vs_oracle_step_max"] == 1.0
        assert res["experiments"][exp]["models"]["gru"]["origin"] in (
            "trained here",
            "shipped default",
        )
    rcs = res["experiments"]["in_rcs"]["compensators"]
    # the reference robot loses motion on long/fast steps: without compensation the stroke
    # ends far behind; the oracle with the trim ends within a few noise σ
    assert rcs["none"]["end_error_max_mm"] > 1.0
    assert rcs["oracle+fb"]["end_error_max_mm"] < 0.1
    assert set(res["targets"]) == {"paper-gru", "inverse-gru", "paper-gru+fb", "inverse-gru+fb"}
    report = (tmp_path / "rep" / "REPORT.md").read_text()
    assert "| inverse-gru+fb |" in report and "Table 3" in report and "Figure 16" in report
    for png in ("in_rcs.png", "in_silico_s1.0.png"):
        assert (tmp_path / "rep" / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "paper (GRU): final error per step 0.014–0.04 mm" in capsys.readouterr().out
    # a second run reuses the cached models instead of training again
    res2_path = tmp_path / "ev2.json"
    assert main(_evaluate_argv(tmp_path, "in_rcs", "rep2", res2_path)) == 0
    again = json.loads(res2_path.read_text())["experiments"]["in_rcs"]
    assert again["models"]["gru"]["origin"] in ("cached", "shipped default")
    assert again["compensators"] == res["experiments"]["in_rcs"]["compensators"]  # seeded


def test_oracle_removes_a_known_deterministic_effect():
    """On a plant with no noise the oracle (inversion of the true plant) is exact."""
    from slave_daemon.compensation import CompensationConfig
    from slave_daemon.compensation.compensators import build

    plant = PlantSpec(sigma_mm=0.0, effects=[StepSaturation(knee_mm=3.0, slope=0.2)])
    exp = experiments(plant)[2]
    strokes = exp.strokes(3, seed=1)
    cfg = CompensationConfig(kind="model", plant_file="-", max_correction_mm=2.0)
    oracle = summarize(run_strokes(plant, lambda: build(cfg, plant=plant), strokes, seed=0))
    trim_only = CompensationConfig(kind="none", feedback=True)
    none = summarize(run_strokes(plant, lambda: build(trim_only), strokes, seed=0))
    assert oracle["step_error_max_mm"] < 1e-6 and oracle["end_error_max_mm"] < 1e-6
    assert none["step_error_max_mm"] > 0.05


def test_experiments_follow_the_paper():
    ex = {e.name: e for e in experiments()}
    s = ex["in_silico_s1.0"].strokes(1, 0)[0]
    assert np.allclose(s.steps_mm, 5.0) and np.isclose(sum(s.steps_mm), 150.0)
    assert ex["in_silico_s1.5"].plant.sigma_mm == 1.5
    r = ex["in_rcs"].strokes(20, 0)
    assert len(r) == 20 and all(np.isclose(sum(x.steps_mm), 120.0) for x in r)
    inc = np.concatenate([x.steps_mm[:-1] for x in r])
    assert inc.min() >= 3.0 and inc.max() <= 5.0
