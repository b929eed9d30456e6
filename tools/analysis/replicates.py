"""The bootstrap of `fit.bootstrap` with its replicates refitted on every core.

Each replicate's refit depends only on its resampling weights, which are drawn up front from
the same generator in the same order; the one piece of state the serial loop carries from
replicate to replicate (whether Newton refits are still worth trying, from how many have
converged so far) is replayed over the results in order. A replicate is refitted by Newton
steps in a worker, and by L-BFGS-B there too when they do not converge; a replicate the
replay sends to L-BFGS-B directly (Newton refits given up) and whose Newton refit did
converge is refitted afterwards. The replicates are so those of `fit.bootstrap`, bit for bit.
"""

from __future__ import annotations

import numpy as np

from tools.analysis.data import StepData, Units
from tools.analysis.fit import (
    BOOT_MAXITER,
    BOOT_TOL_NATS,
    Fit,
    Progress,
    _NewtonRefit,
    bootstrap,
    optimise,
)
from tools.analysis.parallel import pmap, workers


def parallel_bootstrap(
    fit: Fit, data: StepData, units: Units, n_boot: int, seed: int, progress: Progress | None = None
) -> np.ndarray:
    """`fit.bootstrap(fit, data, units, n_boot, seed, progress)` on every core."""
    if workers() < 2 or n_boot < 2:
        return bootstrap(fit, data, units, n_boot, seed, progress)
    rng = np.random.default_rng(seed + 7919)
    weights = [units.weights(rng.integers(0, units.n_units, units.n_units)) for _ in range(n_boot)]
    newton = _NewtonRefit.of(fit, data, units)

    def lbfgsb(w: np.ndarray) -> np.ndarray:
        return optimise(fit.model, data, [fit.x], w, maxiter=BOOT_MAXITER, tol_nats=BOOT_TOL_NATS).x

    def refit(w: np.ndarray) -> tuple[np.ndarray | None, np.ndarray | None]:
        x = newton._refit(w) if newton is not None else None
        return x, (lbfgsb(w) if x is None else None)

    tried = pmap(refit, weights)
    out = np.empty((n_boot, fit.x.size))
    late: list[int] = []
    for b, (x_newton, x_lbfgsb) in enumerate(tried):
        if progress:
            progress("bootstrap")
        x = None
        if newton is not None and newton.useful:
            x = x_newton
            if x is None:
                newton.failed += 1
            else:
                newton.converged += 1
        if x is None:
            x = x_lbfgsb
        if x is None:  # Newton refits given up here, this one's converged: L-BFGS-B's
            late.append(b)
        else:
            out[b] = x
    for b, x in zip(late, pmap(lambda b: lbfgsb(weights[b]), late), strict=True):
        out[b] = x
    return out
