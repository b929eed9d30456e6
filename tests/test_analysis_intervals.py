"""The bootstrap behind the 95 % intervals: every parameter refitted (the noise's too), each
refit converged (as good as L-BFGS-B run to a far tighter tolerance, by Newton steps or by
L-BFGS-B), unbiased percentile points. Their coverage over many logs is `rcs bench coverage`."""

from __future__ import annotations

import numpy as np
import pytest

from tools.analysis.core import _ci
from tools.analysis.data import StepData, Units
from tools.analysis.fit import BOOT_TOL_NATS, Fit, _NewtonRefit, bootstrap, fit_new, optimise
from tools.analysis.hidden.generator import generate
from tools.analysis.model import DataRanges, Model


def _fitted(
    name: str, params: dict[str, float], seed: int, runs: int = 10, steps: int = 40
) -> tuple[Fit, StepData, Units]:
    cols = generate({name: params}, 0.03, runs, steps, seed)
    data = StepData.from_columns(cols)
    model = Model.of((name,), DataRanges.of(data))
    base = fit_new(Model.of((), model.ranges), data, None, None)
    return fit_new(model, data, base, name), data, Units.of(data)


@pytest.mark.parametrize("runs", [10, 60])
def test_bootstrap_refits_are_converged(runs: int) -> None:
    fit, data, units = _fitted("step_saturation", {"knee_mm": 4.0, "slope": 0.2}, 3, runs)
    n_boot, seed = 5, 2
    reps = bootstrap(fit, data, units, n_boot, seed)
    rng = np.random.default_rng(seed + 7919)  # the bootstrap's own draws, replayed
    for b in range(n_boot):
        w = units.weights(rng.integers(0, units.n_units, units.n_units))
        ref = optimise(fit.model, data, [fit.x], w, maxiter=500, tol_nats=1e-7)
        assert fit.model.nll(reps[b], data, w) <= ref.nll + 10 * BOOT_TOL_NATS, b


def test_newton_refits_converge_with_many_units() -> None:
    fit, data, units = _fitted("step_saturation", {"knee_mm": 4.0, "slope": 0.2}, 3, 60)
    refit = _NewtonRefit.of(fit, data, units)
    assert refit is not None
    rng = np.random.default_rng(5)
    for _ in range(4):
        refit(units.weights(rng.integers(0, units.n_units, units.n_units)))
    assert refit.converged >= 3 and refit.useful


def test_bootstrap_refits_the_noise_too() -> None:
    fit, data, units = _fitted("spread", {"step_ratio": 0.01, "speed_s": 0.0}, seed=8)
    reps = bootstrap(fit, data, units, 8, seed=1)
    i_sigma = fit.model.index("noise", "log_sigma")
    assert float(np.std(reps[:, i_sigma])) > 0.0  # sigma trades against the step ratio
    i_ratio = fit.model.index("spread", "step_ratio")
    assert float(np.std(reps[:, i_ratio])) > 0.0


def test_interval_points_are_unbiased_order_statistics() -> None:
    fit, _data, _units = _fitted("scale", {"ratio": 0.02}, seed=11)
    i = fit.model.index("scale", "ratio")
    b = 39  # p·(B + 1) = 1 and 39: exactly the smallest and the largest replicate
    reps = np.repeat(fit.x[None, :], b, axis=0)
    reps[:, i] = fit.x[i] + np.linspace(-1e-3, 1e-3, b)
    lo, hi = _ci(fit, reps, 1.0)["scale"]["ratio"]
    assert np.isclose(lo, fit.x[i] - 1e-3) and np.isclose(hi, fit.x[i] + 1e-3)
