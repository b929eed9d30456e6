"""`rcs analyze` finds effects hidden in generated step logs, and only those.

In-process runs cover many seeds quickly; the subprocess runs prove that the analysis sees
nothing but the written CSV file (the truth stays in this process).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from analysis_helpers import NAMES, draw_effect, make_log, param_errors

from firmware_shims.world.plant import PlantSpec, load_plant, make_effect
from firmware_shims.world.plant.generate import generate_steplog
from protocol.steplog import REQUIRED_COLUMNS, read_steplog, write_steplog
from tools.analysis.core import analyze
from tools.analysis.data import StepData

ROOT = Path(__file__).resolve().parents[1]


def run_inprocess(spec: PlantSpec, seed: int, n_runs: int = 60, steps: int = 30, n_boot: int = 0):
    data = StepData.from_columns(generate_steplog(spec, n_runs, steps, seed=seed))
    return analyze(data, n_boot=n_boot, seed=seed)


@pytest.mark.parametrize("seed", range(14))
def test_hidden_single_effect_is_named_and_recovered(seed: int) -> None:
    rng = np.random.default_rng(1000 + seed)
    name = NAMES[seed % len(NAMES)]  # every effect twice, parameters drawn at random
    truth = draw_effect(name, rng)
    sigma = float(rng.uniform(0.02, 0.08))
    res = run_inprocess(PlantSpec(sigma_mm=sigma, effects=[truth]), seed)
    found = {e.name: e for e in res.effects}
    assert list(found) == [name], (truth, res.effects)
    errs = param_errors(truth, found[name].params)
    assert max(errs.values()) <= 1.0, (truth, found[name].params, errs)
    assert res.gain["nll_per_step"] > 0 and res.gain["rmse_mm"] > 0
    if name != "ar1":  # correlation leaves the marginal distribution of d − u unchanged
        assert res.extended.wasserstein_mm < res.baseline.wasserstein_mm
    assert not res.unexplained, res.unexplained_by


def test_no_effect_reports_none_over_seeds() -> None:
    false_pos, unexplained = [], []
    for seed in range(8):
        sigma = float(np.random.default_rng(seed).uniform(0.02, 0.1))
        res = run_inprocess(PlantSpec(sigma_mm=sigma), 500 + seed)
        false_pos += [e.name for e in res.effects]
        unexplained += res.unexplained_by
        assert abs(res.noise.sigma_mm - sigma) < 0.1 * sigma
    # 8 logs × 7 candidates: bound the false-positive rate at 1 effect in 8 logs; the
    # whiteness tests run at a 1 % family-wise level, so allow 1 in 8 logs there too
    assert len(false_pos) <= 1, false_pos
    assert len(unexplained) <= 1, unexplained


@pytest.mark.parametrize("seed", [0, 1])
def test_heavy_tails_alone_are_not_an_effect(seed: int) -> None:
    res = run_inprocess(PlantSpec(sigma_mm=0.04, noise_df=2.5), 700 + seed)
    assert res.effects == []
    assert res.noise.df is not None and res.noise.df < 6  # the tails are in the noise model
    assert not res.unexplained, res.unexplained_by


@pytest.mark.parametrize(
    "pair", [("stiction", "periodic"), ("velocity_lag", "backlash"), ("step_saturation", "ar1")]
)
def test_two_effects_at_once_are_both_found(pair: tuple[str, str]) -> None:
    rng = np.random.default_rng(len(pair[0]) * 31)
    truths = [draw_effect(n, rng) for n in pair]
    res = run_inprocess(PlantSpec(sigma_mm=0.04, effects=truths), 800 + len(pair[1]))
    found = {e.name: e for e in res.effects}
    assert set(found) == set(pair), (truths, res.effects)
    for t in truths:
        assert max(param_errors(t, found[t.name].params).values()) <= 1.5, (t, found[t.name])


def test_bootstrap_intervals_cover_the_truth() -> None:
    truth = make_effect("step_saturation", knee_mm=4.0, slope=0.25)
    res = run_inprocess(PlantSpec(sigma_mm=0.05, effects=[truth]), 900, n_boot=40)
    (eff,) = res.effects
    for k, v in truth.params().items():
        lo, hi = eff.ci95[k]
        assert lo < eff.params[k] < hi
        width = hi - lo
        assert lo - 0.5 * width <= v <= hi + 0.5 * width, (k, v, lo, hi)
        assert width < 0.1 * abs(v)  # and the interval is informative


def test_structure_no_candidate_explains_is_reported_not_invented() -> None:
    # a tight spot on the rail (40–60 mm) costs every step there 0.1 mm: no candidate effect
    cols = generate_steplog(PlantSpec(sigma_mm=0.03), 60, 30, seed=951)
    x0 = cols["master_mm"] - cols["sent_mm"]
    tight = (x0 > 40) & (x0 < 60)
    d = cols["slave_after_mm"] - cols["slave_before_mm"] - 0.1 * tight * np.sign(cols["sent_mm"])
    after = np.zeros_like(d)
    for r in np.unique(cols["run"]):
        sel = cols["run"] == r
        after[sel] = cols["slave_before_mm"][sel][0] + np.cumsum(d[sel])
    cols["slave_before_mm"] = np.where(
        cols["step"] == 0, cols["slave_before_mm"], np.roll(after, 1)
    )
    cols["slave_after_mm"] = after
    res = analyze(StepData.from_columns(cols), n_boot=0)
    assert res.unexplained
    assert {"periodicity", "ljung_box"} & set(res.unexplained_by), res.unexplained_by
    for trace in res.selection.trace:  # whatever was added won on held-out runs
        if "added" in trace:
            (c,) = [c for c in trace["candidates"] if c["effect"] == trace["added"]]
            assert c["heldout_gain_nats"] > 0 and c["z"] >= 3.0  # > 3, rounded in the trace


def cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "tools.cli", "analyze", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )


@pytest.mark.parametrize(
    ("case", "effects"),
    [
        ("one", [make_effect("velocity_lag", knee_mm_s=22.0, slope_s=0.025)]),
        ("none", []),
        ("two", [make_effect("scale", ratio=-0.04), make_effect("backlash", gap_mm=0.35)]),
    ],
)
def test_cli_on_a_written_file_in_a_separate_process(tmp_path, case, effects) -> None:
    log = tmp_path / "steplog.csv"
    make_log(log, effects, seed=42 + len(case), sigma_mm=0.04)
    assert tuple(read_steplog(log)) == REQUIRED_COLUMNS  # the file holds no truth
    out, rep = tmp_path / "out.json", tmp_path / "report"
    p = cli(
        str(log),
        "--json-out",
        str(out),
        "--out",
        str(rep),
        "--bootstrap",
        "20",
        "--no-plots" if case != "one" else "--seed=0",
    )
    assert p.returncode == 0, p.stderr
    res = json.loads(out.read_text())
    assert {"effects", "baseline", "extended", "gain", "unexplained"} <= set(res)
    for m in ("baseline", "extended"):
        assert {"rmse_mm", "nll_per_step", "wasserstein_mm"} <= set(res[m])
    assert sorted(e["name"] for e in res["effects"]) == sorted(e.name for e in effects)
    truth = {e.name: e for e in effects}
    for e in res["effects"]:
        errs = param_errors(truth[e["name"]], e["params"])
        assert max(errs.values()) <= 1.0, (e, errs)
        for k, (lo, hi) in e["ci95"].items():
            assert lo <= e["params"][k] <= hi
    assert res["unexplained"] is False
    if effects:
        assert res["gain"]["nll_per_step"] > 0.1
    plant = load_plant(res["plant_file"])
    assert sorted(e.name for e in plant.effects) == sorted(e.name for e in effects)
    md = (rep / "report.md").read_text()
    assert "Gain on held-out runs" in md
    if case == "one":
        for png in ("residuals.png", "noise.png", "trajectories.png"):
            assert (rep / png).stat().st_size > 10_000


def test_cli_rejects_bad_input(tmp_path) -> None:
    bad = tmp_path / "bad.csv"
    bad.write_text("run,step\n0,0\n")
    p = cli(str(bad), "--json-out", str(tmp_path / "o.json"))
    assert p.returncode == 2 and "missing columns" in p.stderr
    few = tmp_path / "few.csv"
    write_steplog(few, generate_steplog(PlantSpec(sigma_mm=0.05), 2, 5, seed=0))
    p = cli(str(few), "--json-out", str(tmp_path / "o.json"))
    assert p.returncode == 2 and "at least 80 moving steps" in p.stderr
