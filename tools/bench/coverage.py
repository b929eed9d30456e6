"""`rcs bench coverage`: do the 95 % intervals of `rcs analyze` cover the truth 90–98 % of
the time? Per effect family, many logs generated (by the hidden-set generator, which never
imports the plant) with the effect at random parameters; the true model is fitted and its
bootstrap intervals (the analysis's own `bootstrap` and interval code) are checked against
the truth, parameter by parameter."""

from __future__ import annotations

import argparse
import time
from functools import partial

import numpy as np

from tools.analysis.parallel import pmap
from tools.bench import BenchResult

NAME = "coverage"
DESCRIPTION = "coverage of rcs analyze's 95 % intervals over many simulated logs per effect family"
TARGET = (0.90, 0.98)

#: per family: parameter draws (uniform ranges) at a noise of SIGMA_MM
FAMILIES: dict[str, dict[str, tuple[float, float]]] = {
    "scale": {"ratio": (0.01, 0.04)},
    "drift": {"ratio_per_m": (0.01, 0.04)},
    "stiction": {"loss_mm": (0.05, 0.2)},
    "depth_friction": {"entry_mm": (20.0, 50.0), "loss_mm_per_mm": (0.001, 0.003)},
    "step_saturation": {"knee_mm": (3.0, 5.0), "slope": (0.1, 0.3)},
    "velocity_lag": {"knee_mm_s": (15.0, 30.0), "slope_s": (0.005, 0.02)},
    "backlash": {"gap_mm": (0.1, 0.4)},
    "periodic": {"amplitude_mm": (0.05, 0.15), "period_mm": (6.0, 15.0), "phase_rad": (0.0, 6.0)},
    "carry_over": {"fraction": (0.05, 0.25)},
    "ar1": {"phi": (0.2, 0.6)},
    "spread": {"step_ratio": (0.005, 0.015), "speed_s": (0.0, 0.0)},
}
SIGMA_MM = 0.03


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--logs", type=int, default=200, help="simulated logs per family")
    parser.add_argument("--runs", type=int, default=10, help="runs per log")
    parser.add_argument("--steps", type=int, default=40, help="steps per run")
    parser.add_argument("--bootstrap", type=int, default=40, help="bootstrap replicates")
    parser.add_argument("--families", default="", help="comma-separated families (default all)")
    parser.add_argument("--seed", type=int, default=1, help="random seed")


def covered(name: str, key: str, truth: float, lo: float, hi: float) -> bool:
    if key == "phase_rad":  # circular: the truth moved next to the interval's centre
        c = 0.5 * (lo + hi)
        truth = c + (truth - c + np.pi) % (2 * np.pi) - np.pi
    return lo <= truth <= hi


def draw(name: str, rng: np.random.Generator) -> tuple[dict[str, float], int, int]:
    """One log's truth, its generator's seed and its bootstrap's, drawn in the bench's order."""
    params = {k: float(rng.uniform(*r)) for k, r in FAMILIES[name].items()}
    return params, int(rng.integers(1 << 31)), int(rng.integers(1 << 31))


def one_log(
    name: str, drawn: tuple[dict[str, float], int, int], args: argparse.Namespace
) -> dict[str, bool]:
    from scipy import stats

    from tools.analysis.core import _canonical, _ci
    from tools.analysis.data import StepData, Units
    from tools.analysis.fit import bootstrap, fit_new
    from tools.analysis.hidden.generator import generate
    from tools.analysis.model import DataRanges, Model

    params, log_seed, boot_seed = drawn
    cols = generate({name: params}, SIGMA_MM, args.runs, args.steps, log_seed)
    data = StepData.from_columns(cols)
    model = Model.of((name,), DataRanges.of(data))
    base = fit_new(Model.of((), model.ranges), data, None, None)
    fit = fit_new(model, data, base, name)
    units = Units.of(data)
    reps = bootstrap(fit, data, units, args.bootstrap, boot_seed)
    widen = float(stats.t.ppf(0.975, max(units.n_units - 1, 1)) / stats.norm.ppf(0.975))
    ci = _ci(fit, reps, widen)
    rep = _canonical(name, fit.model.split(fit.x)[name], ci[name])
    out = {}
    for k, v in params.items():
        if FAMILIES[name][k][1] == 0.0:
            continue  # a part held at zero: its interval sits on the bound
        lo, hi = rep.ci95[k]
        out[k] = covered(name, k, v, lo, hi)
    return out


def run(args: argparse.Namespace) -> BenchResult:
    import tools.analysis.core  # noqa: F401  (imported once, before the workers fork)

    fams = [f.strip() for f in args.families.split(",") if f.strip()] or list(FAMILIES)
    bad = [f for f in fams if f not in FAMILIES]
    if bad:
        raise ValueError(f"unknown family {bad[0]} (known: {', '.join(FAMILIES)})")
    rows = []
    rng = np.random.default_rng(args.seed)
    for name in fams:
        t0 = time.perf_counter()
        hits: dict[str, list[bool]] = {}
        logs = [draw(name, rng) for _ in range(args.logs)]  # the logs on every core
        for out in pmap(partial(one_log, name, args=args), logs):
            for k, ok in out.items():
                hits.setdefault(k, []).append(ok)
        for k, h in hits.items():
            cov = float(np.mean(h))
            rows.append(
                {
                    "family": name,
                    "parameter": k,
                    "logs": len(h),
                    "coverage": cov,
                    "verdict": "met" if TARGET[0] <= cov <= TARGET[1] else "not met",
                    "wall_s": time.perf_counter() - t0,
                }
            )
    n_met = sum(r["verdict"] == "met" for r in rows)
    figures = {
        "parameters": len(rows),
        "in_target": n_met,
        "target": list(TARGET),
        "coverage": {f"{r['family']}.{r['parameter']}": r["coverage"] for r in rows},
    }
    res = BenchResult(NAME, rows, figures)
    res.notes.append(
        f"{args.runs} runs x {args.steps} steps per log, sigma {SIGMA_MM} mm, "
        f"bootstrap {args.bootstrap}; target coverage {TARGET[0]:.0%}-{TARGET[1]:.0%}"
    )
    return res.with_target("parameters with coverage in 90-98 %", n_met, len(rows), at_most=False)
