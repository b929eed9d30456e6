"""The library's physics (depth friction, drift, step grid, carry-over,
heteroscedastic spread) hidden in generated logs is named and recovered, alone and with old
effects; runs recorded back to back carry the play state as the robot does."""

from __future__ import annotations

import numpy as np
import pytest
from analysis_helpers import NEW_NAMES, draw_effect, param_errors

from firmware_shims.world.plant import PlantSpec, make_effect
from firmware_shims.world.plant.generate import generate_steplog
from tools.analysis.core import analyze
from tools.analysis.data import StepData


def run(spec: PlantSpec, seed: int, n_runs: int = 60, steps: int = 30, **kw):
    data = StepData.from_columns(generate_steplog(spec, n_runs, steps, seed=seed, **kw))
    return analyze(data, n_boot=0, seed=seed)


@pytest.mark.parametrize("seed", range(10))
def test_hidden_new_effect_is_named_and_recovered(seed: int) -> None:
    rng = np.random.default_rng(2000 + seed)
    name = NEW_NAMES[seed % len(NEW_NAMES)]  # every new effect twice, parameters at random
    truth = draw_effect(name, rng)
    sigma = float(rng.uniform(0.02, 0.06))
    res = run(PlantSpec(sigma_mm=sigma, effects=[truth]), seed)
    found = {e.name: e for e in res.effects}
    assert list(found) == [name], (truth, res.effects)
    errs = param_errors(truth, found[name].params)
    assert max(errs.values()) <= 1.0, (truth, found[name].params, errs)
    assert res.gain["nll_per_step"] > 0
    assert not res.unexplained, res.details
    assert not res.rejections


@pytest.mark.parametrize(
    "names",
    [
        ("depth_friction", "backlash", "periodic"),
        ("scale", "carry_over", "spread"),
        ("quantisation", "stiction", "periodic"),
        ("drift", "quantisation", "backlash"),
    ],
)
def test_three_effects_new_and_old_at_once(names: tuple[str, ...]) -> None:
    rng = np.random.default_rng(sum(map(len, names)))
    truths = [draw_effect(n, rng) for n in names]
    res = run(PlantSpec(sigma_mm=0.03, effects=truths), 850 + len(names[0]), n_runs=60)
    found = {e.name: e for e in res.effects}
    assert set(found) == set(names), (truths, res.effects)
    for t in truths:
        assert max(param_errors(t, found[t.name].params).values()) <= 1.5, (t, found[t.name])
    assert not res.unexplained, res.details


def test_consecutive_runs_carry_the_play_as_loopback_records_them() -> None:
    """Runs recorded back to back (loopback: one drive, never reset; odd runs retract): the
    first step of a run that reverses loses the play, and the analysis, which carries the
    state over consecutive runs, finds the gap with nothing left unexplained."""
    spec = PlantSpec(sigma_mm=0.02, effects=[make_effect("backlash", gap_mm=0.3)])
    cols = generate_steplog(spec, 12, 100, seed=5, consecutive=True)
    data = StepData.from_columns(cols)
    assert data.carried[1:].all() and not data.carried[0]
    res = analyze(data, n_boot=0)
    (eff,) = res.effects
    assert eff.name == "backlash" and abs(eff.params["gap_mm"] - 0.3) < 0.03
    assert not res.unexplained, res.details


def test_play_mixture_likelihood_is_consistent_and_proper() -> None:
    """The likelihood integrates over an unknown initial play state: per-unit sums add up to
    the total under any weights, and the mixture lies between its best and worst state."""
    from tools.analysis.data import Units
    from tools.analysis.model import PLAY_NODES, DataRanges, Model

    spec = PlantSpec(
        sigma_mm=0.03, effects=[make_effect("backlash", gap_mm=0.4), make_effect("ar1", phi=0.5)]
    )
    data = StepData.from_columns(generate_steplog(spec, 12, 30, seed=2))
    model = Model.of(("backlash", "ar1"), DataRanges.of(data))
    x = model.join(
        {
            "backlash": {"gap_mm": 0.4},
            "ar1": {"phi": 0.5},
            "noise": {"log_sigma": np.log(0.03), "log_df": np.log(50.0)},
        }
    )
    t = model.terms(x, data)
    assert t.deltas  # the other initial states change some first steps
    units = Units.of(data)
    w = np.random.default_rng(0).integers(0, 3, units.n_units)[units.unit_of].astype(float)
    assert np.isclose(t.unit_nll(data, w, units.unit_of, units.n_units).sum(), t.total(data, w))
    # per chain, the mixture is −log of the mean likelihood over the initial states
    from firmware_shims.world.plant.vector import deterministic_responses
    from tools.analysis.model import student_t_nll

    chain_of = data.chains.layout.run_of
    n_chains = data.chains.layout.n_runs
    sums = []
    for lost in PLAY_NODES:
        det = deterministic_responses(
            data.u_mm,
            data.v_mm_s,
            data.start_mm,
            model.fast_effects(x),
            data.layout,
            data.carried,
            (lost,),
        )[0]
        r = data.d_mm - det
        p = data.prev
        eta = r - 0.5 * np.where(p >= 0, r[np.maximum(p, 0)], 0.0)
        nll = student_t_nll(eta, float(np.exp(x[-2])), float(np.exp(x[-1]))) * data.moving
        sums.append(np.bincount(chain_of, weights=nll, minlength=n_chains))
    s_k = np.array(sums)
    expected = -np.log(np.mean(np.exp(-(s_k - s_k.min(0))), axis=0)) + s_k.min(0)
    np.testing.assert_allclose(t.unit_nll(data, None, chain_of, n_chains), expected, rtol=1e-9)


def test_loopback_log_with_play_carried_across_runs(tmp_path) -> None:
    """A log recorded by `rcs loopback --plant` (real daemons, the register-level drive never
    reset; odd runs retract): later runs start where the previous stopped and lose the play on
    their first step. The analysis carries the play state and finds the gap, no remainder.
    (The play shows only at those reversals: 7 of them, one per held-out run, are evidence a
    paired test over runs can accept; 3 are not.)"""
    import subprocess
    import sys
    from pathlib import Path

    from protocol.steplog import read_steplog

    PlantSpec(sigma_mm=0.01, effects=[make_effect("backlash", gap_mm=0.3)]).dump(
        tmp_path / "plant.json"
    )
    rcs = str(Path(sys.executable).with_name("rcs"))
    proc = subprocess.run(
        [
            rcs,
            "loopback",
            "--plant",
            str(tmp_path / "plant.json"),
            "--profile",
            "varying",
            "--steps-mm",
            "1:6",
            "--runs",
            "8",
            "--distance-mm",
            "40",
            "--compensator",
            "none",
            "--out",
            str(tmp_path / "steps.csv"),
        ],
        capture_output=True,
        text=True,
        timeout=240,
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr + proc.stdout
    data = StepData.from_columns(read_steplog(tmp_path / "steps.csv"))
    assert data.n_runs == 8 and data.carried[1:].all()
    first = data.layout.first[1:]
    lost = np.abs(data.u_mm[first]) - np.abs(data.d_mm[first])
    assert np.all((lost > 0.2) & (lost < 0.4)), lost  # as the issue saw: 0.26–0.35 mm
    res = analyze(data, n_boot=0)
    (eff,) = res.effects
    assert eff.name == "backlash" and abs(eff.params["gap_mm"] - 0.3) < 0.03, eff
    assert not res.unexplained, res.details
